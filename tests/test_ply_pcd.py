"""PLY and PCD writers/readers: round trips, streaming, atomicity, damage, and Open3D as an oracle."""
from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from r2live_ti.errors import DatasetError
from r2live_ti.io.export.pcd import PcdWriter, pack_rgb, read_pcd, unpack_rgb, write_pcd
from r2live_ti.io.export.ply import PlyWriter, iter_ply, ply_vertex_count, read_ply, read_ply_header, write_ply

SHARED = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def _cloud(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    xyz = (rng.normal(size=(n, 3)) * [20.0, 10.0, 3.0]).astype(np.float32)
    rgb = rng.integers(0, 256, size=(n, 3), dtype=np.uint8)
    inten = rng.uniform(0, 255, n).astype(np.float32)
    return xyz, rgb, inten


# ----------------------------------------------------------------------------------------------
# PLY
# ----------------------------------------------------------------------------------------------

def test_ply_round_trip_exact_and_layout(tmp_path):
    xyz, rgb, inten = _cloud(1234)
    path = tmp_path / "m.ply"
    assert write_ply(path, xyz, rgb, inten) == 1234
    h = read_ply_header(path)
    assert h.fmt == "binary_little_endian" and h.count == 1234
    assert h.dtype.names == ("x", "y", "z", "red", "green", "blue", "intensity")
    assert path.stat().st_size == h.data_offset + 19 * 1234  # 3 f4 + 3 u1 + 1 f4 per point
    c = read_ply(path)
    np.testing.assert_array_equal(c.xyz, xyz)
    np.testing.assert_array_equal(c.rgb, rgb)
    np.testing.assert_array_equal(c.intensity, inten)
    # the first record decoded by hand, independently of numpy's structured dtype
    raw = path.read_bytes()[h.data_offset:h.data_offset + 19]
    x, y, z, r, g, b, i = struct.unpack("<fffBBBf", raw)
    assert (x, y, z) == tuple(map(float, xyz[0])) and (r, g, b) == tuple(map(int, rgb[0])) and i == float(inten[0])


def test_ply_streaming_chunks_equal_one_shot(tmp_path):
    xyz, rgb, inten = _cloud(5000, seed=1)
    with PlyWriter(tmp_path / "s.ply") as w:
        for s in range(0, 5000, 777):
            w.write(xyz[s:s + 777], rgb[s:s + 777], inten[s:s + 777])
        w.write(np.zeros((0, 3), np.float32))
    write_ply(tmp_path / "o.ply", xyz, rgb, inten)
    assert (tmp_path / "s.ply").read_bytes() == (tmp_path / "o.ply").read_bytes()
    parts = list(iter_ply(tmp_path / "s.ply", chunk_points=1000))
    assert [len(p) for p in parts] == [1000] * 5
    np.testing.assert_array_equal(np.concatenate([p.xyz for p in parts]), xyz)


def test_ply_defaults_for_missing_colour_and_intensity(tmp_path):
    xyz, _, _ = _cloud(10)
    write_ply(tmp_path / "g.ply", xyz)
    c = read_ply(tmp_path / "g.ply")
    assert np.all(c.rgb == 128) and np.all(c.intensity == 0)


def test_ply_empty_file_is_valid(tmp_path):
    write_ply(tmp_path / "e.ply", np.zeros((0, 3)))
    assert ply_vertex_count(tmp_path / "e.ply") == 0
    assert len(read_ply(tmp_path / "e.ply")) == 0


def test_ply_writer_is_atomic_on_error(tmp_path):
    path = tmp_path / "m.ply"
    xyz, rgb, inten = _cloud(100)
    write_ply(path, xyz, rgb, inten)
    before = path.read_bytes()
    with pytest.raises(RuntimeError):
        with PlyWriter(path) as w:
            w.write(xyz[:50], rgb[:50])
            raise RuntimeError("interrupted")
    assert path.read_bytes() == before  # the old file is intact
    assert not list(tmp_path.glob("*.tmp"))  # and no partial file remains


def test_ply_rejects_bad_shapes(tmp_path):
    xyz, rgb, _ = _cloud(10)
    with pytest.raises(ValueError, match="rgb"):
        write_ply(tmp_path / "x.ply", xyz, rgb[:5])
    assert not (tmp_path / "x.ply").exists()


def test_ply_reader_foreign_layouts(tmp_path):
    # big-endian doubles with extra properties in another order
    n = 7
    rec = np.zeros(n, [("nx", ">f4"), ("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    rec["x"], rec["y"], rec["z"] = np.arange(n), -np.arange(n), 0.5
    rec["red"] = 200
    header = ("ply\nformat binary_big_endian 1.0\nelement vertex 7\nproperty float nx\nproperty double x\n"
              "property double y\nproperty double z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    (tmp_path / "be.ply").write_bytes(header.encode() + rec.tobytes())
    c = read_ply(tmp_path / "be.ply")
    np.testing.assert_array_equal(c.xyz[:, 0], np.arange(n, dtype=np.float32))
    np.testing.assert_array_equal(c.xyz[:, 1], -np.arange(n, dtype=np.float32))
    assert np.all(c.rgb[:, 0] == 200) and c.intensity is None
    # ASCII
    (tmp_path / "a.ply").write_text("ply\nformat ascii 1.0\ncomment hi\nelement vertex 2\nproperty float x\nproperty float y\n"
                                    "property float z\nproperty float intensity\nend_header\n1 2 3 9\n4 5 6 8\n")
    c = read_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(c.xyz, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(c.intensity, [9, 8])


@pytest.mark.parametrize("content, match", [
    (b"not a ply", "not a PLY"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\nend_header\n", "x, y, z"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex -3\nproperty float x\nend_header\n", "negative"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty list uchar int vertex_indices\nend_header\n", "unsupported"),
    (b"ply\nformat weird 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n", "format"),
])
def test_ply_reader_damage_is_a_dataset_error(tmp_path, content, match):
    (tmp_path / "bad.ply").write_bytes(content)
    with pytest.raises(DatasetError, match=match):
        read_ply(tmp_path / "bad.ply")


def test_ply_truncated_file(tmp_path):
    xyz, rgb, inten = _cloud(100)
    write_ply(tmp_path / "t.ply", xyz, rgb, inten)
    data = (tmp_path / "t.ply").read_bytes()
    (tmp_path / "t.ply").write_bytes(data[:-10])
    with pytest.raises(DatasetError, match="truncated"):
        read_ply(tmp_path / "t.ply")


def test_open3d_reads_our_ply(tmp_path):
    o3d = pytest.importorskip("open3d")
    xyz, rgb, inten = _cloud(3000, seed=2)
    write_ply(tmp_path / "m.ply", xyz, rgb, inten)
    pc = o3d.io.read_point_cloud(str(tmp_path / "m.ply"))
    assert len(pc.points) == 3000
    np.testing.assert_allclose(np.asarray(pc.points), xyz, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(np.rint(np.asarray(pc.colors) * 255).astype(np.uint8), rgb)


# ----------------------------------------------------------------------------------------------
# PCD
# ----------------------------------------------------------------------------------------------

def test_pack_rgb_pcl_layout():
    rgb = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [1, 2, 3]], np.uint8)
    np.testing.assert_array_equal(pack_rgb(rgb), [0xFF0000, 0x00FF00, 0x0000FF, 0x010203])
    np.testing.assert_array_equal(unpack_rgb(pack_rgb(rgb)), rgb)
    np.testing.assert_array_equal(unpack_rgb(pack_rgb(rgb).view(np.float32)), rgb)  # float-typed field


def test_pcd_round_trip_and_header(tmp_path):
    xyz, rgb, inten = _cloud(2500, seed=3)
    with PcdWriter(tmp_path / "m.pcd") as w:
        w.write(xyz[:1000], rgb[:1000], inten[:1000])
        w.write(xyz[1000:], rgb[1000:], inten[1000:])
    head = (tmp_path / "m.pcd").read_bytes()[:400].decode("ascii", "replace")
    assert "FIELDS x y z rgb intensity" in head and "WIDTH 2500" in head and "POINTS 2500" in head
    assert "DATA binary\n" in head
    c = read_pcd(tmp_path / "m.pcd")
    np.testing.assert_array_equal(c.xyz, xyz)
    np.testing.assert_array_equal(c.rgb, rgb)
    np.testing.assert_array_equal(c.intensity, inten)


def test_pcd_atomic_and_damage(tmp_path):
    xyz, rgb, inten = _cloud(50)
    with pytest.raises(KeyError):
        with PcdWriter(tmp_path / "x.pcd") as w:
            w.write(xyz, rgb, inten)
            raise KeyError("stop")
    assert not list(tmp_path.iterdir())
    write_pcd(tmp_path / "t.pcd", xyz, rgb, inten)
    data = (tmp_path / "t.pcd").read_bytes()
    (tmp_path / "t.pcd").write_bytes(data[:-30])
    with pytest.raises(DatasetError, match="truncated|declares"):
        read_pcd(tmp_path / "t.pcd")
    (tmp_path / "c.pcd").write_bytes(data.replace(b"DATA binary", b"DATA binary_compressed"))
    with pytest.raises(DatasetError, match="binary_compressed"):
        read_pcd(tmp_path / "c.pcd")


def test_pcd_ascii_reader(tmp_path):
    (tmp_path / "a.pcd").write_text("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F U\n"
                                    "COUNT 1 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n1 2 3 16711680\n4 5 6 255\n")
    c = read_pcd(tmp_path / "a.pcd")
    np.testing.assert_array_equal(c.xyz, [[1, 2, 3], [4, 5, 6]])
    np.testing.assert_array_equal(c.rgb, [[255, 0, 0], [0, 0, 255]])


def test_open3d_reads_our_pcd(tmp_path):
    o3d = pytest.importorskip("open3d")
    xyz, rgb, inten = _cloud(2000, seed=4)
    write_pcd(tmp_path / "m.pcd", xyz, rgb, inten)
    pc = o3d.io.read_point_cloud(str(tmp_path / "m.pcd"))
    assert len(pc.points) == 2000
    np.testing.assert_allclose(np.asarray(pc.points), xyz, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(np.rint(np.asarray(pc.colors) * 255).astype(np.uint8), rgb)
    t = o3d.t.io.read_point_cloud(str(tmp_path / "m.pcd"))
    np.testing.assert_allclose(t.point["intensity"].numpy().ravel(), inten, rtol=1e-6)


def test_read_real_nuscenes_pcd():
    folder = SHARED / "nuscenes_lidar_keyframes_0_19" / "clouds"
    if not folder.is_dir():
        pytest.skip(f"shared recordings not found at {folder}")
    path = sorted(folder.glob("*.pcd"))[0]
    head = path.read_bytes()[:400].decode("ascii", "replace")
    declared = int(next(line.split()[1] for line in head.splitlines() if line.startswith("POINTS")))
    c = read_pcd(path)
    assert len(c) == declared and c.rgb is None
    assert np.isfinite(c.xyz).all() and np.abs(c.xyz).max() < 200.0  # a 32-beam LiDAR: within ~100 m
    o3d = pytest.importorskip("open3d")
    np.testing.assert_allclose(np.asarray(o3d.io.read_point_cloud(str(path)).points), c.xyz, atol=1e-6)
