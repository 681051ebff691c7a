"""Sliding-window integration (estimator/window_worker.py, vio.CameraUpdateHandler, pipeline report):
the IMU input between keyframes is the one the filter propagated with, the runner's synchronous and
threaded modes, results applied back consistently, and end to end on a short simulated recording
(deterministic synchronous mode, threaded mode applying results, t_d recovered, report calibration).
"""
from __future__ import annotations

import dataclasses
import json
import threading
import time
from types import SimpleNamespace

import numpy as np
import pytest

from r2live_ti.config import Config, ImuConfig
from r2live_ti.errors import EstimatorError
from r2live_ti.estimator.imu import ImuPropagator
from r2live_ti.estimator.state import FilterState, NavState, initial_covariance
from r2live_ti.estimator.window_worker import ImuTrack, WindowIntegration, WindowRunner
from r2live_ti.geometry import exp_so3


# ---- IMU input between keyframes ------------------------------------------------------------------

def _samples(rng, n=40, rate_hz=200.0):
    t = np.arange(n) / rate_hz + 0.013
    g = 0.3 * rng.standard_normal((n, 3))
    a = np.array([0.2, -0.1, 9.81]) + 0.5 * rng.standard_normal((n, 3))
    return t, g, a


def test_imu_inputs_integrate_the_piecewise_linear_signal_exactly():
    rng = np.random.default_rng(0)
    t, g, a = _samples(rng)
    tr = ImuTrack(max_gap_s=0.05)
    for k in range(t.size):
        tr.add(t[k], g[k], a[k])
    t_a, t_b = t[3] + 0.0017, t[30] - 0.0021           # both inside sample intervals
    dt, gi, ai = tr.inputs(t_a, t_b)
    assert np.isclose(dt.sum(), t_b - t_a) and np.all(dt > 0)
    fine = np.linspace(t_a, t_b, 200001)
    for vals, got in ((g, gi), (a, ai)):
        exact = np.array([np.trapezoid(np.interp(fine, t, vals[:, c]), fine) for c in range(3)])
        np.testing.assert_allclose((dt[:, None] * got).sum(axis=0), exact, rtol=0, atol=1e-8)


def test_imu_inputs_hold_the_earlier_sample_across_a_gap():
    tr = ImuTrack(max_gap_s=0.02)
    tr.add(0.0, [1.0, 0, 0], [0, 0, 1.0])
    tr.add(0.1, [3.0, 0, 0], [0, 0, 5.0])                  # a 100 ms gap
    dt, g, a = tr.inputs(0.02, 0.07)
    np.testing.assert_allclose(dt, [0.05])
    np.testing.assert_allclose(g[0], [1.0, 0, 0])
    np.testing.assert_allclose(a[0], [0, 0, 1.0])
    tr.drop_before(0.1)
    assert len(tr) == 1


def test_preintegration_of_the_inputs_matches_the_filter_propagation():
    pre = pytest.importorskip("r2live_ti.estimator.preintegration")
    rng = np.random.default_rng(1)
    t, g, a = _samples(rng, n=60)
    cfg = ImuConfig()
    b_g, b_a = np.array([0.01, -0.02, 0.005]), np.array([0.05, 0.02, -0.03])
    t_a, t_b = t[5] + 0.0013, t[50] + 0.0031
    nav0 = NavState(exp_so3(np.array([0.1, -0.2, 0.3])), np.array([1.0, 2.0, 3.0]), np.eye(3), np.zeros(3),
                    np.array([0.5, -0.3, 0.1]), b_g, b_a, t_a)
    # 1. the filter: start at t_a with the input interpolated there, propagate sample by sample to t_b
    prop = ImuPropagator(cfg)
    fs = FilterState(nav0, initial_covariance(0.1, 0.1, 0.1, 0.01, 0.01, 0.0, 0.0))
    s = (t_a - t[5]) / (t[6] - t[5])
    prop.reset(g[5] + s * (g[6] - g[5]), a[5] + s * (a[6] - a[5]))
    for k in range(6, 51):
        prop.propagate_to(fs, t[k], g[k], a[k])
    gb, ab = prop.input_at(t_b, fs.nav.t_s, t[51], g[51], a[51])
    prop.propagate_to(fs, t_b, gb, ab)
    # 2. the preintegration of ImuTrack's inputs from the same state
    tr = ImuTrack(cfg.max_gap_s)
    for k in range(t.size):
        tr.add(t[k], g[k], a[k])
    pi = pre.Preintegration(b_g, b_a, pre.ImuNoise.from_config(cfg))
    pi.integrate_many(*tr.inputs(t_a, t_b))
    xi = pre.KeyframeState(t_s=t_a, R_GI=np.array(nav0.R_GI), p_GI=np.array(nav0.p_GI), v_G=np.array(nav0.v_G),
                           b_g=b_g, b_a=b_a)
    xj = pi.predict(xi, prop.g_G)
    nav = fs.nav
    assert np.abs(xj.R_GI - nav.R_GI).max() < 1e-9
    np.testing.assert_allclose(xj.v_G, nav.v_G, atol=1e-8)
    np.testing.assert_allclose(xj.p_GI, nav.p_GI, atol=1e-8)


