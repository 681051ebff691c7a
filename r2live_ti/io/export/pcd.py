"""Binary PCD v0.7 (Point Cloud Library format): a streaming, atomic writer and a reader.

Layout written: `FIELDS x y z rgb intensity`, all 4-byte floats (`TYPE F F F F F`), one record of
20 bytes per point, `DATA binary`, unorganised (`HEIGHT 1`). `rgb` follows the PCL convention:
the 32-bit pattern 0x00RRGGBB stored in a float field (byte order b, g, r, 0 in the file), which
PCL, Open3D and CloudCompare decode as colour.

As for PLY, the writer appends points to `<path>.tmp` behind a reserved header; `close()` rewrites
the header with the final WIDTH/POINTS (the spare bytes become a `#` comment line, which PCD
readers skip) and renames the file onto `path` atomically.

The reader handles `DATA ascii` and `DATA binary` with any scalar fields (x, y, z required; `rgb`
or `rgba` packed colour and `intensity` optional); `binary_compressed` is rejected with a clear
message.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ...errors import DatasetError
from .ply import PointCloud, StreamingPointWriter

RECORD_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4"), ("intensity", "<f4")])
_HEADER_RESERVED = 384
_MAX_HEADER = 64 * 1024
_PCD_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4",
              ("U", 8): "<u8", ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8"}


def pack_rgb(rgb: np.ndarray) -> np.ndarray:
    """uint8 (N,3) -> uint32 (N,) with the PCL layout 0x00RRGGBB."""
    rgb = rgb.astype(np.uint32)
    return (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]


def unpack_rgb(packed: np.ndarray) -> np.ndarray:
    """uint32 (N,) 0x00RRGGBB (or float32 reinterpreted) -> uint8 (N,3)."""
    u = np.ascontiguousarray(packed).view(np.uint32) if packed.dtype.itemsize == 4 else packed.astype(np.uint32)
    return np.stack([(u >> 16) & 255, (u >> 8) & 255, u & 255], axis=1).astype(np.uint8)


def _header_head(count: int) -> bytes:
    lines = ["# .PCD v0.7 - Point Cloud Data file format (r2live_ti)", "VERSION 0.7",
             "FIELDS x y z rgb intensity", "SIZE 4 4 4 4 4", "TYPE F F F F F", "COUNT 1 1 1 1 1",
             f"WIDTH {count}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {count}"]
    return ("\n".join(lines) + "\n").encode("ascii")


_PAD_OPEN, _PAD_CLOSE, _TAIL = b"# ", b"\n", b"DATA binary\n"


def _header_text(count: int, reserved: int) -> bytes:
    head = _header_head(count)
    pad = reserved - len(head) - len(_PAD_OPEN) - len(_PAD_CLOSE) - len(_TAIL)
    if pad < 0:
        raise ValueError("PCD header does not fit the reserved size")
    return head + _PAD_OPEN + b" " * pad + _PAD_CLOSE + _TAIL


class PcdWriter(StreamingPointWriter):
    """Streaming binary PCD v0.7 writer (x y z rgb(packed) intensity); see StreamingPointWriter.

    Missing colours are written as mid-grey (128, 128, 128), missing intensity as 0.
    """

    def _header(self, count: int) -> bytes:
        return _header_text(count, _HEADER_RESERVED)

    def _records(self, xyz, rgb, intensity) -> bytes:
        rec = np.empty(xyz.shape[0], RECORD_DTYPE)
        rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        rec["rgb"] = 0x808080 if rgb is None else pack_rgb(rgb)
        rec["intensity"] = 0.0 if intensity is None else intensity
        return rec.tobytes()


def write_pcd(path: str | Path, xyz, rgb=None, intensity=None) -> int:
    """Write one binary PCD atomically; returns the number of points."""
    with PcdWriter(path) as w:
        w.write(xyz, rgb, intensity)
    return w.count


def _parse_header(raw: bytes, p: Path) -> tuple[dict, int]:
    fields: dict[str, list[str]] = {}
    pos = 0
    while True:
        nl = raw.find(b"\n", pos)
        if nl < 0:
            raise DatasetError(f"{p}: PCD header has no DATA line in the first {_MAX_HEADER} bytes")
        line = raw[pos:nl].decode("ascii", "replace").strip()
        pos = nl + 1
        if not line or line.startswith("#"):
            continue
        tok = line.split()
        fields[tok[0].upper()] = tok[1:]
        if tok[0].upper() == "DATA":
            return fields, pos


def _point_count(h: dict, p: Path, body_bytes: int) -> int:
    try:
        n = int(h["POINTS"][0]) if "POINTS" in h else int(h["WIDTH"][0]) * int(h.get("HEIGHT", ["1"])[0])
    except (KeyError, ValueError, IndexError):
        raise DatasetError(f"{p}: PCD header has no valid POINTS or WIDTH/HEIGHT") from None
    if n < 0 or n > body_bytes:  # every point needs at least one byte in either encoding
        raise DatasetError(f"{p}: PCD declares {n} points but the file has only {body_bytes} bytes of data "
                           "(truncated or damaged)")
    return n


def _record_dtype(h: dict, p: Path) -> np.dtype:
    names, sizes, types = h.get("FIELDS", []), h.get("SIZE", []), h.get("TYPE", [])
    counts = h.get("COUNT", ["1"] * len(names))
    if not names or not (len(names) == len(sizes) == len(types) == len(counts)):
        raise DatasetError(f"{p}: PCD header FIELDS/SIZE/TYPE/COUNT are missing or of different lengths")
    out = []
    for i, (n, s, t, c) in enumerate(zip(names, sizes, types, counts)):
        key = (t.upper(), int(s))
        if key not in _PCD_TYPES:
            raise DatasetError(f"{p}: PCD field {n!r} has unsupported TYPE {t} SIZE {s}")
        name = n if n != "_" else f"_pad{i}"
        out.append((name, _PCD_TYPES[key]) if int(c) == 1 else (name, _PCD_TYPES[key], (int(c),)))
    return np.dtype(out)


def read_pcd(path: str | Path) -> PointCloud:
    """Read a PCD file (ascii or binary). Raises DatasetError for anything it cannot read."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            raw = f.read(_MAX_HEADER)
            h, offset = _parse_header(raw, p)
            dtype = _record_dtype(h, p)
            n = _point_count(h, p, os.path.getsize(p) - offset)
            mode = h["DATA"][0].lower() if h["DATA"] else ""
            f.seek(offset)
            rec = _read_body(f, mode, dtype, n, p)
    except OSError as exc:
        raise DatasetError(f"cannot read PCD file {p}: {exc.strerror or exc}") from exc
    return _to_cloud(rec, p)


