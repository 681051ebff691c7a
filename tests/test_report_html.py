"""report.html from a synthetic results folder, and the OpenCV plotting helper it draws with."""
from __future__ import annotations

import base64
import json
import re

import cv2
import numpy as np
import pytest

from r2live_ti.errors import DatasetError
from r2live_ti.io.export import plotting
from r2live_ti.io.export.ply import write_ply
from r2live_ti.io.export.report_html import interpolate_positions, rigid_align, write_report_html

T0 = 1_700_000_000.0
STAGES = ("preprocess", "deskew", "lidar_update", "camera_update", "map_insert")


def _write_tum(path, t, p):
    with open(path, "w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for ti, pi in zip(t, p):
            f.write(f"{ti:.6f} {pi[0]:.6f} {pi[1]:.6f} {pi[2]:.6f} 0 0 0 1\n")


def _results(d, *, gt=True, seed=0):
    rng = np.random.default_rng(seed)
    d.mkdir(parents=True, exist_ok=True)
    t = T0 + np.arange(0, 30, 0.1)
    a = 2 * np.pi * (t - T0) / 30
    p = np.stack([5 * np.cos(a), 3 * np.sin(a), 0.2 * np.sin(3 * a)], 1)
    _write_tum(d / "trajectory.tum", t, p)
    if gt:  # ground truth in another frame (rotated 0.3 rad, shifted), with a 5 cm periodic error
        tg = T0 + np.arange(0, 30, 0.02)
        ag = 2 * np.pi * (tg - T0) / 30
        pg = np.stack([5 * np.cos(ag), 3 * np.sin(ag), 0.2 * np.sin(3 * ag)], 1) + 0.05 * np.sin(ag)[:, None]
        c, s = np.cos(0.3), np.sin(0.3)
        _write_tum(d / "gt_trajectory.tum", tg, pg @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + [10, -4, 1])
    n = 40_000  # the four walls of a 14 m x 10 m room
    u, z, side = rng.uniform(-1, 1, n), rng.uniform(-1, 2.5, n), rng.integers(0, 4, n)
    x = np.where(side < 2, 7 * u, np.where(side == 2, -7, 7))
    y = np.where(side < 2, np.where(side == 0, -5, 5), 5 * u)
    write_ply(d / "map.ply", np.stack([x, y, z], 1), rng.integers(0, 256, (n, 3), dtype=np.uint8))
    with open(d / "timings.csv", "w") as f:
        f.write("stamp_s,kind," + ",".join(STAGES) + "\n")
        for ti in t - T0:
            f.write(f"{ti:.3f},lidar," + ",".join(f"{v:.3f}" for v in rng.gamma(2, [1, 2, 10, 5, 3])) + "\n")
    with open(d / "health.csv", "w") as f:
        f.write("stamp_s,kind,inliers,min_eig,nis,degenerate\n")
        for i, ti in enumerate(t - T0):
            f.write(f"{ti:.3f},lidar,{900 + i % 50},{50 + 10 * np.cos(i / 7):.3f},{rng.chisquare(6):.3f},{int(100 < i < 120)}\n")
    report = {"dataset": "sim.mcap", "interrupted": False,
              "counts": {"imu": 6000, "lidar": 300, "camera": 600, "ground_truth": 1500, "frames": 300},
              "processed_s": 29.9, "wall_s": 61.25, "realtime_factor": 0.4882, "error_state": "so3",
              "timing": {s: {"median_ms": 1.5 + i, "p95_ms": 4.25 + i, "mean_ms": 2.0 + i, "max_ms": 9.5 + i, "count": 300}
                         for i, s in enumerate(STAGES)},
              "source_damage": {"skipped": {"out_of_order": 3}, "repaired": {"nan_points_dropped": 1200},
                                "warnings": ["accelerometer reports g units <scaled>"], "errors": [], "truncated": False},
              "warnings": [], "map": {"points": 123456, "voxel_m": 0.05}}
    if gt:
        report["accuracy"] = {"ate_rmse_m": 0.0421, "ate_mean_m": 0.0375, "ate_max_m": 0.1125, "matched": 298,
                              "align": "se3", "rpe": {"trans_pct_median": 0.875}}
    (d / "report.json").write_text(json.dumps(report))
    return report


def _images(page: str) -> list[np.ndarray]:
    out = []
    for b64 in re.findall(r"src='data:image/png;base64,([A-Za-z0-9+/=]+)'", page):
        img = cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_COLOR)
        assert img is not None, "an embedded picture is not a decodable PNG"
        out.append(img)
    return out


