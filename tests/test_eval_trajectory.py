"""Trajectory readers and writers: round trips, damaged rows, format guessing, real files."""
import os

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from r2live_ti.errors import DatasetError
from r2live_ti.eval import (Trajectory, read_euroc_csv, read_kitti, read_trajectory, read_tum,
                            trajectory_from_poses, write_euroc_csv, write_kitti, write_trajectory, write_tum)
from r2live_ti.types import PoseStamped


def _traj(n=50, seed=0, with_ns=True):
    rng = np.random.default_rng(seed)
    ns = 1_403_715_273_262_140_000 + np.cumsum(rng.integers(4_000_000, 6_000_000, n))
    q = Rotation.random(n, random_state=seed).as_quat()
    p = rng.normal(size=(n, 3)) * 10
    return Trajectory(ns * 1e-9, p, q, stamps_ns=ns if with_ns else None)


def _same(a: Trajectory, b: Trajectory, atol=1e-12):
    assert len(a) == len(b)
    np.testing.assert_allclose(a.stamps_s, b.stamps_s, atol=1e-6, rtol=0)
    np.testing.assert_allclose(a.p, b.p, atol=atol)
    np.testing.assert_allclose(a.rotations, b.rotations, atol=atol)


def test_quaternions_canonical_and_rotations():
    t = _traj()
    assert np.all(t.quat_xyzw[:, 3] >= 0)
    np.testing.assert_allclose(np.linalg.norm(t.quat_xyzw, axis=1), 1.0, atol=1e-15)
    T = t.matrices()
    np.testing.assert_allclose(T[:, :3, 3], t.p)
    t2 = Trajectory.from_matrices(t.stamps_s, T)
    _same(t, t2)


def test_tum_round_trip_keeps_exact_nanoseconds(tmp_path):
    t = _traj()
    out = write_tum(t, tmp_path / "a.tum")
    back = read_tum(out)
    _same(t, back, atol=0)               # repr() floats are exact
    # the written stamps are the exact integer nanoseconds
    first = [ln for ln in out.read_text().splitlines() if not ln.startswith("#")][0].split()[0]
    assert first == f"{t.stamps_ns[0] // 10**9}.{t.stamps_ns[0] % 10**9:09d}"


def test_euroc_round_trip_is_exact_in_ns(tmp_path):
    t = _traj()
    back = read_euroc_csv(write_euroc_csv(t, tmp_path / "gt.csv"))
    np.testing.assert_array_equal(back.stamps_ns, t.stamps_ns)
    _same(t, back, atol=0)
    assert back.meta["quat_order"] == "wxyz"
    head = (tmp_path / "gt.csv").read_text().splitlines()[0]
    assert head.startswith("#timestamp [ns],p_RS_R_x [m]") and "q_RS_w" in head


def test_kitti_round_trip_with_times_file(tmp_path):
    t = _traj(with_ns=False)
    write_kitti(t, tmp_path / "poses.txt", times_path=tmp_path / "poses_times.txt")
    back = read_kitti(tmp_path / "poses.txt")          # finds <stem>_times.txt
    _same(t, back)
    no_times = tmp_path / "other.txt"
    write_kitti(t, no_times)
    idx = read_kitti(no_times)
    assert idx.meta["stamps"] == "index"
    np.testing.assert_array_equal(idx.stamps_s, np.arange(len(t)))
    (tmp_path / "short_times.txt").write_text("0.0\n0.1\n")
    with pytest.raises(DatasetError, match="stamps"):
        read_kitti(no_times, tmp_path / "short_times.txt")


def test_damaged_rows_are_skipped_and_counted(tmp_path):
    good = _traj(10)
    path = write_tum(good, tmp_path / "d.txt")
    lines = path.read_text().splitlines()
    lines.insert(3, "1.0 2.0 garbage 4 5 6 7 8")
    lines.insert(5, "1 2 3")
    lines.insert(7, f"{good.stamps_s[-1] + 1} 0 0 0 0 0 0 0")      # zero quaternion
    lines.insert(8, f"{good.stamps_s[-1] + 2} nan 0 0 0 0 0 1")   # non-finite position
    path.write_text("\n".join(lines) + "\n")
    back = read_tum(path)
    assert len(back) == 10
    assert back.meta["skipped_rows"] == 4
    _same(good, back, atol=0)