def _read_body(f, mode: str, dtype: np.dtype, n: int, p: Path) -> np.ndarray:
    if mode == "binary":
        buf = f.read(n * dtype.itemsize)
        if len(buf) < n * dtype.itemsize:
            raise DatasetError(f"{p}: PCD file is truncated (declares {n} points, has {len(buf) // dtype.itemsize})")
        return np.frombuffer(buf, dtype=dtype, count=n)
    if mode == "ascii":
        text = f.read().decode("ascii", "replace").split()
        k = sum(int(np.prod(dtype[i].shape or (1,))) for i in range(len(dtype.names)))
        if len(text) < n * k:
            raise DatasetError(f"{p}: ASCII PCD declares {n} points but has only {len(text) // max(k, 1)}")
        vals = np.array(text[:n * k], dtype=np.float64).reshape(n, k)
        rec = np.zeros(n, dtype)
        for i, name in enumerate(dtype.names):
            if dtype[name].kind == "u" and name in ("rgb", "rgba"):
                rec[name] = vals[:, i].astype(np.uint32)
            elif name in ("rgb", "rgba") and dtype[name] == np.float32:
                rec[name] = vals[:, i].astype(np.float32)
            else:
                rec[name] = vals[:, i]
        return rec
    raise DatasetError(f"{p}: PCD 'DATA {mode}' is not supported (use ascii or binary; convert "
                       "binary_compressed files with pcl_convert_pcd_ascii_binary)")


def _to_cloud(rec: np.ndarray, p: Path) -> PointCloud:
    names = rec.dtype.names
    if not {"x", "y", "z"} <= set(names):
        raise DatasetError(f"{p}: PCD has no x, y, z fields (fields: {', '.join(names)})")
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float32)
    col = "rgb" if "rgb" in names else ("rgba" if "rgba" in names else None)
    rgb = unpack_rgb(np.ascontiguousarray(rec[col])) if col else None
    inten = rec["intensity"].astype(np.float32) if "intensity" in names else None
    return PointCloud(xyz=xyz, rgb=rgb, intensity=inten)
