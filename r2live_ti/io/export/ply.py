"""Binary little-endian PLY: a streaming, atomic writer and a reader.

Layout written (DESIGN.md section 6): one `vertex` element with the properties
`x y z` (float32, metres), `red green blue` (uchar) and `intensity` (float32), 19 bytes per point.

The writer streams: points are appended chunk by chunk to `<path>.tmp` behind a header of fixed,
reserved size; `close()` rewrites the header in place with the final vertex count (the spare bytes
become a `comment` line, which every PLY reader skips) and renames the file onto `path`
(`os.replace`, atomic). An interrupted write never leaves a half-written `path`.

The reader accepts any binary (little or big endian) or ASCII PLY whose first element is `vertex`
with scalar properties (x, y, z required; colour and intensity optional), so it also reads what
other tools write. Large files are memory-mapped or read in chunks (`iter_ply`).
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from ...errors import DatasetError

log = logging.getLogger(__name__)

VERTEX_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                         ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("intensity", "<f4")])
_HEADER_RESERVED = 512  # bytes; the header is padded to this size with a comment line
_MAX_HEADER = 64 * 1024  # a header longer than this is rejected as malformed
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


@dataclass(frozen=True)
class PointCloud:
    """Points read from a PLY/PCD file: xyz float32 (N,3) m, rgb uint8 (N,3) or None, intensity float32 (N,) or None."""

    xyz: np.ndarray
    rgb: np.ndarray | None = None
    intensity: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


def check_points(xyz, rgb=None, intensity=None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Validate and convert one chunk: xyz -> float32 (N,3), rgb -> uint8 (N,3), intensity -> float32 (N,)."""
    xyz = np.asarray(xyz, dtype=np.float32).reshape(-1, 3) if np.size(xyz) else np.zeros((0, 3), np.float32)
    n = xyz.shape[0]
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != (n, 3):
            raise ValueError(f"rgb must have shape ({n}, 3) to match xyz, got {rgb.shape}")
        if rgb.dtype != np.uint8:
            rgb = np.clip(np.rint(rgb), 0, 255).astype(np.uint8)
    if intensity is not None:
        intensity = np.asarray(intensity, dtype=np.float32).reshape(-1)
        if intensity.shape != (n,):
            raise ValueError(f"intensity must have shape ({n},) to match xyz, got {intensity.shape}")
    return xyz, rgb, intensity


def _header_head(count: int, comments: tuple[str, ...]) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0"] + [f"comment {c}" for c in comments]
    lines += [f"element vertex {count}", "property float x", "property float y", "property float z",
              "property uchar red", "property uchar green", "property uchar blue", "property float intensity"]
    return ("\n".join(lines) + "\n").encode("ascii")


_PAD_OPEN, _PAD_CLOSE, _TAIL = b"comment ", b"\n", b"end_header\n"


def _min_header_size(comments: tuple[str, ...]) -> int:
    """Bytes a header needs for any count up to 20 digits (the rest of the reserve is padding)."""
    return len(_header_head(10 ** 19, comments)) + len(_PAD_OPEN) + len(_PAD_CLOSE) + len(_TAIL)


def _header_text(count: int, comments: tuple[str, ...], reserved: int) -> bytes:
    """The header padded to exactly `reserved` bytes with a trailing comment line of spaces."""
    head = _header_head(count, comments)
    pad = reserved - len(head) - len(_PAD_OPEN) - len(_PAD_CLOSE) - len(_TAIL)
    if pad < 0:
        raise ValueError("PLY header comments are too long for the reserved header size")
    return head + _PAD_OPEN + b" " * pad + _PAD_CLOSE + _TAIL


