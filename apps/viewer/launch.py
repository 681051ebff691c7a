"""Start the viewer process: `view_results` for a results folder, `LiveViewer` for a running estimator.

The window always lives in a child process (`python -m r2live_ti.apps.viewer`): Open3D's GUI
crashes when its event loop ends, and a separate process also keeps rendering off the estimator's
interpreter (no GIL contention). The run talks to the child through its stdin (protocol.py); the
child's stderr goes to a temporary file whose tail is quoted when the viewer fails.
"""
from __future__ import annotations

import inspect
import logging
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from r2live_ti.errors import ConfigError, DatasetError, R2liveError

from .display import require_display
from .events import EventQueue, encode_batch

log = logging.getLogger(__name__)

_MODULE = "r2live_ti.apps.viewer"
_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


class ViewerError(R2liveError):
    """The viewer process could not start or failed."""


def _common_args(screenshot, exit_after_s, point_size: float, size: tuple[int, int]) -> list[str]:
    args = ["--point-size", repr(float(point_size)), "--size", f"{int(size[0])}x{int(size[1])}"]
    if screenshot is not None:
        shot = Path(screenshot)
        if shot.suffix.lower() not in _IMAGE_SUFFIXES:
            raise ConfigError(f"screenshot {shot} must end in .png or .jpg")
        if not shot.parent.is_dir():
            raise ConfigError(f"the folder of the screenshot {shot} does not exist; create it first")
        args += ["--screenshot", str(shot.resolve())]
    if exit_after_s is not None:
        if not exit_after_s >= 0:
            raise ConfigError(f"exit_after_s must be >= 0 seconds, got {exit_after_s}")
        args += ["--exit-after", repr(float(exit_after_s))]
    return args


def _spawn(mode_args: list[str], *, stdin=None) -> tuple[subprocess.Popen, object]:
    log_file = tempfile.TemporaryFile(prefix="r2live_viewer_", suffix=".log")
    env = dict(os.environ)
    env.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
    cmd = [sys.executable, "-m", _MODULE, *mode_args]
    log.debug("starting the viewer: %s", " ".join(cmd))
    try:
        proc = subprocess.Popen(cmd, stdin=stdin, stdout=subprocess.DEVNULL, stderr=log_file, env=env)
    except OSError as exc:
        log_file.close()
        raise ViewerError(f"cannot start the viewer process ({exc}); is r2live_ti installed for {sys.executable}?") from exc
    return proc, log_file


def _log_tail(log_file, n_lines: int = 6) -> str:
    try:
        log_file.seek(0)
        text = log_file.read().decode("utf-8", "replace")
    except (OSError, ValueError):
        return ""
    keep = [ln for ln in text.splitlines() if ln.strip() and not _filament_noise(ln)]
    return " | ".join(keep[-n_lines:])


def _filament_noise(line: str) -> bool:
    return line.startswith(("FEngine", "Vulkan device", "Selected physical", "Backend feature", "vkCreate",
                            "Using 'soft'", "[Open3D INFO]"))


def _raise_for_exit(rc: int, log_file) -> None:
    if rc == 0:
        return
    tail = _log_tail(log_file)
    if rc == 2:  # the child's own one-line error (no display, bad folder, bad arguments)
        msg = tail.split("error: ", 1)[-1] if "error: " in tail else tail
        raise ViewerError(msg or "the viewer rejected its arguments")
    raise ViewerError(f"the viewer process failed (exit code {rc}){': ' + tail if tail else ''}")


