"""The Open3D window (runs only inside the viewer process, see __main__.py).

Layout: the 3D scene (map, trajectory, current pose) on the left; a side panel on the right with
the status line, playback controls (results folders), the health readouts and the camera image
with its tracked features (shown only once an image event arrived).

Open3D's GUI segfaults when `app.run()` returns (ENVIRONMENT.md), so this process never lets it
return: closing the window, `exit_after_s` or a finished screenshot end the process with
`os._exit` after flushing. The parent process sees a clean exit code.
"""
from __future__ import annotations

import logging
import os
import sys
import threading
import time
from collections import deque

import numpy as np

from .model import DisplayMap, Playback, ResultsData, draw_features, readouts

log = logging.getLogger(__name__)

BACKGROUND_RGB = (0.07, 0.08, 0.10)
TRAJECTORY_RGB = (1.0, 0.55, 0.05)
_MAX_DELTA_CHUNKS = 24
_LIVE_REFRESH_S = 0.15
_DEADLINE_GRACE_S = 60.0
_REDRAW_AFTER_CHANGE_S = 0.6


def exit_process(code: int) -> None:
    """Flush and leave without running Open3D's crashing teardown."""
    try:
        sys.stdout.flush()
        sys.stderr.flush()
    finally:
        os._exit(code)