# ---- runner --------------------------------------------------------------------------------------

class FakeWindow:
    """Records what it was given; solve() returns a WindowResult-like record."""

    def __init__(self, delay_s=0.0, fail=None):
        self.added, self.solves, self.delay_s, self.fail = [], 0, delay_s, fail
        self.release = threading.Event()
        self.release.set()

    def add_keyframe(self, kf, landmarks):
        self.added.append(kf.frame_index)

    def solve(self):
        self.release.wait(5.0)
        time.sleep(self.delay_s)
        if self.fail is not None:
            raise self.fail
        self.solves += 1
        n = min(len(self.added), 3)
        kfs = [SimpleNamespace(R_GI=np.eye(3), p_GI=np.array([float(i), 0, 0])) for i in self.added[-n:]]
        return SimpleNamespace(ids=np.array([1, 2, 99]), P_G=np.array([[1.0, 2, 3], [4, 5, 6], [7, 8, 9]]),
                               cov_G=np.tile(np.eye(3) * 1e-4, (3, 1, 1)), R_IC=exp_so3(np.array([0.0, 0.0, 0.01])),
                               p_IC=np.array([0.1, 0.0, 0.0]), td_s=0.02 + 0.001 * self.solves,
                               cov_globals=np.eye(7) * 1e-6, keyframes=kfs, iterations=3, cost_initial=10.0,
                               cost_final=2.0, time_ms=1.5, n_obs=100, n_outliers=2)


def _kf(i):
    return SimpleNamespace(frame_index=i)


def test_synchronous_runner_solves_every_keyframe_in_order():
    w = FakeWindow()
    r = WindowRunner(w, threaded=False)
    for i in range(4):
        r.submit(_kf(i), {})
    res, frames = r.poll()
    assert w.added == [0, 1, 2, 3] and w.solves == 4 and r.stats.solves == 4 and r.stats.merged == 0
    assert frames == [1, 2, 3] and [k.p_GI[0] for k in res.keyframes] == [1.0, 2.0, 3.0]
    assert r.poll() is None


def test_threaded_runner_merges_pending_keyframes_and_drains_on_close():
    w = FakeWindow()
    w.release.clear()                                   # the first solve blocks until released
    r = WindowRunner(w, threaded=True)
    r.submit(_kf(0), {})
    for _ in range(200):                                # wait until the worker took job 0
        if w.added:
            break
        time.sleep(0.005)
    for i in range(1, 5):
        r.submit(_kf(i), {})                            # one pending job: 1..4 merged into it
    w.release.set()
    r.close(drain=True)
    assert w.added == [0, 1, 2, 3, 4]                   # no keyframe lost
    assert w.solves == 2 and r.stats.merged == 3 and r.stats.submitted == 5
    res, frames = r.poll()
    assert frames == [2, 3, 4]


def test_runner_counts_numerical_failures_and_reraises_bugs():
    r = WindowRunner(FakeWindow(fail=EstimatorError("singular")), threaded=False)
    r.submit(_kf(0), {})
    assert r.stats.failed == 1 and r.poll() is None
    r = WindowRunner(FakeWindow(fail=TypeError("bug")), threaded=True)
    r.submit(_kf(0), {})
    r.close()
    with pytest.raises(TypeError):
        r.poll()


class PicklableWindow:
    """A FakeWindow that can go to the worker process (no locks); its result reports the keyframes
    it was given, the process and that process's CPU scheduling, so the tests can see where it ran."""

    def __init__(self, delay_s=0.0, fail=None, crash_in_child=False):
        import os

        self.added, self.solves, self.delay_s, self.fail = [], 0, delay_s, fail
        self.parent_pid, self.crash_in_child = os.getpid(), crash_in_child

    def add_keyframe(self, kf, landmarks):
        self.added.append(kf.frame_index)

    def solve(self):
        import os

        if self.crash_in_child and os.getpid() != self.parent_pid:
            os._exit(3)                                 # a hard crash (no exception, no reply)
        time.sleep(self.delay_s)
        if self.fail is not None:
            raise self.fail
        self.solves += 1
        kfs = [SimpleNamespace(R_GI=np.eye(3), p_GI=np.array([float(i), 0, 0])) for i in self.added[-3:]]
        return SimpleNamespace(keyframes=kfs, added=list(self.added), pid=os.getpid(),
                               policy=os.sched_getscheduler(0) if hasattr(os, "sched_getscheduler") else None,
                               nice=os.nice(0))


