"""The byte protocol between a run (parent) and its viewer process (child), no pickle.

One message = `MAGIC` (4 bytes) + header length (uint32 little endian) + a JSON header + the raw
bytes of each array the header lists, in order. The header is `{"type": str, ...scalars...,
"arrays": [[name, dtype, shape], ...]}`; arrays come back as NumPy arrays under their names.
Readers enforce size limits so a corrupt stream fails with `ProtocolError` instead of a huge
allocation.
"""
from __future__ import annotations

import json
import struct
from typing import BinaryIO

import numpy as np

from r2live_ti.errors import R2liveError

MAGIC = b"R2V1"
MAX_HEADER_BYTES = 1 << 20
MAX_ARRAY_BYTES = 1 << 30
_ALLOWED_DTYPES = {"|u1", "<f4", "<f8", "<i4", "<i8", "<u4"}


class ProtocolError(R2liveError):
    """The viewer byte stream is malformed."""


def encode(msg_type: str, arrays: dict[str, np.ndarray] | None = None, **fields) -> bytes:
    """One framed message; `fields` must be JSON-serialisable."""
    arrays = arrays or {}
    specs, blobs = [], []
    for name, a in arrays.items():
        a = np.ascontiguousarray(a)
        if a.dtype.byteorder == ">":
            a = a.astype(a.dtype.newbyteorder("<"))
        if a.dtype.str not in _ALLOWED_DTYPES:
            raise ValueError(f"array {name!r}: dtype {a.dtype} is not sendable to the viewer")
        specs.append([name, a.dtype.str, list(a.shape)])
        blobs.append(a.tobytes())
    header = json.dumps({"type": msg_type, **fields, "arrays": specs}, separators=(",", ":")).encode()
    return b"".join([MAGIC, struct.pack("<I", len(header)), header, *blobs])


def _read_exact(f: BinaryIO, n: int) -> bytes | None:
    chunks, got = [], 0
    while got < n:
        b = f.read(n - got)
        if not b:
            if got == 0:
                return None
            raise ProtocolError(f"viewer stream ended inside a message ({got} of {n} bytes)")
        chunks.append(b)
        got += len(b)
    return b"".join(chunks)


def read_message(f: BinaryIO) -> dict | None:
    """The next message as a dict (arrays included), or None at a clean end of stream."""
    head = _read_exact(f, 8)
    if head is None:
        return None
    if head[:4] != MAGIC:
        raise ProtocolError("viewer stream is out of sync (bad magic)")
    (n,) = struct.unpack("<I", head[4:])
    if n > MAX_HEADER_BYTES:
        raise ProtocolError(f"viewer message header of {n} bytes exceeds the {MAX_HEADER_BYTES} limit")
    raw = _read_exact(f, n)
    try:
        msg = json.loads(raw)
    except (TypeError, ValueError) as exc:
        raise ProtocolError(f"viewer message header is not JSON: {exc}") from None
    if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
        raise ProtocolError("viewer message header has no 'type'")
    for name, dtype, shape in msg.pop("arrays", []):
        msg[name] = _read_array(f, name, dtype, shape)
    return msg


def _read_array(f: BinaryIO, name: str, dtype: str, shape: list) -> np.ndarray:
    if dtype not in _ALLOWED_DTYPES or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise ProtocolError(f"viewer array {name!r} has an invalid dtype/shape ({dtype}, {shape})")
    dt = np.dtype(dtype)
    nbytes = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
    if nbytes > MAX_ARRAY_BYTES:
        raise ProtocolError(f"viewer array {name!r} of {nbytes} bytes exceeds the {MAX_ARRAY_BYTES} limit")
    raw = _read_exact(f, nbytes) if nbytes else b""
    if raw is None:
        raise ProtocolError(f"viewer stream ended before array {name!r}")
    return np.frombuffer(raw, dtype=dt).reshape(shape).copy()
