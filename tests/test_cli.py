"""The CLI through subprocess: version, dump-config, one-line errors with exit code 1."""
from __future__ import annotations

import subprocess
import sys

import yaml

from r2live_ti import __version__
from r2live_ti.config import Config, from_dict


def mapper(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "r2live_ti.apps.mapper", *args], capture_output=True,
                          text=True, timeout=timeout)


def test_version_names_package_taichi_and_backend():
    p = mapper("--version")
    assert p.returncode == 0, p.stderr
    line = p.stdout.strip()
    assert line.startswith(f"r2live-mapper {__version__}") and "taichi 1." in line and "backend cpu" in line
    assert "\n" not in line


def test_dump_config_writes_full_documented_default(tmp_path):
    out = tmp_path / "default.yaml"
    p = mapper("dump-config", "--out", str(out))
    assert p.returncode == 0, p.stderr
    text = out.read_text()
    assert from_dict(yaml.safe_load(text)) == Config()
    assert "# [m/s^2/sqrt(Hz)]" in text


def test_missing_dataset_is_one_line_error_exit_1(tmp_path):
    p = mapper("inspect", str(tmp_path / "nope.mcap"))
    assert p.returncode == 1
    err = p.stderr.strip().splitlines()
    assert len(err) == 1 and "no such file" in err[0] and "Traceback" not in p.stderr


def test_bad_config_is_one_line_error_exit_1(tmp_path):
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("lidar:\n  knn: many\n")
    p = mapper("dump-config", "--config", str(cfg))
    assert p.returncode == 1
    assert p.stderr.count("\n") == 1 and "lidar.knn" in p.stderr and str(cfg) in p.stderr


def test_debug_shows_traceback(tmp_path):
    p = mapper("--debug", "inspect", str(tmp_path / "nope.mcap"))
    assert p.returncode == 1 and "Traceback" in p.stderr


def test_usage_error_is_one_line_exit_1():
    p = mapper("simulate", "nowhere")
    assert p.returncode == 1 and len(p.stderr.strip().splitlines()) == 1 and "invalid choice" in p.stderr
