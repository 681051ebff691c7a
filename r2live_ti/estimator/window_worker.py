"""Sliding-window integration: keyframe snapshots from the filter, the solve runner (synchronous or a
worker thread) and applying the results back (R2LIVE Section V, issue 8).

    win = WindowIntegration.create(config, camera, R_IC, p_IC, td_s, imu_config)   # None when disabled
    win.on_imu(t_s, gyro, accel)        # every IMU sample the estimator consumes (Estimator._consume_imu)
    applied = win.apply(fs, frontend)   # start of each camera update: latest finished result -> filter
    win.on_keyframe(fs, tf, frame_index, td_used_s, landmarks)   # after LandmarkManager.add_frame
    win.close(fs)                       # Estimator.finish(): drain the worker, apply the last result

Keyframe snapshot (KeyframeInput, W_interface.md): the filter state right after the camera update of
the keyframe (so at the image's exposure time t = stamp - t_d_used; it already holds the LiDAR and
camera information up to that image), the 6x6 pose covariance, the keyframe's tracked features
(all of them: a feature without a landmark yet can get one at a later keyframe) and the IMU
preintegration since the previous keyframe. The preintegration waits for the first IMU sample after
the exposure time, so the last IMU interval is split exactly at the keyframe time with the input
the filter used there (linear between samples, held over gaps longer than imu.max_gap_s): the
preintegrated input is the same piecewise-linear signal the filter propagated with.

Runner modes (config.window.threaded, config.window.worker):
- synchronous (default): the solve runs as soon as the keyframe's preintegration is complete
  (inside the IMU hook, between filter updates); the result is applied at the start of the next
  camera update. Deterministic: the same input gives bit-identical output run to run.
- threaded: one worker owns the SlidingWindow: a low-priority worker process (window.worker:
  process, the default; no GIL or CPU priority shared with the filter, see WindowRunner) or a
  worker thread (window.worker: thread). At most one job is pending: keyframes that
  arrive while a solve runs are merged into the next job (all are added to the window, one solve
  for them; `merged` counts the skipped solves). The newest finished result is applied at the start
  of the next camera update, never during one.

Applying a result: refined landmarks (by id, only those the LandmarkManager still holds with a
position) and the window's keyframe poses into the LandmarkManager; the extrinsic into the filter
mean (and its covariance blocks from cov_globals when the filter estimates the extrinsic) only with
window.apply_extrinsic (off by default, see config); t_d into
the front end's `time_offset_s` (clipped to the initial value +- window.time_offset_max_change_s,
which the estimator's IMU lag covers, see CameraUpdateHandler.max_delay_s).

Worker exceptions: numerical failures (R2liveError, LinAlgError, FloatingPointError, ValueError)
are logged and counted (`failed`); anything else is re-raised in the filter's thread at the next
`apply`.
"""
from __future__ import annotations

import logging
import os
import pickle
import signal
import threading
import time
import weakref
from collections import deque
from dataclasses import dataclass

import numpy as np

from ..config import Config, ImuConfig
from ..errors import ConfigError, EstimatorError, R2liveError
from .imu import gravity_vector
from .state import POSE_NAMES

log = logging.getLogger(__name__)

_EXPECTED = (R2liveError, np.linalg.LinAlgError, FloatingPointError, ValueError)


# ---- IMU input between keyframes -----------------------------------------------------------------

