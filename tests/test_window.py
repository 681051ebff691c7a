"""Sliding-window solver (issue 8): Schur step vs dense solve, gauge, convergence to the truth,
time offset, marginalisation, determinism."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from r2live_ti.errors import EstimatorError
from r2live_ti.estimator import window_solver as ws
from r2live_ti.estimator.window import KeyframeInput, SlidingWindow
from r2live_ti.estimator.window_factors import huber_cost, huber_weights, reprojection_factor

from window_synth import CAMERA, G_G, P_IC_TRUE, R_IC_TRUE, make_window, window_config


def _window(sw, cfg, inputs=None, landmarks=None) -> SlidingWindow:
    w = SlidingWindow(cfg, CAMERA, R_IC_TRUE, P_IC_TRUE, sw.td_used, G_G)
    for kf in (inputs or sw.inputs):
        w.add_keyframe(kf, landmarks or sw.landmarks)
    return w


def _truth_variables(sw, lm_ids, K0=0):
    tr = sw.truth[K0:]
    return ws.Variables(np.stack([s.R_GI for s in tr]), np.stack([s.p_GI for s in tr]),
                        np.stack([s.v_G for s in tr]), np.stack([s.b_g for s in tr]),
                        np.stack([s.b_a for s in tr]), R_IC_TRUE, P_IC_TRUE, sw.td_true,
                        np.array([sw.P_true[int(i)] for i in lm_ids]))


def _small(seed=0, K=4, n=25, **kw):
    cfg = window_config(pixel_noise_px=0.5, keyframes=K, **kw.pop("window", {}))
    return make_window(seed=seed, K=K, n_landmarks=n, config=cfg, pose_std=(0.002, 0.01), lm_std_m=0.3, **kw), cfg


def test_schur_step_equals_dense_solve():
    sw, cfg = _small(seed=1, td_true=0.01, outlier_fraction=0.05)
    w = _window(sw, cfg)
    lm_ids, x, obs, fac, act = w.problem()
    sysm = ws.assemble(x, obs, fac)
    assert np.any(sysm.weights < 1.0)                    # Huber active on the outliers
    H, g = ws.dense_normal_equations(sysm)
    for lam in (0.0, 1e-3):
        step = ws.solve_step(sysm, act, lam)
        Hd = H + lam * np.diag(np.maximum(np.diag(H), 1e-9))
        dx = -np.linalg.solve(Hd, g)
        np.testing.assert_allclose(np.r_[step[0], step[1].reshape(-1)], dx, rtol=1e-7, atol=1e-9)
        # predicted decrease of the quadratic model
        np.testing.assert_allclose(step[2], -(2 * g @ dx + dx @ H @ dx), rtol=1e-7)


def _naive_normal_equations(x, obs, fac, idx, with_priors):
    """Dense [H, g, cost] summed factor by factor in plain loops (the reference for the solver's
    index structures): reprojection of the observations idx with IRLS weights; with_priors adds
    the pose, velocity/bias and landmark priors."""
    K, N = x.K, x.P.shape[0]
    S = ws.KF_DIM * K + ws.G_DIM
    D = S + 3 * N
    H, g, cost = np.zeros((D, D)), np.zeros(D), 0.0
    o = ws.KF_DIM * K
    for n in idx:
        k, l = int(obs.kf[n]), int(obs.lm[n])
        t = reprojection_factor(x.P[l:l + 1], x.R[k:k + 1], x.p[k:k + 1], x.R_IC, x.p_IC, obs.xy[n:n + 1],
                                obs.vel[n:n + 1], np.array([x.td_s - obs.td_used[n]]), obs.S[n:n + 1])
        s = np.linalg.norm(t.r[0])
        w = float(huber_weights(np.array([s]), fac.huber_k)[0])
        cost += float(huber_cost(np.array([s]), fac.huber_k)[0])
        J = np.zeros((2, D))
        J[:, ws.KF_DIM * k:ws.KF_DIM * k + 6] = t.J_pose[0]
        J[:, o:o + ws.G_DIM] = t.J_glob[0]
        J[:, S + 3 * l:S + 3 * l + 3] = t.J_P[0]
        H += w * J.T @ J
        g += w * J.T @ t.r[0]
    if with_priors:
        for k in range(K):
            c = ws.KF_DIM * k
            if fac.pose_priors[k] is not None:
                r, Jp = fac.pose_priors[k].evaluate(x.R[k], x.p[k])
                H[c:c + 6, c:c + 6] += Jp.T @ Jp
                g[c:c + 6] += Jp.T @ r
                cost += float(r @ r)
            if fac.vb_priors[k] is not None:
                r, Jv = fac.vb_priors[k].evaluate([x.v[k], x.bg[k], x.ba[k]])
                H[c + 6:c + 15, c + 6:c + 15] += Jv.T @ Jv
                g[c + 6:c + 15] += Jv.T @ r
                cost += float(r @ r)
        for l in range(N):
            L = fac.L_P[l]
            r = L @ (x.P[l] - fac.P0[l])
            H[S + 3 * l:S + 3 * l + 3, S + 3 * l:S + 3 * l + 3] += L.T @ L
            g[S + 3 * l:S + 3 * l + 3] += L.T @ r
            cost += float(r @ r)
    return H, g, cost


@pytest.mark.parametrize("subset", [False, True])
def test_assembly_matches_factor_by_factor_sums(subset):
    """The vectorised assembly (per-solve index structures, compact B, batched priors) equals the
    plain factor-by-factor sum, Huber weights active; also for an unsorted subset of observations."""
    sw, cfg = _small(seed=4, K=5, n=30, td_true=0.01, outlier_fraction=0.05)
    lm_ids, x, obs, fac, act = _window(sw, cfg).problem()
    if subset:
        idx = np.random.default_rng(0).permutation(np.flatnonzero(obs.active))[: len(obs) // 2]
        sel = ws.Selection(obs=idx, kf_priors=(), imu_edges=(), lm_priors=np.zeros(0, np.int64),
                           globals_prior=False, marginal=False)
    else:
        idx = np.flatnonzero(obs.active)
        sel = ws.Selection(imu_edges=(), globals_prior=False, marginal=False)
    sysm = ws.assemble(x, obs, fac, sel)
    assert np.any(sysm.weights < 1.0)
    H, g = ws.dense_normal_equations(sysm)
    H0, g0, c0 = _naive_normal_equations(x, obs, fac, idx, with_priors=not subset)
    scale = np.abs(H0).max()
    np.testing.assert_allclose(H, H0, rtol=1e-10, atol=1e-12 * scale)
    np.testing.assert_allclose(g, g0, rtol=1e-10, atol=1e-12 * np.abs(g0).max())
    assert sysm.cost == pytest.approx(c0, rel=1e-12)
    rows = np.flatnonzero(np.any(sysm.B != 0.0, axis=(1, 2)))
    assert set(rows) <= set(ws._b_rows(sysm.S))                 # the compact B holds every non-zero row


def test_schur_step_with_fixed_variables_matches_dense_subsystem():
    sw, cfg = _small(seed=2, window={"fix_lidar_poses": True, "estimate_time_offset": False})
    w = _window(sw, cfg)
    lm_ids, x, obs, fac, act = w.problem()
    assert not act[0:6].any() and not act[-1]
    sysm = ws.assemble(x, obs, fac)
    H, g = ws.dense_normal_equations(sysm)
    full_act = np.r_[act, np.ones(H.shape[0] - act.size, bool)]
    a = np.flatnonzero(full_act)
    dx = np.zeros(H.shape[0])
    dx[a] = -np.linalg.solve(H[np.ix_(a, a)], g[a])
    step = ws.solve_step(sysm, act, 0.0)
    np.testing.assert_allclose(np.r_[step[0], step[1].reshape(-1)], dx, rtol=1e-7, atol=1e-10)


def test_gauge_well_posed_with_pose_priors_only():
    """With pose priors the information is full rank; without them (and without landmark priors)
    the global translation is an exact null space of the camera + IMU problem (yaw is held only by
    the first keyframe's velocity prior)."""
    sw, cfg = _small(seed=3, window={"landmark_prior_weight": 0.0, "landmark_prior_min_obs": 0})
    w = _window(sw, cfg)
    lm_ids, x, obs, fac, act = w.problem()
    def scaled_eigs(H):                                  # Jacobi scaling: units do not matter
        d = 1.0 / np.sqrt(np.diag(H))
        return np.linalg.eigvalsh(H * d[:, None] * d[None, :])

    H, _ = ws.dense_normal_equations(ws.assemble(x, obs, fac))
    ev = scaled_eigs(H)
    assert ev[0] > 1e-8
    fac_free = dataclasses.replace(fac, pose_priors=[None] * len(fac.pose_priors), _imu_cache=None)
    H2, _ = ws.dense_normal_equations(ws.assemble(x, obs, fac_free))
    ev2 = scaled_eigs(H2)
    assert np.sum(ev2 < 1e-12) == 3                      # global translation (yaw: only the v prior)


def test_solve_converges_to_truth_within_noise():
    cfg = window_config(pixel_noise_px=0.5, keyframes=10, max_iterations=20)
    sw = make_window(seed=4, config=cfg, td_true=0.02, pose_std=(0.002, 0.01), lm_std_m=0.3)
    w = _window(sw, cfg)
    lm_ids, x0, obs, fac, act = w.problem()
    cost_truth = ws.assemble(_truth_variables(sw, lm_ids), obs, fac).cost
    P_init = x0.P.copy()
    res = w.solve()
    assert res.converged
    assert res.cost_final < res.cost_initial
    assert res.cost_final <= cost_truth                  # at (or below) the truth's cost: a minimum
    # the minimum has the chi-square size of the residuals minus the fitted parameters
    n_res = 2 * res.n_obs
    assert 0.6 * n_res < res.cost_final < 1.2 * n_res
    P_true = np.array([sw.P_true[int(i)] for i in res.ids])
    e0 = np.linalg.norm(P_init - P_true, axis=1)
    e1 = np.linalg.norm(res.P_G - P_true, axis=1)
    assert np.median(e1) < 0.7 * np.median(e0)           # landmarks improved by >= 30 %
    e = res.P_G - P_true
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(res.cov_G), e)
    assert 0.3 < nees.mean() < 6.0                       # covariance of the right size (3 ideal)
    sd = np.sqrt(res.cov_globals[6, 6])
    assert abs(res.td_s - sw.td_true) < 3.5 * sd
    p_err = np.mean([np.linalg.norm(k.p_GI - s.p_GI) for k, s in zip(res.keyframes, sw.truth)])
    p_err0 = np.mean([np.linalg.norm(k.state.p_GI - s.p_GI) for k, s in zip(sw.inputs, sw.truth)])
    assert p_err < p_err0


