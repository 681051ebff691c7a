"""Batch IMU propagation (ImuPropagator.push / flush, the estimator's path) against the per-sample
reference (ImuPropagator.propagate_to -> step, itself tested against the dense eq. (7) forms and
central differences in test_imu_propagation.py): same mean, covariance and deskew steps over many
samples, with irregular rates, IMU gaps, inputs interpolated at job times and flushes at
arbitrary points; the closed-form covariance composition against the product of the dense
Appendix A Jacobians; StepBatch; the Estimator's accessors and camera seam on the batch path."""
from __future__ import annotations

import numpy as np
import pytest

from r2live_ti.config import Config, ImuConfig
from r2live_ti.errors import EstimatorError
from r2live_ti.estimator import imu as imu_mod
from r2live_ti.estimator.deskew import deskew_points, deskew_table
from r2live_ti.estimator.imu import ImuPropagator, StepBatch, error_jacobians, noise_covariance, propagate_mean
from r2live_ti.estimator.state import DIM, FilterState, NavState
from r2live_ti.geometry import exp_so3
from r2live_ti.types import ImuSample

REL = 1e-12   # the brief's parity bound (relative to the largest entry)


def random_nav(rng, t_s=3.0) -> NavState:
    return NavState(exp_so3(rng.normal(size=3)), rng.normal(size=3) * 5, exp_so3(rng.normal(size=3) * 0.2),
                    rng.normal(size=3) * 0.1, rng.normal(size=3) * 2, rng.normal(size=3) * 0.05,
                    rng.normal(size=3) * 0.2, t_s)


def random_P(rng) -> np.ndarray:
    M = rng.normal(size=(DIM, DIM))
    return M @ M.T * 1e-3


def samples(rng, n, t0=3.0, gaps=()):
    """Irregular 200 Hz stamps (+-20 %), with (index, extra seconds) gaps; fast rotation."""
    t = t0 + np.cumsum(0.005 * (1.0 + 0.2 * rng.uniform(-1, 1, n)))
    for i, g in gaps:
        t[i:] += g
    return t, rng.normal(size=(n, 3)) * 1.5, rng.normal(size=(n, 3)) * 3 + [0.0, 0.0, 9.81]


def assert_close(a, b, rel=REL):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert a.shape == b.shape
    assert np.abs(a - b).max() <= rel * max(np.abs(b).max(), 1.0)


def assert_nav_close(x: NavState, y: NavState):
    for n in ("R_GI", "p_GI", "v_G", "b_g", "b_a", "R_IC", "p_IC"):
        assert_close(getattr(x, n), getattr(y, n))
    assert x.t_s == y.t_s


def assert_steps_close(got: StepBatch, ref: list):
    assert len(got) == len(ref) > 0
    want = StepBatch.from_steps(ref)
    for f in ("t0_s", "dt_s", "R_GI", "p_GI", "v_G", "w_I", "a_G"):
        assert_close(getattr(got, f), getattr(want, f))


def _pair(seed, cfg=None):
    rng = np.random.default_rng(seed)
    nav, P = random_nav(rng), random_P(rng)
    cfg = cfg or ImuConfig()
    ref, new = FilterState(nav, P), FilterState(nav, P)
    pr, pn = ImuPropagator(cfg), ImuPropagator(cfg)
    u0 = rng.normal(size=3), rng.normal(size=3) + [0.0, 0.0, 9.81]
    pr.reset(*u0)
    pn.reset(*u0)
    return rng, ref, new, pr, pn


@pytest.mark.parametrize("seed,batch", [(1, 1), (2, 7), (3, 23), (4, 400)])
def test_batch_equals_per_sample_reference(seed, batch):
    """400 samples (two gaps: 0.3 s and just over max_gap_s), flushed every `batch` samples."""
    rng, ref, new, pr, pn = _pair(seed)
    t, G, A = samples(rng, 400, gaps=((50, 0.3), (200, 0.1)))
    ref_steps, new_steps = [], []
    for k in range(400):
        ref_steps += pr.propagate_to(ref, t[k], G[k], A[k])
        pn.push(new, t[k], G[k], A[k])
        assert pn.time_s(new) == t[k]
        if (k + 1) % batch == 0 or k == 399:
            new_steps.append(pn.flush(new))
            assert pn.pending == 0 and new.nav.t_s == t[k]
            assert_nav_close(new.nav, ref.nav)
    assert_close(new.P, ref.P)
    assert_steps_close(StepBatch.concat(new_steps), ref_steps)
    assert pn.counters == pr.counters and pn.counters.gaps == 2
    assert len(ref_steps) > 400 + 50          # the 0.3 s gap was bridged in sub-steps
    assert pn.flush(new) is None               # nothing queued


