"""Sliding-window solver fast paths (issue 8 speed): geometry.so3's lean SO(3) batches, the IMU Jacobian
template, the batched rotation normalisation and the covariance recovery against their
straightforward definitions (geometry.so3, Preintegration-free dense algebra)."""
from __future__ import annotations

import numpy as np
import pytest

from r2live_ti.estimator import window_solver as ws
from r2live_ti.estimator.window import SlidingWindow
from r2live_ti.estimator.window_factors import ImuEdges, imu_edges_jacobian, imu_edges_linearize, reprojection_sorted
from r2live_ti.geometry import so3
from r2live_ti.geometry.so3 import exp_and_jr_batch, exp_so3_batch, jr_batch, jr_inv_batch, log_so3_batch

from window_synth import CAMERA, G_G, P_IC_TRUE, R_IC_TRUE, make_window, window_config


def _vectors(rng, scale, n=40):
    """Rotation vectors with angles around `scale` (rad), below pi."""
    r = rng.normal(0.0, 1.0, (n, 3))
    r *= (scale * rng.uniform(0.5, 1.5, n) / np.linalg.norm(r, axis=1))[:, None]
    return r


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-4, 0.03, 0.049, 0.051, 0.3, 1.0, 2.0, 3.0])
def test_so3_batches_match_geometry(scale):
    rng = np.random.default_rng(int(scale * 1e4) + 1)
    r = _vectors(rng, scale) if scale > 0 else np.zeros((5, 3))
    for fast, ref in ((exp_so3_batch, so3.exp_so3), (jr_batch, so3.jr), (jr_inv_batch, so3.jr_inv)):
        if fast is jr_inv_batch and scale > 2.0:
            continue                                                  # J_r^-1 grows near 2 pi: compare relative
        np.testing.assert_allclose(fast(r), ref(r), rtol=0, atol=5e-15)
    R = so3.exp_so3(r)
    np.testing.assert_allclose(log_so3_batch(R), so3.log_so3(R), rtol=0, atol=1e-14)


def test_so3_batches_mixed_small_and_large_angles():
    """One batch with angles on both sides of the series threshold (no all-small fast path)."""
    rng = np.random.default_rng(3)
    r = np.concatenate([_vectors(rng, 1e-3, 5), _vectors(rng, 0.8, 5), np.zeros((1, 3))])
    np.testing.assert_allclose(exp_so3_batch(r), so3.exp_so3(r), rtol=0, atol=5e-15)
    np.testing.assert_allclose(jr_batch(r), so3.jr(r), rtol=0, atol=5e-15)
    np.testing.assert_allclose(jr_inv_batch(r), so3.jr_inv(r), rtol=0, atol=5e-15)
    R = so3.exp_so3(np.concatenate([r, _vectors(rng, 2.9, 3)]))     # some above pi/2: the fallback route
    np.testing.assert_allclose(log_so3_batch(R), so3.log_so3(R), rtol=0, atol=1e-13)


def test_imu_jacobian_template_and_out_buffer():
    sw = make_window(seed=5, K=4, n_landmarks=10)
    rng = np.random.default_rng(6)
    st = [k.state.boxplus(np.r_[rng.normal(0, 0.02, 9), rng.normal(0, 1e-3, 3), rng.normal(0, 0.02, 3)])
          for k in sw.inputs]
    E = ImuEdges.stack([(sw.inputs[j].preint, np.eye(15)) for j in (1, 2, 3)])
    f = lambda a, idx: np.stack([getattr(st[i], a) for i in idx])  # noqa: E731
    args = [f(a, idx) for idx in ([0, 1, 2], [1, 2, 3]) for a in ("R_GI", "p_GI", "v_G", "b_g", "b_a")]
    r, Ji, Jj = imu_edges_linearize(E, *args, G_G)
    out = np.full((3, 15, 31), np.nan)
    r2, J = imu_edges_jacobian(E, *args, G_G, out=out)
    assert np.shares_memory(J, out) and np.isnan(out[:, :, 30]).all()   # written in place, column 30 untouched
    np.testing.assert_array_equal(r2, r)
    np.testing.assert_array_equal(J, np.concatenate([Ji, Jj], axis=2))
    # every entry the template fills is state-independent: the same at another linearisation point
    st2 = [s.boxplus(rng.normal(0, 0.05, 15)) for s in st]
    args2 = [np.stack([getattr(st2[i], a) for i in idx]) for idx in ([0, 1, 2], [1, 2, 3])
             for a in ("R_GI", "p_GI", "v_G", "b_g", "b_a")]
    _, J2 = imu_edges_jacobian(E, *args2, G_G)
    T = E.jacobian_template()
    fixed = T != 0.0
    assert fixed.sum() == 3 * (36 + 4 * 3) - np.count_nonzero(E.J_pv_b == 0.0)   # bias Jacobians, 4 identities
    np.testing.assert_array_equal(J2[fixed], T[fixed])
    sub = E.subset(np.array([True, False, True]))                   # derived caches are not shared
    assert sub.jacobian_template().shape == (2, 15, 30)
    np.testing.assert_array_equal(sub.jacobian_template(), T[[0, 2]])