def test_unsorted_and_duplicate_stamps_are_sorted(tmp_path):
    p = tmp_path / "u.txt"
    p.write_text("2.0 2 0 0 0 0 0 1\n1.0 1 0 0 0 0 0 1\n2.0 9 9 9 0 0 0 1\n3.0 3 0 0 0 0 0 1\n")
    t = read_tum(p)
    np.testing.assert_array_equal(t.stamps_s, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(t.p[:, 0], [1.0, 2.0, 3.0])     # first of the duplicates kept
    assert t.meta["duplicate_stamps_dropped"] == 1


def test_format_guessing_and_writer_dispatch(tmp_path):
    t = _traj(20)
    write_trajectory(t, tmp_path / "x.txt")                       # tum
    write_trajectory(t, tmp_path / "x.csv")                       # euroc
    write_kitti(t, tmp_path / "k.txt")
    assert read_trajectory(tmp_path / "x.txt").meta["format"] == "tum"
    assert read_trajectory(tmp_path / "x.csv").meta["format"] == "euroc"
    assert read_trajectory(tmp_path / "k.txt").meta["format"] == "kitti"
    (tmp_path / "bad.txt").write_text("1 2 3 4 5\n")
    with pytest.raises(DatasetError, match="format"):
        read_trajectory(tmp_path / "bad.txt")
    with pytest.raises(DatasetError, match="no such"):
        read_trajectory(tmp_path / "missing.txt")


def test_atomic_write_replaces_and_leaves_no_temp(tmp_path):
    path = tmp_path / "sub" / "t.tum"
    write_tum(_traj(5, seed=1), path)
    write_tum(_traj(7, seed=2), path)
    assert len(read_tum(path)) == 7
    assert sorted(os.listdir(path.parent)) == ["t.tum"]


def test_euroc_xyzw_header_variant(tmp_path):
    p = tmp_path / "v.csv"
    q = Rotation.from_rotvec([0.1, 0.2, 0.3]).as_quat()
    p.write_text("# timestamp, x, y, z, qx, qy, qz, qw\n"
                 f"1.5,1,2,3,{q[0]},{q[1]},{q[2]},{q[3]}\n2.5,1,2,3,{q[0]},{q[1]},{q[2]},{q[3]}\n")
    t = read_euroc_csv(p)
    assert t.meta["quat_order"] == "xyzw" and t.stamps_ns is None
    np.testing.assert_allclose(t.rotations[0], Rotation.from_quat(q).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(t.stamps_s, [1.5, 2.5])


def test_trajectory_from_poses():
    rng = np.random.default_rng(3)
    poses = [PoseStamped(1000 + 10 * i, rng.normal(size=3), Rotation.random(random_state=i).as_quat(), topic="gt")
             for i in range(5)]
    poses.append(PoseStamped(5, [0, 0, 0], [0, 0, 0, 1], topic="other"))
    t = trajectory_from_poses(poses, topic="gt")
    assert len(t) == 5
    np.testing.assert_array_equal(t.stamps_ns, [1000, 1010, 1020, 1030, 1040])
    np.testing.assert_allclose(t.p, [p.p_GI for p in poses[:5]])
    t_all = trajectory_from_poses(poses)
    assert t_all.stamps_ns[0] == 5                 # sorted


def test_real_reference_files_parse(shared_data):
    d = shared_data / "trajectory_eval_refs" / "evo_test_data"
    k = read_trajectory(d / "KITTI_00_gt.txt", times_path=d / "KITTI_00_gt_times.txt")
    assert len(k) == 4541 and k.meta["format"] == "kitti"
    assert abs(k.stamps_s[1] - 0.1037359) < 1e-9
    raw = np.loadtxt(d / "KITTI_00_gt.txt")
    np.testing.assert_allclose(k.p, raw[:, [3, 7, 11]], atol=1e-12)
    e = read_trajectory(d / "V102_groundtruth.csv")
    assert len(e) == 16702 and e.stamps_ns[0] == 1403715524907143168
    np.testing.assert_allclose(e.p[0], [0.515356, 1.996773, 0.971104])
    # q_RS = (w 0.161996, x 0.789985, y -0.205376, z 0.554528)
    np.testing.assert_allclose(e.quat_xyzw[0], np.array([0.789985, -0.205376, 0.554528, 0.161996]) /
                               np.linalg.norm([0.789985, -0.205376, 0.554528, 0.161996]), atol=1e-12)
    t = read_trajectory(d / "fr2_desk_groundtruth.txt")
    raw_t = np.loadtxt(d / "fr2_desk_groundtruth.txt")[:, 0]
    assert raw_t.size == 20957                                   # one stamp appears twice
    assert len(t) == np.unique(raw_t).size and t.meta["format"] == "tum"
    assert t.meta["duplicate_stamps_dropped"] == raw_t.size - np.unique(raw_t).size


def test_recording_route_reads_poses_from_a_source(shared_data):
    """read_trajectory on a recording goes through open_source (EuRoC folder ground truth)."""
    folder = shared_data / "euroc_v1_01_micro"
    if not folder.is_dir():
        pytest.skip("euroc_v1_01_micro not in shared data")
    t = read_trajectory(folder, fmt="source")
    assert len(t) > 10 and t.meta["format"] == "source"
    assert np.all(np.diff(t.stamps_ns) > 0)


def test_mcap_route_reads_ground_truth_poses(tmp_path):
    """A small ROS2 MCAP with IMU and ground-truth poses -> read_trajectory(.mcap)."""
    mw = pytest.importorskip("r2live_ti.io.mcap_writer", reason="the MCAP writer is another helper's module")
    from r2live_ti.types import ImuSample
    rng = np.random.default_rng(5)
    poses = [PoseStamped(10_000 + i * 5_000_000, rng.normal(size=3), Rotation.random(random_state=i).as_quat(),
                         v_GI=rng.normal(size=3)) for i in range(30)]
    with mw.Ros2McapWriter(tmp_path / "t.mcap") as w:
        for p in poses:
            w.write("/imu", ImuSample(p.stamp_ns, [0, 0, 0], [0, 0, 9.81]))
            w.write("/ground_truth", p)
    t = read_trajectory(tmp_path / "t.mcap")
    assert t.meta["format"] == "source" and len(t) == 30
    np.testing.assert_array_equal(t.stamps_ns, [p.stamp_ns for p in poses])
    np.testing.assert_allclose(t.p, [p.p_GI for p in poses], atol=1e-12)
    np.testing.assert_allclose(t.rotations, Rotation.from_quat([p.quat_GI_xyzw for p in poses]).as_matrix(), atol=1e-12)