def test_job_inputs_zero_dt_and_gap_flags_follow_the_reference():
    """The estimator's job rule: input interpolated toward the next sample at a job time, a job at
    exactly a sample time (dt = 0: only the input changes), a job inside a gap."""
    rng, ref, new, pr, pn = _pair(7)
    t, G, A = samples(rng, 120, gaps=((60, 0.25),))
    jobs = [(k, s) for k, s in ((10, 0.3), (25, 0.0), (40, 0.999), (60, 0.5), (90, 1.0))]
    for k in range(120):
        for kj, s in jobs:
            if kj != k:
                continue
            t_prev = t[k - 1]
            t_job = t_prev + s * (t[k] - t_prev)
            g, a = pr.input_at(t_job, ref.nav.t_s, t[k], G[k], A[k])
            gn, an = pn.input_at(t_job, pn.time_s(new), t[k], G[k], A[k])
            np.testing.assert_array_equal(g, gn)
            pr.propagate_to(ref, t_job, g, a)
            pn.push(new, t_job, gn, an)
            pn.flush(new)
            assert_nav_close(new.nav, ref.nav)
            assert_close(new.P, ref.P)
            assert pn.take_gap_flag() == pr.take_gap_flag()
        pr.propagate_to(ref, t[k], G[k], A[k])
        pn.push(new, t[k], G[k], A[k])
        assert pn.take_gap_flag() == pr.take_gap_flag()
    pn.flush(new)
    assert_nav_close(new.nav, ref.nav)
    assert_close(new.P, ref.P)
    assert pn.counters == pr.counters and pn.counters.gaps >= 1


def test_push_to_the_same_time_replaces_the_input():
    rng, ref, new, pr, pn = _pair(8)
    t, G, A = samples(rng, 6)
    for k in range(6):
        for fs, p, f in ((ref, pr, pr.propagate_to), (new, pn, lambda *x: pn.push(*x))):
            f(fs, t[k], G[k], A[k])
            f(fs, t[k], G[k] * 0.5, A[k] + 1.0)     # no time elapses: the input at t[k] changes
    pn.flush(new)
    assert_nav_close(new.nav, ref.nav)
    assert_close(new.P, ref.P)
    np.testing.assert_array_equal(pn.last_input[0], pr.last_input[0])


def test_reference_path_refuses_queued_targets():
    rng, ref, new, pr, pn = _pair(9)
    pn.push(new, new.nav.t_s + 0.005, np.zeros(3), np.array([0.0, 0.0, 9.81]))
    with pytest.raises(EstimatorError, match="flush"):
        pn.propagate_to(new, new.nav.t_s + 0.01, np.zeros(3), np.array([0.0, 0.0, 9.81]))


@pytest.mark.parametrize("scale", [1e-7, 1e-3, 0.05, 2.0])   # Taylor branch (|r/2| < 1e-4) .. large angles
def test_exp_jr_batch_matches_the_single_forms(scale):
    rng = np.random.default_rng(10)
    r = rng.normal(size=(25, 3)) * scale
    r[0] = 0.0
    E, Jh, Ew, Jw = imu_mod._exp_jr_batch(r)
    for k in range(r.shape[0]):
        want = imu_mod._exp_jr3(0.5 * r[k]) + imu_mod._exp_jr3(r[k])
        for got, w in zip((E[k], Jh[k], Ew[k], Jw[k]), want):
            # Exp(r), J_r(r) come from the half angle here, from r itself in _exp_jr3: just above the
            # 1e-4 rad Taylor threshold 1 - cos t loses ~9 digits in either, which times |r| in J_r's
            # first-order term is up to ~1e-13
            np.testing.assert_allclose(got, w, rtol=0, atol=1e-12)
        np.testing.assert_allclose(Ew[k] @ Ew[k].T, np.eye(3), rtol=0, atol=1e-15)