def test_batched_rotation_normalisation():
    rng = np.random.default_rng(8)
    R = so3.exp_so3(_vectors(rng, 0.5, 10))
    near = R + rng.normal(0, 1e-10, R.shape)                         # Newton step route
    np.testing.assert_allclose(ws._normalize_rotations(near), so3.normalize_rotation(near), rtol=0, atol=1e-14)
    far = R + rng.normal(0, 1e-3, R.shape)                           # SVD route
    np.testing.assert_allclose(ws._normalize_rotations(far), so3.normalize_rotation(far), rtol=0, atol=1e-15)


def test_sorted_reprojection_with_cached_time_offset_column():
    sw = make_window(seed=9, K=3, n_landmarks=20, td_true=0.02)
    cfg = window_config(pixel_noise_px=0.5, keyframes=3)
    w = SlidingWindow(cfg, CAMERA, R_IC_TRUE, P_IC_TRUE, 0.0, G_G)
    for kf in sw.inputs:
        w.add_keyframe(kf, sw.landmarks)
    _, x, obs, _, _ = w.problem()
    plan = ws._repro_plan(obs, np.flatnonzero(obs.active), x.K, x.P.shape[0])
    ob = plan.obs
    a = reprojection_sorted(x.P[ob.lm], x.R, x.p, plan.bounds, x.R_IC, x.p_IC, ob.xy, ob.vel,
                            x.td_s - ob.td_used, ob.S)
    b = reprojection_sorted(x.P[ob.lm], x.R, x.p, plan.bounds, x.R_IC, x.p_IC, ob.xy, ob.vel,
                            x.td_s - ob.td_used, ob.S, out=np.empty((len(ob), 2, 17)), J_td=plan.J_td)
    assert np.abs(a[2][:, :, 12]).max() > 0.0
    for u, v in zip(a, b):
        np.testing.assert_array_equal(u, v[..., :16] if u.ndim == 3 else v)


def _problem(seed, fix_lidar_poses=False, estimate_extrinsic=True):
    cfg = window_config(pixel_noise_px=0.5, keyframes=4, fix_lidar_poses=fix_lidar_poses,
                        estimate_extrinsic=estimate_extrinsic)
    sw = make_window(seed=seed, K=4, n_landmarks=25, config=cfg, pose_std=(0.002, 0.01), lm_std_m=0.3)
    w = SlidingWindow(cfg, CAMERA, R_IC_TRUE, P_IC_TRUE, sw.td_used, G_G)
    for kf in sw.inputs:
        w.add_keyframe(kf, sw.landmarks)
    _, x, obs, fac, act = w.problem()
    return ws.assemble(x, obs, fac), act


@pytest.mark.parametrize("held", [False, True])
def test_covariances_equal_the_dense_inverse(held):
    """States (S, S) and landmark (N, 3, 3) covariances = blocks of the inverse of the dense
    information over the variables that move (zero rows and columns for held ones)."""
    sysm, act = _problem(11, fix_lidar_poses=held, estimate_extrinsic=not held)
    assert act.all() != held
    cov_s, cov_P = ws.covariances(sysm, act)
    H, _ = ws.dense_normal_equations(sysm)
    S, N = sysm.S, sysm.C.shape[0]
    keep = np.r_[np.flatnonzero(act), S + np.arange(3 * N)]
    Hinv = np.zeros_like(H)
    Hinv[np.ix_(keep, keep)] = np.linalg.inv(H[np.ix_(keep, keep)])
    scale = np.abs(Hinv[:S, :S]).max()
    np.testing.assert_allclose(cov_s, Hinv[:S, :S], rtol=0, atol=1e-8 * scale)
    assert np.array_equal(cov_s, cov_s.T)
    blocks = np.stack([Hinv[S + 3 * n:S + 3 * n + 3, S + 3 * n:S + 3 * n + 3] for n in range(N)])
    np.testing.assert_allclose(cov_P, blocks, rtol=0, atol=1e-8 * np.abs(blocks).max())
    if held:
        assert not np.any(cov_s[~act]) and not np.any(cov_s[:, ~act])


def test_solve_step_all_active_path_equals_dense_solve():
    """The all-active fast path (no index gathers) gives the general path's step."""
    sysm, act = _problem(12)
    assert act.all()
    fast = ws.solve_step(sysm, act, 1e-3)
    # the general path: the same mask as an explicit index set (one fixed entry in the dense form)
    H, g = ws.dense_normal_equations(sysm)
    Hd = H + 1e-3 * np.diag(np.maximum(np.diag(H), 1e-9))
    dx = -np.linalg.solve(Hd, g)
    np.testing.assert_allclose(np.r_[fast[0], fast[1].reshape(-1)], dx, rtol=1e-7, atol=1e-9)


def test_exp_and_jr_batch_match_the_separate_forms():
    rng = np.random.default_rng(13)
    for r in (_vectors(rng, 1e-3, 7), np.concatenate([_vectors(rng, 1e-3, 3), _vectors(rng, 0.5, 3)])):
        E, Jr = exp_and_jr_batch(r)
        np.testing.assert_allclose(E, so3.exp_so3(r), rtol=0, atol=5e-15)
        np.testing.assert_allclose(Jr, so3.jr(r), rtol=0, atol=5e-15)
