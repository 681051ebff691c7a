"""The app commands around `run`: SIGINT safety, export, batch, profile (through subprocess)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from r2live_ti.eval.trajectory import read_trajectory
from r2live_ti.io.export.pcd import read_pcd
from r2live_ti.io.export.ply import read_ply

CMD = [sys.executable, "-m", "r2live_ti.apps.mapper"]


def mapper(*args, timeout=900):
    return subprocess.run([*CMD, *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_sigint_leaves_valid_trajectory_map_and_report(demo_recording, tmp_path):
    out = tmp_path / "interrupted"
    proc = subprocess.Popen([*CMD, "run", str(demo_recording), "--out", str(out), "--no-camera", "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # wait until the estimator is mapping (the first frames are in), then interrupt
    deadline = time.time() + 300
    while time.time() < deadline and not (out / "dense_tiles").exists():
        time.sleep(0.2)
    time.sleep(2.0)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=300)
    assert proc.returncode in (0, 130), stderr[-2000:]
    rep = json.loads((out / "report.json").read_text())
    traj = read_trajectory(out / "trajectory.tum")
    assert np.all(np.diff(traj.stamps_s) > 0)
    if proc.returncode == 130:  # interrupted mid-run: what was processed is all there
        assert rep["interrupted"] is True and "SIGINT" in stderr
        assert rep["counts"]["frames"] == len(traj.stamps_s)
    cloud = read_ply(out / "map.ply")
    assert cloud.xyz.shape[0] == rep["map"]["points"]
    assert not list(out.glob("*.tmp"))  # atomic writes left no partial files


@pytest.mark.slow
def test_export_crop_voxel_and_pcd(demo_recording, tmp_path):
    out = tmp_path / "r"
    assert mapper("run", str(demo_recording), "--out", str(out), "--no-camera", "--no-progress").returncode == 0
    full = read_ply(out / "map.ply")
    p = mapper("export", str(out), "--format", "pcd", "--voxel", "0.25", "--crop=-2,-3,-1,2,3,3",
               "--out", str(tmp_path / "crop.pcd"))
    assert p.returncode == 0, p.stderr
    crop = read_pcd(tmp_path / "crop.pcd")
    xyz = crop.xyz if hasattr(crop, "xyz") else crop["xyz"]
    assert 0 < xyz.shape[0] < full.xyz.shape[0]
    assert np.all(xyz >= np.array([-2, -3, -1]) - 1e-4) and np.all(xyz <= np.array([2, 3, 3]) + 1e-4)
    bad = mapper("export", str(out), "--crop=1,2,3")
    assert bad.returncode == 1 and "6 numbers" in bad.stderr


@pytest.mark.slow
def test_batch_keeps_going_when_one_recording_fails(demo_recording, tmp_path):
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(b"not an mcap file at all")
    p = mapper("batch", str(demo_recording), str(broken), "--out", str(tmp_path / "batch"), "--no-camera")
    assert p.returncode == 1  # one failed
    assert "1/2 recordings processed" in p.stdout and "FAILED" in p.stdout
    good = tmp_path / "batch" / demo_recording.stem
    assert read_trajectory(good / "trajectory.tum").stamps_s.size > 50


@pytest.mark.slow
def test_profile_prints_kernel_and_stage_tables(demo_recording, tmp_path):
    p = mapper("profile", str(demo_recording), "--out", str(tmp_path / "prof"), "--no-camera", "--end", "4")
    assert p.returncode == 0, p.stderr[-2000:]
    assert "per kernel" in p.stdout and "per stage" in p.stdout
    kernel_rows = p.stdout.split("per kernel")[1].split("per stage")[0].strip().splitlines()[3:]
    assert len(kernel_rows) >= 3  # several Taichi kernels were profiled with counts and times
    assert all(int(r.split()[1]) > 0 for r in kernel_rows)


@pytest.mark.slow
def test_demo_simulates_maps_and_says_where_the_files_are(tmp_path):
    p = mapper("demo", "--out", str(tmp_path / "demo"), "--duration", "5", "--no-progress")
    assert p.returncode == 0, p.stderr[-3000:]
    res = tmp_path / "demo" / "results"
    assert str(res) in p.stdout and "ATE RMSE" in p.stdout
    for name in ("trajectory.tum", "map.ply", "report.json", "report.html", "timings.csv", "health.csv", "config.yaml"):
        assert (res / name).is_file(), name
    rep = json.loads((res / "report.json").read_text())
    assert rep["counts"]["camera"] > 0 and rep["accuracy"]["ate_rmse_m"] < 0.10
