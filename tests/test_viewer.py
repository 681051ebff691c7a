"""The desktop viewer: headless logic (protocol, queue, reveal, playback, loading, overlays) and,
under Xvfb, real windows in subprocesses whose screenshots must show the map.
"""
from __future__ import annotations

import csv
import io
import json
import os
import shutil
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest

from r2live_ti.apps.viewer import (EventQueue, ImageProcessed, LiveViewer, NoDisplayError, ViewerError,
                                   pipeline_accepts_subscribers, require_display, view_results)
from r2live_ti.apps.viewer import model
from r2live_ti.apps.viewer.events import encode_batch, json_safe
from r2live_ti.apps.viewer.protocol import MAGIC, ProtocolError, encode, read_message
from r2live_ti.errors import DatasetError, R2liveError
from r2live_ti.estimator.estimator import FrameProcessed, MapUpdated

GREEN = (40, 200, 60)  # the floor: the map's dominant colour
RED = (210, 40, 40)  # one wall


# ---- fixtures -----------------------------------------------------------------------------------

def _frame(t: float, p, health=None) -> FrameProcessed:
    return FrameProcessed(t, int(t * 1e9), np.eye(3), np.asarray(p, float), np.zeros(3), {"total": 1.0},
                          health if health is not None else {"n_inliers": 100, "info_min_eig": 2.0})