def _kfp(i):
    return SimpleNamespace(frame_index=i, ids=np.array([i, i + 1], np.int64))


def _wait_result(r, timeout_s=60.0):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        got = r.poll()
        if got is not None:
            return got
        time.sleep(0.01)
    raise AssertionError("no result from the worker")


def _gone(pid) -> bool:
    import os

    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_process_runner_gives_the_synchronous_results_and_leaves_no_process():
    """The same keyframes solved in the worker process (one at a time) give bit-identical results
    to the synchronous runner; the worker runs at the lowest priority and is gone after close()."""
    import os

    from r2live_ti.estimator.window import SlidingWindow
    from window_synth import CAMERA, G_G, P_IC_TRUE, R_IC_TRUE, make_window, window_config

    cfg = window_config(pixel_noise_px=0.5, keyframes=4)
    sw = make_window(seed=5, K=6, n_landmarks=25, config=cfg, pose_std=(0.002, 0.01), lm_std_m=0.3)
    out = {}
    for mode in ("sync", "process"):
        with WindowRunner(SlidingWindow(cfg, CAMERA, R_IC_TRUE, P_IC_TRUE, sw.td_used, G_G),
                          threaded=mode == "process", worker="process") as r:
            out[mode] = []
            for kf in sw.inputs:
                r.submit(kf, sw.landmarks)
                out[mode].append(r.poll() if mode == "sync" else _wait_result(r))
            pid = r.worker_pid
        assert r.stats.solves == len(sw.inputs) and r.stats.crashed == 0
    assert pid is not None and pid != os.getpid() and _gone(pid)
    for (a, fa), (b, fb) in zip(out["sync"], out["process"]):
        assert fa == fb and a.td_s == b.td_s and np.array_equal(a.P_G, b.P_G) and np.array_equal(a.cov_G, b.cov_G)
        assert all(np.array_equal(x.p_GI, y.p_GI) for x, y in zip(a.keyframes, b.keyframes))


def test_process_runner_merges_pending_keyframes_runs_idle_and_drains():
    import os

    r = WindowRunner(PicklableWindow(delay_s=0.5), threaded=True, worker="process")
    r.submit(_kfp(0), {})
    res, frames = _wait_result(r)                       # the worker is up (first solve done)
    assert res.pid != os.getpid() and res.added == [0]
    if hasattr(os, "SCHED_IDLE"):
        assert res.policy == os.SCHED_IDLE or res.nice == 19
    r.submit(_kfp(1), {})
    time.sleep(0.2)                                     # the worker is inside solve(1)
    for i in range(2, 6):
        r.submit(_kfp(i), {})                           # one pending job: 2..5 merged into it
    r.close(drain=True)
    res, frames = r.poll()
    assert res.added == [0, 1, 2, 3, 4, 5]              # no keyframe lost, added in order
    assert r.stats.solves == 3 and r.stats.merged == 3 and r.stats.submitted == 6
    assert frames == [3, 4, 5] and len(r.solve_cpu_ms) == 3
    assert r.worker_pid is None and _gone(res.pid)


def test_process_runner_counts_numerical_failures_and_reraises_bugs():
    with WindowRunner(PicklableWindow(fail=EstimatorError("singular")), threaded=True, worker="process") as r:
        r.submit(_kfp(0), {})
    assert r.stats.failed == 1 and r.stats.solves == 0 and r.poll() is None
    with WindowRunner(PicklableWindow(fail=TypeError("bug")), threaded=True, worker="process") as r:
        r.submit(_kfp(0), {})
    with pytest.raises(TypeError, match="bug"):
        r.poll()


def test_process_worker_crash_falls_back_to_a_thread_or_raises():
    from r2live_ti.estimator.window_worker import WindowWorkerError

    r = WindowRunner(PicklableWindow(crash_in_child=True), threaded=True, worker="process")
    r.submit(_kfp(0), {})
    res, frames = _wait_result(r)                       # the job re-ran on the fallback thread
    import os

    assert r.stats.crashed == 1 and r.mode == "thread" and res.pid == os.getpid() and r.worker_pid is None
    r.submit(_kfp(1), {})
    r.close()
    res, frames = r.poll()
    assert res.added == [0, 1] and r.stats.solves == 2
    r = WindowRunner(PicklableWindow(crash_in_child=True), threaded=True, worker="process", on_crash="raise")
    r.submit(_kfp(0), {})
    t_end = time.monotonic() + 60.0
    with pytest.raises(WindowWorkerError, match="died"):
        while time.monotonic() < t_end:
            r.poll()
            time.sleep(0.01)
    r.close()
    assert r.stats.crashed == 1


