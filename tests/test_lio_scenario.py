"""LiDAR-inertial odometry end to end on short seeded simulations (slow): simulator -> MCAP ->
source -> Estimator (Taichi map) -> ATE after SE(3) alignment (r2live_ti.eval)."""
from __future__ import annotations

import numpy as np
import pytest

from r2live_ti.config import Config
from r2live_ti.estimator import Estimator, FrameProcessed
from r2live_ti.eval import evaluate
from r2live_ti.eval.trajectory import Trajectory, trajectory_from_poses
from r2live_ti.geometry import rot_to_quat_xyzw
from r2live_ti.io.sources import open_source
from r2live_ti.map import VoxelMap
from r2live_ti.types import PoseStamped

pytestmark = pytest.mark.slow


def run_lio(path, cfg: Config | None = None):
    cfg = cfg or Config()
    src = open_source(path, io_config=cfg.io, roles=("imu", "lidar", "ground_truth"))
    est = Estimator(cfg, src.calibration(), VoxelMap(cfg.map, cfg.lidar, backend="taichi"))
    frames, gt = [], []
    est.subscribe(lambda e: frames.append(e) if isinstance(e, FrameProcessed) else None)
    for rec in src:
        if not est.feed(rec) and isinstance(rec, PoseStamped):
            gt.append(rec)
    est.finish()
    src.close()
    traj = Trajectory(stamps_s=np.array([f.stamp_ns for f in frames], np.float64) * 1e-9,
                      p=np.array([f.p_GI for f in frames]),
                      quat_xyzw=np.array([rot_to_quat_xyzw(f.R_GI) for f in frames]))
    return est, frames, evaluate(traj, trajectory_from_poses(gt), align="se3")


@pytest.fixture(scope="module")
def demo_mcap(tmp_path_factory, ti_cpu):
    from r2live_ti.sim import simulate

    path = tmp_path_factory.mktemp("lio") / "demo.mcap"
    simulate("demo", path, seed=3, duration_s=14.0, camera=False)
    return path


def test_demo_lio_accuracy(demo_mcap):
    est, frames, res = run_lio(demo_mcap)
    assert res["matched"] >= 100
    assert res["ate_rmse_m"] < 0.08
    health = [f.health for f in frames[1:]]
    assert not any(h["diverged"] for h in health)
    assert np.mean([h["too_few_correspondences"] for h in health]) < 0.05
    assert est.summary()["imu"]["out_of_order"] == 0


def test_lidar_blackout_recovers(tmp_path, ti_cpu):
    from r2live_ti.sim import simulate

    path = tmp_path / "blackout.mcap"
    simulate("demo", path, seed=4, duration_s=14.0, camera=False, faults="lidar_block:6-9")
    est, frames, res = run_lio(path)
    stamps = np.array([f.stamp_s for f in frames])
    t_rel = stamps - stamps[0]
    gap = np.diff(stamps).max()
    assert 2.8 < gap < 3.3  # the 3 s blackout is bridged by IMU propagation alone
    assert np.sum(t_rel > t_rel[np.argmax(np.diff(stamps)) + 1]) >= 30  # frames keep coming after it
    # IMU-only propagation for 3 s drifts (the tilt of the map frame vs gravity that the initial
    # accelerometer bias hides leaks in as ~0.5 g theta t^2); the first scan after the blackout
    # re-locks onto the map and the frames after it register normally
    first_after = int(np.argmax(np.diff(stamps))) + 1
    after = [f.health for f in frames[first_after + 1:]]
    assert frames[first_after].health["updated"] and frames[first_after].health["correction_pos_m"] > 0.01
    assert np.median([h["n_inliers"] / max(h["n_queried"], 1) for h in after]) > 0.6
    assert np.median([h["correction_pos_m"] for h in after]) < 0.02
    assert res["ate_rmse_m"] < 0.25
    assert not any(f.health["diverged"] for f in frames[1:])