def test_rotation_chain_is_the_sequential_product():
    rng = np.random.default_rng(11)
    for K in (1, 2, 5, 16, 33):
        R0, M = exp_so3(rng.normal(size=3)), exp_so3(rng.normal(size=(K, 3)))
        R = imu_mod._rotation_chain(R0, M)
        ref = [R0]
        for k in range(K):
            ref.append(ref[-1] @ M[k])
        np.testing.assert_allclose(R, np.stack(ref), rtol=0, atol=1e-14)


def test_composed_covariance_equals_the_dense_appendix_a_recursion():
    """P_K from propagate_steps vs P <- F P F^T + F_w Q F_w^T with error_jacobians / noise_covariance
    (the dense eq. (7) forms, not ImuPropagator.step) over steps of varying length."""
    rng = np.random.default_rng(12)
    cfg = ImuConfig()
    nav, P = random_nav(rng), random_P(rng)
    K = 30
    dt = 0.005 * (1.0 + 0.5 * rng.uniform(-1, 1, K))
    dt[7] = 0.3                                   # one long step
    gyro, accel = rng.normal(size=(K, 3)) * 2.0, rng.normal(size=(K, 3)) * 3 + [0.0, 0.0, 9.81]
    t0 = nav.t_s + np.r_[0.0, np.cumsum(dt)[:-1]]
    fs, prop = FilterState(nav, P), ImuPropagator(cfg)
    batch = prop.propagate_steps(fs, t0, dt, gyro, accel, float(nav.t_s + dt.sum()))
    x, Pr = nav, P.copy()
    for k in range(K):
        F, Fw = error_jacobians(x, gyro[k], accel[k], dt[k])
        Pr = F @ Pr @ F.T + Fw @ noise_covariance(cfg, dt[k]) @ Fw.T
        np.testing.assert_allclose(batch.R_GI[k], x.R_GI, rtol=0, atol=1e-13)
        assert_close(batch.p_GI[k], x.p_GI)
        x = propagate_mean(x, gyro[k], accel[k], dt[k], prop.g_G)
    assert_close(fs.P, Pr, rel=1e-11)             # dense products of 30 steps: rounding of both sides
    assert np.allclose(fs.P, fs.P.T, rtol=0, atol=0)
    np.testing.assert_allclose(fs.nav.R_GI, x.R_GI, rtol=0, atol=1e-13)
    assert_close(fs.nav.v_G, x.v_G)
    assert_close(fs.nav.p_GI, x.p_GI)
    assert not np.allclose(fs.P, P)               # it did propagate


def test_step_batch_concat_tail_rebase_and_deskew_table():
    rng = np.random.default_rng(13)
    _, _, new, _, pn = _pair(13)
    t, G, A = samples(rng, 30)
    parts = []
    for k in range(30):
        pn.push(new, t[k], G[k], A[k])
        if k in (9, 29):
            parts.append(pn.flush(new))
    b = StepBatch.concat(parts)
    assert len(b) == 30 and StepBatch.concat([parts[0]]) is parts[0]
    tail = b.tail(12)
    np.testing.assert_array_equal(tail.t0_s, b.t0_s[-12:])
    assert b.tail(100) is b
    # rebase: the rigid correction applied to every step's pose, velocity and acceleration
    dR, p_old, p_new = exp_so3([0.1, -0.2, 0.3]), rng.normal(size=3), rng.normal(size=3)
    rb = b.rebased(dR, p_old, p_new)
    for k in (0, 17, 29):
        st = b.steps()[k]
        np.testing.assert_allclose(rb.R_GI[k], dR @ st.R_GI, atol=1e-14)
        np.testing.assert_allclose(rb.p_GI[k], dR @ (st.p_GI - p_old) + p_new, atol=1e-13)
        np.testing.assert_allclose(rb.v_G[k], dR @ st.v_G, atol=1e-13)
        np.testing.assert_allclose(rb.a_G[k], dR @ st.a_G, atol=1e-13)
        np.testing.assert_array_equal(rb.w_I[k], st.w_I)
    # deskew from the batch = from its ImuStep list
    nav = new.nav
    t0a, tab_a = deskew_table(b, nav.R_GI, nav.p_GI)
    t0b, tab_b = deskew_table(b.steps(), nav.R_GI, nav.p_GI)
    np.testing.assert_array_equal(t0a, t0b)
    np.testing.assert_allclose(tab_a, tab_b, rtol=0, atol=1e-13)
    pts, tp = rng.normal(size=(200, 3)) * 10, rng.uniform(t[0] - 0.01, t[-1] + 0.01, 200)
    np.testing.assert_allclose(deskew_points(pts, tp, b, nav.R_GI, nav.p_GI),
                               deskew_points(pts, tp, b.steps(), nav.R_GI, nav.p_GI), rtol=0, atol=1e-12)
    assert len(StepBatch.from_steps([])) == 0


