"""Online camera-IMU extrinsic (filter.estimate_extrinsic, state dr_IC / dp_IC; issue 5).

End to end (slow): a seeded `aggressive` simulation (rich rotation: the extrinsic needs
excitation) is run through the estimator with T_IC perturbed by 2 deg and 5 cm and
camera.anchor_landmarks on (the calibration mode: landmarks follow the estimated extrinsic); the
estimate must converge to within 0.3 deg and 1 cm of the simulator's extrinsic. Without anchored
landmarks (the default) landmarks positioned with the wrong extrinsic confirm it and the error
stays near 2 deg / 4 cm: that run is the control that shows the test can fail.

The sliding window (window.enabled) is switched off: this checks the filter's own estimate.
"""
from __future__ import annotations

import numpy as np
import pytest

from r2live_ti.geometry import exp_so3, log_so3

slow = pytest.mark.slow

SIM = dict(seed=5, duration_s=9.0)
ROT_ERR_RAD = np.deg2rad(2.0)
POS_ERR_M = 0.05


def perturbed_extrinsic(T_IC: np.ndarray) -> np.ndarray:
    """T_IC rotated by 2 deg about a skew axis and moved by 5 cm (right perturbation)."""
    ax = np.array([1.0, -1.0, 0.5]) / 1.5
    d = np.array([1.0, 1.0, -1.0]) / np.sqrt(3.0)
    T = np.array(T_IC, np.float64)
    T[:3, :3] = T[:3, :3] @ exp_so3(ROT_ERR_RAD * ax)
    T[:3, 3] = T[:3, 3] + POS_ERR_M * d
    return T


def test_perturbation_has_the_requested_size():
    T0 = np.eye(4)
    T = perturbed_extrinsic(T0)
    assert np.degrees(np.linalg.norm(log_so3(T[:3, :3]))) == pytest.approx(2.0, rel=1e-9)
    assert np.linalg.norm(T[:3, 3]) == pytest.approx(0.05, rel=1e-9)


def run_extrinsic(path, overrides: dict) -> list[tuple[float, float, float]]:
    """(t_s, rotation error deg, translation error m) of the extrinsic estimate at every image."""
    from r2live_ti.config import Config, replace
    from r2live_ti.estimator import Estimator
    from r2live_ti.io.sources import open_source
    from r2live_ti.map import VoxelMap
    from r2live_ti.pipeline import resolve_calibration

    cfg = replace(Config(), window={"enabled": False}, **overrides)
    src = open_source(path, io_config=cfg.io, roles=("imu", "lidar", "camera"))
    calib = resolve_calibration(src.calibration(), cfg)
    T_true = np.array(calib["T_IC"], np.float64)
    calib["T_IC"] = perturbed_extrinsic(T_true).tolist()
    est = Estimator(cfg, calib, VoxelMap(cfg.map, cfg.lidar), camera=True)
    curve = []

    def on_event(ev):
        if getattr(ev, "kind", None) == "camera":
            n = est.state
            curve.append((ev.stamp_s, float(np.degrees(np.linalg.norm(log_so3(T_true[:3, :3].T @ n.R_IC)))),
                          float(np.linalg.norm(n.p_IC - T_true[:3, 3]))))
    est.subscribe(on_event)
    try:
        for rec in src:
            est.feed(rec)
        est.finish()
    finally:
        src.close()
    return curve


@pytest.fixture(scope="module")
def recording(tmp_path_factory, ti_cpu):
    from r2live_ti.sim import simulate

    path = tmp_path_factory.mktemp("extrinsic") / "aggressive.mcap"
    simulate("aggressive", path, compressed_images=True, **SIM)
    return path


@slow
def test_extrinsic_converges_from_2deg_5cm(recording):
    curve = np.array(run_extrinsic(recording, {"camera": {"anchor_landmarks": True}}))
    assert curve.shape[0] > 100
    assert curve[0, 1] > 1.5 and curve[0, 2] > 0.04              # it started perturbed
    late = curve[curve[:, 0] > curve[-1, 0] - 1.0]                 # the last second
    assert late[:, 1].max() < 0.3                                  # deg
    assert late[:, 2].max() < 0.01                                 # m


@slow
def test_without_anchored_landmarks_the_wrong_extrinsic_is_confirmed(recording):
    curve = np.array(run_extrinsic(recording, {"camera": {"anchor_landmarks": False}}))
    assert curve[-1, 1] > 1.0 or curve[-1, 2] > 0.02