def test_process_runner_close_without_drain_stops_a_running_solve():
    r = WindowRunner(PicklableWindow(delay_s=30.0), threaded=True, worker="process")
    r.submit(_kfp(0), {})
    t_end = time.monotonic() + 60.0
    while r.worker_pid is None and time.monotonic() < t_end:
        time.sleep(0.01)
    pid = r.worker_pid
    time.sleep(0.3)                                     # the job is in flight (or the worker still starting)
    t0 = time.monotonic()
    r.close(drain=False)
    assert time.monotonic() - t0 < 10.0                 # did not wait for the 30 s solve
    assert r.poll() is None and r.stats.crashed == 0 and r.stats.solves == 0
    assert pid is not None and _gone(pid)


def test_runner_rejects_an_unknown_worker():
    from r2live_ti.errors import ConfigError

    with pytest.raises(ConfigError, match="window.worker"):
        WindowRunner(FakeWindow(), threaded=True, worker="fiber")
    with pytest.raises(ConfigError, match="priority"):
        WindowRunner(FakeWindow(), threaded=True, worker="process", priority="realtime")


# ---- applying results ------------------------------------------------------------------------------

def _integration(cfg=None, td0=0.0):
    cfg = cfg or Config()
    win = WindowIntegration.__new__(WindowIntegration)
    win.cfg, win.imu_cfg, win.td0_s = cfg, cfg.imu, td0
    win.max_td_change_s = cfg.window.time_offset_max_change_s
    win.runner = WindowRunner(FakeWindow(), threaded=False)
    win.last = {}
    return win


def _frontend():
    from r2live_ti.estimator.vision.landmarks import Landmark

    lms = {1: Landmark(1, 0, 0, "triangulated", np.zeros(3), np.eye(3)),
           2: Landmark(2, 0, 0, "rejected"),
           3: Landmark(3, 0, 0, "depth_prior", np.ones(3), np.eye(3))}
    kf_poses = {}
    mgr = SimpleNamespace(landmarks=lms, set_keyframe_pose=lambda fi, R, p: kf_poses.__setitem__(fi, (R, p)))
    return SimpleNamespace(landmarks=mgr, time_offset_s=0.0), kf_poses


def _cfg_window(**kw):
    cfg = Config()
    return dataclasses.replace(cfg, window=dataclasses.replace(cfg.window, **kw))


def test_apply_updates_existing_landmarks_extrinsic_td_and_keyframe_poses():
    win = _integration(_cfg_window(apply_extrinsic=True))
    fe, kf_poses = _frontend()
    nav = NavState.identity(1.0)
    fs = FilterState(nav, initial_covariance(0.1, 0.1, 0.1, 0.01, 0.01, 0.01, 0.01))
    for i in range(3):
        win.runner.submit(_kf(10 + i), {})
    timings, health = win.apply(fs, fe)
    np.testing.assert_array_equal(fe.landmarks.landmarks[1].P_G, [1.0, 2, 3])   # refined
    assert fe.landmarks.landmarks[2].P_G is None                                 # rejected stays rejected
    np.testing.assert_array_equal(fe.landmarks.landmarks[3].P_G, np.ones(3))    # not in the result
    assert health["window_landmarks_applied"] == 1 and 99 not in fe.landmarks.landmarks
    np.testing.assert_allclose(fs.nav.R_IC, exp_so3(np.array([0.0, 0.0, 0.01])))
    np.testing.assert_allclose(fs.nav.p_IC, [0.1, 0, 0])
    np.testing.assert_allclose(fs.block("r_IC"), np.eye(3) * 1e-6)
    np.testing.assert_array_equal(fs.nav.p_GI, nav.p_GI)                         # pose untouched
    assert np.isclose(fe.time_offset_s, 0.023) and health["window_td_s"] == fe.time_offset_s
    assert sorted(kf_poses) == [10, 11, 12]
    R, p = kf_poses[12]                                                          # R_GI I R_IC, R_GI p_IC + p_GI
    np.testing.assert_allclose(p, [12.1, 0, 0])
    assert {"window_solve", "window_apply"} <= set(timings) and health["window_iterations"] == 3
    assert win.apply(fs, fe)[0] == {}                                            # nothing new


def test_apply_keeps_the_filter_extrinsic_by_default():
    """window.apply_extrinsic off (default): t_d and landmarks are applied, the filter's extrinsic
    mean and covariance stay what the filter estimated (no double-counted window information)."""
    assert Config().window.apply_extrinsic is False
    win = _integration()
    fe, _ = _frontend()
    R_IC0 = exp_so3(np.array([0.002, -0.001, 0.003]))
    nav = NavState.identity(1.0).with_(R_IC=R_IC0, p_IC=np.array([0.05, 0.0, -0.02]))
    fs = FilterState(nav, initial_covariance(0.1, 0.1, 0.1, 0.01, 0.01, 0.01, 0.01))
    P0 = fs.P.copy()
    win.runner.submit(_kf(0), {})
    win.apply(fs, fe)
    np.testing.assert_array_equal(fs.nav.R_IC, R_IC0)
    np.testing.assert_array_equal(fs.nav.p_IC, [0.05, 0.0, -0.02])
    np.testing.assert_array_equal(fs.P, P0)
    assert np.isclose(fe.time_offset_s, 0.021)                                   # t_d still applied
    np.testing.assert_array_equal(fe.landmarks.landmarks[1].P_G, [1.0, 2, 3])   # landmarks still applied


