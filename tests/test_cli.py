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


def test_inspect_json_on_euroc_folder(shared_data):
    import json

    p = mapper("inspect", str(shared_data / "euroc_v1_01_micro"), "--json")
    assert p.returncode == 0, p.stderr
    info = json.loads(p.stdout)
    assert {"path", "topics", "warnings", "errors", "truncated"} <= set(info)
    by_topic = {t["topic"]: t for t in info["topics"]}
    assert by_topic["imu0"]["count"] == 29120 and by_topic["imu0"]["role"] == "imu"
    assert abs(by_topic["imu0"]["rate_hz"] - 200.0) < 0.5
    assert by_topic["cam0"]["count"] == 95 and by_topic["cam0"]["role"] == "camera"
    assert info["truncated"] is False


def test_convert_bag_to_mcap_readable_by_plain_mcap(shared_data, tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    bag = shared_data / "trajectory_eval_refs" / "evo_test_data" / "ROS_example.bag"
    out = tmp_path / "converted.mcap"
    p = mapper("convert", str(bag), str(out))
    assert p.returncode == 0, p.stderr
    with open(out, "rb") as f:
        msgs = list(make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    assert len(msgs) > 1000
    first = msgs[0]
    assert first.schema.name.startswith("geometry_msgs/msg/") and hasattr(first.decoded_message, "header")


def test_eval_json_matches_library(shared_data):
    import json

    from r2live_ti.eval import evaluate_files

    ref = shared_data / "trajectory_eval_refs" / "evo_test_data"
    est, gt = ref / "fr2_desk_ORB.txt", ref / "fr2_desk_groundtruth.txt"
    p = mapper("eval", str(est), str(gt), "--align", "sim3", "--json")
    assert p.returncode == 0, p.stderr
    got = json.loads(p.stdout)
    want = evaluate_files(est, gt, align="sim3")
    assert got["matched"] == want["matched"] > 100
    assert abs(got["ate_rmse_m"] - want["ate_rmse_m"]) < 1e-12