def _table_value(page: str, key: str) -> str:
    m = re.search(rf"<tr><th>{re.escape(key)}</th><td>([^<]*)</td></tr>", page)
    assert m, f"no table row for {key}"
    return m.group(1)


def test_report_has_pictures_and_the_numbers_of_report_json(tmp_path):
    rep = _results(tmp_path / "res")
    out = write_report_html(tmp_path / "res")
    assert out == tmp_path / "res" / "report.html"
    page = out.read_text()
    imgs = _images(page)
    assert len(imgs) == 4  # trajectory, error over time, timing, health
    for img in imgs:
        assert img.shape[0] > 100 and img.shape[1] > 500
        assert float(img.astype(np.float32).std()) > 10.0, "a picture is blank"
    visible = page.split("<details>")[0]  # numbers must be in the tables, not only in the raw JSON dump
    assert _table_value(visible, "counts.frames") == str(rep["counts"]["frames"])
    assert _table_value(visible, "wall_s") == "61.25"
    assert _table_value(visible, "realtime_factor") == "0.4882"
    assert _table_value(visible, "ate_rmse_m") == "0.0421"
    assert _table_value(visible, "rpe.trans_pct_median") == "0.875"
    assert _table_value(visible, "skipped.out_of_order") == "3"
    assert "<h2>Map</h2>" in visible and _table_value(visible, "points") == "123456"  # any other section
    for i, s in enumerate(STAGES):
        row = re.search(rf"<tr><th>{s}</th>(.*?)</tr>", visible).group(1)
        cells = re.findall(r"<td>([^<]*)</td>", row)
        assert cells[:2] == [f"{1.5 + i:g}", f"{4.25 + i:g}"]  # median, p95
    assert "&lt;scaled&gt;" in visible and "<scaled>" not in visible  # warnings are escaped
    assert "http://" not in page and "https://" not in page  # self-contained


def test_trajectory_picture_shows_the_path_and_the_map(tmp_path):
    _results(tmp_path / "res", gt=False)
    page = write_report_html(tmp_path / "res").read_text()
    imgs = _images(page)
    assert len(imgs) == 3  # no ground truth: no error picture
    top = imgs[0]
    red = (top[:, :, 2] > 180) & (top[:, :, 1] < 90) & (top[:, :, 0] < 90)  # the estimate is drawn in red
    assert red.sum() > 500
    # the map walls (random colours, lightened) occupy a rectangle around the path
    coloured = (np.abs(top.astype(int) - 255).sum(axis=2) > 30) & ~red
    ys, xs = np.nonzero(coloured[40:-50, 80:-30])
    assert xs.max() - xs.min() > 600 and ys.max() - ys.min() > 400


def test_minimal_folder_and_missing_report(tmp_path):
    d = tmp_path / "min"
    d.mkdir()
    (d / "report.json").write_text(json.dumps({"dataset": "x", "counts": {"frames": 0}}))
    page = write_report_html(d).read_text()
    assert "<h2>Summary</h2>" in page and _table_value(page, "counts.frames") == "0"
    assert not _images(page) and "No trajectory.tum poses" in page  # nothing to draw: no empty pictures
    (d / "trajectory.tum").write_text("# empty\n1.0 0 0 0 0 0 0 1\ngarbage line\n2.0 1 1 0 0 0 0 1\n")
    imgs = _images(write_report_html(d).read_text())
    assert len(imgs) == 1 and imgs[0].std() > 10  # two good poses drawn, the garbage line skipped
    (d / "report.json").write_text("{broken")
    with pytest.raises(DatasetError, match="not valid JSON"):
        write_report_html(d)
    with pytest.raises(DatasetError, match="report.json"):
        write_report_html(tmp_path / "nowhere")