def test_apply_clips_td_to_the_lag_margin():
    cfg = Config()
    cfg = dataclasses.replace(cfg, window=dataclasses.replace(cfg.window, time_offset_max_change_s=0.01))
    win = _integration(cfg, td0=0.005)
    fe, _ = _frontend()
    fs = FilterState(NavState.identity(1.0), initial_covariance(0.1, 0.1, 0.1, 0.01, 0.01, 0.01, 0.01))
    win.runner.submit(_kf(0), {})
    win.apply(fs, fe)
    assert np.isclose(fe.time_offset_s, 0.015)                                   # 0.021 clipped to 0.005 + 0.01


def test_handler_lag_covers_the_td_search_range():
    from r2live_ti.estimator.vio import CameraUpdateHandler

    cfg = Config()
    fe = SimpleNamespace(time_offset_s=0.01, camera=None, depth_lookup=None)
    h = CameraUpdateHandler.__new__(CameraUpdateHandler)
    h.vio, h.cfg, h._window_on = fe, cfg, True
    lag_on = h.max_delay_s
    h._window_on = False
    lag_off = h.max_delay_s
    assert np.isclose(lag_on - lag_off, cfg.window.time_offset_max_change_s)
    assert lag_off >= 0.01


# ---- end to end on a short simulated recording ------------------------------------------------------

TRUE_TD_S = 0.03


@pytest.fixture(scope="module")
def td_recording(tmp_path_factory, ti_cpu):
    """demo, seed 3, 7 s (2 s at rest), camera stamps 30 ms late (calibration says so)."""
    pytest.importorskip("r2live_ti.estimator.window")
    from r2live_ti.sim import simulate

    path = tmp_path_factory.mktemp("win") / "demo7_td30.mcap"
    simulate("demo", path, seed=3, duration_s=7.0, faults=f"time_offset:{TRUE_TD_S}", compressed_images=True)
    return path


def _run_estimator(path, *, threaded=False, td0=0.0, window=True, hook=None, worker="process"):
    from r2live_ti.estimator import Estimator
    from r2live_ti.io.sources import open_source
    from r2live_ti.map import VoxelMap
    from r2live_ti.pipeline import resolve_calibration

    cfg = Config()
    cfg = dataclasses.replace(cfg, window=dataclasses.replace(cfg.window, enabled=window, threaded=threaded,
                                                              worker=worker))
    src = open_source(path)
    cal = resolve_calibration(src.calibration(), cfg)
    assert np.isclose(cal["camera_time_offset_s"], TRUE_TD_S)
    cal["camera_time_offset_s"] = td0                       # start the window's t_d from td0
    est = Estimator(cfg, cal, VoxelMap(cfg.map, cfg.lidar))
    poses = []
    est.subscribe(lambda ev: poses.append(np.concatenate([ev.p_GI, np.ravel(ev.R_GI), ev.v_G, [ev.stamp_s]]))
                  if type(ev).__name__ == "FrameProcessed" else None)
    first = True
    for rec in src:
        est.feed(rec)
        if first and hook is not None and est._camera is not None:
            hook(est)
            first = False
    est.finish()
    src.close()
    return est, np.array(poses)


@pytest.mark.slow
def test_synchronous_window_is_deterministic_and_recovers_td(td_recording):
    """Two synchronous runs give bit-identical trajectories; t_d (started at 0) ends within 3 ms of
    the true 30 ms. Bound: the window sees ~10 keyframes x ~100 tracked features whose image-plane
    velocities are KLT finite differences (~0.5 px over 50 ms -> ~10 px/s of noise at ~100 px/s of
    motion), so the statistical error of t_d is a fraction of a ms; 3 ms (10 % of the offset) leaves
    room for the constant-velocity model error on a 7 s walk with turns."""
    est1, poses1 = _run_estimator(td_recording)
    est2, poses2 = _run_estimator(td_recording)
    assert poses1.shape == poses2.shape and poses1.shape[0] > 50
    assert np.array_equal(poses1, poses2)
    w = est1._camera.window
    assert w is not None and w.stats.solves >= 10 and w.stats.applied >= 10 and w.stats.merged == 0
    td = est1._camera.time_offset_s
    assert abs(td - TRUE_TD_S) < 3e-3, td
    assert td == est2._camera.time_offset_s