# ---- the Estimator on the batch path -------------------------------------------------------------

class _Handler:
    """A camera handler that records what the estimator shows it."""

    def __init__(self):
        self.imu, self.updates = [], []

    def image_stamp_ns(self, frame):
        return frame.stamp_ns

    def on_imu(self, t_s, s):
        self.imu.append((t_s, len(self.updates)))

    def update(self, fs, frame, t_s):
        self.updates.append((t_s, fs.nav, fs.P.copy()))
        return {}, {}


def test_estimator_state_and_camera_seam_equal_the_per_sample_reference(ti_cpu):
    from r2live_ti.estimator import Estimator
    from r2live_ti.map import VoxelMap
    from r2live_ti.types import CameraFrame

    rng = np.random.default_rng(14)
    cfg = Config()
    nav0, P0 = random_nav(rng, 0.0).with_(R_IC=np.eye(3), p_IC=np.zeros(3)), random_P(rng)
    est = Estimator(cfg, {}, VoxelMap(cfg.map, cfg.lidar, backend="numpy"), t0_ns=0)
    h = _Handler()
    est.set_camera_handler(h)
    est.initialize(nav0, P0, stamp_ns=0)
    t, G, A = samples(rng, 300, t0=0.0, gaps=((150, 0.2),))
    stamps = np.round(t * 1e9).astype(np.int64)
    t = stamps * 1e-9
    img_at = {40: 0.4, 41: 0.0, 150: 0.5, 200: 0.7}   # image between samples k-1 and k (fraction)
    # reference: per-sample propagate_to, jobs at their times with the interpolated input
    fs, prop = FilterState(nav0, P0), ImuPropagator(est.imu_cfg)
    ref_jobs, first = [], True
    for k in range(300):
        s = ImuSample(int(stamps[k]), G[k], A[k])
        if k in img_at:
            st = int(stamps[k - 1] + round(img_at[k] * (stamps[k] - stamps[k - 1])))
            if st > stamps[k - 1]:
                est.feed_image(CameraFrame(st, np.zeros((4, 4), np.uint8)))
                g, a = prop.input_at(st * 1e-9, fs.nav.t_s, t[k], G[k], A[k])
                prop.propagate_to(fs, st * 1e-9, g, a)
                ref_jobs.append((st * 1e-9, fs.nav, fs.P.copy()))
        est.feed_imu(s)
        if first:                                  # after initialize(): the input at the start
            prop.reset(G[k], A[k])
            first = False
            if t[k] <= nav0.t_s:
                continue
        prop.propagate_to(fs, t[k], G[k], A[k])
        if k == 120:                               # the accessor applies the queued samples
            assert_nav_close(est.state, fs.nav)
            assert_close(est.covariance, fs.P)
            assert_close(est.pose_covariance, fs.marginal(("r_GI", "p_GI")))
    assert len(h.updates) == len(ref_jobs) == 3      # (none at 41: at a sample's own time)
    for (t_img, nav, P), (t_ref, nav_ref, P_ref) in zip(h.updates, ref_jobs):
        assert t_img == t_ref and nav.t_s == t_img
        assert_nav_close(nav, nav_ref)
        assert_close(P, P_ref)
    # on_imu: every consumed sample once, in order, after the images stamped before it
    seen = [x[0] for x in h.imu]
    assert seen == sorted(seen) and len(seen) == 300 and seen[-1] == t[-1]
    for t_s, n_done in h.imu:
        assert n_done == sum(u[0] <= t_s for u in h.updates)
    est.finish()
    assert_nav_close(est.state, fs.nav)
    assert_close(est.covariance, fs.P)
    assert est.summary()["imu"] == dict(vars(prop.counters)) | {"samples": 300}
    assert est.prop.counters.gaps == 2             # the gap, split by the image inside it