def view_results(results_dir, *, screenshot=None, exit_after_s: float | None = None, play: bool = False,
                 speed: float = 1.0, progressive: bool = True, color: str = "auto",
                 max_points: int = 3_000_000, reveal_radius_m: float = 10.0, point_size: float = 3.0,
                 size: tuple[int, int] = (1280, 800), timeout_s: float | None = None) -> Path | None:
    """Open a results folder (map.ply, trajectory.tum, health.csv, report.json) in the viewer window.

    Blocks until the window is closed, `exit_after_s` seconds have passed, or - with `screenshot`
    and no `exit_after_s` - the 3D view has been written to `screenshot` (PNG/JPEG). The window
    opens on the whole map and trajectory; Play replays the trajectory (`speed` x real time),
    revealing the map over time when `progressive` (a point appears once the trajectory has come
    within `reveal_radius_m` of it; the map file holds no per-point time). Returns the screenshot
    path (or None).
    Raises NoDisplayError without a display, DatasetError for a folder that is not a results
    folder, ViewerError when the viewer process fails.
    """
    d = Path(results_dir)
    if not d.is_dir():
        raise DatasetError(f"results folder {d} does not exist; pass the --out folder of a `run`")
    if not (d / "map.ply").is_file() and not (d / "trajectory.tum").is_file():
        raise DatasetError(f"{d} holds neither map.ply nor trajectory.tum; is it a results folder of `run`?")
    if not reveal_radius_m > 0:
        raise ConfigError(f"reveal_radius_m must be > 0 m, got {reveal_radius_m}")
    if color not in ("auto", "rgb", "height", "intensity"):
        raise ConfigError(f"color must be auto, rgb, height or intensity, got {color!r}")
    require_display()
    args = ["results", str(d.resolve()), "--speed", repr(float(speed)), "--color", color,
            "--max-points", str(int(max_points)), "--reveal-radius", repr(float(reveal_radius_m))]
    args += (["--play"] if play else []) + ([] if progressive else ["--all-at-once"])
    args += _common_args(screenshot, exit_after_s, point_size, size)
    proc, log_file = _spawn(args)
    try:
        rc = proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise ViewerError(f"the viewer did not finish within {timeout_s} s") from None
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    try:
        _raise_for_exit(rc, log_file)
    finally:
        log_file.close()
    if screenshot is not None:
        if not Path(screenshot).is_file():
            raise ViewerError(f"the viewer exited before writing the screenshot {screenshot}")
        return Path(screenshot)
    return None


