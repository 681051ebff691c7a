"""`r2live-mapper run` end to end through subprocess on a short simulated recording: every output
re-read and checked against the recording's ground truth."""
from __future__ import annotations

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from r2live_ti.eval import evaluate
from r2live_ti.eval.trajectory import read_trajectory


def mapper(*args, timeout=900):
    return subprocess.run([sys.executable, "-m", "r2live_ti.apps.mapper", *args], capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="module")
def lio_run(demo_recording, tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "results"
    p = mapper("run", str(demo_recording), "--out", str(out), "--no-camera", "--no-progress")
    assert p.returncode == 0, p.stderr[-3000:]
    return out, p


@pytest.mark.slow
def test_run_writes_trajectory_in_dataset_time_base_with_small_ate(lio_run, demo_recording):
    out, _ = lio_run
    est = read_trajectory(out / "trajectory.tum")
    gt = read_trajectory(demo_recording)
    assert len(est.stamps_s) >= 50  # 10 Hz over ~6 s after initialisation
    assert np.all(np.diff(est.stamps_s) > 0)
    assert gt.stamps_s[0] - 1.0 <= est.stamps_s[0] <= gt.stamps_s[-1]  # same clock as the recording
    res = evaluate(est, gt, align="se3")
    assert res["matched"] >= 0.9 * len(est.stamps_s)
    assert res["ate_rmse_m"] < 0.10


@pytest.mark.slow
def test_run_writes_timings_health_report_config(lio_run):
    out, p = lio_run
    with open(out / "timings.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) >= 50 and {"update", "total", "stamp_s"} <= set(rows[0])
    assert all(float(r["total"]) >= float(r["update"]) for r in rows)
    with open(out / "health.csv") as f:
        health = list(csv.DictReader(f))
    assert len(health) == len(rows)
    rep = json.loads((out / "report.json").read_text())
    assert rep["counts"]["lidar"] >= 70 and rep["counts"]["imu"] >= 1500 and rep["counts"]["camera"] == 0
    assert rep["timing"]["update"]["p95_ms"] >= rep["timing"]["update"]["median_ms"] > 0
    assert rep["accuracy"]["ate_rmse_m"] < 0.10
    assert (out / "config.yaml").read_text().startswith("runtime:")
    assert "processed" in p.stdout and "ATE RMSE" in p.stdout


@pytest.mark.slow
def test_run_is_deterministic(lio_run, demo_recording, tmp_path):
    out, _ = lio_run
    p = mapper("run", str(demo_recording), "--out", str(tmp_path / "again"), "--no-camera", "--no-progress")
    assert p.returncode == 0, p.stderr[-2000:]
    assert (tmp_path / "again" / "trajectory.tum").read_text() == (out / "trajectory.tum").read_text()


def test_run_on_missing_recording_is_one_line_error(tmp_path):
    p = mapper("run", str(tmp_path / "missing.mcap"), "--out", str(tmp_path / "o"))
    assert p.returncode == 1 and len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr


@pytest.mark.slow
def test_livo_run_fuses_images_and_colours_the_map(demo_recording, tmp_path):
    from r2live_ti.io.export.ply import read_ply

    out = tmp_path / "livo"
    p = mapper("run", str(demo_recording), "--out", str(out), "--no-progress")
    assert p.returncode == 0, p.stderr[-3000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["counts"]["camera"] >= 150  # 20 Hz over 8 s
    with open(out / "health.csv") as f:
        cam = [r for r in csv.DictReader(f) if r["kind"] == "camera"]
    used = [int(r["n_used"]) for r in cam if r.get("n_used")]
    assert len(used) > 50 and np.median(used) >= 20  # reprojection updates really ran
    assert rep["accuracy"]["ate_rmse_m"] < 0.10
    by_kind = rep["timing_by_kind"]
    assert by_kind["camera"]["track"]["count"] == len(cam) and "update" in by_kind["lidar"]
    assert by_kind["camera"]["total"]["count"] + by_kind["lidar"]["total"]["count"] == rep["counts"]["frames"]
    cloud = read_ply(out / "map.ply")
    assert cloud.xyz.shape[0] == rep["map"]["points"] > 1000
    # camera colours, not the height ramp: many distinct colours and grey-ish textured walls
    assert np.unique(cloud.rgb, axis=0).shape[0] > 1000
    # LiDAR intensity travels with the map points (the simulator's returns are 0..255)
    assert np.median(cloud.intensity) > 1.0 and cloud.intensity.max() <= 255.0
    assert (out / "report.html").stat().st_size > 10_000
