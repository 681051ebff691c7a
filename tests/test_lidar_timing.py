"""LiDAR point timing end to end (issue 4: "a 3 ms LiDAR timing offset?").

A point's absolute time is `LidarScan.stamp_ns + time_offset_s`; it must be the time of the pose
the simulator ray-cast it from, and that pose must be what the ground-truth stream (IMU pose,
200 Hz) and the calibrated T_IL give. Both checks estimate the best common time shift delta of
all points of noise-free scans against known planes: the signed plane distance
r_i(delta) = n_i . (R_GI(t_i + delta) p_I,i + p_GI(t_i + delta)) - d_i is linearised in delta
(central difference) and delta = -sum(r g) / sum(g^2). A 3 ms timing error moves a point by
~3 mm at ~1 m/s and gives delta ~ -3 ms; the checks require |delta| at the microsecond level.
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from r2live_ti.io.sources import open_source
from r2live_ti.sim import SensorRig, simulate
from r2live_ti.sim import recording as sim_mod
from r2live_ti.sim import textures as tx
from r2live_ti.sim.lidar import lidar_spec, simulate_scan
from r2live_ti.sim.raycast import RayCaster
from r2live_ti.sim.world import Material, WorldBuilder, build_world
from r2live_ti.types import LidarScan, PoseStamped

SPEED_M_S = 1.1
YAW_RATE_RAD_S = 0.4
R_IL = Rotation.from_euler("zyx", [4.0, -6.0, 1.5], degrees=True).as_matrix()
P_IL = np.array([0.12, -0.04, 0.09])


def imu_pose(t):
    """Constant-velocity, constant-yaw-rate IMU pose (R_GI (M,3,3), p_GI (M,3)) at times t (s)."""
    t = np.atleast_1d(np.asarray(t, np.float64))
    p = np.stack([SPEED_M_S * t, 0.3 * t, np.full_like(t, 1.2)], axis=1)
    R = Rotation.from_rotvec(np.outer(YAW_RATE_RAD_S * t, [0.0, 0.0, 1.0])).as_matrix()
    return R, p


def lidar_pose(t):
    """The LiDAR rigidly mounted at (R_IL, P_IL): x_I = R_IL x_L + p_IL."""
    R, p = imu_pose(t)
    return R @ R_IL, p + R @ P_IL


def best_time_shift(pose_fn, t_s, p_I, n, d, h_s=1e-3):
    """(delta (s), rms residual (m)) of points p_I (IMU frame) at times t_s on planes n.x = d."""
    def resid(dt):
        R, p = pose_fn(t_s + dt)
        return np.einsum("nj,nj->n", n, np.einsum("nij,nj->ni", R, p_I) + p) - d

    r = resid(0.0)
    g = (resid(h_s) - resid(-h_s)) / (2 * h_s)
    return -float(r @ g) / float(g @ g), float(np.sqrt(np.mean(r * r)))


@pytest.fixture(scope="module")
def walls(ti_cpu):
    """A wall ahead (normal -x) and one on the left (normal -y), both large."""
    bld = WorldBuilder("timing_walls", 0)
    mat = Material(tx.UNIFORM, (0.8, 0.8, 0.8), (0, 0, 0), 1.0, (0, 0, 0, 0))
    bld.quad((8.0, 20.0, -20.0), (0, -40.0, 0), (0, 0, 40.0), mat)   # x = 8, edge_u x edge_v = -x
    bld.quad((-20.0, 4.0, -20.0), (40.0, 0, 0), (0, 0, 40.0), mat)   # y = 4, normal -y
    w = bld.build(np.zeros((2, 3)))
    return w, RayCaster(w)


def test_simulated_points_sit_at_the_pose_of_their_own_time(walls):
    w, rc = walls
    t0 = 0.5
    scan, truth = simulate_scan(rc, lidar_pose, t0, np.random.default_rng(0), lidar_spec("avia").noiseless(),
                                with_truth=True)
    assert scan.points_L.shape[0] > 10_000
    t = t0 + scan.time_offset_s.astype(np.float64)           # what a LidarScan record carries (f32 offsets)
    np.testing.assert_allclose(t, truth.times_s, atol=2e-9)  # f32 offsets of < 0.1 s: ns-exact
    assert scan.time_offset_s.min() < 1e-5 and 0.099 < scan.time_offset_s.max() < 0.1  # stamp = sweep start
    p_I = scan.points_L.astype(np.float64) @ R_IL.T + P_IL
    sid = truth.surface_id
    assert set(np.unique(sid)) == {0, 1}                     # both walls seen
    n, d = w.normal[sid], np.einsum("nj,nj->n", w.normal[sid], w.corner[sid])
    delta, rms = best_time_shift(imu_pose, t, p_I, n, d)
    assert abs(delta) < 2e-6 and rms < 2e-5
    # the estimate is sensitive: points stamped 3 ms late are found 3 ms late, ~3 mm off the walls
    delta_late, rms_late = best_time_shift(imu_pose, t + 3e-3, p_I, n, d)
    assert abs(delta_late + 3e-3) < 2e-5 and rms_late > 1e-3


@pytest.fixture(scope="module")
def noiseless_demo(ti_cpu, tmp_path_factory):
    rig = dataclasses.replace(SensorRig(), lidar_range_noise_m=0.0)
    path = tmp_path_factory.mktemp("sim") / "demo_timing.mcap"
    simulate("demo", path, seed=3, duration_s=2.5, camera=False, start_moving=True, rig=rig)
    return path, build_world("demo", 3)


def _ground_truth(path):
    T, P, Q = [], [], []
    for r in open_source(path, roles=("ground_truth",)):
        if isinstance(r, PoseStamped):
            T.append(r.stamp_ns), P.append(r.p_GI), Q.append(r.quat_GI_xyzw)
    ts = (np.array(T, np.int64) - sim_mod.STAMP_EPOCH_NS) * 1e-9
    P, slerp = np.array(P), Slerp(ts, Rotation.from_quat(np.array(Q)))

    def pose(t):
        t = np.clip(np.atleast_1d(t), ts[0], ts[-1])
        return slerp(t).as_matrix(), np.stack([np.interp(t, ts, P[:, a]) for a in range(3)], axis=1)

    return ts, pose


def test_recorded_scans_match_the_ground_truth_clock(noiseless_demo):
    """simulate -> MCAP -> reader -> GT stream + T_IL: noise-free points land on the world's
    surfaces at their own time, with no common time shift (the chain behind issue 4's harness)."""
    path, world = noiseless_demo
    ts, gt_pose = _ground_truth(path)
    src = open_source(path, roles=("lidar",))
    T_IL = np.array(src.calibration()["T_IL"])
    scans = [s for s in src if isinstance(s, LidarScan)]
    assert len(scans) >= 20
    rng = np.random.default_rng(0)
    t_all, pI_all, n_all, d_all = [], [], [], []
    for s in scans[::3]:
        t = (s.stamp_ns - sim_mod.STAMP_EPOCH_NS) * 1e-9 + s.time_offset_s.astype(np.float64)
        assert s.end_stamp_ns - s.stamp_ns == round(float(s.time_offset_s.max()) * 1e9)
        if t.min() < ts[0] + 0.01 or t.max() > ts[-1] - 0.01:
            continue
        sel = rng.choice(t.size, min(t.size, 1500), replace=False)
        p_I = s.points_xyz[sel].astype(np.float64) @ T_IL[:3, :3].T + T_IL[:3, 3]
        R, p = gt_pose(t[sel])
        dist, sid = world.closest_surface(np.einsum("nij,nj->ni", R, p_I) + p)
        ok = dist < 0.05                                     # drop the rare point nearer another quad
        assert ok.mean() > 0.98 and np.percentile(dist, 99) < 5e-4
        n = world.normal[sid[ok]]
        t_all.append(t[sel][ok]), pI_all.append(p_I[ok]), n_all.append(n)
        d_all.append(np.einsum("nj,nj->n", n, world.corner[sid[ok]]))
    assert len(t_all) >= 5
    t, p_I, n, d = (np.concatenate(a) for a in (t_all, pI_all, n_all, d_all))
    delta, rms = best_time_shift(gt_pose, t, p_I, n, d)
    assert abs(delta) < 5e-6 and rms < 5e-5
    delta_late, _ = best_time_shift(gt_pose, t + 3e-3, p_I, n, d)
    assert abs(delta_late + 3e-3) < 1e-4