class ImuTrack:
    """The consumed IMU samples (t_s, gyro rad/s, accel m/s^2) and the piecewise input between them.

    `inputs(t_a, t_b)` returns the sub-intervals of [t_a, t_b] with the input the filter's
    propagation used over each (imu.ImuPropagator: the mean of the linearly interpolated input at
    the interval ends; the held earlier sample across a gap longer than max_gap_s)."""

    def __init__(self, max_gap_s: float):
        self.max_gap_s = float(max_gap_s)
        self._t: deque[float] = deque()
        self._g: deque[np.ndarray] = deque()
        self._a: deque[np.ndarray] = deque()

    def __len__(self) -> int:
        return len(self._t)

    @property
    def last_t_s(self) -> float:
        return self._t[-1] if self._t else -np.inf

    def add(self, t_s: float, gyro, accel) -> None:
        if self._t and t_s <= self._t[-1]:
            return
        self._t.append(float(t_s))
        self._g.append(np.asarray(gyro, np.float64).reshape(3))
        self._a.append(np.asarray(accel, np.float64).reshape(3))

    def drop_before(self, t_s: float) -> None:
        """Forget samples no longer needed for intervals starting at t_s (keeps one at or before)."""
        while len(self._t) >= 2 and self._t[1] <= t_s:
            self._t.popleft()
            self._g.popleft()
            self._a.popleft()

    def inputs(self, t_a: float, t_b: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(dt_s (n,), gyro (n, 3), accel (n, 3)) over [t_a, t_b] (s); needs a sample at or after t_b."""
        t = np.fromiter(self._t, np.float64, len(self._t))
        if t.size == 0 or t_b <= t_a:
            return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
        G, A = np.array(self._g), np.array(self._a)
        inner = t[(t > t_a) & (t < t_b)]
        knots = np.concatenate([[t_a], inner, [t_b]])
        # 1. bracketing sample of every sub-interval (the last sample at or before its start)
        i = np.clip(np.searchsorted(t, knots[:-1], side="right") - 1, 0, t.size - 1)
        j = np.minimum(i + 1, t.size - 1)
        span = t[j] - t[i]
        held = (span <= 0.0) | (span > self.max_gap_s)
        # 2. linear input at both ends of each sub-interval (within the bracket), mean of the two
        with np.errstate(invalid="ignore", divide="ignore"):
            s0 = np.where(held, 0.0, np.clip((knots[:-1] - t[i]) / span, 0.0, 1.0))
            s1 = np.where(held, 0.0, np.clip((knots[1:] - t[i]) / span, 0.0, 1.0))
        sm = 0.5 * (s0 + s1)[:, None]
        g = G[i] + sm * (G[j] - G[i])
        a = A[i] + sm * (A[j] - A[i])
        return np.diff(knots), g, a


# ---- runner ---------------------------------------------------------------------------------------

@dataclass
class RunnerStats:
    submitted: int = 0       # keyframes handed to the window
    solves: int = 0
    merged: int = 0          # solves skipped because a newer keyframe arrived first (threaded)
    failed: int = 0
    applied: int = 0
    crashed: int = 0         # worker process deaths (process mode; the runner falls back to a thread)


class WindowWorkerError(EstimatorError):
    """The sliding-window worker process could not start or died (process mode)."""


_PRIORITIES = ("idle", "nice", "normal")


class WindowRunner:
    """Runs `window.add_keyframe` + `window.solve` synchronously, on a worker thread, or in a worker
    process (window.worker).

    `poll()` returns the newest finished (WindowResult, frame_indices of its keyframes) or None.

    Process mode: the window (a SlidingWindow: NumPy/SciPy only, no Taichi) is pickled once into a
    worker process started with "spawn" (a fresh interpreter: no Taichi runtime or threads forked
    into it) at the lowest CPU priority (`priority`: "idle" = SCHED_IDLE where available, else
    nice 19; "nice" = nice 19; "normal"), so the filter's threads win the cores and there is no
    shared GIL. SCHED_IDLE runs the solve only on otherwise idle cores: on a machine loaded by other
    work it starves (tunnel 20 s at load 8-10 on 2 cores: 26-34 solves for 142 keyframes, the rest
    merged), which delays the window's results but never the filter. The worker owns the window from then on; each
    job (keyframes merged while the worker was busy, their landmark priors as stacked arrays) goes
    over a pipe and the WindowResult comes back the same way. A small dispatcher thread in the
    filter's process waits on the pipe (blocking reads release the GIL); the one-pending-job and
    merge semantics are those of the thread mode. If the process cannot start or dies, a
    `WindowWorkerError` is logged and counted (`crashed`) and the runner continues on a worker
    thread with the window as it was handed over (its history restarts); with
    on_crash="raise" the error is raised at the next `poll()` instead. `close()` (or leaving the
    runner as a context manager) stops the worker: no orphan process is left."""

    default_priority: str = "idle"     # process mode's CPU priority when none is given (tests may lift it)

    def __init__(self, window, threaded: bool = False, worker: str = "thread", on_crash: str = "fallback",
                 priority: str | None = None):
        self.window = window
        mode = ("process" if worker == "process" else "thread") if threaded else "sync"
        if worker not in ("thread", "process"):
            raise ConfigError(f"window.worker must be 'thread' or 'process', got {worker!r}")
        if on_crash not in ("fallback", "raise"):
            raise ConfigError(f"on_crash must be 'fallback' or 'raise', got {on_crash!r}")
        priority = self.default_priority if priority is None else priority
        if priority not in _PRIORITIES:
            raise ConfigError(f"priority must be one of {_PRIORITIES}, got {priority!r}")
        self.mode, self.on_crash, self.priority = mode, on_crash, priority
        self.threaded = mode != "sync"
        self.stats = RunnerStats()
        self._cond = threading.Condition()
        self._jobs: list[tuple] = []
        self._busy = False
        self._stop = False
        self._frames: list[int] = []
        self._result = None
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None
        self._proc = None
        self._conn = None
        self._closed = False                                   # close() began: no fallback solves
        self._recent_ids: deque = deque(maxlen=max(int(getattr(getattr(window, "cfg", None), "keyframes", 0) or 0) + 1, 1))
        self.solve_cpu_ms: deque[float] = deque(maxlen=100_000)   # solver CPU time per solve (ms)
        if self.threaded:
            self._thread = threading.Thread(target=self._loop, name="r2live-window", daemon=True)
            self._thread.start()

    # 1. public interface ------------------------------------------------------------------------
    def submit(self, kf, landmarks: dict) -> None:
        self.stats.submitted += 1
        if not self.threaded:
            self._run([(kf, landmarks)])
            return
        with self._cond:
            if self._stop:
                return
            if self._jobs:
                self.stats.merged += 1
            self._jobs.append((kf, landmarks))
            self._cond.notify()

    def poll(self):
        with self._cond:
            err, self._error = self._error, None
            res, self._result = self._result, None
        if err is not None:
            raise err
        return res

    def close(self, drain: bool = True, timeout_s: float = 30.0) -> None:
        """Stop the worker (after the pending job when `drain`); the worker process is joined, and
        terminated if it does not exit within `timeout_s`."""
        if self._thread is not None:
            with self._cond:
                if not drain:
                    self._jobs.clear()
                    self._closed = True
                self._stop = True
                self._cond.notify()
            if not drain and self._proc is not None:
                self._kill_process()                           # do not wait for a running solve
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.warning("sliding-window worker did not stop within %.0f s", timeout_s)
            self._thread = None
        self._closed = True
        self._stop_process(timeout_s)

    finish = close

    def __enter__(self) -> "WindowRunner":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(drain=exc_type is None)

    @property
    def worker_pid(self) -> int | None:
        """The worker process id (process mode, while it runs), else None."""
        return self._proc.pid if self._proc is not None else None

    # 2. worker loop (thread, or dispatcher of the process) ---------------------------------------
    def _loop(self) -> None:
        if self.mode == "process":                            # started here: the filter never waits
            try:
                self._start_process()
            except Exception as exc:  # noqa: BLE001 - any start failure: run on this thread instead
                self._process_failed(WindowWorkerError(
                    f"sliding-window worker process could not start ({type(exc).__name__}: {exc}); "
                    "solving on a worker thread instead (set window.worker: thread to silence this)"))
            if self._proc is not None:
                self._handshake()
        while True:
            with self._cond:
                while not self._jobs and not self._stop:
                    self._cond.wait()
                if not self._jobs:
                    return
                jobs, self._jobs = self._jobs, []
            if self._proc is not None:
                self._run_remote(jobs)
            else:
                self._run(jobs)

    def _run(self, jobs: list[tuple]) -> None:
        c0 = time.thread_time()
        try:
            for kf, lms in jobs:
                self.window.add_keyframe(kf, lms)
                self._frames.append(int(kf.frame_index))
            res = self.window.solve()
            self.solve_cpu_ms.append((time.thread_time() - c0) * 1e3)
        except _EXPECTED as exc:
            self._count_failure(exc)
            return
        except Exception as exc:  # noqa: BLE001 - handed to the filter's thread, re-raised in poll()
            with self._cond:
                self._error = exc
            return
        self._finished(res, [])

    def _count_failure(self, exc) -> None:
        self.stats.failed += 1
        log.warning("sliding-window solve failed (%s: %s); the filter continues without it",
                    type(exc).__name__, exc)

    def _finished(self, res, frames_new: list[int]) -> None:
        self._frames.extend(frames_new)
        self.stats.solves += 1
        n = len(res.keyframes)
        self._frames = self._frames[-max(n, 1):]
        frames = list(getattr(res, "frame_indices", None) or (self._frames[-n:] if n else []))
        with self._cond:
            self._result = (res, frames)

    # 3. process mode -------------------------------------------------------------------------------
    def _start_process(self) -> None:
        import multiprocessing as mp  # noqa: PLC0415

        ctx = mp.get_context("spawn")
        parent, child = ctx.Pipe(duplex=True)
        added = {k: v for k, v in _CHILD_ENV.items() if k not in os.environ}
        os.environ.update(added)                               # the child's BLAS reads it at import
        try:
            proc = ctx.Process(target=_process_main, args=(child, self.priority), name="r2live-window-worker",
                               daemon=True)
            proc.start()
        finally:
            for k in added:
                os.environ.pop(k, None)
        child.close()
        self._proc, self._conn = proc, parent
        self._finalizer = weakref.finalize(self, _terminate, proc, parent)   # no orphan if never closed
        parent.send(self.window)                               # the empty window, once

    def _handshake(self) -> None:
        """Wait (on the dispatcher thread, not the filter's) until the worker has imported and
        unpickled the window (about 1-2 s for a fresh interpreter)."""
        try:
            ok = self._recv()
            if ok != ("ready", self._proc.pid):
                raise WindowWorkerError(f"sliding-window worker: unexpected handshake {ok!r}")
        except WindowWorkerError as exc:
            self._process_failed(exc)

    def _recv(self):
        """The next message from the worker; WindowWorkerError when it died."""
        try:
            return self._conn.recv()
        except (EOFError, OSError) as exc:
            code = self._proc.exitcode if self._proc is not None else None
            raise WindowWorkerError(f"sliding-window worker process died (exit code {code}, "
                                    f"{type(exc).__name__})") from exc

    def _run_remote(self, jobs: list[tuple]) -> None:
        frames = [int(kf.frame_index) for kf, _ in jobs]
        try:
            self._conn.send([(kf, self._pack_landmarks(kf, lms)) for kf, lms in jobs])
            msg = self._recv()
        except (WindowWorkerError, OSError) as exc:
            if self._closed:
                return
            err = exc if isinstance(exc, WindowWorkerError) else WindowWorkerError(f"worker pipe failed: {exc}")
            self._process_failed(err)
            if self.on_crash == "fallback":
                self._run(jobs)                                # this job on the fallback thread's window
            return
        kind = msg[0]
        if kind == "result":
            self.solve_cpu_ms.append(float(msg[2]))
            self._finished(msg[1], frames)
        elif kind == "failed":
            self._frames.extend(frames)
            self._count_failure(msg[1])
        else:                                                  # "error": a bug in the worker
            self._frames.extend(frames)
            with self._cond:
                self._error = msg[1]

    def _pack_landmarks(self, kf, lms: dict) -> tuple:
        """Landmark priors as stacked arrays (ids, P (L, 3), cov (L, 3, 3), full (L,)), restricted to
        the ids the last window.keyframes + 1 keyframes observe (the window ignores the others;
        window.SlidingWindow._merge_landmarks), so the pipe carries a few arrays, not a dict."""
        self._recent_ids.append(np.asarray(kf.ids, np.int64))
        seen = set(np.concatenate(list(self._recent_ids)).tolist())
        keys = [i for i in lms if int(i) in seen]
        ids = np.array(keys, np.int64)
        P = np.array([np.asarray(lms[i][0], np.float64).reshape(3) for i in keys]).reshape(-1, 3)
        C = np.array([np.asarray(lms[i][1], np.float64).reshape(3, 3) for i in keys]).reshape(-1, 3, 3)
        full = np.array([bool(lms[i][2]) if len(lms[i]) > 2 else False for i in keys], bool)
        return ids, P, C, full

    def _process_failed(self, err: WindowWorkerError) -> None:
        if self._closed:                                       # close() stopped the worker: not a crash
            self._kill_process()
            return
        self.stats.crashed += 1
        self.mode = "thread"
        self._kill_process()
        if self.on_crash == "raise":
            with self._cond:
                self._error = err
            log.error("%s", err)
        else:
            log.warning("%s; continuing on a worker thread", err)

    def _kill_process(self) -> None:
        if self._proc is not None:
            self._finalizer.detach()
            _terminate(self._proc, self._conn)
            self._proc = self._conn = None

    def _stop_process(self, timeout_s: float) -> None:
        if self._proc is None:
            return
        proc, conn = self._proc, self._conn
        self._finalizer.detach()
        try:
            conn.send(None)                                    # orderly exit
        except OSError:
            pass
        proc.join(timeout_s)
        if proc.is_alive():
            log.warning("sliding-window worker process did not exit within %.0f s; terminating it", timeout_s)
        _terminate(proc, conn)
        self._proc = self._conn = None


_CHILD_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _terminate(proc, conn) -> None:
    """Close the pipe, terminate (then kill) the worker process if alive, reap it."""
    try:
        conn.close()
    except OSError:
        pass
    if proc.is_alive():
        proc.terminate()
        proc.join(2.0)
        if proc.is_alive():
            proc.kill()
    proc.join(2.0)


def _lower_priority(priority: str = "idle") -> str:
    """CPU priority of this process: "idle" = SCHED_IDLE where available (runs only on otherwise
    idle cores), else nice 19; "nice" = nice 19; "normal" = unchanged."""
    if priority == "idle":
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
            return "SCHED_IDLE"
        except (AttributeError, OSError):
            priority = "nice"
    if priority == "nice":
        try:
            os.nice(19 - os.nice(0))
            return "nice 19"
        except OSError:
            pass
    return "default"


def _process_main(conn, priority: str = "idle") -> None:
    """Worker process: receives the window once, then job lists; replies per job with
    ("result", WindowResult, cpu_ms), ("failed", exc) for numerical failures or ("error", exc).
    Ctrl-C is left to the filter's process (which stops this one through close())."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _lower_priority(priority)
    window = conn.recv()
    conn.send(("ready", os.getpid()))
    while True:
        try:
            jobs = conn.recv()
        except (EOFError, OSError):
            return                                             # the filter's process went away
        if jobs is None:
            return
        c0 = time.process_time()
        try:
            for kf, (ids, P, C, full) in jobs:
                window.add_keyframe(kf, {int(i): (P[n], C[n], bool(full[n])) for n, i in enumerate(ids)})
            res = window.solve()
            msg = ("result", res, (time.process_time() - c0) * 1e3)
        except _EXPECTED as exc:
            msg = ("failed", exc)
        except Exception as exc:  # noqa: BLE001 - a bug: re-raised in the filter's process
            msg = ("error", exc)
        try:
            conn.send(msg)
        except (pickle.PicklingError, TypeError, AttributeError) as exc:
            conn.send(("error", WindowWorkerError(f"worker reply could not be pickled: {exc!r} ({msg[1]!r})")))
        except (EOFError, OSError):
            return


# ---- integration into the camera handler -----------------------------------------------------------

@dataclass
class _PendingKeyframe:
    frame_index: int
    t_s: float
    nav: object
    cov_pose: np.ndarray
    ids: np.ndarray
    xy: np.ndarray
    vel_xy: np.ndarray
    td_used_s: float
    landmarks: dict


class WindowIntegration:
    """Keyframe snapshots + runner + applying results (see the module docstring)."""

    keep_lidar_landmarks: bool | None = None    # None: follow camera.depth_prior_over_triangulation
    apply_landmarks: bool = True                # False: the front end keeps its own landmarks (ablation)
    apply_keyframe_poses: bool = True           # False: triangulation keeps the filter's poses (ablation)

    def __init__(self, config: Config, window, imu_config: ImuConfig, td0_s: float):
        from .preintegration import ImuNoise  # noqa: PLC0415 - W1's module

        self.cfg = config
        self.imu_cfg = imu_config
        self.noise = _imu_noise(ImuNoise, imu_config)
        self.runner = WindowRunner(window, threaded=bool(getattr(config.window, "threaded", False)),
                                   worker=str(getattr(config.window, "worker", "thread")))
        self.td0_s = float(td0_s)
        self.max_td_change_s = float(getattr(config.window, "time_offset_max_change_s", 0.05))
        self.imu = ImuTrack(imu_config.max_gap_s)
        self._pending: list[_PendingKeyframe] = []
        self._prev: _PendingKeyframe | None = None
        self.last: dict = {}

    @classmethod
    def create(cls, config: Config, camera, R_IC, p_IC, td_s: float, imu_config: ImuConfig | None = None):
        """The integration, or None when window.enabled is off or the window modules are missing."""
        if not config.window.enabled:
            return None
        try:
            from .window import SlidingWindow  # noqa: PLC0415 - W2's module
        except ImportError as exc:
            log.warning("sliding window unavailable (%s); running the filter without it", exc)
            return None
        imu_config = imu_config or config.imu
        window = SlidingWindow(config, camera, np.asarray(R_IC, np.float64), np.asarray(p_IC, np.float64),
                               float(td_s), gravity_vector(imu_config.gravity_m_s2))
        return cls(config, window, imu_config, td_s)

    @property
    def stats(self) -> RunnerStats:
        return self.runner.stats

    # 1. inputs from the filter ------------------------------------------------------------------
    def seed_imu(self, t_s: float, gyro, accel) -> None:
        """The sample consumed just before the window was created (brackets the first keyframe)."""
        self.imu.add(t_s, gyro, accel)

    def on_imu(self, t_s: float, gyro, accel) -> None:
        """One consumed IMU sample; completes the keyframes whose exposure time it passes."""
        self.imu.add(t_s, gyro, accel)
        while self._pending and self._pending[0].t_s <= self.imu.last_t_s:
            self._submit(self._pending.pop(0))

    def on_keyframe(self, fs, tf, frame_index: int, td_used_s: float, landmarks: dict) -> None:
        """Snapshot the filter right after the keyframe's camera update (fs.nav at the exposure time)."""
        order = np.argsort(tf.ids, kind="stable")
        self._pending.append(_PendingKeyframe(
            int(frame_index), float(fs.nav.t_s), fs.nav, fs.marginal(POSE_NAMES), np.asarray(tf.ids, np.int64)[order],
            np.asarray(tf.xy, np.float64)[order], np.asarray(tf.velocity, np.float64)[order], float(td_used_s),
            landmarks))

    def _submit(self, p: _PendingKeyframe) -> None:
        from .preintegration import KeyframeState, Preintegration  # noqa: PLC0415
        from .window import KeyframeInput  # noqa: PLC0415

        nav = p.nav
        state = KeyframeState(t_s=p.t_s, R_GI=np.array(nav.R_GI), p_GI=np.array(nav.p_GI), v_G=np.array(nav.v_G),
                              b_g=np.array(nav.b_g), b_a=np.array(nav.b_a))
        preint = None
        if self._prev is not None:
            prev = self._prev.nav
            preint = Preintegration(np.array(prev.b_g), np.array(prev.b_a), self.noise)
            dt, g, a = self.imu.inputs(self._prev.t_s, p.t_s)
            if dt.size:
                preint.integrate_many(dt, g, a)
        kf = KeyframeInput(frame_index=p.frame_index, state=state, cov_pose=p.cov_pose, ids=p.ids, xy=p.xy,
                           vel_xy=p.vel_xy, td_used_s=p.td_used_s, preint=preint,
                           R_IC=np.array(nav.R_IC), p_IC=np.array(nav.p_IC))
        self._prev = p
        self.imu.drop_before(p.t_s)
        self.runner.submit(kf, p.landmarks)

    # 2. results back into the filter and the front end ----------------------------------------------
    def apply(self, fs, frontend) -> tuple[dict, dict]:
        """Apply the newest finished result (if any): (timings ms, health) under a "window_" prefix."""
        t0 = time.perf_counter()
        got = self.runner.poll()
        st = self.runner.stats
        health = {"window_submitted": st.submitted, "window_solves": st.solves, "window_merged": st.merged,
                  "window_failed": st.failed, "window_td_s": float(frontend.time_offset_s)}
        if got is None:
            return {}, health
        res, frames = got
        n_lm = self._apply_landmarks(res, frontend.landmarks) if self.apply_landmarks else 0
        self._apply_extrinsic(fs, res)
        if self.apply_keyframe_poses:
            self._apply_keyframe_poses(res, frames, fs.nav, frontend.landmarks)
        if getattr(self.cfg.window, "estimate_time_offset", True) and np.isfinite(res.td_s):
            frontend.time_offset_s = float(np.clip(res.td_s, self.td0_s - self.max_td_change_s,
                                                   self.td0_s + self.max_td_change_s))
        st.applied += 1
        health.update(window_td_s=float(frontend.time_offset_s), window_iterations=int(res.iterations),
                      window_cost_initial=float(res.cost_initial), window_cost_final=float(res.cost_final),
                      window_n_obs=int(res.n_obs), window_n_outliers=int(res.n_outliers),
                      window_landmarks_applied=n_lm, window_applied=st.applied)
        timings = {"window_solve": float(res.time_ms), "window_apply": (time.perf_counter() - t0) * 1e3}
        self.last = {**health, **timings}
        return timings, health

    def _apply_landmarks(self, res, manager) -> int:
        """Refined positions into the LandmarkManager; LiDAR-placed landmarks keep their position
        when camera.depth_prior_over_triangulation (the front end's policy: the LiDAR depth fixes the
        scale; the window uses them as full-weight priors but does not move them), unless
        `keep_lidar_landmarks` says otherwise; window.refine_lidar_landmarks writes them back too."""
        keep_lidar = self.keep_lidar_landmarks
        if keep_lidar is None:
            keep_lidar = bool(getattr(self.cfg.camera, "depth_prior_over_triangulation", False)) and not bool(
                getattr(self.cfg.window, "refine_lidar_landmarks", False))
        n = 0
        for k, i in enumerate(np.asarray(res.ids, np.int64)):
            lm = manager.landmarks.get(int(i))
            if lm is None or lm.P_G is None or lm.status == "rejected" or (keep_lidar and lm.status == "depth_prior"):
                continue
            P, C = np.asarray(res.P_G[k], np.float64), np.asarray(res.cov_G[k], np.float64)
            if np.all(np.isfinite(P)) and np.all(np.isfinite(C)):
                lm.P_G, lm.cov_G = P.copy(), 0.5 * (C + C.T)
                n += 1
        return n

    def _apply_extrinsic(self, fs, res) -> None:
        """Only when the window estimates the extrinsic and window.apply_extrinsic says to feed it
        back; otherwise the filter keeps its own."""
        R_IC, p_IC = np.asarray(res.R_IC, np.float64), np.asarray(res.p_IC, np.float64)
        w = self.cfg.window
        if not w.apply_extrinsic or not w.estimate_extrinsic or not (
                np.all(np.isfinite(R_IC)) and np.all(np.isfinite(p_IC))):
            return
        fs.set_nav(fs.nav.with_(R_IC=R_IC, p_IC=p_IC))
        C = np.asarray(res.cov_globals, np.float64)
        if self.cfg.filter.estimate_extrinsic and C.shape == (7, 7) and np.all(np.isfinite(C)):
            fs.set_block("r_IC", C[0:3, 0:3])
            fs.set_block("p_IC", C[3:6, 3:6])

    @staticmethod
    def _apply_keyframe_poses(res, frames, nav, manager) -> None:
        """The refined keyframe camera poses (with the refined extrinsic) for later triangulations."""
        R_IC, p_IC = np.asarray(res.R_IC, np.float64), np.asarray(res.p_IC, np.float64)
        for fi, x in zip(frames, res.keyframes):
            R_GI, p_GI = np.asarray(x.R_GI, np.float64), np.asarray(x.p_GI, np.float64)
            if np.all(np.isfinite(R_GI)) and np.all(np.isfinite(p_GI)):
                manager.set_keyframe_pose(int(fi), R_GI @ R_IC, R_GI @ p_IC + p_GI)

    def close(self, fs=None, frontend=None) -> None:
        """Submit keyframes still waiting for IMU (the last input held, as Estimator.finish does),
        drain the worker; apply its last result when fs and frontend are given."""
        while self._pending:
            self._submit(self._pending.pop(0))
        self.runner.close(drain=True)
        if fs is not None and frontend is not None:
            self.apply(fs, frontend)


def _imu_noise(ImuNoise, cfg: ImuConfig):
    """ImuNoise from the (recording's) IMU config, whichever constructor W1's class offers."""
    if hasattr(ImuNoise, "from_config"):
        return ImuNoise.from_config(cfg)
    return ImuNoise(gyro_noise_density=cfg.gyro_noise_density, accel_noise_density=cfg.accel_noise_density,
                    gyro_random_walk=cfg.gyro_random_walk, accel_random_walk=cfg.accel_random_walk)


__all__ = ["ImuTrack", "RunnerStats", "WindowRunner", "WindowWorkerError", "WindowIntegration"]