def make_results(d: Path, n_poses: int = 60, seed: int = 0) -> dict:
    """A results folder: a green floor, a red wall, a straight trajectory along x."""
    from r2live_ti.eval.trajectory import Trajectory, write_tum
    from r2live_ti.io.export.ply import write_ply

    rng = np.random.default_rng(seed)
    d.mkdir(parents=True, exist_ok=True)
    n = 30_000
    floor = np.c_[rng.uniform(0, 20, n), rng.uniform(0, 10, n), rng.normal(0, 0.01, n)]
    wall = np.c_[rng.uniform(0, 20, n // 3), np.full(n // 3, 10.0), rng.uniform(0, 3, n // 3)]
    xyz = np.vstack([floor, wall]).astype(np.float32)
    rgb = np.vstack([np.tile(GREEN, (n, 1)), np.tile(RED, (n // 3, 1))]).astype(np.uint8)
    write_ply(d / "map.ply", xyz, rgb, np.ones(len(xyz), np.float32))
    t = 1.7e9 + np.arange(n_poses) * 0.1
    p = np.c_[1.0 + np.arange(n_poses) * 0.3, np.full(n_poses, 5.0), np.full(n_poses, 1.0)]
    write_tum(Trajectory(t, p, np.tile([0.0, 0.0, 0.0, 1.0], (n_poses, 1))), d / "trajectory.tum")
    with open(d / "health.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["stamp_s", "kind", "n_inliers", "info_min_eig", "info_pos_eig_0", "degenerate"])
        for i in range(n_poses):
            w.writerow([0.1 * i, "lidar", 500 + i, 12.5, 300.0, int(i == 3)])
    (d / "report.json").write_text(json.dumps({"realtime_factor": 3.25}))
    return {"xyz": xyz, "rgb": rgb, "p": p}


@pytest.fixture(scope="module")
def xvfb():
    """A private Xvfb server on a free display number; yields the environment to run viewers in."""
    exe = shutil.which("Xvfb")
    if exe is None:
        pytest.skip("Xvfb is not installed (apt-get install xvfb); the window tests need a display")
    r, w = os.pipe()
    proc = subprocess.Popen([exe, "-displayfd", str(w), "-screen", "0", "1280x800x24", "-nolisten", "tcp"],
                            pass_fds=(w,), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    os.close(w)
    with os.fdopen(r) as f:
        number = f.readline().strip()
    if not number:
        proc.kill()
        pytest.skip("Xvfb did not start")
    env = dict(os.environ, DISPLAY=f":{number}")
    env.pop("WAYLAND_DISPLAY", None)
    yield env
    proc.terminate()
    proc.wait(timeout=10)


def _run_py(code: str, env: dict, timeout: float = 150.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env, capture_output=True,
                          text=True, timeout=timeout)


def _load_png(path: Path) -> np.ndarray:
    import cv2

    im = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert im is not None, f"{path} is not a readable image"
    return im[:, :, ::-1].astype(np.int32)  # RGB


def _border_colour(im: np.ndarray) -> np.ndarray:
    border = np.concatenate([im[0], im[-1], im[:, 0], im[:, -1]])
    vals, counts = np.unique(border, axis=0, return_counts=True)
    return vals[np.argmax(counts)]


def _fraction_near(im: np.ndarray, colour, tol: int = 20) -> float:
    return float(np.mean(np.all(np.abs(im - np.asarray(colour)) <= tol, axis=2)))


# ---- protocol -----------------------------------------------------------------------------------

def test_protocol_round_trip_and_damage():
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(50, 3)).astype(np.float32)
    img = rng.integers(0, 255, (4, 5, 3), dtype=np.uint8)
    be = np.arange(4, dtype=">f8")  # big endian input is converted
    stream = io.BytesIO(encode("map", {"xyz": xyz, "img": img, "be": be}, note="hi", k=3) + encode("stats", stats={}))
    m = read_message(stream)
    assert m["type"] == "map" and m["note"] == "hi" and m["k"] == 3
    np.testing.assert_array_equal(m["xyz"], xyz)
    np.testing.assert_array_equal(m["img"], img)
    np.testing.assert_array_equal(m["be"], np.arange(4.0))
    assert read_message(stream)["type"] == "stats"
    assert read_message(stream) is None  # clean end
    whole = encode("map", {"xyz": xyz})
    with pytest.raises(ProtocolError, match="ended"):
        read_message(io.BytesIO(whole[:-7]))
    with pytest.raises(ProtocolError, match="magic"):
        read_message(io.BytesIO(b"XXXX" + whole[4:]))
    with pytest.raises(ProtocolError, match="limit"):
        read_message(io.BytesIO(MAGIC + (1 << 30).to_bytes(4, "little")))
    with pytest.raises(ValueError, match="not sendable"):
        encode("x", {"s": np.array(["a"])})


# ---- event queue --------------------------------------------------------------------------------

def test_queue_keeps_every_pose_and_the_latest_health():
    q = EventQueue()
    for i in range(25):
        q.put_event(_frame(0.1 * i, [i, 0, 0], {"n_inliers": i, "info_pos_eig": np.array([1.0, 2.0, 3.0])}))
    q.put_event(object())  # unknown events are ignored
    b = q.take()
    np.testing.assert_allclose(b.pose_t, 0.1 * np.arange(25))
    np.testing.assert_allclose(b.pose_p[:, 0], np.arange(25))
    assert b.pose_R.shape == (25, 3, 3)
    assert b.health["n_inliers"] == 24 and b.health["stamp_s"] == pytest.approx(2.4)
    assert json_safe(b.health)["info_pos_eig"] == [1.0, 2.0, 3.0]
    assert b.progress is not None and b.progress["rtf"] > 0  # from the frames' stamps and arrival times
    assert q.take().empty()  # take() empties the queue


def test_queue_drops_oldest_poses_beyond_capacity():
    q = EventQueue(max_poses=10)
    for i in range(15):
        q.put_event(_frame(float(i), [i, 0, 0]))
    b = q.take()
    np.testing.assert_allclose(b.pose_t, np.arange(5, 15))
    assert q.stats["poses_dropped"] == 5


def test_queue_decimates_map_chunks_when_the_gui_lags():
    rng = np.random.default_rng(2)
    q = EventQueue(max_map_points=10_000)
    chunks = [rng.uniform(-50, 50, (3000, 3)).astype(np.float32) for _ in range(8)]
    for i, c in enumerate(chunks):
        q.put_event(MapUpdated(float(i), c))
    b = q.take()
    total = sum(x.shape[0] for x, _ in b.map_chunks)
    assert total <= 10_000
    assert q.stats["map_points_decimated"] == 8 * 3000 - total
    assert len(b.map_chunks) == 8  # every chunk survives, only sparser
    kept = np.concatenate([x for x, _ in b.map_chunks])
    np.testing.assert_allclose(kept.min(0), np.concatenate(chunks).min(0), atol=5.0)
    np.testing.assert_allclose(kept.max(0), np.concatenate(chunks).max(0), atol=5.0)
    # the kept points are a subset of the inserted ones
    assert np.isin(kept[:, 0], np.concatenate(chunks)[:, 0]).all()


def test_queue_keeps_only_the_latest_image_and_encodes_it_scaled():
    q = EventQueue()
    for i in range(3):
        q.put_event(ImageProcessed(float(i), np.full((960, 1280, 3), i, np.uint8), np.array([[640.0, 480.0]])))
    b = q.take()
    assert b.image.stamp_s == 2.0 and q.stats["images_replaced"] == 2
    msgs = [read_message(io.BytesIO(m)) for m in encode_batch(b, max_image_width=640)]
    img = next(m for m in msgs if m["type"] == "image")
    assert img["image"].shape == (480, 640, 3) and img["image"].max() == 2
    np.testing.assert_allclose(img["features"], [[320.0, 240.0]])


def test_live_viewer_callbacks_never_raise_into_the_estimator():
    v = LiveViewer()  # not started: callbacks only enqueue
    bad = FrameProcessed(0.0, 0, np.eye(3), np.zeros(2), np.zeros(3), {}, {})  # p_GI of the wrong size
    v.on_event(bad)
    assert v.callback_errors == 1
    v.on_event(_frame(1.0, [1, 2, 3]))
    assert v.queue.take().pose_p.tolist() == [[1.0, 2.0, 3.0]]


def test_pipeline_kwargs_subscribe_chain_progress_and_bind_stop():
    seen = []
    v = LiveViewer()
    stop = threading.Event()
    kw = v.pipeline_kwargs({"on_progress": seen.append, "stop": stop, "use_camera": False})
    assert kw["use_camera"] is False and kw["stop"] is stop and v.stop is stop
    assert kw["subscribers"] == [v.on_event]

    class P:
        processed_s, realtime_factor, frames, wall_s = 4.0, 2.0, 40, 2.0

    kw["on_progress"](P())
    assert len(seen) == 1 and v.queue.take().progress["rtf"] == 2.0
    assert pipeline_accepts_subscribers(lambda dataset, subscribers=(): None)
    assert not pipeline_accepts_subscribers(lambda dataset, stop=None: None)


# ---- model --------------------------------------------------------------------------------------

def test_reveal_order_matches_a_brute_force_first_pose_in_range():
    rng = np.random.default_rng(3)
    P = np.c_[np.linspace(0, 20, 21), np.zeros(21), np.zeros(21)]  # 21 poses 1 m apart (< 32 neighbours)
    xyz = np.c_[rng.uniform(-10, 30, 4000), rng.uniform(-3, 3, 4000), rng.uniform(-1, 1, 4000)]
    got = model.reveal_order(xyz, P, radius_m=4.0, voxel_m=1.0, spacing_m=0.25)
    centres = (np.floor(xyz) + 0.5)
    d = np.linalg.norm(centres[:, None, :] - P[None], axis=2)
    in_range = d <= 4.0
    want = np.where(in_range.any(1), np.argmax(in_range, axis=1), np.argmin(d, axis=1))
    np.testing.assert_array_equal(got, want)


def test_playback_clock():
    pb = model.Playback(np.arange(10) * 0.5, speed=2.0)
    assert pb.index == 9 and not pb.playing  # opens at the end, paused
    pb.play()
    assert pb.t == 0.0 and pb.playing and pb.index == 0
    assert pb.advance(0.6) and pb.t == pytest.approx(1.2) and pb.index == 2
    pb.step(1)
    assert not pb.playing and pb.index == 3 and pb.t == 1.5
    pb.step(-10)
    assert pb.index == 0
    pb.seek(100.0)
    assert pb.t == 4.5
    pb.play()
    pb.advance(100.0)
    assert pb.t == 4.5 and not pb.playing  # pauses at the end
    assert not pb.advance(1.0)


def test_display_map_stays_under_its_cap():
    rng = np.random.default_rng(4)
    dm = model.DisplayMap(max_points=20_000, max_chunks=100, voxel_m=0.05)
    for _ in range(10):
        dm.add(rng.uniform(0, 30, (5000, 3)))
        assert dm.num_points <= 20_000
    assert dm.generation >= 1 and dm.decimated > 0 and len(dm.chunks) <= 10
    assert all(c.rgb.shape == c.xyz.shape and c.rgb.dtype == np.uint8 for c in dm.chunks)
    one = model.DisplayMap()
    one.add_many([(rng.uniform(0, 1, (10, 3)), None), (rng.uniform(0, 1, (5, 3)), np.full((5, 3), 9, np.uint8))])
    assert len(one.chunks) == 1 and one.num_points == 15 and (one.chunks[0].rgb[10:] == 9).all()
    many = model.DisplayMap(max_points=10**6, max_chunks=4)
    for _ in range(6):
        many.add(rng.uniform(0, 1, (10, 3)))
    assert len(many.chunks) <= 4 and many.generation >= 1


def test_map_colors_modes():
    xyz = np.c_[np.zeros((3, 2)), [0.0, 1.0, 2.0]]
    grey = np.full((3, 3), 128, np.uint8)
    by_height = model.map_colors(xyz, grey)  # the writer's grey default is not a real colour
    assert not np.array_equal(by_height[0], by_height[2])
    rgb = np.array([[1, 2, 3], [4, 5, 6], [7, 8, 9]], np.uint8)
    np.testing.assert_array_equal(model.map_colors(xyz, rgb), rgb)
    np.testing.assert_array_equal(model.ramp_colors(np.array([-5.0, 5.0]), 0.0, 1.0), model._RAMP[[0, -1]])


def test_load_results_sorts_by_reveal_and_aligns_health(tmp_path):
    made = make_results(tmp_path / "res", n_poses=60)
    d = model.load_results(tmp_path / "res")
    assert len(d.xyz) == len(made["xyz"]) == d.map_points_total
    assert np.all(np.diff(d.first_seen) >= 0)
    assert d.revealed_count(len(d.t_s) - 1) == len(d.xyz)
    assert 0 < d.revealed_count(0) < len(d.xyz)  # the far end of the room appears later
    np.testing.assert_allclose(d.t_s, np.arange(60) * 0.1, atol=1e-6)
    assert d.health_at(3)["degenerate"] == 1 and d.health_at(10)["n_inliers"] == 510
    assert d.report["realtime_factor"] == 3.25
    # the same multiset of points and colours as in the file
    key = lambda x, c: np.lexsort(np.c_[x, c].T)  # noqa: E731
    a, b = key(made["xyz"], made["rgb"]), key(d.xyz, d.rgb)
    np.testing.assert_array_equal(d.xyz[b], made["xyz"][a])
    sub = model.load_results(tmp_path / "res", max_points=10_000)
    assert len(sub.xyz) <= 10_000 and sub.map_points_total == len(made["xyz"])


def test_load_results_rejects_non_results_and_hides_misaligned_health(tmp_path):
    with pytest.raises(DatasetError, match="does not exist"):
        model.load_results(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="neither map.ply nor trajectory.tum"):
        model.load_results(tmp_path / "empty")
    make_results(tmp_path / "res", n_poses=20)
    lines = (tmp_path / "res" / "health.csv").read_text().splitlines()
    (tmp_path / "res" / "health.csv").write_text("\n".join(lines[:5]) + "\n")
    assert model.load_results(tmp_path / "res").health == []


def test_readouts_and_feature_overlay():
    rows = dict(model.readouts({"n_inliers": 812, "info_min_eig": 0.01234, "info_pos_eig": [5.0, 2.0, 9.0],
                                "degenerate": True}, rtf=2.5, map_points=12345, t_s=1.5, frame="3/10"))
    assert rows["LiDAR inliers"] == "812" and rows["min eigenvalue"] == "0.0123"
    assert rows["min pos. eigenvalue"] == "2" and rows["degenerate"] == "yes"
    assert rows["realtime factor"] == "2.50x" and rows["map points"] == "12,345" and rows["time"] == "1.50 s"
    assert dict(model.readouts(None))["LiDAR inliers"] == "-"
    bgr = np.zeros((60, 80, 3), np.uint8)
    bgr[..., 0] = 255  # pure blue in OpenCV order
    out = model.draw_features(bgr, np.array([[40.0, 30.0]]))
    assert out.shape == (60, 80, 3) and out[0, 0].tolist() == [0, 0, 255]
    ring = out[25:36, 35:46].reshape(-1, 3)
    assert np.any(np.any(ring != [0, 0, 255], axis=1))  # a marker was drawn around (40, 30)
    mono = model.draw_features(np.full((10, 10), 7, np.uint8), np.zeros((0, 2)))
    assert mono.shape == (10, 10, 3) and (mono == 7).all()


# ---- no display ---------------------------------------------------------------------------------

def test_no_display_is_a_clear_one_line_error(tmp_path, monkeypatch):
    with pytest.raises(NoDisplayError, match="no display: set DISPLAY or run under xvfb-run"):
        require_display({})
    assert isinstance(NoDisplayError("x"), R2liveError)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    make_results(tmp_path / "res", n_poses=5)
    with pytest.raises(NoDisplayError, match="no display"):
        view_results(tmp_path / "res")
    with pytest.raises(NoDisplayError):
        LiveViewer().start()
    with pytest.raises(DatasetError):
        view_results(tmp_path / "nothing-here")
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    r = subprocess.run([sys.executable, "-m", "r2live_ti.apps.viewer", "results", str(tmp_path / "res")],
                       env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1].startswith("r2live-viewer: error: no display")


def test_an_unreachable_x_display_is_reported():
    import ctypes.util

    if ctypes.util.find_library("X11") is None:
        pytest.skip("libX11 cannot be loaded here")
    with pytest.raises(NoDisplayError, match="cannot open the X display ':9876'"):
        require_display({"DISPLAY": ":9876"})


def test_mapper_view_glue(tmp_path, monkeypatch, capsys):
    import argparse

    import r2live_ti.apps.viewer as viewer_pkg
    from r2live_ti.apps.mapper import view

    calls = {}

    def fake_view_results(results_dir, **kw):
        calls.update(kw, results_dir=results_dir)
        return Path(kw["screenshot"]) if kw["screenshot"] else None

    monkeypatch.setattr(viewer_pkg, "view_results", fake_view_results)
    ap = argparse.ArgumentParser()
    view.add_view_arguments(ap)
    args = ap.parse_args([str(tmp_path), "--screenshot", str(tmp_path / "s.png"), "--exit-after", "2.5",
                          "--all-at-once", "--color", "height"])
    assert view.view_command(args) == 0
    assert calls["results_dir"] == str(tmp_path) and calls["exit_after_s"] == 2.5
    assert calls["progressive"] is False and calls["color"] == "height" and calls["play"] is False
    assert f"wrote {tmp_path / 's.png'}" in capsys.readouterr().out
    run_ap = argparse.ArgumentParser()
    view.add_live_view_arguments(run_ap)
    assert view.live_viewer_for(run_ap.parse_args([])) is None
    view.finish_live_view(None)  # no viewer: nothing to do
    monkeypatch.setattr(viewer_pkg, "pipeline_accepts_subscribers", lambda *a: False)
    with pytest.raises(R2liveError, match="subscribers"):
        view.live_viewer_for(run_ap.parse_args(["--view"]))
    monkeypatch.setattr(viewer_pkg, "pipeline_accepts_subscribers", lambda *a: True)
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(NoDisplayError):
        view.live_viewer_for(run_ap.parse_args(["--view"]))


# ---- real windows under Xvfb --------------------------------------------------------------------

def test_viewer_process_errors_come_back_as_one_line(tmp_path, xvfb, monkeypatch):
    make_results(tmp_path / "res", n_poses=5)
    (tmp_path / "res" / "map.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nend_header\n")
    monkeypatch.setenv("DISPLAY", xvfb["DISPLAY"])
    with pytest.raises(ViewerError, match="map.ply.*x, y, z"):
        view_results(tmp_path / "res", timeout_s=60)
    with pytest.raises(R2liveError, match=".png or .jpg"):
        view_results(tmp_path / "res", screenshot=tmp_path / "shot.bmp")


@pytest.mark.slow
def test_view_results_screenshot_shows_the_map(tmp_path, xvfb):
    make_results(tmp_path / "res")
    shot = tmp_path / "shot.png"
    r = _run_py(f"""
        from r2live_ti.apps.viewer import view_results
        print("wrote", view_results({str(tmp_path / 'res')!r}, screenshot={str(shot)!r}, timeout_s=120))
        """, xvfb)
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"wrote {shot}" in r.stdout
    im = _load_png(shot)
    assert im.shape[0] >= 400 and im.shape[1] >= 400
    bg = _border_colour(im)
    differs = np.mean(np.any(np.abs(im - bg) > 30, axis=2))
    assert differs > 0.10, f"only {differs:.1%} of the pixels differ from the background {bg}"
    assert _fraction_near(im, GREEN) > 0.05  # the floor, the dominant map colour
    assert _fraction_near(im, RED) > 0.002  # the wall
    from r2live_ti.apps.viewer.window import TRAJECTORY_RGB

    orange = np.rint(np.asarray(TRAJECTORY_RGB) * 255)
    assert np.sum(np.all(np.abs(im - orange) <= 40, axis=2)) > 30  # the trajectory line


@pytest.mark.slow
def test_live_viewer_shows_streamed_map_and_exits_cleanly(tmp_path, xvfb):
    shot = tmp_path / "live.png"
    r = _run_py(f"""
        import threading, numpy as np
        from r2live_ti.apps.viewer import LiveViewer, ImageProcessed
        from r2live_ti.estimator.estimator import FrameProcessed, MapUpdated
        rng = np.random.default_rng(0)
        stop = threading.Event()
        v = LiveViewer(screenshot={str(shot)!r}).start()
        v.bind_stop(stop)
        for k in range(20):
            t = 0.1 * k
            pts = np.c_[rng.uniform(0, 20, 4000), rng.uniform(0, 10, 4000), rng.uniform(0, 3, 4000)]
            v.on_event(MapUpdated(t, pts.astype(np.float32)))
            v.on_event(FrameProcessed(t, 0, np.eye(3), np.array([k, 5.0, 1.0]), np.zeros(3), {{}},
                                      {{"n_inliers": 700, "info_min_eig": 1.5}}))
            v.on_event(ImageProcessed(t, np.full((120, 160), 90, np.uint8), rng.uniform(0, 150, (20, 2))))
        v.finish({{"frames": 20}})
        rc = v.wait(timeout=120)
        v.close()
        print("RC", rc, "STOP", stop.is_set(), "ERRORS", v.callback_errors)
        """, xvfb)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "RC 0 STOP False ERRORS 0" in r.stdout, r.stdout + r.stderr[-2000:]
    im = _load_png(shot)
    bg = _border_colour(im)
    differs = np.mean(np.any(np.abs(im - bg) > 30, axis=2))
    assert differs > 0.10, f"only {differs:.1%} of the pixels differ from the background {bg}"
    # height colouring: both ends of the colour ramp (low and high points) are on screen
    lo, hi = model._RAMP[1], model._RAMP[-2]
    assert _fraction_near(im, lo, 40) > 0.001 and _fraction_near(im, hi, 40) > 0.001


@pytest.mark.slow
def test_closing_the_live_window_stops_the_run(xvfb):
    r = _run_py("""
        import threading, time, numpy as np
        from r2live_ti.apps.viewer import LiveViewer
        from r2live_ti.estimator.estimator import FrameProcessed
        stop = threading.Event()
        v = LiveViewer(exit_after_s=1.0).start()  # the "user" closes the window after 1 s
        v.bind_stop(stop)
        t0, k = time.monotonic(), 0
        while not stop.is_set() and time.monotonic() - t0 < 90:  # the run's loop checks stop
            v.on_event(FrameProcessed(0.1 * k, 0, np.eye(3), np.array([k, 0.0, 0.0]), np.zeros(3), {}, {}))
            k += 1
            time.sleep(0.01)
        print("STOPPED", stop.is_set(), "RC", v.wait(timeout=30))
        v.close()
        """, xvfb)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "STOPPED True RC 0" in r.stdout, r.stdout + r.stderr[-2000:]
