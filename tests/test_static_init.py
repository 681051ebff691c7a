"""Static initialisation on the real EuRoC V1_01 IMU (ADIS16448): gravity direction vs ground
truth, gyro bias, the "never rests" and wrong-units errors."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from r2live_ti.config import Config, ImuConfig, replace
from r2live_ti.errors import InitializationError
from r2live_ti.estimator import Estimator, Initialized
from r2live_ti.estimator.imu import StaticInitializer, rotation_from_gravity
from r2live_ti.geometry import exp_so3, quat_wxyz_to_rot
from r2live_ti.types import ImuSample

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "euroc_v1_01_micro" / "mav0"
# The MAV idles with its propellers spinning: accelerometer std ~0.2 m/s^2 while on the ground.
EUROC_IMU = dict(init_max_accel_std_m_s2=0.3, init_max_gyro_std_rad_s=0.02)


@pytest.fixture(scope="module")
def euroc():
    if not (DATA / "imu0" / "data.csv").is_file():
        pytest.skip(f"EuRoC excerpt not found at {DATA} (shared recordings live beside the repository)")
    imu = np.loadtxt(DATA / "imu0" / "data.csv", delimiter=",", comments="#")
    gt = np.loadtxt(DATA / "state_groundtruth_estimate0" / "data.csv", delimiter=",", comments="#")
    return imu, gt


def _run(cfg: ImuConfig, imu: np.ndarray, scale: float = 1.0):
    init = StaticInitializer(cfg)
    t0 = imu[0, 0]
    for row in imu:
        res = init.add((row[0] - t0) * 1e-9, row[1:4], row[4:7] * scale)
        if res is not None:
            return res, t0
    return None, t0


def test_gravity_direction_and_gyro_bias_vs_ground_truth(euroc):
    imu, gt = euroc
    res, t0 = _run(ImuConfig(**EUROC_IMU), imu)
    assert res is not None
    t_ns = t0 + res.t_s * 1e9
    k = int(np.argmin(np.abs(gt[:, 0] - t_ns)))
    assert abs(gt[k, 0] - t_ns) < 0.03e9
    R_gt = quat_wxyz_to_rot(gt[k, 4:8])          # body (= IMU) in the gravity-aligned Vicon world
    up_gt = R_gt.T @ np.array([0.0, 0.0, 1.0])   # world up seen in the body frame
    up_est = res.R_GI.T @ np.array([0.0, 0.0, 1.0])
    angle_deg = np.degrees(np.arccos(np.clip(up_gt @ up_est, -1, 1)))
    assert angle_deg < 1.0
    # at rest the mean gyro is the bias (ground truth carries the estimated biases bw)
    assert np.linalg.norm(res.gyro_bias - gt[k, 11:14]) < 5e-3
    # the window really was at rest in the ground truth (speed below 5 cm/s)
    assert np.linalg.norm(gt[k, 8:11]) < 0.05
    # yaw is zero by construction: the body x axis has no world-y component when pitch/roll only
    assert abs(res.R_GI[1, 0]) < 1e-12


def test_rotation_from_gravity_inverts_the_reading():
    rng = np.random.default_rng(50)
    for _ in range(10):
        R = exp_so3(rng.normal(size=3) * 0.8)
        reading = R.T @ np.array([0.0, 0.0, 9.81])
        R_est = rotation_from_gravity(reading)
        np.testing.assert_allclose(R_est.T @ [0, 0, 1.0], reading / 9.81, atol=1e-12)
        np.testing.assert_allclose(R_est @ R_est.T, np.eye(3), atol=1e-12)


def test_never_rests_raises_clear_error(euroc):
    imu, _ = euroc
    flying = imu[imu[:, 0] > imu[0, 0] + 10e9]  # the MAV is airborne after ~5 s
    with pytest.raises(InitializationError, match="never rested") as exc:
        _run(ImuConfig(init_timeout_s=5.0, **EUROC_IMU), flying)
    assert "init_max_accel_std_m_s2" in str(exc.value)


def test_accelerometer_in_g_is_detected(euroc):
    imu, _ = euroc
    with pytest.raises(InitializationError, match="accel_in_g: g"):
        _run(ImuConfig(**EUROC_IMU), imu, scale=1.0 / 9.81)


def test_estimator_initialises_from_real_imu(euroc):
    imu, gt = euroc
    cfg = replace(Config(), imu=EUROC_IMU)
    est = Estimator(cfg, {}, lidar_map=None)
    events = []
    est.subscribe(events.append)
    for row in imu[:1200]:
        est.feed_imu(ImuSample(int(row[0]), row[1:4], row[4:7]))
    inits = [e for e in events if isinstance(e, Initialized)]
    assert len(inits) == 1 and est.initialized
    # 1200 samples = 6 s: propagated a few seconds from rest, the position stays within metres
    assert est.state.t_s == pytest.approx((imu[1199, 0] - imu[0, 0]) * 1e-9)
    assert np.linalg.norm(est.state.p_GI) < 5.0
    assert est.pose_covariance.shape == (6, 6)