def test_rigid_alignment_and_interpolation():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(50, 3))
    c, s = np.cos(0.7), np.sin(0.7)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    dst = src @ R.T + [1.0, -2.0, 3.0]
    R_est, t_est = rigid_align(src, dst)
    np.testing.assert_allclose(R_est, R, atol=1e-10)
    np.testing.assert_allclose(t_est, [1.0, -2.0, 3.0], atol=1e-10)
    tg = np.array([0.0, 1.0, 2.0, 5.0])
    pg = np.array([[0, 0, 0], [1, 0, 0], [2, 2, 0], [5, 5, 5]], float)
    out = interpolate_positions(tg, pg, np.array([0.5, 1.5, 3.0, -1.0, 6.0]), max_gap_s=1.5)
    np.testing.assert_allclose(out[:2], [[0.5, 0, 0], [1.5, 1, 0]])
    assert np.isnan(out[2:]).all()  # across a gap larger than max_gap_s, and outside the span


# ----------------------------------------------------------------------------------------------
# plotting helper
# ----------------------------------------------------------------------------------------------

def test_nice_ticks():
    np.testing.assert_allclose(plotting.nice_ticks(0.0, 10.0, 6), [0, 2, 4, 6, 8, 10])
    t = plotting.nice_ticks(-0.13, 0.97, 7)
    assert t[0] >= -0.13 and t[-1] <= 0.97 and len(t) >= 4
    steps = np.diff(t)
    np.testing.assert_allclose(steps, steps[0])
    m = steps[0] / 10 ** np.floor(np.log10(steps[0]))
    assert any(abs(m - k) < 1e-9 for k in (1, 2, 2.5, 5))
    assert plotting.format_tick(2.5, 2.5) == "2.5" and plotting.format_tick(40.0, 20.0) == "40"


def test_line_is_drawn_where_the_data_are():
    ax = plotting.Axes(400, 300, margins=(50, 10, 20, 30))
    ax.xlim, ax.ylim = (0.0, 10.0), (0.0, 10.0)
    ax.line([0, 10], [5, 5], colour=(255, 0, 0), thickness=1)  # horizontal line at y = 5
    img = ax.render()
    ph = 300 - 20 - 30
    row = 20 + int(round((1 - 0.5) * (ph - 1)))
    band = img[row - 1:row + 2, 60:380]
    is_red = (band[:, :, 2] > 200) & (band[:, :, 0] < 80)
    assert is_red.any(axis=0).mean() > 0.95  # red across the whole width at the expected row
    assert not ((img[:row - 5, :, 2] > 200) & (img[:row - 5, :, 0] < 80) & (img[:row - 5, :, 1] < 80)).any()


def test_scatter_per_point_colours_and_equal_aspect():
    ax = plotting.Axes(500, 300, equal_aspect=True, margins=(10, 10, 10, 10))
    ax.scatter([0.0, 1.0], [0.0, 1.0], colour=np.array([[0, 0, 255], [0, 255, 0]], np.uint8), radius=2)
    x0, x1, y0, y1 = ax._limits()
    pw, ph = ax._plot_size()
    assert (x1 - x0) / pw == pytest.approx((y1 - y0) / ph)  # one metre is as long on both axes
    img = ax.render()
    assert ((img[:, :, 0] > 200) & (img[:, :, 1] < 50) & (img[:, :, 2] < 50)).sum() >= 4  # blue point (BGR)
    assert ((img[:, :, 1] > 200) & (img[:, :, 0] < 50) & (img[:, :, 2] < 50)).sum() >= 4  # green point


def test_box_plot_and_png_round_trip():
    rng = np.random.default_rng(0)
    img = plotting.box_plot(["a", "bb"], [rng.gamma(2, 1, 100), rng.gamma(2, 5, 100)], 600, "t", "ms")
    assert img.shape[1] == 600 and img.std() > 10
    back = cv2.imdecode(np.frombuffer(base64.b64decode(plotting.png_base64(img)), np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(back, img)