class StreamingPointWriter:
    """Streams point records to `<path>.tmp` behind a fixed-size header, rewrites the header with
    the final count on `close()` and moves the file into place atomically. Use as a context
    manager; on an exception the partial file is removed (the previous `path` stays untouched).

    Subclasses give `_header(count) -> bytes` (always the same length) and
    `_records(xyz, rgb, intensity) -> bytes` for a checked chunk.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.count = 0
        self._tmp = self.path.with_name(self.path.name + ".tmp")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self._tmp, "wb")  # noqa: SIM115 - closed in close()/abort()
        self._f.write(self._header(0))

    def _header(self, count: int) -> bytes:
        raise NotImplementedError

    def _records(self, xyz: np.ndarray, rgb: np.ndarray | None, intensity: np.ndarray | None) -> bytes:
        raise NotImplementedError

    def write(self, xyz, rgb=None, intensity=None) -> int:
        """Append points; returns how many were written in this call. Missing colours are written
        as mid-grey (128, 128, 128), missing intensity as 0."""
        xyz, rgb, intensity = check_points(xyz, rgb, intensity)
        if xyz.shape[0] == 0:
            return 0
        self._f.write(self._records(xyz, rgb, intensity))
        self.count += xyz.shape[0]
        return xyz.shape[0]

    def close(self) -> int:
        """Write the final header, flush, and atomically move the file to `path`."""
        if self._f is None:
            return self.count
        self._f.seek(0)
        self._f.write(self._header(self.count))
        self._f.flush()
        os.fsync(self._f.fileno())
        self._f.close()
        self._f = None
        os.replace(self._tmp, self.path)
        return self.count

    def abort(self) -> None:
        """Discard the partial file."""
        if self._f is not None:
            self._f.close()
            self._f = None
        self._tmp.unlink(missing_ok=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


class PlyWriter(StreamingPointWriter):
    """Streaming binary little-endian PLY writer (x y z float32, red green blue uchar, intensity
    float32); see StreamingPointWriter. `close()` returns the number of points written."""

    def __init__(self, path: str | Path, comments: tuple[str, ...] = ("r2live_ti",)):
        self._comments = tuple(str(c).replace("\n", " ") for c in comments)
        self._reserved = max(_HEADER_RESERVED, _min_header_size(self._comments))
        super().__init__(path)

    def _header(self, count: int) -> bytes:
        return _header_text(count, self._comments, self._reserved)

    def _records(self, xyz, rgb, intensity) -> bytes:
        rec = np.empty(xyz.shape[0], VERTEX_DTYPE)
        rec["x"], rec["y"], rec["z"] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        if rgb is None:
            rec["red"] = rec["green"] = rec["blue"] = 128
        else:
            rec["red"], rec["green"], rec["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
        rec["intensity"] = 0.0 if intensity is None else intensity
        return rec.tobytes()


def write_ply(path: str | Path, xyz, rgb=None, intensity=None, comments: tuple[str, ...] = ("r2live_ti",)) -> int:
    """Write one binary PLY atomically; returns the number of points."""
    with PlyWriter(path, comments) as w:
        w.write(xyz, rgb, intensity)
    return w.count


# ----------------------------------------------------------------------------------------------
# reader
# ----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PlyHeader:
    fmt: str  # "binary_little_endian" | "binary_big_endian" | "ascii"
    count: int  # vertices
    dtype: np.dtype  # one vertex record
    data_offset: int  # byte offset of the vertex data


def read_ply_header(path: str | Path) -> PlyHeader:
    """Parse a PLY header; raises DatasetError naming the problem for anything we cannot read."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            raw = f.read(_MAX_HEADER)
    except OSError as exc:
        raise DatasetError(f"cannot read PLY file {p}: {exc.strerror or exc}") from exc
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise DatasetError(f"{p}: not a PLY file (no 'ply' magic or no 'end_header' in the first {_MAX_HEADER} bytes)")
    nl = raw.find(b"\n", end)
    if nl < 0:
        raise DatasetError(f"{p}: PLY header is not terminated by a newline")
    lines = raw[:end].decode("ascii", "replace").splitlines()
    fmt, count, props, element, seen_vertex = None, None, [], None, False
    for line in lines[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        if tok[0] == "format" and len(tok) >= 2:
            fmt = tok[1]
        elif tok[0] == "element" and len(tok) == 3:
            element = tok[1]
            if element == "vertex":
                seen_vertex, count = True, _parse_count(tok[2], p)
            elif not seen_vertex:
                raise DatasetError(f"{p}: PLY element '{element}' comes before 'vertex'; only files whose "
                                   "first element is vertex are supported")
        elif tok[0] == "property" and element == "vertex":
            if len(tok) != 3 or tok[1] == "list" or tok[1] not in _PLY_TYPES:
                raise DatasetError(f"{p}: unsupported vertex property '{line.strip()}' (only scalar properties)")
            props.append((tok[2], _PLY_TYPES[tok[1]]))
    if fmt not in ("binary_little_endian", "binary_big_endian", "ascii"):
        raise DatasetError(f"{p}: unsupported PLY format {fmt!r}")
    names = [n for n, _ in props]
    if count is None or not {"x", "y", "z"} <= set(names) or len(set(names)) != len(names):
        raise DatasetError(f"{p}: PLY has no vertex element with unique x, y, z properties")
    endian = ">" if fmt == "binary_big_endian" else "<"
    dtype = np.dtype([(n, endian + t if t[1] != "1" else t) for n, t in props])
    return PlyHeader(fmt=fmt, count=count, dtype=dtype, data_offset=nl + 1)


def _parse_count(text: str, p: Path) -> int:
    try:
        n = int(text)
    except ValueError:
        raise DatasetError(f"{p}: PLY vertex count {text!r} is not an integer") from None
    if n < 0:
        raise DatasetError(f"{p}: PLY vertex count {n} is negative")
    return n


def _to_cloud(rec: np.ndarray) -> PointCloud:
    names = rec.dtype.names
    xyz = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float32)
    rgb = None
    if {"red", "green", "blue"} <= set(names):
        rgb = np.stack([rec["red"], rec["green"], rec["blue"]], axis=1)
        if rgb.dtype != np.uint8:
            if rgb.dtype.kind == "f":  # float colours in [0, 1]
                rgb = (np.clip(rgb, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
            else:
                rgb = np.clip(rgb, 0, 255).astype(np.uint8)
    inten = rec["intensity"].astype(np.float32) if "intensity" in names else None
    return PointCloud(xyz=xyz, rgb=rgb, intensity=inten)


def iter_ply(path: str | Path, chunk_points: int = 1 << 20) -> Iterator[PointCloud]:
    """Yield the vertices of a PLY file in chunks of at most `chunk_points` (bounded memory)."""
    h = read_ply_header(path)
    p = Path(path)
    if h.fmt == "ascii":
        yield read_ply(p)
        return
    need = h.data_offset + h.count * h.dtype.itemsize
    if os.path.getsize(p) < need:
        raise DatasetError(f"{p}: PLY file is truncated ({os.path.getsize(p)} bytes, the header declares {h.count} "
                           f"vertices = {need} bytes); re-export the map")
    if h.count == 0:
        return
    mm = np.memmap(p, dtype=h.dtype, mode="r", offset=h.data_offset, shape=(h.count,))
    for s in range(0, h.count, chunk_points):
        yield _to_cloud(np.array(mm[s:s + chunk_points]))
    del mm


def read_ply(path: str | Path) -> PointCloud:
    """Read all vertices of a PLY file (binary or ASCII)."""
    h = read_ply_header(path)
    p = Path(path)
    if h.fmt != "ascii":
        chunks = list(iter_ply(p, chunk_points=max(h.count, 1)))
        return chunks[0] if chunks else PointCloud(np.zeros((0, 3), np.float32), None, None)
    with open(p, "rb") as f:
        f.seek(h.data_offset)
        text = f.read().decode("ascii", "replace").split()
    k = len(h.dtype.names)
    if len(text) < h.count * k:
        raise DatasetError(f"{p}: ASCII PLY declares {h.count} vertices but has only {len(text) // k}")
    vals = np.array(text[:h.count * k], dtype=np.float64).reshape(h.count, k)
    rec = np.empty(h.count, h.dtype.newbyteorder("="))
    for i, n in enumerate(h.dtype.names):
        rec[n] = vals[:, i]
    return _to_cloud(rec)


def ply_vertex_count(path: str | Path) -> int:
    """Number of vertices declared in a PLY header."""
    return read_ply_header(path).count