@pytest.mark.slow
@pytest.mark.parametrize("worker", ["thread", "process"])
def test_threaded_window_applies_results_consistently(td_recording, worker, monkeypatch):
    """Results of the worker (thread, or process) are applied whole at the start of a camera
    update. The process runs at normal priority here: at its default SCHED_IDLE it gets no CPU
    while the batch-fed filter (and anything else on a shared machine) keeps the cores busy, and
    this test is about applying results, not about scheduling (test_process_runner_merges_...)."""
    monkeypatch.setattr(WindowRunner, "default_priority", "normal")
    checks = {"applied": 0, "moved": 0, "bad": []}

    def hook(est):
        h = est._camera
        orig_start = h._window_start

        def wrapped(fs):
            out = orig_start(fs)
            win = h.window
            if win is not None and not hasattr(win.runner, "_orig_poll"):
                win.runner._orig_poll = win.runner.poll
                win.runner.last_got = None

                def poll():
                    got = win.runner._orig_poll()
                    win.runner.last_got = got
                    return got
                win.runner.poll = poll
            got = getattr(win.runner, "last_got", None) if win is not None else None
            if got is not None:
                res, _ = got
                win.runner.last_got = None
                checks["applied"] += 1
                same = np.array_equal(fs.nav.R_IC, res.R_IC) and np.array_equal(fs.nav.p_IC, res.p_IC)
                if win.cfg.window.apply_extrinsic and not same:       # applied only with window.apply_extrinsic
                    checks["bad"].append("extrinsic")                 # (off: test_apply_keeps_the_filter_extrinsic_by_default)
                td = float(np.clip(res.td_s, win.td0_s - win.max_td_change_s, win.td0_s + win.max_td_change_s))
                if h.vio.time_offset_s != td:
                    checks["bad"].append("td")
                lms = h.vio.landmarks.landmarks
                for k, i in enumerate(res.ids):
                    lm = lms.get(int(i))
                    if lm is None or lm.P_G is None or lm.status != "triangulated":
                        continue           # gone, rejected, or LiDAR-placed (kept by default)
                    checks["moved"] += 1
                    if not np.array_equal(lm.P_G, res.P_G[k]):
                        checks["bad"].append(f"landmark {int(i)}")
            return out
        h._window_start = wrapped

    est, poses = _run_estimator(td_recording, threaded=True, td0=TRUE_TD_S, hook=hook, worker=worker)
    w = est._camera.window
    assert w.runner.threaded and w.runner._thread is None            # worker stopped in finish()
    assert w.runner.mode == worker and w.stats.crashed == 0 and w.runner.worker_pid is None
    assert w.stats.solves >= 5 and checks["applied"] >= 5, (w.stats, checks["applied"])
    assert checks["bad"] == [] and checks["moved"] > 0
    assert abs(est._camera.time_offset_s - TRUE_TD_S) < 5e-3         # started at the truth, stays near it
    assert np.all(np.isfinite(poses))


@pytest.mark.slow
def test_report_carries_the_final_calibration(td_recording, tmp_path):
    from r2live_ti.pipeline import run

    cfg = Config()
    cfg = dataclasses.replace(cfg, window=dataclasses.replace(cfg.window, enabled=False),
                              output=dataclasses.replace(cfg.output, write_map=False, report_html=False))
    res = run(td_recording, tmp_path / "out", cfg, end_s=4.0, calibration_overrides={"camera_time_offset_s": 0.012})
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    cal = rep["calibration"]
    assert set(cal) == {"camera_time_offset_s", "R_IC", "p_IC"}
    assert np.asarray(cal["R_IC"]).shape == (3, 3) and np.asarray(cal["p_IC"]).shape == (3,)
    assert cal["camera_time_offset_s"] == 0.012                     # window off: the fixed (overridden) t_d
    R = np.asarray(cal["R_IC"])
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-9)
    assert res.report["calibration"] == cal and "window" not in rep
    # window on (synchronous): its t_d estimate is reported, and its counters
    cfg_w = dataclasses.replace(cfg, window=dataclasses.replace(cfg.window, enabled=True))
    res_w = run(td_recording, tmp_path / "out_w", cfg_w, end_s=5.0, calibration_overrides={"camera_time_offset_s": 0.0})
    rep_w = json.loads((tmp_path / "out_w" / "report.json").read_text())
    assert rep_w["window"]["solves"] >= 1 and rep_w["window"]["threaded"] is False
    assert rep_w["calibration"]["camera_time_offset_s"] != 0.0       # moved from the overridden start
    assert np.asarray(rep_w["calibration"]["R_IC"]).shape == (3, 3) and res_w.report["calibration"] == rep_w["calibration"]