class ViewerWindow:
    """Scene + side panel shared by the results and live modes (subclasses fill them)."""

    def __init__(self, title: str, *, screenshot: str | None = None, exit_after_s: float | None = None,
                 point_size: float = 3.0, width: int = 1280, height: int = 800):
        import open3d as o3d  # noqa: PLC0415
        from open3d.visualization import gui, rendering  # noqa: PLC0415

        self.o3d, self.gui, self.rendering = o3d, gui, rendering
        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
        self.app = gui.Application.instance
        self.app.initialize()
        self.window = self.app.create_window(title, width, height)
        self.screenshot, self.exit_after_s = screenshot, exit_after_s
        self._t_open = time.monotonic()
        self._ticks = 0
        self._redraw_until = self._t_open + _REDRAW_AFTER_CHANGE_S
        self._shot_state = "none" if screenshot is None else "pending"  # pending -> requested -> done
        self._ready = False  # subclasses set it when the scene shows what a screenshot should show
        self._view_fitted = False
        self._map_names: list[str] = []
        self._arm_deadline()
        self._build_scene(point_size)
        self._build_panel()
        self.window.set_on_layout(self._on_layout)
        self.window.set_on_tick_event(self._on_tick)
        self.window.set_on_close(self._on_close)

    # ---- construction ---------------------------------------------------------------------------
    def _arm_deadline(self) -> None:
        """Unattended runs (screenshot / exit_after_s) get a hard deadline that works even while the
        main thread is stuck inside the renderer: faulthandler's C timer dumps the stacks to stderr
        and exits with code 1."""
        if self.screenshot is None and self.exit_after_s is None:
            return
        import faulthandler  # noqa: PLC0415

        faulthandler.dump_traceback_later((self.exit_after_s or 0.0) + _DEADLINE_GRACE_S, exit=True)

    def _build_scene(self, point_size: float) -> None:
        gui, rendering = self.gui, self.rendering
        self.scene = gui.SceneWidget()
        self.scene.scene = rendering.Open3DScene(self.window.renderer)
        self.scene.scene.set_background([*BACKGROUND_RGB, 1.0])
        self.scene.scene.show_axes(False)
        self.scene.scene.view.set_post_processing(False)  # no tone mapping: map colours as stored
        self.mat_points = rendering.MaterialRecord()
        self.mat_points.shader = "defaultUnlit"
        self.mat_points.point_size = float(point_size) * self.window.scaling
        self.mat_line = rendering.MaterialRecord()
        self.mat_line.shader = "unlitLine"
        self.mat_line.line_width = 3.0 * self.window.scaling
        self.scene.set_on_mouse(self._on_mouse)
        self._user_camera = False  # set once the user moves the camera: no more automatic fits
        self._fitted_extent = 0.0
        self.window.add_child(self.scene)

    def _on_mouse(self, event):
        t = self.gui.MouseEvent.Type
        if event.type in (t.BUTTON_DOWN, t.WHEEL, t.DRAG):
            self._user_camera = True
        return self.gui.Widget.EventCallbackResult.IGNORED  # the default camera controls still run

    def _build_panel(self) -> None:
        gui = self.gui
        em = self.window.theme.font_size
        self.panel = gui.Vert(0.4 * em, gui.Margins(0.6 * em, 0.6 * em, 0.6 * em, 0.6 * em))
        self.status = gui.Label("")
        self.panel.add_child(self.status)
        self.build_controls(self.panel, em)
        self.panel.add_fixed(0.5 * em)
        grid = gui.VGrid(2, 0.25 * em)
        self._readout_labels = {}
        for name, _ in readouts(None):
            grid.add_child(gui.Label(name))
            self._readout_labels[name] = gui.Label("-")
            grid.add_child(self._readout_labels[name])
        self.panel.add_child(grid)
        self.panel.add_fixed(0.5 * em)
        fit = gui.Button("Fit view")
        fit.set_on_clicked(self._on_fit)
        self.panel.add_child(fit)
        self.image_title = gui.Label("camera: no images")
        self.panel.add_child(self.image_title)
        self.image = gui.ImageWidget(self.o3d.geometry.Image(np.zeros((2, 2, 3), np.uint8)))
        self.image.visible = False
        self.panel.add_child(self.image)
        self.window.add_child(self.panel)

    def build_controls(self, panel, em: float) -> None:
        """Subclass hook: add mode-specific controls under the status line."""

    def _on_layout(self, ctx) -> None:
        r = self.window.content_rect
        pw = min(int(24 * self.window.theme.font_size), r.width // 2)
        self.scene.frame = self.gui.Rect(r.x, r.y, r.width - pw, r.height)
        self.panel.frame = self.gui.Rect(r.get_right() - pw, r.y, pw, r.height)

    # ---- scene updates ---------------------------------------------------------------------------
    def _cloud(self, xyz: np.ndarray, rgb: np.ndarray):
        o3c = self.o3d.core
        pc = self.o3d.t.geometry.PointCloud(o3c.Tensor(np.ascontiguousarray(xyz, np.float32)))
        pc.point.colors = o3c.Tensor(np.ascontiguousarray(rgb, np.float32) / 255.0)
        return pc

    def add_map_chunk(self, name: str, xyz: np.ndarray, rgb: np.ndarray) -> None:
        if xyz.shape[0] == 0:
            return
        self.scene.scene.add_geometry(name, self._cloud(xyz, rgb), self.mat_points)
        self._map_names.append(name)

    def clear_map(self) -> None:
        for n in self._map_names:
            self.scene.scene.remove_geometry(n)
        self._map_names = []

    def set_trajectory(self, p: np.ndarray) -> None:
        sc = self.scene.scene
        if sc.has_geometry("trajectory"):
            sc.remove_geometry("trajectory")
        if p.shape[0] < 2:
            return
        ls = self.o3d.geometry.LineSet()
        ls.points = self.o3d.utility.Vector3dVector(np.asarray(p, np.float64))
        ls.lines = self.o3d.utility.Vector2iVector(np.stack([np.arange(len(p) - 1), np.arange(1, len(p))], 1))
        ls.paint_uniform_color(TRAJECTORY_RGB)
        sc.add_geometry("trajectory", ls, self.mat_line)

    def set_pose(self, R: np.ndarray, p: np.ndarray, size_m: float) -> None:
        sc = self.scene.scene
        if not sc.has_geometry("pose"):
            # axes as lines: a TriangleMesh frame made render_to_image hang on lavapipe (Open3D 0.20)
            axes = self.o3d.geometry.LineSet()
            axes.points = self.o3d.utility.Vector3dVector(np.vstack([np.zeros(3), np.eye(3) * float(size_m)]))
            axes.lines = self.o3d.utility.Vector2iVector(np.array([[0, 1], [0, 2], [0, 3]]))
            axes.colors = self.o3d.utility.Vector3dVector(np.eye(3))
            sc.add_geometry("pose", axes, self.mat_line)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, p
        sc.set_geometry_transform("pose", T)

    def fit_view(self, bounds: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Look at the scene from above and behind (z up)."""
        o3d = self.o3d
        if bounds is None:
            bb = self.scene.scene.bounding_box
            lo, hi = np.asarray(bb.min_bound), np.asarray(bb.max_bound)
        else:
            lo, hi = bounds
        if not np.all(np.isfinite(lo)) or np.any(hi < lo):
            return
        c = 0.5 * (lo + hi)
        ext = max(float(np.linalg.norm(hi - lo)), 1.0)
        self._fitted_extent = ext
        bbox = o3d.geometry.AxisAlignedBoundingBox(lo.astype(np.float64), np.maximum(hi, lo + 1e-3).astype(np.float64))
        self.scene.setup_camera(60.0, bbox, c.astype(np.float32))
        eye = c + np.array([-0.45, -0.65, 0.75]) * ext
        self.scene.look_at(c.astype(np.float32), eye.astype(np.float32), np.array([0, 0, 1], np.float32))
        self._view_fitted = True

    def _on_fit(self) -> None:
        self._user_camera = False
        self.fit_view()

    def set_readouts(self, rows: list[tuple[str, str]]) -> None:
        relayout = False
        for name, text in rows:
            lab = self._readout_labels.get(name)
            if lab is not None and lab.text != text:
                relayout |= len(text) > len(lab.text)  # labels are sized at layout time
                lab.text = text
        if relayout:
            self.window.set_needs_layout()

    def show_image(self, image: np.ndarray, features: np.ndarray, ids=None, encoding: str = "bgr8",
                   stamp_s: float | None = None) -> None:
        rgb = draw_features(image, features, ids, encoding)
        self.image.update_image(self.o3d.geometry.Image(rgb))
        first = not self.image.visible
        self.image.visible = True
        t = "" if stamp_s is None else f" t={stamp_s:.2f} s"
        self.image_title.text = f"camera{t}: {len(features)} tracked features"
        if first:
            self.window.set_needs_layout()

    # ---- ticks, screenshot, exit -------------------------------------------------------------------
    def update(self, now: float) -> bool:
        """Subclass hook, once per tick; returns True when something changed."""
        return False

    def _on_tick(self) -> bool:
        try:
            self._ticks += 1
            now = time.monotonic()
            changed = self.update(now)
            self._screenshot_step(now)
            if self.exit_after_s is not None and now - self._t_open >= self.exit_after_s \
                    and self._shot_state in ("none", "done"):
                exit_process(0)
            if changed:
                self._redraw_until = now + _REDRAW_AFTER_CHANGE_S
            if now < self._redraw_until:  # swapchains present a few frames late (seen on Xvfb):
                self.window.post_redraw()  # keep drawing a moment so the latest state reaches the screen
            return changed
        except Exception:  # noqa: BLE001 - a GUI callback must not leave a half-dead window
            log.exception("viewer tick failed")
            exit_process(1)
        return False

    def _screenshot_step(self, now: float) -> None:
        if self._shot_state != "pending" or not self._ready or self._ticks < 30 or now - self._t_open < 1.0:
            return
        self._shot_state = "requested"
        fr = self.scene.frame  # the 3D view only (the side panel is not part of the image)
        img = self.app.render_to_image(self.scene.scene, max(int(fr.width), 64), max(int(fr.height), 64))
        self._write_shot(img)

    def _write_shot(self, img) -> None:
        path = self.screenshot
        root, ext = os.path.splitext(path)
        tmp = f"{root}.tmp{ext or '.png'}"
        if not self.o3d.io.write_image(tmp, img):
            log.error("could not write the screenshot %s", path)
            exit_process(1)
        os.replace(tmp, path)
        self._shot_state = "done"
        if self.exit_after_s is None:
            exit_process(0)

    def _on_close(self) -> bool:
        exit_process(0)
        return True

    def run(self) -> None:
        log.info("viewer window open after %.2f s", time.monotonic() - self._t_open)
        self.app.run()  # never returns normally: every exit path goes through exit_process
        exit_process(0)


class ResultsWindow(ViewerWindow):
    """A results folder: the whole map at open; play replays the trajectory and reveals the map."""

    def __init__(self, data: ResultsData, *, play: bool = False, speed: float = 1.0, progressive: bool = True, **kw):
        self.data = data
        self.playback = Playback(data.t_s, speed=speed)
        self.progressive = progressive
        super().__init__(f"r2live_ti viewer - {data.path}", **kw)
        self._shown = 0
        self._delta_chunks = 0
        self._index = None
        self._last = time.monotonic()
        self._pose_size = _pose_size(data.xyz, data.p)
        self.status.text = f"results: {data.path.name}\n{len(data.xyz):,} map points, {len(data.t_s)} poses"
        self._refresh(force=True)
        bounds = _bounds(data.xyz, data.p)
        if bounds is not None:
            self.fit_view(bounds)
        if play:
            self.playback.play()
            self._set_slider(self.playback.t)
            self._refresh()
        self._ready = True

    def build_controls(self, panel, em: float) -> None:
        gui = self.gui
        self.controls = gui.Vert(0.3 * em)
        panel.add_child(self.controls)
        row = gui.Horiz(0.3 * em)
        self.play_button = gui.Button("Play")
        self.play_button.set_on_clicked(self._on_play)
        back, fwd = gui.Button("< Step"), gui.Button("Step >")
        back.set_on_clicked(lambda: self._on_step(-1))
        fwd.set_on_clicked(lambda: self._on_step(1))
        for b in (self.play_button, back, fwd):
            row.add_child(b)
        self.controls.add_child(row)
        self.slider = gui.Slider(gui.Slider.DOUBLE)
        self.slider.set_limits(self.playback.start, max(self.playback.end, self.playback.start + 1e-3))
        self._set_slider(self.playback.t)
        self.slider.set_on_value_changed(self._on_seek)
        self.controls.add_child(self.slider)
        opts = gui.Horiz(0.3 * em)
        self.speed_box = gui.Combobox()
        self._speeds = [0.25, 0.5, 1.0, 2.0, 5.0, 10.0, 30.0]
        for s in self._speeds:
            self.speed_box.add_item(f"{s:g}x")
        self.speed_box.selected_index = int(np.argmin([abs(s - self.playback.speed) for s in self._speeds]))
        self.speed_box.set_on_selection_changed(lambda _t, i: setattr(self.playback, "speed", self._speeds[i]))
        self.reveal_box = gui.Checkbox("reveal map over time")
        self.reveal_box.checked = self.progressive
        self.reveal_box.set_on_checked(self._on_reveal)
        opts.add_child(self.speed_box)
        opts.add_child(self.reveal_box)
        self.controls.add_child(opts)

    # ---- callbacks ----------------------------------------------------------------------------
    def _on_play(self) -> None:
        self.playback.toggle()
        self._last = time.monotonic()
        self._set_slider(self.playback.t)
        self._refresh()

    def _on_step(self, k: int) -> None:
        self.playback.step(k)
        self._set_slider(self.playback.t)
        self._refresh()

    def _set_slider(self, t: float) -> None:
        self._slider_value = float(t)
        self.slider.double_value = float(t)

    def _on_seek(self, v: float) -> None:
        if abs(v - self._slider_value) < 1e-6:  # the echo of a programmatic update, not the user
            return
        self._slider_value = float(v)
        self.playback.pause()
        self.playback.seek(v)
        self._refresh()

    def _on_reveal(self, checked: bool) -> None:
        self.progressive = bool(checked)
        self._refresh(force=True)

    # ---- refresh -----------------------------------------------------------------------------
    def update(self, now: float) -> bool:
        dt, self._last = now - self._last, now
        moved = self.playback.advance(dt)
        label = "Pause" if self.playback.playing else "Play"
        if self.play_button.text != label:
            self.play_button.text = label
        if moved:
            self._set_slider(self.playback.t)
            return self._refresh()
        return False

    def _refresh(self, force: bool = False) -> bool:
        d, i = self.data, self.playback.index
        if i == self._index and not force:
            return False
        self._index = i
        target = d.revealed_count(i) if (self.progressive and i >= 0) else len(d.xyz)
        self._sync_map(target, force)
        if i >= 0:
            self.set_trajectory(d.p[: i + 1])
            self.set_pose(d.R[i], d.p[i], self._pose_size)
        rtf = d.report.get("realtime_factor")
        self.set_readouts(readouts(d.health_at(i), rtf=rtf, map_points=target,
                                   t_s=self.playback.t if i >= 0 else None,
                                   frame=f"{i + 1}/{len(d.t_s)}" if i >= 0 else None))
        return True

    def _sync_map(self, target: int, force: bool) -> None:
        d = self.data
        if target == self._shown and not force:
            return
        if target > self._shown and self._delta_chunks < _MAX_DELTA_CHUNKS and not force:
            self.add_map_chunk(f"map_{len(self._map_names)}", d.xyz[self._shown:target], d.rgb[self._shown:target])
            self._delta_chunks += 1
        else:
            self.clear_map()
            self.add_map_chunk("map_0", d.xyz[:target], d.rgb[:target])
            self._delta_chunks = 0
        self._shown = target


class LiveWindow(ViewerWindow):
    """A running estimator: messages from the parent (stdin) are drained on the GUI tick."""

    def __init__(self, stream, *, title: str = "r2live_ti - live", max_points: int = 2_000_000, **kw):
        super().__init__(title, **kw)
        self.map = DisplayMap(max_points=max_points)
        self._gen, self._added = -1, set()
        self.poses_p: list[np.ndarray] = []
        self.last_R = self.last_p = None
        self.health: dict = {}
        self.progress: dict = {}
        self.stats: dict = {}
        self.finished = False
        self._inbox: deque = deque()
        self._lock = threading.Lock()
        self._eof = False
        self._last_refresh = 0.0
        self.status.text = "live: waiting for the estimator..."
        threading.Thread(target=self._reader, args=(stream,), name="viewer-reader", daemon=True).start()

    def _reader(self, stream) -> None:
        from .protocol import ProtocolError, read_message  # noqa: PLC0415

        try:
            while True:
                msg = read_message(stream)
                if msg is None:
                    break
                with self._lock:
                    self._inbox.append(msg)
        except (ProtocolError, OSError) as exc:
            log.warning("viewer input stopped: %s", exc)
        self._eof = True

    def update(self, now: float) -> bool:
        if now - self._last_refresh < _LIVE_REFRESH_S:
            return False
        self._last_refresh = now
        with self._lock:
            msgs = list(self._inbox)
            self._inbox.clear()
        maps = [(m["xyz"], m.get("rgb")) for m in msgs if m["type"] == "map"]
        self.map.add_many(maps)  # one geometry per refresh, not one per scan
        for m in msgs:
            self._apply(m)
        if self._eof and not self.finished:  # the parent closed the stream without "finished"
            self.finished, self._ready = True, True
            msgs.append(None)
        if msgs:
            self._sync_scene()
        return bool(msgs)

    def _apply(self, m: dict) -> None:
        kind = m["type"]
        if kind == "poses":
            self.poses_p.extend(np.asarray(m["p"]).reshape(-1, 3))
            if len(m["t"]):
                self.last_R, self.last_p = m["R"][-1], m["p"][-1]
        elif kind == "health":
            self.health = m.get("health") or {}
        elif kind == "progress":
            self.progress = m.get("progress") or {}
        elif kind == "stats":
            self.stats = m.get("stats") or {}
        elif kind == "image":
            self.show_image(m["image"], m["features"], m.get("ids"), m.get("encoding", "bgr8"), m.get("stamp_s"))
        elif kind == "finished":
            self.finished = True
            self._ready = True

    def _sync_scene(self) -> None:
        if self.map.generation != self._gen:
            self.clear_map()
            self._gen, self._added = self.map.generation, set()
        for c in self.map.chunks:
            if c.id not in self._added:
                self.add_map_chunk(f"map_{c.id}", c.xyz, c.rgb)
                self._added.add(c.id)
        P = np.asarray(self.poses_p).reshape(-1, 3)
        self.set_trajectory(P)
        if self.last_p is not None:
            self.set_pose(self.last_R, self.last_p, 0.5)
        if self.map.num_points and not self._user_camera:
            bb = self.scene.scene.bounding_box
            ext = float(np.linalg.norm(np.asarray(bb.max_bound) - np.asarray(bb.min_bound)))
            if not self._view_fitted or ext > 1.5 * self._fitted_extent:  # the map outgrew the view
                self.fit_view()
        dropped = self.stats.get("map_points_decimated", 0) + self.map.decimated
        state = "finished" if self.finished else "running"
        self.status.text = f"live: run {state}\n{len(P)} frames" + (f", {dropped:,} map points thinned" if dropped else "")
        self.set_readouts(readouts(self.health, rtf=self.progress.get("rtf"), map_points=self.map.num_points,
                                   t_s=self.health.get("stamp_s"), frame=str(len(P)) if len(P) else None))


def _bounds(xyz: np.ndarray, p: np.ndarray):
    pts = [a for a in (np.asarray(xyz, np.float64).reshape(-1, 3), np.asarray(p, np.float64).reshape(-1, 3)) if len(a)]
    if not pts:
        return None
    allp = np.concatenate(pts)
    lo, hi = np.percentile(allp, 0.5, axis=0), np.percentile(allp, 99.5, axis=0)
    return lo, hi


def _pose_size(xyz: np.ndarray, p: np.ndarray) -> float:
    b = _bounds(xyz, p)
    if b is None:
        return 0.5
    return float(np.clip(0.03 * np.linalg.norm(b[1] - b[0]), 0.2, 3.0))
