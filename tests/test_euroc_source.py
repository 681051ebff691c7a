"""EuRoC/ASL folder source on the real V1_01_easy excerpt and on damaged copies built in tmp_path."""
import os
import shutil
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import pytest

from r2live_ti.config import IoConfig
from r2live_ti.errors import ConfigError, DatasetError
from r2live_ti.io.sources import open_source
from r2live_ti.io.sources.euroc_source import EurocSource, probe
from r2live_ti.types import CameraFrame, ImuSample, PoseStamped

FIRST_NS = 1403715273262142976


@pytest.fixture(scope="module")
def euroc(shared_data) -> Path:
    d = shared_data / "euroc_v1_01_micro"
    if not (d / "mav0" / "imu0" / "data.csv").is_file():
        pytest.skip(f"{d} is missing")
    return d


@pytest.fixture(scope="module")
def all_records(euroc):
    src = open_source(euroc)
    recs = [(type(r).__name__, r.topic, r.stamp_ns) for r in src]
    return src, recs


def test_opened_by_probe_and_topics_are_exact(euroc):
    assert probe(euroc) and probe(euroc / "mav0")
    src = open_source(euroc)
    assert isinstance(src, EurocSource)
    t = {ti.topic: ti for ti in src.topics()}
    assert set(t) == {"imu0", "cam0", "cam1", "ground_truth"}
    assert (t["imu0"].count, t["imu0"].role) == (29120, "imu")
    assert t["imu0"].first_ns == FIRST_NS and t["imu0"].last_ns == 1403715418857143040
    assert abs(t["imu0"].rate_hz - 200.0) < 0.5
    for cam in ("cam0", "cam1"):
        assert (t[cam].count, t[cam].role) == (95, "camera")
        assert t[cam].first_ns == FIRST_NS and t[cam].last_ns == 1403715277962142976
        assert t[cam].details["missing_files"] == 0
    assert (t["ground_truth"].count, t["ground_truth"].role) == (2895, "ground_truth")
    assert t["ground_truth"].last_ns == 1403715417962142976


def test_iteration_counts_order_and_no_damage(all_records):
    src, recs = all_records
    c = Counter(topic for _, topic, _ in recs)
    assert c == {"imu0": 29120, "cam0": 95, "cam1": 95, "ground_truth": 2895}
    stamps = [s for _, _, s in recs]
    assert all(a <= b for a, b in zip(stamps, stamps[1:]))
    # equal stamps: IMU first, then ground truth, then the cameras
    assert [r[:2] for r in recs[:4]] == [("ImuSample", "imu0"), ("PoseStamped", "ground_truth"),
                                         ("CameraFrame", "cam0"), ("CameraFrame", "cam1")]
    assert sum(src.report.skipped.values()) == 0 and not src.report.errors


def test_record_contents_match_the_files(euroc):
    src = open_source(euroc, roles=("imu", "ground_truth", "camera"), cameras=["cam0"])
    imu = gt = cam = None
    for r in src:
        if isinstance(r, ImuSample) and imu is None:
            imu = r
        elif isinstance(r, PoseStamped) and gt is None:
            gt = r
        elif isinstance(r, CameraFrame) and cam is None:
            cam = r
        if imu and gt and cam:
            break
    np.testing.assert_allclose(imu.gyro_rad_s, [-0.0020943951023931952, 0.017453292519943295, 0.07749261878854824])
    np.testing.assert_allclose(imu.accel_m_s2, [9.0874956666666655, 0.13075533333333333, -3.6938381666666662])
    np.testing.assert_allclose(gt.p_GI, [0.878895, 2.1834, 0.948427])
    q = np.array([-0.824237, -0.106942, -0.551702, 0.069433])     # file order w x y z -> x y z w
    np.testing.assert_allclose(gt.quat_GI_xyzw, q / np.linalg.norm(q), atol=1e-12)
    np.testing.assert_allclose(gt.v_GI, [0.00157587, 0.00179383, -0.00231615])
    np.testing.assert_allclose(gt.gyro_bias, [-0.00224703, 0.0215352, 0.0770299])
    np.testing.assert_allclose(gt.accel_bias, [-0.0180115, 0.0659796, 0.0309774])
    assert cam.topic == "cam0" and cam.encoding == "mono8" and cam.image.shape == (480, 752)
    ref = cv2.imread(str(euroc / "mav0/cam0/data" / f"{FIRST_NS}.png"), cv2.IMREAD_GRAYSCALE)
    np.testing.assert_array_equal(cam.image, ref)