@pytest.mark.slow
def test_two_pass_run_reruns_the_filter_on_the_first_pass_t_d(td_recording, tmp_path):
    """window.two_pass: the first pass (calibration_pass, window on) moves t_d from the overridden 0
    toward the true 30 ms; the results are a window-off run on that t_d, trajectory identical to such
    a run made directly; report.json records the first pass."""
    from r2live_ti.eval.trajectory import read_tum
    from r2live_ti.pipeline import calibration_pass, run

    cfg = Config()
    cfg = dataclasses.replace(cfg, window=dataclasses.replace(cfg.window, enabled=True, two_pass=True),
                              output=dataclasses.replace(cfg.output, write_map=False, report_html=False))
    start = {"camera_time_offset_s": 0.0}
    res = run(td_recording, tmp_path / "two", cfg, end_s=5.0, calibration_overrides=start)
    first = calibration_pass(td_recording, cfg, end_s=5.0, calibration_overrides=start)
    td = first["camera_time_offset_s"]
    assert abs(td - TRUE_TD_S) < 0.5 * TRUE_TD_S and first["images"] > 50          # converging from 0
    assert res.report["calibration_pass"]["camera_time_offset_s"] == td            # deterministic
    assert res.report["calibration"]["camera_time_offset_s"] == td and "window" not in res.report
    rep = json.loads((tmp_path / "two" / "report.json").read_text())
    assert rep["calibration_pass"]["camera_time_offset_s"] == td
    cfg_off = dataclasses.replace(cfg, window=dataclasses.replace(cfg.window, enabled=False))
    run(td_recording, tmp_path / "one", cfg_off, end_s=5.0, calibration_overrides={"camera_time_offset_s": td})
    a, b = read_tum(tmp_path / "two" / "trajectory.tum"), read_tum(tmp_path / "one" / "trajectory.tum")
    assert len(a) > 50 and np.array_equal(a.p, b.p) and np.array_equal(a.stamps_s, b.stamps_s)


def test_lidar_pose_cov_scale_inflates_the_pose_prior():
    """window.lidar_pose_cov_scale s multiplies the filter's pose covariance: the prior's square-root
    information is 1/sqrt(s) of the unscaled one, keyframe by keyframe."""
    from r2live_ti.estimator.window import SlidingWindow
    from window_synth import CAMERA, G_G, P_IC_TRUE, R_IC_TRUE, make_window, window_config

    Ls = {}
    for s in (1.0, 16.0):
        cfg = window_config(keyframes=3, lidar_pose_cov_scale=s)
        sw = make_window(seed=2, K=3, n_landmarks=20, config=cfg)
        w = SlidingWindow(cfg, CAMERA, R_IC_TRUE, P_IC_TRUE, sw.td_used, G_G)
        for kf in sw.inputs:
            w.add_keyframe(kf, sw.landmarks)
        Ls[s] = [k.pose_prior.L for k in w._kfs]
    assert len(Ls[1.0]) == 3
    for L1, L16 in zip(Ls[1.0], Ls[16.0]):
        np.testing.assert_allclose(L16.T @ L16, (L1.T @ L1) / 16.0, rtol=1e-9, atol=0)


def test_lidar_placed_landmarks_are_written_back_only_with_refine_lidar_landmarks():
    fs = FilterState(NavState.identity(1.0), initial_covariance(0.1, 0.1, 0.1, 0.01, 0.01, 0.01, 0.01))
    for refine, expect in ((False, np.zeros(3)), (True, np.array([1.0, 2, 3]))):
        win = _integration(_cfg_window(refine_lidar_landmarks=refine))
        assert WindowIntegration.keep_lidar_landmarks is None          # the config decides
        fe, _ = _frontend()
        fe.landmarks.landmarks[1].status = "depth_prior"               # LiDAR-placed, in the result
        win.runner.submit(_kf(0), {})
        win.apply(fs, fe)
        np.testing.assert_array_equal(fe.landmarks.landmarks[1].P_G, expect)