class LiveViewer:
    """The viewer of a running estimator (`run --view`).

        viewer = LiveViewer().start()                 # NoDisplayError without a display
        kwargs = viewer.pipeline_kwargs(dict(stop=stop, on_progress=bar_update))
        result = pipeline.run(dataset, out, cfg, **kwargs)   # needs pipeline.run(subscribers=...)
        viewer.finish(result.report); viewer.wait(); viewer.close()

    `on_event` (the estimator callback) and `on_progress` only enqueue into a bounded coalescing
    `EventQueue` (events.py); a sender thread ships batches to the window process at most
    `send_rate_hz` times a second. A window closed during the run sets the bound `stop` event when
    `stop_on_close` (the pipeline then writes its outputs as on Ctrl-C); a viewer that crashed
    never affects the run (it is logged once and further events are dropped).
    """

    def __init__(self, *, title: str = "r2live_ti - live", screenshot=None, exit_after_s: float | None = None,
                 max_points: int = 2_000_000, queue_max_map_points: int = 1_000_000, send_rate_hz: float = 10.0,
                 stop_on_close: bool = True, point_size: float = 3.0, size: tuple[int, int] = (1280, 800)):
        self.queue = EventQueue(max_map_points=queue_max_map_points)
        self._args = ["live", "--title", title, "--max-points", str(int(max_points))]
        self._args += _common_args(screenshot, exit_after_s, point_size, size)
        self.send_period_s = 1.0 / max(float(send_rate_hz), 0.1)
        self.stop_on_close = stop_on_close
        self.stop: threading.Event | None = None
        self.proc: subprocess.Popen | None = None
        self._log_file = None
        self._sender: threading.Thread | None = None
        self._gone = threading.Event()  # the window process is no longer reachable
        self._finished = False
        self.callback_errors = 0

    # ---- lifecycle -----------------------------------------------------------------------------
    def start(self) -> "LiveViewer":
        require_display()
        self.proc, self._log_file = _spawn(self._args, stdin=subprocess.PIPE)
        self._sender = threading.Thread(target=self._send_loop, name="viewer-sender", daemon=True)
        self._sender.start()
        return self

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def bind_stop(self, stop: threading.Event | None) -> None:
        """The event to set when the user closes the window before the run has finished."""
        self.stop = stop

    def pipeline_kwargs(self, kwargs: dict | None = None) -> dict:
        """`kwargs` for pipeline.run with this viewer subscribed and `on_progress` chained."""
        kw = dict(kwargs or {})
        kw["subscribers"] = list(kw.get("subscribers") or []) + [self.on_event]
        user = kw.get("on_progress")

        def on_progress(p) -> None:
            self.on_progress(p)
            if user is not None:
                user(p)

        kw["on_progress"] = on_progress
        if kw.get("stop") is None:
            kw["stop"] = threading.Event()
        self.bind_stop(kw["stop"])
        return kw

    # ---- producer callbacks (estimator / pipeline threads) --------------------------------------
    def on_event(self, event) -> None:
        """Estimator callback: enqueue only; never raises into the estimator."""
        if self._gone.is_set():
            return
        try:
            self.queue.put_event(event)
        except Exception:  # noqa: BLE001 - the viewer must never break a run
            self._callback_failed()

    def on_progress(self, progress) -> None:
        if self._gone.is_set():
            return
        try:
            self.queue.put_progress(progress)
        except Exception:  # noqa: BLE001
            self._callback_failed()

    def _callback_failed(self) -> None:
        self.callback_errors += 1
        if self.callback_errors == 1:
            log.exception("viewer: an event could not be queued (further failures are only counted)")

    def finish(self, report: dict | None = None) -> None:
        """Tell the window the run has ended (it keeps showing the final map)."""
        self._finished = True
        summary = {k: v for k, v in (report or {}).items() if not isinstance(v, (dict, list))}
        self.queue.put_finished(summary)

    def wait(self, timeout: float | None = None) -> int | None:
        """Wait for the window to close; returns its exit code (None on timeout)."""
        if self.proc is None:
            return None
        try:
            rc = self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None
        if self._sender is not None:
            self._sender.join(timeout=2.0)
        return rc

    def close(self) -> None:
        """Stop the window process (if still open) and the sender thread."""
        self._gone.set()
        self.queue.wake.set()
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self._sender is not None:
            self._sender.join(timeout=2.0)
        if self._log_file is not None:
            self._log_file.close()
            self._log_file = None

    def error_tail(self) -> str:
        return _log_tail(self._log_file) if self._log_file is not None else ""

    def __enter__(self) -> "LiveViewer":
        return self.start() if self.proc is None else self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- sender thread ---------------------------------------------------------------------------
    def _send_loop(self) -> None:
        next_t = time.monotonic()
        while not self._gone.is_set():
            self.queue.wake.wait(timeout=self.send_period_s)
            time.sleep(max(0.0, next_t - time.monotonic()))
            next_t = time.monotonic() + self.send_period_s
            if self.proc.poll() is not None:
                self._window_gone()
                return
            batch = self.queue.take()
            if batch.empty():
                continue
            try:
                for msg in encode_batch(batch):
                    self.proc.stdin.write(msg)
                self.proc.stdin.flush()
            except (BrokenPipeError, OSError, ValueError):
                self._window_gone()
                return
            if batch.finished is not None:
                self._close_stdin()
                return

    def _close_stdin(self) -> None:
        try:
            self.proc.stdin.close()
        except OSError:
            pass

    def _window_gone(self) -> None:
        self._gone.set()
        rc = self.proc.poll()
        if rc not in (None, 0):
            log.warning("viewer: the window process exited with code %s; the run continues headless (%s)",
                        rc, self.error_tail())
        elif not self._finished and self.stop_on_close and self.stop is not None:
            log.warning("viewer closed: stopping the run; the outputs of what was processed are written")
            self.stop.set()
        self._close_stdin()


def pipeline_accepts_subscribers(run_fn=None) -> bool:
    """Whether `pipeline.run` takes `subscribers=` (needed to feed a LiveViewer)."""
    if run_fn is None:
        from r2live_ti import pipeline  # noqa: PLC0415

        run_fn = pipeline.run
    return "subscribers" in inspect.signature(run_fn).parameters