def test_calibration_canonical_and_per_camera(euroc):
    cal = open_source(euroc).calibration()
    T_IC = np.array(cal["T_IC"])
    assert T_IC.shape == (4, 4) and T_IC.dtype == np.float64
    assert T_IC[0, 0] == 0.0148655429818 and T_IC[1, 3] == -0.064676986768
    np.testing.assert_allclose(T_IC[:3, :3].T @ T_IC[:3, :3], np.eye(3), atol=1e-6)
    cam = cal["camera"]
    assert cam["model"] == "pinhole" and cam["distortion_model"] == "radtan"
    assert (cam["width"], cam["height"]) == (752, 480)
    assert cam["intrinsics"] == [458.654, 457.296, 367.215, 248.375]
    assert cam["distortion"] == [-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
    assert cal["imu"] == {"gyro_noise_density": 1.6968e-04, "gyro_random_walk": 1.9393e-05,
                          "accel_noise_density": 2.0e-3, "accel_random_walk": 3.0e-3, "rate_hz": 200.0}
    assert cal["topics"] == {"imu": "imu0", "camera": "cam0", "ground_truth": "ground_truth"}
    c1 = cal["cameras"]["cam1"]
    assert np.array(c1["T_BS"])[1, 3] == 0.0453689425024 and c1["rate_hz"] == 20.0
    assert c1["resolution"] == [752, 480] and c1["distortion_model"] == "radtan"
    # stereo baseline of EuRoC ~ 0.11 m
    base = np.linalg.norm(np.array(c1["T_BS"])[:3, 3] - T_IC[:3, 3])
    assert 0.10 < base < 0.12


def test_roles_camera_choice_and_window(euroc):
    src = open_source(euroc, roles=("ground_truth",))
    assert {r.topic for r in src} == {"ground_truth"}
    assert [t.role for t in src.topics() if t.topic == "imu0"] == [None]
    one = EurocSource(euroc, roles=("camera",), io_config=IoConfig(camera_topic="cam1"), end_s=1.0)
    assert Counter(r.topic for r in one) == {"cam1": 21}          # 20 Hz over [0 s, 1 s]
    assert one.calibration()["topics"]["camera"] == "cam1"
    win = EurocSource(euroc, roles=("imu",), start_s=1.0, end_s=2.0)
    st = [r.stamp_ns for r in win]
    assert 200 <= len(st) <= 201                                 # 200 Hz over [1 s, 2 s]
    assert (st[0] - FIRST_NS) >= 1e9 and (st[-1] - FIRST_NS) <= 2e9
    with pytest.raises(ConfigError, match="cam7"):
        EurocSource(euroc, topics={"camera": "cam7"})
    with pytest.raises(ConfigError, match="roles"):
        EurocSource(euroc, roles=("sonar",))


def _mini_copy(euroc: Path, tmp: Path, n_imu=400, n_img=6) -> Path:
    """A small EuRoC folder in tmp: the first rows of each CSV, PNGs linked, YAMLs copied."""
    src, dst = euroc / "mav0", tmp / "seq" / "mav0"
    (dst / "imu0").mkdir(parents=True)
    lines = (src / "imu0/data.csv").read_text().splitlines()
    (dst / "imu0/data.csv").write_text("\n".join(lines[: n_imu + 1]) + "\n")
    shutil.copy(src / "imu0/sensor.yaml", dst / "imu0/sensor.yaml")
    (dst / "cam0/data").mkdir(parents=True)
    rows = (src / "cam0/data.csv").read_text().splitlines()[: n_img + 1]
    (dst / "cam0/data.csv").write_text("\n".join(rows) + "\n")
    shutil.copy(src / "cam0/sensor.yaml", dst / "cam0/sensor.yaml")
    for row in rows[1:]:
        name = row.split(",")[1].strip()
        os.symlink(src / "cam0/data" / name, dst / "cam0/data" / name)
    return tmp / "seq"


def test_damaged_copy_is_read_with_counts(euroc, tmp_path):
    root = _mini_copy(euroc, tmp_path)
    imu_csv = root / "mav0/imu0/data.csv"
    lines = imu_csv.read_text().splitlines()
    lines.insert(10, "garbage,row,here")                       # wrong column count
    lines.insert(20, "1403715273400000000,0.1,nan,0,0,0,9.8")  # non-finite value
    lines.insert(30, lines[29])                                 # duplicate stamp
    lines.insert(40, "14037152x3,1,2,3,4,5,6")                  # bad stamp
    imu_csv.write_text("\n".join(lines) + "\n")
    pngs = sorted((root / "mav0/cam0/data").iterdir())
    pngs[2].unlink()                                            # a PNG listed but missing
    (root / "mav0/cam0/data" / pngs[4].name).unlink()
    (root / "mav0/cam0/data" / pngs[4].name).write_bytes(b"not a png")   # unreadable image
    src = open_source(root)
    c = Counter(r.topic for r in src)
    assert c == {"imu0": 400, "cam0": 6 - 2}                    # every inserted IMU row is rejected
    rep = src.report
    assert rep.skipped["malformed_row"] == 3 and rep.skipped["imu0:malformed_row"] == 3
    assert rep.skipped["duplicate_stamp"] == 1
    assert rep.skipped["missing_image"] == 1 and rep.skipped["undecodable_image"] == 1
    assert any("imu0" in w and "line 11" in w for w in rep.warnings)
    # iterating again gives the same report, not doubled counts
    list(src)
    assert src.report.skipped["malformed_row"] == 3
    assert "ground_truth" not in {t.topic for t in src.topics()}


def test_upstream_cam1_csv_with_missing_pngs(euroc, tmp_path):
    cam1 = tmp_path / "seq/mav0/cam1"
    cam1.mkdir(parents=True)
    (tmp_path / "seq/mav0/imu0").mkdir()
    shutil.copy(euroc / "mav0/imu0/data.csv", tmp_path / "seq/mav0/imu0/data.csv")
    shutil.copy(euroc / "mav0/cam1/data.csv.upstream", cam1 / "data.csv")
    os.symlink(euroc / "mav0/cam1/data", cam1 / "data")
    src = open_source(tmp_path / "seq", roles=("camera",))
    assert [t.count for t in src.topics() if t.topic == "cam1"] == [99]
    assert [t.details["missing_files"] for t in src.topics() if t.topic == "cam1"] == [4]
    assert sum(1 for _ in src) == 95
    assert src.report.skipped["missing_image"] == 4


def test_missing_imu_csv_is_a_dataset_error(euroc, tmp_path):
    (tmp_path / "seq/mav0/cam0").mkdir(parents=True)
    assert probe(tmp_path / "seq")
    with pytest.raises(DatasetError, match="imu0"):
        open_source(tmp_path / "seq")
    empty = tmp_path / "empty"
    empty.mkdir()
    assert not probe(empty)
    with pytest.raises(DatasetError, match="EuRoC"):
        EurocSource(empty)


def test_accelerometer_in_g_is_converted(euroc, tmp_path):
    root = _mini_copy(euroc, tmp_path, n_imu=300, n_img=1)
    csv = root / "mav0/imu0/data.csv"
    rows = csv.read_text().splitlines()
    out = [rows[0]]
    for r in rows[1:]:
        f = r.split(",")
        out.append(",".join(f[:4] + [repr(float(x) / 9.81) for x in f[4:]]))
    csv.write_text("\n".join(out) + "\n")
    ref = next(iter(open_source(euroc, roles=("imu",))))
    got = next(iter(open_source(root, roles=("imu",))))
    np.testing.assert_allclose(got.accel_m_s2, ref.accel_m_s2, rtol=1e-12)
    forced = next(iter(EurocSource(root, roles=("imu",), io_config=IoConfig(accel_in_g="m_s2"))))
    np.testing.assert_allclose(forced.accel_m_s2 * 9.81, ref.accel_m_s2, rtol=1e-12)
