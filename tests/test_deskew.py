"""Deskew by IMU back-propagation (deskew.py): a simulated constant rotation (plus translation)
during a sweep; deskewed points must coincide with the points measured at the end pose."""
from __future__ import annotations

import numpy as np

from r2live_ti.config import ImuConfig
from r2live_ti.estimator.deskew import (cap_indices, deskew_points, rotate_vectors,
                                        voxel_downsample_indices)
from r2live_ti.estimator.imu import ImuPropagator, gravity_vector
from r2live_ti.estimator.state import FilterState, NavState
from r2live_ti.geometry import exp_so3

G = gravity_vector(9.81)


def _sweep(omega, v, T=0.1, rate=200.0, n_pts=2000, seed=40):
    """Constant body rate `omega` and constant world velocity `v` over a sweep of T seconds."""
    rng = np.random.default_rng(seed)
    R0, p0 = exp_so3([0.05, -0.1, 0.7]), np.array([1.0, 2.0, 0.5])

    def pose(t):
        return R0 @ exp_so3(omega * t), p0 + v * t

    fs = FilterState(NavState(R0, p0, np.eye(3), np.zeros(3), v, np.zeros(3), np.zeros(3), 0.0))
    prop = ImuPropagator(ImuConfig(rate_hz=rate))

    def meas(t):
        R, _ = pose(t)
        return omega, R.T @ (-G)  # no world acceleration: specific force = -R^T g

    prop.reset(*meas(0.0))
    steps = []
    for k in range(1, int(round(T * rate)) + 1):
        steps += prop.propagate_to(fs, k / rate, *meas(k / rate))
    q_G = rng.uniform(-10, 10, size=(n_pts, 3))
    t_j = np.sort(rng.uniform(0.0, T, n_pts))
    R_j = np.stack([pose(t)[0] for t in t_j])
    p_j = np.stack([pose(t)[1] for t in t_j])
    p_I = np.einsum("nji,nj->ni", R_j, q_G - p_j)  # measured at their own times: R_j^T (q - p_j)
    R_end, p_end = pose(T)
    expected = (q_G - p_end) @ R_end            # as measured from the end pose
    return p_I, t_j, steps, fs.nav, expected


def test_constant_rotation_deskews_to_end_pose():
    omega = np.array([0.0, 0.0, 2.0])  # 2 rad/s yaw: ~11 deg over the sweep
    p_I, t_j, steps, nav_end, expected = _sweep(omega, np.zeros(3))
    out = deskew_points(p_I, t_j, steps, nav_end.R_GI, nav_end.p_GI)
    err = np.linalg.norm(out - expected, axis=1)
    raw_err = np.linalg.norm(p_I - expected, axis=1)
    assert raw_err.max() > 0.5          # without deskew points far away are off by metres
    assert err.max() < 1e-6


def test_rotation_and_translation_deskew():
    omega = np.array([0.8, -1.2, 3.0])
    v = np.array([1.5, -0.5, 0.2])
    p_I, t_j, steps, nav_end, expected = _sweep(omega, v)
    out = deskew_points(p_I, t_j, steps, nav_end.R_GI, nav_end.p_GI)
    err = np.linalg.norm(out - expected, axis=1)
    assert err.max() < 1e-4  # limited by the second-order velocity integration, not by deskew


def test_points_outside_the_steps_extrapolate():
    omega = np.array([0.0, 0.0, 1.0])
    p_I, t_j, steps, nav_end, expected = _sweep(omega, np.zeros(3), T=0.1)
    # drop the first 40 ms of steps: early points extrapolate the first remaining step's motion
    late = [s for s in steps if s.t0_s >= 0.04 - 1e-12]
    out = deskew_points(p_I, t_j, late, nav_end.R_GI, nav_end.p_GI)
    assert np.linalg.norm(out - expected, axis=1).max() < 1e-6  # constant rate: exact
    np.testing.assert_array_equal(deskew_points(p_I, t_j, [], nav_end.R_GI, nav_end.p_GI), p_I)


def test_rotate_vectors_matches_matrices():
    rng = np.random.default_rng(41)
    r = rng.normal(size=(50, 3)) * np.r_[np.full(25, 1e-9), np.ones(25)][:, None]
    v = rng.normal(size=(50, 3))
    np.testing.assert_allclose(rotate_vectors(r, v), np.einsum("nij,nj->ni", exp_so3(r), v), atol=1e-12)


def test_voxel_downsample_keeps_one_point_per_voxel_nearest_centroid():
    rng = np.random.default_rng(42)
    pts = rng.uniform(-2, 2, size=(5000, 3)).astype(np.float32)
    idx = voxel_downsample_indices(pts, 0.5)
    keys = np.floor(pts.astype(np.float64) / 0.5).astype(np.int64)
    uniq = {tuple(k) for k in keys}
    assert len(idx) == len(uniq) == len({tuple(k) for k in keys[idx]})
    assert np.all(np.diff(idx) > 0)
    np.testing.assert_array_equal(idx, voxel_downsample_indices(pts, 0.5))  # deterministic
    # the kept point of one voxel is the one nearest to that voxel's centroid
    k0 = tuple(keys[idx[0]])
    members = np.flatnonzero(np.all(keys == k0, axis=1))
    c = pts[members].astype(np.float64).mean(0)
    assert idx[0] == members[np.argmin(np.linalg.norm(pts[members] - c, axis=1))]
    assert len(voxel_downsample_indices(pts, 0.0)) == len(pts)


def test_cap_indices():
    assert cap_indices(10, 20).tolist() == list(range(10))
    idx = cap_indices(10_000, 4000)
    assert len(idx) == 4000 and idx[0] == 0 and idx[-1] == 9999 and np.all(np.diff(idx) > 0)


def test_voxel_first_indices():
    from r2live_ti.estimator.deskew import voxel_first_indices

    rng = np.random.default_rng(43)
    pts = rng.uniform(-2, 2, size=(3000, 3))
    idx = voxel_first_indices(pts, 0.5)
    keys = [tuple(k) for k in np.floor(pts / 0.5).astype(np.int64)]
    first = {}
    for i, k in enumerate(keys):
        first.setdefault(k, i)
    assert idx.tolist() == sorted(first.values())