def test_time_offset_recovered_with_tight_lidar_poses():
    cfg = window_config(pixel_noise_px=0.5, keyframes=10, max_iterations=20, fix_lidar_poses=True)
    sw = make_window(seed=5, config=cfg, td_true=0.02, td_used=0.0, pose_std=(1e-7, 1e-7), lm_std_m=0.3)
    res = _window(sw, cfg).solve()
    sd = np.sqrt(res.cov_globals[6, 6])
    assert sd < 0.005
    assert abs(res.td_s - 0.02) < 3.5 * sd
    assert abs(res.td_s - 0.02) < 0.01
    # poses were held: bit-identical to the filter's
    for k, kin in zip(res.keyframes, sw.inputs):
        np.testing.assert_array_equal(k.R_GI, kin.state.R_GI)
        np.testing.assert_array_equal(k.p_GI, kin.state.p_GI)


def test_held_extrinsic_follows_the_filter_and_time_offset_stays_unbiased():
    """window.estimate_extrinsic off: the window uses each keyframe's R_IC/p_IC (the filter's
    current extrinsic), not the stale one it was created with. With a 1 deg stale initial
    extrinsic the t_d estimate is pulled off; with the keyframes' (true) extrinsic it is recovered."""
    from r2live_ti.geometry import exp_so3

    cfg = window_config(pixel_noise_px=0.5, keyframes=10, max_iterations=20, fix_lidar_poses=True,
                        estimate_extrinsic=False)
    sw = make_window(seed=5, config=cfg, td_true=0.02, td_used=0.0, pose_std=(1e-7, 1e-7), lm_std_m=0.3)
    R_stale = R_IC_TRUE @ exp_so3(np.deg2rad([0.0, 1.0, 0.0]))
    p_stale = P_IC_TRUE + np.array([0.02, 0.0, 0.0])
    errs = {}
    for given in (False, True):
        w = SlidingWindow(cfg, CAMERA, R_stale, p_stale, sw.td_used, G_G)
        for kf in sw.inputs:
            w.add_keyframe(dataclasses.replace(kf, R_IC=R_IC_TRUE, p_IC=P_IC_TRUE) if given else kf, sw.landmarks)
        res = w.solve()
        np.testing.assert_array_equal(res.R_IC, R_IC_TRUE if given else R_stale)   # held, not estimated
        np.testing.assert_array_equal(res.p_IC, P_IC_TRUE if given else p_stale)
        errs[given] = abs(res.td_s - sw.td_true)
        sd = np.sqrt(res.cov_globals[6, 6])
    assert errs[True] < 3.5 * sd and errs[True] < 0.005
    assert errs[False] > errs[True]