def test_echoed_window_estimate_keeps_the_entry_landmark_prior():
    """window.keep_entry_landmark_prior: the window's own estimate handed back by the front end
    (what WindowIntegration wrote) leaves the landmark's prior as it entered; a different position
    (the front end re-triangulated) still refreshes it; off, the echo replaces the prior."""
    from r2live_ti.estimator.window import SlidingWindow
    from window_synth import CAMERA, G_G, P_IC_TRUE, R_IC_TRUE, make_window, window_config

    for keep in (True, False):
        cfg = window_config(keyframes=3, keep_entry_landmark_prior=keep)
        sw = make_window(seed=4, K=4, n_landmarks=20, config=cfg, lm_std_m=0.3)
        w = SlidingWindow(cfg, CAMERA, R_IC_TRUE, P_IC_TRUE, sw.td_used, G_G)
        for kf in sw.inputs[:3]:
            w.add_keyframe(kf, sw.landmarks)
        res = w.solve()
        i0, i1 = int(res.ids[0]), int(res.ids[1])
        entry = {i: (w._lms[i].P0.copy(), w._lms[i].info.copy()) for i in (i0, i1)}
        echo = dict(sw.landmarks)
        echo[i0] = (res.P_G[0].copy(), 1e-6 * np.eye(3), False)             # the window's estimate, tight
        echo[i1] = (res.P_G[1] + 0.05, 1e-6 * np.eye(3), False)             # re-placed by the front end
        w.add_keyframe(sw.inputs[3], echo)
        assert not np.allclose(res.P_G[0], entry[i0][0])                     # the solve moved it
        if keep:
            np.testing.assert_array_equal(w._lms[i0].P0, entry[i0][0])
            np.testing.assert_array_equal(w._lms[i0].info, entry[i0][1])
        else:
            np.testing.assert_array_equal(w._lms[i0].P0, res.P_G[0])
        np.testing.assert_allclose(w._lms[i1].P0, res.P_G[1] + 0.05)        # refreshed either way
        np.testing.assert_allclose(w._lms[i1].info, 1e6 * np.eye(3), rtol=1e-9)


def test_window_result_reports_observations_and_variance_ratio_along_the_prior_ray():
    """lm_n_obs counts each landmark's active observations; lm_var_ratio (posterior / prior variance
    along the prior's weakest direction) is in (0, 1] for full-weight (LiDAR-depth) priors and smaller
    for a landmark seen by more keyframes."""
    from r2live_ti.estimator.window import SlidingWindow
    from window_synth import CAMERA, G_G, P_IC_TRUE, R_IC_TRUE, make_window, window_config

    cfg = window_config(keyframes=6)
    sw = make_window(seed=7, K=6, n_landmarks=30, config=cfg, lm_std_m=0.3)
    w = SlidingWindow(cfg, CAMERA, R_IC_TRUE, P_IC_TRUE, sw.td_used, G_G)
    assert w.landmark_diagnostics is False                              # off by default: no cost per solve
    w.landmark_diagnostics = True
    full = {i: (e[0], e[1], True) for i, e in sw.landmarks.items()}     # full-weight priors, as LiDAR depth
    for kf in sw.inputs:
        w.add_keyframe(kf, full)
    lm_ids, _, obs, _, _ = w.problem()
    res = w.solve()
    expect = np.bincount(obs.lm[obs.active], minlength=lm_ids.size)
    np.testing.assert_array_equal(res.lm_n_obs, expect)
    assert np.all(res.lm_var_ratio > 0) and np.all(res.lm_var_ratio <= 1.0 + 1e-9)
    few, many = res.lm_n_obs <= 2, res.lm_n_obs >= 5
    if few.any() and many.any():
        assert np.median(res.lm_var_ratio[many]) < np.median(res.lm_var_ratio[few])


def test_window_result_counts_outlying_observations_per_landmark():
    """lm_n_outliers / lm_max_px / lm_n_views: a landmark moved far off its true position shows
    outlying observations in the keyframes that see it; the others have none."""
    from r2live_ti.estimator.window import SlidingWindow
    from window_synth import CAMERA, G_G, P_IC_TRUE, R_IC_TRUE, make_window, window_config

    cfg = window_config(keyframes=6, outlier_gate_px=10.0, max_iterations=1)
    sw = make_window(seed=8, K=6, n_landmarks=30, config=cfg, lm_std_m=0.0)
    lms = {i: (np.array(sw.P_true[i], float), 1e-8 * np.eye(3), True) for i in sw.landmarks}  # held at the truth
    bad = sorted(lms)[0]
    c = np.array(sw.truth[0].p_GI)
    lms[bad] = (c + 0.5 * (lms[bad][0] - c), 1e-8 * np.eye(3), True)        # half-way to the camera, held there
    w = SlidingWindow(cfg, CAMERA, R_IC_TRUE, P_IC_TRUE, sw.td_used, G_G)
    for kf in sw.inputs:
        w.add_keyframe(kf, lms)
    assert w.solve().lm_n_outliers is None                                 # diagnostics off: not computed
    w.landmark_diagnostics = True
    res = w.solve()
    k = int(np.flatnonzero(res.ids == bad)[0])
    others = np.arange(res.ids.size) != k
    assert res.lm_n_views[k] >= 3 and 2 * res.lm_n_outliers[k] >= res.lm_n_views[k]    # no single point explains it
    assert res.lm_max_px[k] > 10.0
    assert np.all(res.lm_n_outliers[others] == 0) and np.all(res.lm_max_px[others] < 10.0)
    assert np.all(res.lm_n_views >= res.lm_n_obs)
