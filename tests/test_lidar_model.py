"""LiDAR point-to-plane model (models/lidar_plane.py) over the map's NumPy reference backend:
H_j^l (Appendix C, common.md convention) vs central differences of e(x (+) dx), and the model
inside the iterated update recovering a perturbed pose."""
from __future__ import annotations

import numpy as np
import pytest

from r2live_ti.config import Config
from r2live_ti.estimator.esikf import iterated_update
from r2live_ti.estimator.models.lidar_plane import POSE_COLS, LidarPlaneModel
from r2live_ti.estimator.state import DIM, FilterState, NavState
from r2live_ti.geometry import exp_so3
from r2live_ti.map import VoxelMap


def room_points(rng, n_per_plane=4000) -> np.ndarray:
    """Floor, ceiling and four walls of a 10 x 8 x 3 m room (metres, world frame)."""
    u = rng.uniform(0, 1, size=(6, n_per_plane, 2))
    planes = [
        np.c_[u[0, :, 0] * 10 - 5, u[0, :, 1] * 8 - 4, np.zeros(n_per_plane)],
        np.c_[u[1, :, 0] * 10 - 5, u[1, :, 1] * 8 - 4, np.full(n_per_plane, 3.0)],
        np.c_[np.full(n_per_plane, 5.0), u[2, :, 0] * 8 - 4, u[2, :, 1] * 3],
        np.c_[np.full(n_per_plane, -5.0), u[3, :, 0] * 8 - 4, u[3, :, 1] * 3],
        np.c_[u[4, :, 0] * 10 - 5, np.full(n_per_plane, 4.0), u[4, :, 1] * 3],
        np.c_[u[5, :, 0] * 10 - 5, np.full(n_per_plane, -4.0), u[5, :, 1] * 3],
    ]
    return np.concatenate(planes).astype(np.float32)


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(30)
    cfg = Config()
    vmap = VoxelMap(cfg.map, cfg.lidar, backend="numpy")
    vmap.insert(room_points(rng), np.array([0.0, 0.0, 1.5]))
    truth = NavState(exp_so3([0.02, -0.03, 0.4]), np.array([0.5, -0.3, 1.4]), np.eye(3), np.zeros(3),
                     np.zeros(3), np.zeros(3), np.zeros(3))
    pts_G = room_points(np.random.default_rng(31), 300).astype(np.float64)
    pts_I = ((pts_G - truth.p_GI) @ truth.R_GI).astype(np.float32)  # p_I = R^T (p_G - p)
    return vmap, truth, pts_I


def test_normal_equations_match_numerical_jacobian(scene):
    vmap, truth, pts_I = scene
    x = truth.boxplus(np.r_[0.01, -0.02, 0.015, 0.03, -0.02, 0.04, np.zeros(15)])
    ne = vmap.lidar_normal_equations(pts_I, x.R_GI, x.p_GI, debug=True)
    valid = ne.valid
    assert ne.n_inliers > 0.8 * len(pts_I)
    # residual e = n . (R p_I + p) + d with the plane fixed, as a function of the pose error
    n, d = ne.normal_G[valid], ne.plane_d_m[valid]
    P = pts_I[valid].astype(np.float64)

    def residuals(dx6):
        y = x.boxplus(np.r_[dx6, np.zeros(15)])
        return np.einsum("mj,mj->m", n, P @ y.R_GI.T + y.p_GI) + d

    np.testing.assert_allclose(residuals(np.zeros(6)), ne.residual_m[valid], atol=1e-5)
    eps = 1e-6
    H = np.stack([(residuals(e) - residuals(-e)) / (2 * eps) for e in np.eye(6) * eps], axis=1)
    w = ne.weight[valid]
    e0 = residuals(np.zeros(6))
    A_num = (H * w[:, None]).T @ H
    b_num = H.T @ (w * e0)
    np.testing.assert_allclose(ne.A, A_num, rtol=1e-4, atol=1e-3 * np.abs(A_num).max() * 1e-3)
    np.testing.assert_allclose(ne.b, b_num, rtol=1e-4, atol=1e-6 * np.abs(b_num).max())
    assert ne.sq_sum == pytest.approx(float(np.sum(w * e0 * e0)), rel=1e-4)


def test_model_adapts_the_map_answer(scene):
    vmap, truth, pts_I = scene
    model = LidarPlaneModel(vmap, pts_I, min_inliers=10)
    ne = model.normal_equations(truth)
    raw = vmap.lidar_normal_equations(pts_I, truth.R_GI, truth.p_GI)
    assert ne.cols.tolist() == POSE_COLS.tolist() == [0, 1, 2, 3, 4, 5]
    np.testing.assert_allclose(ne.A, raw.A)
    np.testing.assert_allclose(ne.b, raw.b)
    assert ne.n == raw.n_inliers and ne.name == "lidar"
    # at the true pose the residuals are tiny (noise-free points on the map's planes)
    assert ne.sq_sum / ne.n < 1.0
    # too few inliers -> no measurement
    few = LidarPlaneModel(vmap, pts_I, min_inliers=10 ** 6)
    assert few.normal_equations(truth) is None and few.too_few


def test_iterated_update_recovers_perturbed_pose(scene):
    vmap, truth, pts_I = scene
    d0 = np.zeros(DIM)
    d0[0:6] = [0.02, -0.015, 0.04, 0.15, -0.12, 0.08]  # ~2.7 deg, ~0.2 m
    x0 = truth.boxplus(d0)
    P = np.diag(np.r_[np.full(3, 0.05 ** 2), np.full(3, 0.3 ** 2), np.full(15, 1e-2)])
    fs = FilterState(x0, P)
    model = LidarPlaneModel(vmap, pts_I, min_inliers=10)
    res = iterated_update(fs, [model], max_iterations=15, eps=1e-4)
    err = fs.nav.boxminus(truth)
    assert res.updated and res.converged
    assert np.linalg.norm(err[3:6]) < 0.01 and np.linalg.norm(err[0:3]) < np.deg2rad(0.1)
    # the posterior pose is much tighter than the prior
    assert np.all(np.sqrt(np.diag(fs.P)[3:6]) < 0.05)


def test_cauchy_weight_from_the_configured_iteration(scene):
    """lidar.robust_from_iteration = 2: the first pass of a scan is plain least squares, the later
    ones carry the Cauchy weight (smaller information for the same correspondences)."""
    vmap, truth, pts_I = scene
    x = truth.boxplus(np.r_[0.0, 0.0, 0.004, 0.01, -0.01, 0.0, np.zeros(15)])
    base = vmap.params
    plain = vmap.lidar_normal_equations(pts_I, x.R_GI, x.p_GI)
    robust = vmap.lidar_normal_equations(pts_I, x.R_GI, x.p_GI, params=base.replace(robust_c=1.0))
    assert np.trace(robust.A) < 0.9 * np.trace(plain.A)

    class Spy:  # the map seen by the model, with robust params configured
        params = base.replace(robust_c=1.0, robust_from_iteration=2)

        def __init__(self):
            self.seen = []

        def lidar_normal_equations(self, p, R, t, **kw):
            self.seen.append(kw.get("params", self.params).robust_c)
            return vmap.lidar_normal_equations(p, R, t, **kw)

    spy = Spy()
    model = LidarPlaneModel(spy, pts_I, min_inliers=10, gate_m=0.5)
    first, second = model.normal_equations(x), model.normal_equations(x)
    assert spy.seen == [0.0, 1.0]
    np.testing.assert_allclose(first.A, plain.A, rtol=1e-12)
    np.testing.assert_allclose(second.A, robust.A, rtol=1e-12)