def test_outliers_are_gated_and_downweighted():
    cfg = window_config(pixel_noise_px=0.5, keyframes=6, max_iterations=15)
    sw = make_window(seed=6, K=6, n_landmarks=60, config=cfg, pose_std=(0.002, 0.01), lm_std_m=0.2,
                     outlier_fraction=0.05)
    res = _window(sw, cfg).solve()
    assert res.n_outliers > 0
    P_true = np.array([sw.P_true[int(i)] for i in res.ids])
    assert np.median(np.linalg.norm(res.P_G - P_true, axis=1)) < 0.15


def _split_landmarks(sw, K0_only: int):
    """Inputs where keyframe 0 sees only its own landmarks (the first K0_only ids), which no
    other keyframe sees."""
    ids = sw.inputs[0].ids
    own = ids[:K0_only]
    out = []
    for k, kin in enumerate(sw.inputs):
        keep = np.isin(kin.ids, own) if k == 0 else ~np.isin(kin.ids, own)
        out.append(dataclasses.replace(kin, ids=kin.ids[keep], xy=kin.xy[keep], vel_xy=kin.vel_xy[keep]))
    return out


@pytest.mark.parametrize("shared", [False, True])
def test_marginalisation_equals_full_problem_step(shared):
    """Marginalising keyframe 0 (Schur complement into a prior on keyframe 1 + globals) and then
    taking a Gauss-Newton step gives the full problem's step on the remaining variables, at the
    linearisation point, when keyframe 0 observes only landmarks leaving with it. With shared
    landmarks its observations of them are dropped (documented), so the steps differ."""
    K = 4
    cfg_full = window_config(pixel_noise_px=0.5, keyframes=K + 1)
    cfg_marg = window_config(pixel_noise_px=0.5, keyframes=K)
    sw = make_window(seed=7, K=K + 1, n_landmarks=30, config=cfg_full, td_true=0.01,
                     pose_std=(0.002, 0.01), lm_std_m=0.3)
    inputs = sw.inputs if shared else _split_landmarks(sw, 10)
    full = _window(sw, cfg_full, inputs)
    marg = _window(sw, cfg_marg, inputs)
    assert len(marg) == K and marg.n_marginalised == 1 and len(full) == K + 1
    ids_f, dxs_f, dP_f, _ = full.linear_step()
    ids_m, dxs_m, dP_m, _ = marg.linear_step()
    common = np.isin(ids_f, ids_m)
    if shared:
        assert common.sum() == ids_m.size
        assert not np.allclose(dxs_f[15:], dxs_m, rtol=1e-3, atol=1e-6)
        return
    assert (~common).sum() == 10                           # keyframe 0's own landmarks left
    np.testing.assert_allclose(dxs_m, dxs_f[15:], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(dP_m, dP_f[common], rtol=1e-6, atol=1e-9)


def test_long_run_with_marginalisation_stays_consistent():
    cfg = window_config(pixel_noise_px=0.5, keyframes=5, max_iterations=10)
    sw = make_window(seed=8, K=14, n_landmarks=80, config=cfg, td_true=0.02, pose_std=(0.002, 0.01),
                     lm_std_m=0.3)
    w = SlidingWindow(cfg, CAMERA, R_IC_TRUE, P_IC_TRUE, 0.0, G_G)
    sds = []
    for k, kin in enumerate(sw.inputs):
        w.add_keyframe(kin, sw.landmarks)
        if k >= 1:
            res = w.solve()
            assert len(res.keyframes) == min(k + 1, 5)
            assert np.all(np.isfinite(res.P_G)) and np.isfinite(res.td_s)
            sds.append(np.sqrt(res.cov_globals[6, 6]))
    assert w.n_marginalised == 14 - 5
    J0 = w._marginal.J0
    assert np.all(np.linalg.eigvalsh(J0.T @ J0) > -1e-9)
    assert sds[-1] < sds[0]                              # t_d information accumulates through the prior
    assert abs(res.td_s - 0.02) < 3.5 * sds[-1] + 1e-3
    truth = sw.truth[-5:]
    p_err = np.mean([np.linalg.norm(k.p_GI - s.p_GI) for k, s in zip(res.keyframes, truth)])
    assert p_err < 0.02


@pytest.mark.parametrize("window", [{"fix_lidar_poses": True}, {"estimate_time_offset": False, "estimate_extrinsic": False}])
def test_marginalisation_with_held_variables(window):
    cfg = window_config(pixel_noise_px=0.5, keyframes=3, max_iterations=6, **window)
    pose_std = (1e-4, 5e-4) if window.get("fix_lidar_poses") else (0.002, 0.01)   # held poses must be good
    sw = make_window(seed=11, K=6, n_landmarks=40, config=cfg, td_true=0.0, pose_std=pose_std, lm_std_m=0.3)
    w = SlidingWindow(cfg, CAMERA, R_IC_TRUE, P_IC_TRUE, 0.0, G_G)
    for kin in sw.inputs:
        w.add_keyframe(kin, sw.landmarks)
        res = w.solve()
    assert w.n_marginalised == 3 and res.cost_final <= res.cost_initial
    # a window of the same last 3 keyframes built from scratch (no marginalisation prior): the
    # prior must not make the landmarks worse (it constrains keyframe 1 and the globals)
    fresh = SlidingWindow(cfg, CAMERA, R_IC_TRUE, P_IC_TRUE, 0.0, G_G)
    for j, kin in enumerate(sw.inputs[3:]):
        fresh.add_keyframe(kin if j else dataclasses.replace(kin, preint=None), sw.landmarks)
    ref = fresh.solve()
    P_true = np.array([sw.P_true[int(i)] for i in res.ids])
    np.testing.assert_array_equal(ref.ids, res.ids)
    err = np.median(np.linalg.norm(res.P_G - P_true, axis=1))
    assert err <= 1.05 * np.median(np.linalg.norm(ref.P_G - P_true, axis=1))
    if window.get("fix_lidar_poses"):
        for k, kin in zip(res.keyframes, sw.inputs[-3:]):
            np.testing.assert_array_equal(k.p_GI, kin.state.p_GI)
    else:
        assert res.td_s == 0.0 and np.array_equal(res.p_IC, P_IC_TRUE)
        assert np.all(res.cov_globals == 0.0)


def test_solve_is_deterministic():
    sw, cfg = _small(seed=9, K=5, n=40, td_true=0.01)
    r1, r2 = _window(sw, cfg).solve(), _window(sw, cfg).solve()
    for a, b in [(r1.P_G, r2.P_G), (r1.cov_G, r2.cov_G), (r1.R_IC, r2.R_IC), (r1.p_IC, r2.p_IC),
                 (r1.cov_globals, r2.cov_globals)]:
        np.testing.assert_array_equal(a, b)
    assert r1.td_s == r2.td_s and r1.cost_final == r2.cost_final and r1.iterations == r2.iterations
    for a, b in zip(r1.keyframes, r2.keyframes):
        np.testing.assert_array_equal(a.R_GI, b.R_GI)
        np.testing.assert_array_equal(a.v_G, b.v_G)


def test_bad_inputs_raise_typed_errors():
    sw, cfg = _small(seed=10, K=3, n=10)
    w = SlidingWindow(cfg, CAMERA, R_IC_TRUE, P_IC_TRUE, 0.0, G_G)
    with pytest.raises(EstimatorError, match="before any add_keyframe"):
        w.solve()
    kin = sw.inputs[0]
    bad = dataclasses.replace(kin, ids=kin.ids[::-1].copy())
    with pytest.raises(EstimatorError, match="ascending"):
        w.add_keyframe(bad, sw.landmarks)
    with pytest.raises(EstimatorError, match="positive definite"):
        w.add_keyframe(dataclasses.replace(kin, cov_pose=-np.eye(6)), sw.landmarks)
    # an empty preintegration (no IMU samples between the keyframes) is no IMU factor
    from r2live_ti.estimator.preintegration import ImuNoise, Preintegration
    empty = Preintegration(kin.state.b_g, kin.state.b_a, ImuNoise.from_config(cfg.imu))
    w.add_keyframe(dataclasses.replace(sw.inputs[0], frame_index=7), sw.landmarks)
    w.add_keyframe(dataclasses.replace(sw.inputs[1], preint=empty), sw.landmarks)
    assert w._kfs[-1].imu is None and w._kfs[-1].vb_prior is not None
    w.reset()
    # NaN observations are dropped, not fatal
    xy = kin.xy.copy()
    xy[0] = np.nan
    w.add_keyframe(dataclasses.replace(kin, xy=xy), sw.landmarks)
    assert isinstance(w.solve().P_G, np.ndarray)


def test_landmark_bookkeeping_and_restart_from_front_end():
    sw, cfg = _small(seed=12, K=3, n=20)
    w = SlidingWindow(cfg, CAMERA, R_IC_TRUE, P_IC_TRUE, 0.0, G_G)
    lms = dict(sw.landmarks)
    bad_id = int(sw.inputs[0].ids[0])
    lms[bad_id] = (sw.P_true[bad_id] + np.array([0.0, -3.0, 2.0]), np.eye(3) * 0.01)   # far off: gated
    lms[999999] = (np.zeros(3), np.eye(3))                                               # never observed
    w.add_keyframe(sw.inputs[0], lms)
    assert 999999 not in set(w.landmark_ids) and bad_id in set(w.landmark_ids)
    r1 = w.solve()
    assert r1.n_outliers >= 1
    # the front end re-triangulates the landmark: its observations pass the gate again
    lms[bad_id] = (sw.P_true[bad_id] + 0.01, np.eye(3) * 0.01)
    w.add_keyframe(sw.inputs[1], lms)
    r2 = w.solve()
    k = int(np.flatnonzero(r2.ids == bad_id)[0])
    assert np.linalg.norm(r2.P_G[k] - sw.P_true[bad_id]) < 0.3
    assert r2.n_outliers == 0


def test_keyframe_input_fields_match_interface():
    names = [f.name for f in dataclasses.fields(KeyframeInput)]
    assert names[:8] == ["frame_index", "state", "cov_pose", "ids", "xy", "vel_xy", "td_used_s", "preint"]
