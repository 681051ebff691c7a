"""Alignment, association, ATE/RPE on constructed trajectories with known answers, and NEES."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from r2live_ti.eval import (AlignmentError, Trajectory, align_posyaw, align_umeyama, associate,
                            associate_trajectories, ate, evaluate, nees, nees_band, nees_monte_carlo,
                            rpe_delta, rpe_segments)
from r2live_ti.geometry import exp_so3


def _line(n, spacing_m=0.01, dt_s=0.01, yaw_rate_per_m=0.0, scale=1.0):
    s = np.arange(n) * spacing_m
    p = np.stack([scale * s, np.zeros(n), np.zeros(n)], 1)
    R = exp_so3(np.stack([np.zeros(n), np.zeros(n), yaw_rate_per_m * s], 1))
    return Trajectory.from_rotations(np.arange(n) * dt_s, p, R)


def test_umeyama_recovers_a_known_similarity():
    rng = np.random.default_rng(40)
    src = rng.normal(size=(200, 3)) * 5
    R = Rotation.from_rotvec([0.3, -0.7, 1.9]).as_matrix()
    t = np.array([1.0, -2.0, 3.0])
    dst = 2.5 * src @ R.T + t
    R_est, t_est, s_est = align_umeyama(src, dst, with_scale=True)
    np.testing.assert_allclose(R_est, R, atol=1e-12)
    np.testing.assert_allclose(t_est, t, atol=1e-11)
    assert abs(s_est - 2.5) < 1e-12
    R2, t2, s2 = align_umeyama(src, src @ R.T + t, with_scale=False)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    assert s2 == 1.0
    # a reflection is never returned
    R3, _, _ = align_umeyama(src, src * np.array([1, 1, -1]))
    assert np.linalg.det(R3) > 0.999


def test_umeyama_degenerate_and_too_few_points_raise():
    line = np.stack([np.arange(10.0), np.zeros(10), np.zeros(10)], 1)
    with pytest.raises(AlignmentError, match="collinear"):
        align_umeyama(line, line + 1.0)
    with pytest.raises(AlignmentError, match="at least"):
        align_umeyama(np.zeros((2, 3)), np.zeros((2, 3)))


def test_posyaw_recovers_yaw_and_translation_only():
    rng = np.random.default_rng(41)
    src = rng.normal(size=(100, 3)) * 3
    R = Rotation.from_euler("z", 1.2).as_matrix()
    t = np.array([0.5, 4.0, -1.0])
    R_est, t_est, s = align_posyaw(src, src @ R.T + t)
    np.testing.assert_allclose(R_est, R, atol=1e-12)
    np.testing.assert_allclose(t_est, t, atol=1e-12)
    assert s == 1.0
    # with an extra roll in the data, the result stays a pure yaw (z axis fixed)
    Rr = Rotation.from_euler("zx", [0.4, 0.2]).as_matrix()
    R_est2, _, _ = align_posyaw(src, src @ Rr.T)
    np.testing.assert_allclose(R_est2[:, 2], [0, 0, 1], atol=1e-15)


def _evo_reference_match(a, b, max_diff):
    """Brute force: each a takes its nearest b (earlier on ties) if within max_diff."""
    ia, ib = [], []
    for i, t in enumerate(a):
        d = np.abs(b - t)
        k = int(np.argmin(d))          # argmin returns the first (earlier) index on ties
        if d[k] <= max_diff:
            ia.append(i)
            ib.append(k)
    return np.array(ia), np.array(ib)


def test_association_matches_a_brute_force_nearest_search():
    rng = np.random.default_rng(42)
    for _ in range(20):
        a = np.sort(rng.uniform(0, 10, rng.integers(5, 200)))
        b = np.sort(rng.uniform(-1, 11, rng.integers(5, 300)))
        ia, ib = associate(a, b, 0.02)
        ra, rb = _evo_reference_match(a, b, 0.02)
        np.testing.assert_array_equal(ia, ra)
        np.testing.assert_array_equal(ib, rb)
    ia, ib = associate(np.array([1.0, 2.0]), np.array([1.005, 3.0]), 0.01)
    assert ia.tolist() == [0] and ib.tolist() == [0]


def test_association_starts_from_the_shorter_trajectory_and_offsets():
    gt = _line(1000, dt_s=0.005)
    sub = gt.subset(np.arange(0, 700, 7))                    # 100 poses, shifted by 0.5013 s
    est = Trajectory(sub.stamps_s + 0.5013, sub.p, sub.quat_xyzw)
    e, g = associate_trajectories(est, gt, 0.001, offset_s=-0.5013)
    assert len(e) == 100
    np.testing.assert_allclose(g.stamps_s, sub.stamps_s, atol=1e-12)
    np.testing.assert_allclose(g.p, e.p, atol=0)
    e2, _ = associate_trajectories(est, gt, 0.001)        # without the offset nothing within 1 ms
    assert len(e2) == 0
    # the longer estimate: every ground-truth pose finds its partner
    e3, g3 = associate_trajectories(gt, sub, 0.001)
    assert len(e3) == len(sub) and np.all(e3.stamps_s == g3.stamps_s)


def test_ate_of_a_known_offset_and_rotation():
    gt = _line(500)
    est = gt.transformed(np.eye(3), [0.0, 0.3, 0.4])
    a = ate(est, gt)
    np.testing.assert_allclose(a["trans_err_m"], 0.5, atol=1e-12)
    assert a["trans"]["rmse"] == pytest.approx(0.5)
    r = evaluate(est, gt, align="none")
    assert r["ate_rmse_m"] == pytest.approx(0.5) and r["matched"] == 500
    # se3 alignment removes a rigid motion of the whole estimate; the rotation error is 0 too
    Rg = Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix()
    rng = np.random.default_rng(43)
    gt2 = Trajectory.from_rotations(np.arange(300) * 0.1, rng.normal(size=(300, 3)),
                                    Rotation.random(300, random_state=1).as_matrix())
    r2 = evaluate(gt2.transformed(Rg, [1, 2, 3]), gt2, align="se3")
    assert r2["ate_rmse_m"] < 1e-10 and r2["ate_rot_rmse_deg"] < 1e-8
    r3 = evaluate(gt2.transformed(Rg, [1, 2, 3], s=0.5), gt2, align="sim3")
    assert r3["ate_rmse_m"] < 1e-10 and abs(r3["alignment"]["scale"] - 2.0) < 1e-10


def test_rpe_segments_one_percent_scale_error_gives_one_percent():
    gt = _line(40001, spacing_m=0.01)                       # 400 m straight line
    est = _line(40001, spacing_m=0.01, scale=1.01)
    r = rpe_segments(est, gt)
    for L in (50.0, 100.0, 300.0):
        seg = r["lengths"][L]
        assert seg["trans_pct_mean"] == pytest.approx(1.0, rel=1e-3)
        assert seg["trans_pct_median"] == pytest.approx(1.0, rel=1e-3)
        assert seg["rot_deg_per_100m_mean"] < 1e-9
    # the 300 m segments only start in the first 100 m
    assert abs(r["lengths"][300.0]["n"] - 10000) <= 2

    # on a gently curving path: Sim(3) alignment removes the scale error, SE(3) keeps it
    s_m = np.arange(30001) * 0.01
    p = np.stack([s_m, 0.5 * np.sin(s_m / 20.0), 0.2 * np.cos(s_m / 30.0)], 1)
    R = exp_so3(np.stack([np.zeros_like(s_m), np.zeros_like(s_m), 0.025 * np.cos(s_m / 20.0)], 1))
    gt_c = Trajectory.from_rotations(s_m, p, R)
    est_c = Trajectory.from_rotations(s_m, 1.01 * p, R)
    assert evaluate(est_c, gt_c, align="sim3")["rpe"]["segments"]["trans_pct_mean"] < 1e-6
    res_se3 = evaluate(est_c, gt_c, align="se3")
    assert res_se3["rpe"]["segments"]["trans_pct_mean"] == pytest.approx(1.0, rel=2e-3)


def test_rpe_segments_known_heading_drift():
    k = np.radians(0.5) / 100.0                              # 0.5 deg per 100 m of yaw drift
    gt = _line(20001, spacing_m=0.01)
    est = _line(20001, spacing_m=0.01, yaw_rate_per_m=k)
    r = rpe_segments(est, gt, lengths_m=(50.0, 100.0))
    assert r["rot_deg_per_100m_mean"] == pytest.approx(0.5, rel=1e-3)
    # a rotating frame walking a straight line: the relative translation seen in the body frame
    # differs, so the translational error is positive but small
    assert 0 < r["trans_pct_mean"] < 1.0


def test_rpe_short_trajectory_has_no_segments():
    r = rpe_segments(_line(100), _line(100))
    assert r["n"] == 0 and r["trans_pct_mean"] is None


def test_rpe_delta_time_and_frames():
    gt = _line(1001, spacing_m=0.01, dt_s=0.1)               # 0.1 m/s
    est = _line(1001, spacing_m=0.01, dt_s=0.1, scale=1.02)
    r = rpe_delta(est, gt, 1.0, "s")
    assert r["trans_m"]["n"] == 991
    assert r["trans_m"]["mean"] == pytest.approx(0.02 * 0.1, rel=1e-9)
    rf = rpe_delta(est, gt, 10, "frames")
    assert rf["trans_m"]["n"] == 991 and rf["trans_m"]["mean"] == pytest.approx(r["trans_m"]["mean"])
    rm = rpe_delta(est, gt, 1.0, "m")
    # pairs are the first pose more than 1 m further on: 1.00 m (rounding) to 1.01 m apart
    assert 0.02 * 1.0 - 1e-12 <= rm["trans_m"]["mean"] <= 0.02 * 1.01 + 1e-12


def test_nees_is_consistent_for_errors_drawn_from_the_covariance():
    rng = np.random.default_rng(44)
    n = 4000
    gt = Trajectory.from_rotations(np.arange(n) * 0.1, rng.normal(size=(n, 3)),
                                   Rotation.random(n, random_state=2).as_matrix())
    A = rng.normal(size=(6, 6)) * 0.05
    P = A @ A.T + np.diag([1e-4] * 3 + [1e-2] * 3)
    L = np.linalg.cholesky(P)
    z = rng.normal(size=(n, 6))
    e = z @ L.T
    # estimate = truth [-] e : R_est = R_gt Exp(-dr), p_est = p_gt - dp (so gt = est [+] e to first order)
    R_est = gt.rotations @ exp_so3(-e[:, :3])
    est = Trajectory.from_rotations(gt.stamps_s, gt.p - e[:, 3:], R_est, cov=np.broadcast_to(P, (n, 6, 6)))
    out = nees(est, gt)
    # e^T P^-1 e = z^T z exactly for e = L z; the blocks against explicit inverses
    np.testing.assert_allclose(out["pose"], np.sum(z * z, axis=1), rtol=1e-8)
    Pi = np.linalg.inv(P[3:, 3:])
    np.testing.assert_allclose(out["pos"], np.einsum("ni,ij,nj->n", e[:, 3:], Pi, e[:, 3:]), rtol=1e-8)
    lo6, hi6 = nees_band(6, n, prob=0.99)
    assert lo6 < out["pose_mean"] < hi6
    lo3, hi3 = nees_band(3, n, prob=0.99)
    assert lo3 < out["pos_mean"] < hi3 and lo3 < out["rot_mean"] < hi3
    # an over-confident filter (covariance 4x too small) fails the test
    over = Trajectory.from_rotations(gt.stamps_s, est.p, R_est, cov=np.broadcast_to(P / 4, (n, 6, 6)))
    assert nees(over, gt)["pose_mean"] > hi6
    res = evaluate(est, gt, align="none")
    assert res["nees"]["pose"] == pytest.approx(out["pose_mean"])


def test_nees_band_and_monte_carlo():
    lo, hi = nees_band(3, 1)
    assert lo == pytest.approx(chi2.ppf(0.025, 3)) and hi == pytest.approx(chi2.ppf(0.975, 3))
    lo50, hi50 = nees_band(3, 50)
    assert lo < lo50 < 3.0 < hi50 < hi
    rng = np.random.default_rng(45)
    runs = [np.sum(rng.normal(size=(200, 3)) ** 2, axis=1) for _ in range(50)]
    mc = nees_monte_carlo(runs, 3)
    assert mc["fraction_inside"] > 0.85 and abs(mc["mean"] - 3.0) < 0.2
    mc_bad = nees_monte_carlo([4 * r for r in runs], 3)
    assert mc_bad["fraction_inside"] < 0.05
