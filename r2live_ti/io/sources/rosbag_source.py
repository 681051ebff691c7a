"""ROS1 bags (`.bag`) and ROS2 bags (folder with metadata.yaml; sqlite3 or mcap storage).

ROS1: a healthy bag (its index at the end is readable) is read through
`rosbags.highlevel.AnyReader` in log-time order; message types come from the definitions stored
in the bag's connection records, so custom types such as livox_ros_driver/CustomMsg decode with
no ROS package installed. When the index cannot be read (a bag cut short, `rosbag record`
killed before writing it, a damaged index) or reading through it fails part-way (a damaged
chunk), the bag is read by our own linear scan of the ROS1 bag v2.0 records
(http://wiki.ros.org/Bags/Format/2.0): bag header (op 3), chunks (op 5, none/bz2/lz4),
connections (op 7), message data (op 2), index data (op 4) and chunk info (op 6). The scan checks
every declared length against the bytes present, salvages the complete messages of a chunk cut
short, re-synchronises on the next well-formed record after garbage, and marks the report
truncated with the byte offset where the data stops. After a failure part-way through the index
read, the scan resumes with the messages not yet delivered.

ROS2: sqlite3 storage through `rosbags` (`AnyReader`, with the ROS2 Humble types plus the Livox
definitions from `r2live_ti/io/schemas` as the default typestore for bags that store no
definitions); mcap storage through our damage-tolerant MCAP reader (`mcap_source.McapSource`),
one file after another. `metadata.yaml` custom_data "calibration" (JSON/YAML) is the calibration.
"""
from __future__ import annotations

import bz2
import dataclasses
import logging
import re
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

import yaml

from ...errors import DatasetError
from . import base
from .base import DamageReport
from .common import (ContainerSource, ResyncMixin, RawMessage, TopicStats, fast_deserializer, merge_dicts, normalize_type,
                     parse_value)

log = logging.getLogger(__name__)

ROS1_MAGIC = b"#ROSBAG V2.0\n"
_U32 = struct.Struct("<I")
_OP_MSG, _OP_BAGHEADER, _OP_INDEX, _OP_CHUNK, _OP_CHUNK_INFO, _OP_CONN = 2, 3, 4, 5, 6, 7
_OPS = {_OP_MSG, _OP_BAGHEADER, _OP_INDEX, _OP_CHUNK, _OP_CHUNK_INFO, _OP_CONN}
_OP_NAMES = {2: "message data", 3: "bag header", 4: "index data", 5: "chunk", 6: "chunk info", 7: "connection"}
_MAX_HEADER = 1 << 20  # a record header (connection headers carry the message definition text)
_RESYNC_BLOCK = 1 << 20
_OP_FIELD = re.compile(rb"\x04\x00\x00\x00op=[\x02-\x07]")


# ------------------------------------------------------------------------------------------
# ROS1 record parsing
# ------------------------------------------------------------------------------------------

def parse_header(buf: bytes | memoryview) -> dict[str, bytes]:
    """ROS1 record header bytes (fields `u32 len, name=value`) -> {name: value}. Raises ValueError."""
    out: dict[str, bytes] = {}
    p, n = 0, len(buf)
    while p < n:
        if n - p < 4:
            raise ValueError("header field length cut off")
        (flen,) = _U32.unpack_from(buf, p)
        p += 4
        if flen > n - p:
            raise ValueError(f"header field declares {flen} bytes, {n - p} left in the header")
        name, sep, value = bytes(buf[p:p + flen]).partition(b"=")
        if not sep:
            raise ValueError("header field without '='")
        out[name.decode("ascii")] = value
        p += flen
    if "op" not in out or len(out["op"]) != 1:
        raise ValueError("header has no op field")
    return out


def _u32(h: dict, name: str) -> int:
    v = h.get(name)
    if v is None or len(v) != 4:
        raise ValueError(f"header field {name!r} missing or not 4 bytes")
    return _U32.unpack(v)[0]


def _time_ns(h: dict, name: str = "time") -> int:
    v = h.get(name)
    if v is None or len(v) != 8:
        raise ValueError(f"header field {name!r} missing or not 8 bytes")
    sec, nsec = struct.unpack("<II", v)
    return sec * 1_000_000_000 + nsec


@dataclass
class Ros1Connection:
    id: int
    topic: str
    msgtype: str  # normalised ROS2 name
    msgdef: str
    md5sum: str


@dataclass
class Ros1Message:
    conn: int
    time_ns: int
    data: bytes | memoryview
    offset: int  # of the record, or of its chunk


def _connection(h: dict, data: bytes | memoryview) -> Ros1Connection:
    fields = parse_header_loose(data)
    topic = (fields.get("topic") or h.get("topic") or b"").decode()
    return Ros1Connection(_u32(h, "conn"), _normalize_topic(topic), normalize_type(fields.get("type", b"").decode()),
                          fields.get("message_definition", b"").decode(errors="replace"),
                          fields.get("md5sum", b"").decode())


def parse_header_loose(buf) -> dict[str, bytes]:
    """Like `parse_header` but without requiring an op field (connection record data)."""
    out: dict[str, bytes] = {}
    p, n = 0, len(buf)
    while p + 4 <= n:
        (flen,) = _U32.unpack_from(buf, p)
        p += 4
        if flen > n - p:
            raise ValueError(f"connection field declares {flen} bytes, {n - p} left")
        name, _sep, value = bytes(buf[p:p + flen]).partition(b"=")
        out[name.decode("ascii", errors="replace")] = value
        p += flen
    return out


def _normalize_topic(name: str) -> str:
    lead = "/" if name.startswith("/") else ""
    return lead + "/".join(x for x in name.split("/") if x)


class Ros1Scanner(ResyncMixin):
    """Damage-tolerant linear walk over a ROS1 bag v2.0 (see module docstring).

    `records()` yields `Ros1Connection` and `Ros1Message` objects in file order.
    `skip_chunk(pos) -> bool` may skip whole chunks unread (used when resuming).
    """

    def __init__(self, path: Path, report: DamageReport, *, max_record_bytes: int,
                 skip_chunk: Callable[[int], bool] | None = None):
        self.path = Path(path)
        self.report = report
        self.max_record_bytes = int(max_record_bytes)
        self.size = self.path.stat().st_size
        self.connections: dict[int, Ros1Connection] = {}
        self.messages_read = 0
        self.skip_chunk = skip_chunk
        self.index_reached = False

    def records(self) -> Iterator[Any]:
        with open(self.path, "rb") as f:
            if f.read(len(ROS1_MAGIC)) != ROS1_MAGIC:
                raise DatasetError(f"{self.path}: not a ROS1 bag v2.0 (bad magic line)")
            pos = len(ROS1_MAGIC)
            while pos is not None:
                pos = yield from self._step(f, pos)

    # -- one top-level record --------------------------------------------------------------
    def _step(self, f, pos: int):
        if pos >= self.size:
            if not self.index_reached:
                self._cut_short(pos, None)
            return None
        head = self._read_header(f, pos)
        if isinstance(head, str):
            if head.startswith("overrun"):
                return (yield from self._overrun(f, pos, None, head))
            return self._resync(f, pos, head)
        h, hlen = head
        dpos = pos + 4 + hlen + 4
        if dpos > self.size:
            return (yield from self._overrun(f, pos, h, "record data length cut off"))
        f.seek(pos + 4 + hlen)
        (dlen,) = _U32.unpack(f.read(4))
        op = h["op"][0]
        end = dpos + dlen
        if end > self.size:
            return (yield from self._overrun(f, pos, h, f"data declares {dlen} bytes, {self.size - dpos} present"))
        if op == _OP_CHUNK:
            if self.skip_chunk is not None and self.skip_chunk(pos):
                return end
            if dlen > self.max_record_bytes:
                return self._resync(f, pos, f"chunk of {dlen} bytes over io.max_message_bytes")
            yield from self._chunk(h, f.read(dlen), pos)
        elif op == _OP_CHUNK_INFO:  # only in the index section at the end of a finished bag
            self.index_reached = True
        elif op == _OP_BAGHEADER:
            try:
                # a finished bag without any chunk is complete without a chunk info record
                self.index_reached = _u32(h, "chunk_count") == 0 and struct.unpack("<Q", h["index_pos"])[0] != 0
            except (ValueError, KeyError, struct.error):
                pass
        elif op in (_OP_CONN, _OP_MSG):
            if dlen > self.max_record_bytes:
                return self._resync(f, pos, f"record of {dlen} bytes over io.max_message_bytes")
            yield from self._emit(h, f.read(dlen), pos)
        return end

    def _read_header(self, f, pos: int):
        """(fields, header length) or an error string ("overrun..." when cut by the file end)."""
        if self.size - pos < 4:
            return f"overrun: {self.size - pos} bytes where a record header length belongs"
        f.seek(pos)
        (hlen,) = _U32.unpack(f.read(4))
        if hlen > _MAX_HEADER or hlen < 4 + 4:
            return f"implausible header length {hlen}"
        if pos + 4 + hlen > self.size:
            return f"overrun: header declares {hlen} bytes, {self.size - pos - 4} present"
        try:
            h = parse_header(f.read(hlen))
        except ValueError as exc:
            return f"header does not parse ({exc})"
        if h["op"][0] not in _OPS:
            return f"unknown op {h['op'][0]}"
        return h, hlen

    def _emit(self, h: dict, data, offset: int):
        """A connection or message record (top level or inside a chunk)."""
        op = h["op"][0]
        if op == _OP_CONN:
            conn = _connection(h, data)
            if conn.id not in self.connections:
                self.connections[conn.id] = conn
                yield conn
        elif op == _OP_MSG:
            msg = Ros1Message(_u32(h, "conn"), _time_ns(h), data, offset)
            self.messages_read += 1
            yield msg

    # -- chunks ------------------------------------------------------------------------------
    def _chunk(self, h: dict, data: bytes, pos: int):
        comp = h.get("compression", b"none").decode(errors="replace")
        try:
            size = _u32(h, "size")
            if size > self.max_record_bytes:
                raise ValueError(f"declares {size} uncompressed bytes, over io.max_message_bytes")
            raw = _decompress(comp, data)
            if len(raw) != size:
                raise ValueError(f"decompresses to {len(raw)} bytes, declares {size}")
        except Exception as exc:  # noqa: BLE001 - any failure here is a damaged chunk
            self.report.skip("damaged_chunk")
            self.report.error(f"chunk at byte {pos} cannot be read ({exc}); its messages were skipped")
            return
        _used, err = yield from self._inner(raw, pos)
        if err:
            self.report.skip("damaged_chunk")
            self.report.error(f"chunk at byte {pos}: {err}; the damaged part of the chunk was skipped")

    def _inner(self, raw: bytes, chunk_pos: int):
        """Records inside a chunk; returns (bytes consumed, error or None). Garbage inside an
        uncompressed chunk is skipped by re-synchronising within the chunk."""
        view = memoryview(raw)
        p, n, err = 0, len(view), None
        while p < n:
            try:
                h, hlen, dlen = _inner_record(view, p)
            except _Overrun as exc:
                return p, str(exc)
            except ValueError as exc:
                nxt = _resync_in(view, p + 1, self.connections)
                err = err or f"damaged record at chunk offset {p} ({exc})"
                if nxt is None:
                    return p, err
                p = nxt
                continue
            body = view[p + 8 + hlen:p + 8 + hlen + dlen]
            try:
                yield from self._emit(h, body, chunk_pos)
            except ValueError as exc:
                err = err or f"record at chunk offset {p} does not parse ({exc})"
            p += 8 + hlen + dlen
        return p, err

    # -- damage ------------------------------------------------------------------------------
    def _overrun(self, f, pos: int, h: dict | None, why: str):
        resume = pos + 1
        if h is not None and h["op"][0] == _OP_CHUNK:
            resume = yield from self._partial_chunk(f, pos, h)
        nxt = self._find_record(f, resume)
        if nxt is not None:
            self.report.error(f"record at byte {pos} runs past the end of the file ({why}): damaged; "
                              f"resumed at byte {nxt}")
            return nxt
        self._cut_short(pos, why)
        return None

    def _partial_chunk(self, f, pos: int, h: dict):
        f.seek(pos)
        (hlen,) = _U32.unpack(f.read(4))
        dpos = pos + 8 + hlen
        if dpos > self.size:
            return pos + 1
        f.seek(dpos)
        data = f.read(self.max_record_bytes)
        comp = h.get("compression", b"none").decode(errors="replace")
        try:
            raw, used = _decompress_partial(comp, data)
        except Exception as exc:  # noqa: BLE001
            self.report.error(f"chunk at byte {pos} cut short and its start cannot be decompressed: {exc}")
            return self.size
        consumed, _err = yield from self._inner(raw, pos)
        return dpos + (consumed if comp == "none" else used)

    def _find_record(self, f, start: int) -> int | None:
        block = start
        while block < self.size:
            f.seek(block)
            buf = f.read(_RESYNC_BLOCK + 64)
            for m in _OP_FIELD.finditer(buf):
                if m.start() >= _RESYNC_BLOCK:
                    break
                for cand in _record_starts(buf, m.start()):
                    if block + cand >= start and self._plausible(f, block + cand):
                        return block + cand
            block += _RESYNC_BLOCK
        return None

    def _plausible(self, f, pos: int) -> bool:
        head = self._read_header(f, pos)
        if isinstance(head, str):
            return False
        h, hlen = head
        dpos = pos + 8 + hlen
        if dpos > self.size:
            return False
        f.seek(dpos - 4)
        (dlen,) = _U32.unpack(f.read(4))
        end = dpos + dlen
        if end > self.size:
            return False
        op = h["op"][0]
        try:
            if op == _OP_MSG and _u32(h, "conn") not in self.connections:
                return False
            if op == _OP_CHUNK and h.get("compression", b"") not in (b"none", b"bz2", b"lz4"):
                return False
        except ValueError:
            return False
        if end == self.size:
            return True
        nxt = self._read_header(f, end)
        return not isinstance(nxt, str) or nxt.startswith("overrun")

    def _cut_short(self, pos: int, detail: str | None) -> None:
        self.report.truncated = True
        where = f"inside the record at byte {pos}: {detail}" if detail else f"at byte {pos} before the index"
        self.report.error(f"{self.path.name}: recording cut short (truncated) {where}; "
                          f"{self.messages_read} complete messages before it were read")


class _Overrun(ValueError):
    pass


def _inner_record(view: memoryview, p: int) -> tuple[dict, int, int]:
    n = len(view)
    if n - p < 4:
        raise _Overrun(f"{n - p} stray bytes at the end of the chunk")
    (hlen,) = _U32.unpack_from(view, p)
    if hlen > _MAX_HEADER or hlen < 8:
        raise ValueError(f"implausible header length {hlen}")
    if p + 8 + hlen > n:
        raise _Overrun(f"inner record header of {hlen} bytes cut off")
    h = parse_header(view[p + 4:p + 4 + hlen])
    (dlen,) = _U32.unpack_from(view, p + 4 + hlen)
    if p + 8 + hlen + dlen > n:
        raise _Overrun(f"inner record declares {dlen} data bytes, {n - p - 8 - hlen} present")
    if h["op"][0] not in (_OP_MSG, _OP_CONN):
        raise ValueError(f"op {h['op'][0]} inside a chunk")
    return h, hlen, dlen


def _record_starts(buf: bytes | memoryview, op_at: int, depth: int = 4) -> list[int]:
    """Candidate record starts for an "op=" field at `op_at`: the op field first in the header
    (rosbags), or after up to `depth` other fields (ROS C++ writes fields in name order)."""
    out = [op_at - 4]
    frontier = [op_at]
    for _ in range(depth):
        nxt = []
        for q in frontier:
            for flen in range(5, 64):
                s = q - 4 - flen
                if s < 4:
                    break
                if _U32.unpack_from(buf, s)[0] == flen and b"=" in bytes(buf[s + 4:s + 4 + flen]):
                    nxt.append(s)
                    out.append(s - 4)
        frontier = nxt
        if not frontier:
            break
    return [c for c in out if c >= 0]


def _resync_in(view: memoryview, start: int, connections: dict) -> int | None:
    """Next well-formed inner record (message of a known connection, or a connection) in a chunk."""
    for m in _OP_FIELD.finditer(view, start):
        for cand in _record_starts(view, m.start()):
            if cand < start:
                continue
            try:
                h, _hlen, _dlen = _inner_record(view, cand)
                if h["op"][0] == _OP_MSG and _u32(h, "conn") not in connections:
                    continue
            except ValueError:
                continue
            return cand
    return None


def _decompress(comp: str, data: bytes) -> bytes:
    if comp == "none":
        return data
    if comp == "bz2":
        return bz2.decompress(data)
    if comp == "lz4":
        import lz4.frame  # noqa: PLC0415

        return lz4.frame.decompress(data)
    raise ValueError(f"unsupported chunk compression {comp!r}")


def _decompress_partial(comp: str, data: bytes) -> tuple[bytes, int]:
    if comp == "none":
        return data, len(data)
    if comp == "bz2":
        d = bz2.BZ2Decompressor()
    elif comp == "lz4":
        import lz4.frame  # noqa: PLC0415

        d = lz4.frame.LZ4FrameDecompressor()
    else:
        raise ValueError(f"unsupported chunk compression {comp!r}")
    out = d.decompress(data)
    used = len(data) - len(d.unused_data) if d.eof else len(data)
    return out, used


# ------------------------------------------------------------------------------------------
# Typestores
# ------------------------------------------------------------------------------------------

class _Ros1Types:
    """Message classes built from the definitions in the bag's connection records."""

    def __init__(self):
        from rosbags.typesys import Stores, get_typestore  # noqa: PLC0415

        self.store = get_typestore(Stores.EMPTY)
        self._failed: dict[str, str] = {}
        self._fast: dict[int, Callable | bool] = {}

    def add(self, conn: Ros1Connection) -> str | None:
        """Register the connection's types; returns an error text when impossible."""
        from rosbags.typesys import get_types_from_msg  # noqa: PLC0415

        if conn.msgtype in self.store.types:
            return None
        if conn.msgtype in self._failed:
            return self._failed[conn.msgtype]
        try:
            if conn.msgdef.strip():
                typs = get_types_from_msg(conn.msgdef, conn.msgtype)
            else:  # a bag without the definition text: fall back to the standard + Livox types
                from ..schemas import typestore  # noqa: PLC0415

                ref = typestore(1)
                if conn.msgtype not in ref.types:
                    raise ValueError("the bag stores no definition and the type is not a standard one")
                typs = dict(ref.fielddefs)
            self.store.register({k: v for k, v in typs.items() if k not in self.store.types})
        except Exception as exc:  # noqa: BLE001 - a definition rosbags cannot parse
            self._failed[conn.msgtype] = f"message definition of {conn.msgtype} cannot be used: {exc}"
            return self._failed[conn.msgtype]
        return None

    def deserializer(self, conn: Ros1Connection, data) -> Callable[[], Any]:
        raw = bytes(data) if isinstance(data, memoryview) else data
        fast = self._fast.get(conn.id)
        if fast is None:
            fast = self._fast[conn.id] = fast_deserializer(conn.msgtype, "ros1", conn.msgdef) or False
        return _deser(fast or None, self.store.deserialize_ros1, raw, conn.msgtype)


# ------------------------------------------------------------------------------------------
# ROS1 source
# ------------------------------------------------------------------------------------------

class Ros1BagSource(ContainerSource):
    """`Source` over one ROS1 bag (module docstring)."""

    kind = "rosbag1"

    def __init__(self, path: str | Path, **options):
        super().__init__(path, **options)
        if not self.path.is_file():
            raise DatasetError(f"{self.path}: not a file")
        with open(self.path, "rb") as f:
            if f.read(len(ROS1_MAGIC)) != ROS1_MAGIC:
                raise DatasetError(f"{self.path}: not a ROS1 bag v2.0 (bad magic line)")
        self.index_error: str | None = None
        self._index = self._read_index()
        self.scan_report: DamageReport | None = None
        self._check_overrides()

    def _read_index(self):
        """(connections, per-connection (count, first, last), chunk infos) from rosbags, or None."""
        from rosbags.rosbag1 import Reader  # noqa: PLC0415

        try:
            with Reader(self.path) as r:
                conns = list(r.connections)
                spans = {c.id: (len(r.indexes[c.id]), r.indexes[c.id][0].time if r.indexes[c.id] else None,
                                r.indexes[c.id][-1].time if r.indexes[c.id] else None) for c in conns}
                chunks = [(ci.pos, ci.start_time, ci.end_time) for ci in r.chunk_infos]
        except Exception as exc:  # noqa: BLE001 - any failure means: read it linearly
            self.index_error = f"{type(exc).__name__}: {exc}"
            self.report.warn(f"{self.path.name}: the bag index cannot be read ({self.index_error}); "
                             "reading the bag by a linear scan of its records")
            return None
        return conns, spans, chunks

    # -- hooks ---------------------------------------------------------------------------
    def _scan_stats(self) -> list[TopicStats]:
        if self._index is None:
            return self.scan()
        conns, spans, _chunks = self._index
        by_topic: dict[str, TopicStats] = {}
        for c in conns:
            st = by_topic.setdefault(c.topic, TopicStats(c.topic, c.msgtype))
            n, lo, hi = spans[c.id]
            if n:
                st.add(lo, 0)
                st.add(hi, 0)
                st.count += n
        return list(by_topic.values())

    def scan(self) -> list[TopicStats]:
        """Read the whole bag linearly once (no decoding): counts, spans, damage (to `scan_report`;
        errors and truncation are copied to `report`)."""
        rep = DamageReport()
        sc = Ros1Scanner(self.path, rep, max_record_bytes=self._max_record())
        by_topic: dict[str, TopicStats] = {}
        for rec in sc.records():
            if isinstance(rec, Ros1Connection):
                by_topic.setdefault(rec.topic, TopicStats(rec.topic, rec.msgtype))
            elif rec.conn in sc.connections:
                by_topic[sc.connections[rec.conn].topic].add(rec.time_ns)
            else:
                rep.skip("unknown_connection")
        self.scan_report = rep
        self.report.truncated = self.report.truncated or rep.truncated
        for e in rep.errors:
            self.report.error(e)
        self._stats = list(by_topic.values())
        return self._stats

    def _max_record(self) -> int:
        return max(int(self.io_config.max_message_bytes), 1 << 20)

    def _raw_messages(self, topics: set[str]) -> Iterator[RawMessage]:
        if self._index is None:
            yield from self._raw_linear(topics)
            return
        yield from self._raw_indexed(topics)

    def _raw_indexed(self, topics: set[str]) -> Iterator[RawMessage]:
        from rosbags.highlevel import AnyReader  # noqa: PLC0415
        from ..schemas import typestore  # noqa: PLC0415

        t_last, at_last = None, set()
        try:
            with AnyReader([self.path], default_typestore=typestore(1)) as reader:
                store = reader.typestore
                conns = [c for c in reader.connections if c.topic in topics]
                if not conns:
                    return
                fast = {c.id: fast_deserializer(c.msgtype, "ros1", c.msgdef.data) for c in conns}
                for conn, t, raw in reader.messages(connections=conns):
                    if t != t_last:
                        t_last, at_last = t, set()
                    at_last.add((conn.id, len(raw)))
                    yield RawMessage(conn.topic, conn.msgtype, t, _deser(fast[conn.id], store.deserialize_ros1,
                                                                         raw, conn.msgtype))
            return
        except Exception as exc:  # noqa: BLE001 - a damaged chunk behind a healthy index
            self.report.error(f"{self.path.name}: reading through the index failed after log time {t_last} ns "
                              f"({type(exc).__name__}: {exc}); continuing with a linear scan")
        yield from self._raw_linear(topics, after_ns=t_last, already=at_last)

    def _raw_linear(self, topics: set[str], *, after_ns: int | None = None,
                    already: set | None = None) -> Iterator[RawMessage]:
        skip = None
        if after_ns is not None and self._index is not None:
            done = {pos for pos, _s, end in self._index[2] if end <= after_ns}
            skip = done.__contains__
        sc = Ros1Scanner(self.path, self.report, max_record_bytes=self._max_record(), skip_chunk=skip)
        types = _Ros1Types()
        usable: dict[int, bool] = {}
        if self._index is not None:  # connections known from the index (their chunk may be skipped)
            for c in self._index[0]:
                conn = Ros1Connection(c.id, c.topic, normalize_type(c.msgtype), c.msgdef.data, c.digest)
                sc.connections[c.id] = conn
                if conn.topic in topics:
                    err = types.add(conn)
                    usable[c.id] = err is None
        for rec in sc.records():
            if isinstance(rec, Ros1Connection):
                if rec.topic in topics:
                    err = types.add(rec)
                    if err:
                        self.report.error(f"{rec.topic}: {err}")
                    usable[rec.id] = err is None
                continue
            conn = sc.connections.get(rec.conn)
            if conn is None:
                self.report.skip("unknown_connection")
                continue
            if conn.topic not in topics:
                continue
            if after_ns is not None and (rec.time_ns < after_ns or
                                         (rec.time_ns == after_ns and (rec.conn, len(rec.data)) in already)):
                continue
            if not usable.get(rec.conn):
                self.report.skip("undecodable")
                continue
            yield RawMessage(conn.topic, conn.msgtype, rec.time_ns, types.deserializer(conn, rec.data),
                             offset=rec.offset)


def _deser(fast: Callable | None, generic: Callable, raw, msgtype: str) -> Callable[[], Any]:
    if fast is not None:
        return lambda: fast(raw)
    return lambda: generic(raw, msgtype)


# ------------------------------------------------------------------------------------------
# ROS2 bags
# ------------------------------------------------------------------------------------------

def _sqlite_stats(files: list[Path]) -> list[TopicStats] | None:
    """Counts and log-time spans per topic straight from the sqlite3 files (no message read)."""
    import sqlite3  # noqa: PLC0415

    by_topic: dict[str, TopicStats] = {}
    try:
        for f in files:
            db = sqlite3.connect(f"file:{f}?mode=ro", uri=True)
            try:
                for name, typ in db.execute("SELECT name, type FROM topics"):
                    by_topic.setdefault(name, TopicStats(name, normalize_type(typ)))
                rows = db.execute("SELECT t.name, COUNT(*), MIN(m.timestamp), MAX(m.timestamp) FROM messages m "
                                  "JOIN topics t ON m.topic_id = t.id GROUP BY t.id").fetchall()
            finally:
                db.close()
            for name, n, lo, hi in rows:
                st = by_topic[name]
                st.add(int(lo), 0)
                st.add(int(hi), 0)
                st.count += int(n)
    except (sqlite3.Error, KeyError) as exc:
        log.info("sqlite3 statistics unavailable (%s); counting through rosbags", exc)
        return None
    return list(by_topic.values())


def _ros2_metadata(folder: Path) -> dict:
    meta_path = folder / "metadata.yaml"
    try:
        meta = yaml.safe_load(meta_path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise DatasetError(f"{meta_path}: cannot be read as YAML ({exc}); is this a ROS2 bag folder?") from exc
    info = (meta or {}).get("rosbag2_bagfile_information")
    if not isinstance(info, dict):
        raise DatasetError(f"{meta_path}: no rosbag2_bagfile_information section; not a ROS2 bag")
    return info


class Ros2BagSource(ContainerSource):
    """`Source` over a ROS2 bag folder (module docstring)."""

    kind = "rosbag2"

    def __init__(self, path: str | Path, **options):
        super().__init__(path, **options)
        if not self.path.is_dir():
            raise DatasetError(f"{self.path}: a ROS2 bag is a folder with metadata.yaml")
        self.info = _ros2_metadata(self.path)
        self.storage = str(self.info.get("storage_identifier", "sqlite3"))
        self.files = [self.path / p for p in self.info.get("relative_file_paths", [])]
        missing = [p.name for p in self.files if not p.exists()]
        if missing:
            self.report.error(f"{self.path.name}: bag files listed in metadata.yaml are missing: {', '.join(missing)}")
            self.files = [p for p in self.files if p.exists()]
        if not self.files:
            raise DatasetError(f"{self.path}: none of the bag's storage files exist")
        comp = self.info.get("compression_format") or ""
        self._mcap_parts = None
        if self.storage == "mcap" and not comp:
            from .mcap_source import McapSource  # noqa: PLC0415

            part_cfg = dataclasses.replace(self.io_config, imu_topic="", lidar_topic="", camera_topic="",
                                           ground_truth_topic="")  # topics are chosen over the whole bag
            self._mcap_parts = [McapSource(p, io_config=part_cfg) for p in self.files]
        self._check_overrides()

    def _scan_stats(self) -> list[TopicStats]:
        if self._mcap_parts is not None:
            by_topic: dict[str, TopicStats] = {}
            for part in self._mcap_parts:
                for st in part._get_stats():
                    have = by_topic.setdefault(st.topic, TopicStats(st.topic, st.msgtype, details=dict(st.details)))
                    if st.count:
                        have.add(st.first_ns, 0)
                        have.add(st.last_ns, 0)
                        have.count += st.count
                self._merge_part_report(part)
            return list(by_topic.values())
        if self.storage == "sqlite3" and not self.info.get("compression_format"):
            stats = _sqlite_stats(self.files)
            if stats is not None:
                return stats
        return self._anyreader_stats()

    def _merge_part_report(self, part) -> None:
        self.report.truncated = self.report.truncated or part.report.truncated
        for e in part.report.errors:
            self.report.error(e)

    def _anyreader_stats(self) -> list[TopicStats]:
        from rosbags.highlevel import AnyReader  # noqa: PLC0415

        try:
            with AnyReader([self.path], default_typestore=self._default_store()) as reader:
                stats = {}
                for c in reader.connections:
                    stats.setdefault(c.topic, TopicStats(c.topic, normalize_type(c.msgtype)))
                for conn, t, _raw in reader.messages():
                    stats[conn.topic].add(t)
        except Exception as exc:  # noqa: BLE001
            raise DatasetError(f"{self.path}: the ROS2 bag cannot be read ({type(exc).__name__}: {exc})") from exc
        return list(stats.values())

    @staticmethod
    def _default_store():
        from ..schemas import typestore  # noqa: PLC0415

        return typestore(2)

    def _raw_messages(self, topics: set[str]) -> Iterator[RawMessage]:
        if self._mcap_parts is not None:
            for part in self._mcap_parts:
                part.report = self.report
                yield from part._raw_messages(topics)
            return
        yield from self._raw_anyreader(topics)

    def _raw_anyreader(self, topics: set[str]) -> Iterator[RawMessage]:
        from rosbags.highlevel import AnyReader  # noqa: PLC0415

        t_last = None
        try:
            with AnyReader([self.path], default_typestore=self._default_store()) as reader:
                store = reader.typestore
                conns = [c for c in reader.connections if c.topic in topics]
                if not conns:
                    return
                fast = {c.id: fast_deserializer(normalize_type(c.msgtype), "cdr", c.msgdef.data)
                        if c.msgdef.format.name == "MSG" else None for c in conns}
                for conn, t, raw in reader.messages(connections=conns):
                    t_last = t
                    yield RawMessage(conn.topic, normalize_type(conn.msgtype), t,
                                     _deser(fast[conn.id], store.deserialize_cdr, raw, conn.msgtype))
        except Exception as exc:  # noqa: BLE001 - a damaged database: keep what was read
            self.report.truncated = True
            self.report.error(f"{self.path.name}: reading stopped after log time {t_last} ns "
                              f"({type(exc).__name__}: {exc})")

    def _stored_calibration(self) -> dict:
        custom = self.info.get("custom_data") or {}
        cal: dict = {}
        if isinstance(custom, dict):
            for key in ("calibration", "r2live_calibration"):
                if key in custom:
                    val = parse_value(str(custom[key])) if isinstance(custom[key], str) else custom[key]
                    if isinstance(val, dict):
                        cal = merge_dicts(cal, val)
        if self._mcap_parts is not None:
            for part in self._mcap_parts:
                cal = merge_dicts(part._stored_calibration(), cal)
        return cal


# ------------------------------------------------------------------------------------------
# Registry
# ------------------------------------------------------------------------------------------

def probe_ros1(path: Path) -> bool:
    p = Path(path)
    if not p.is_file():
        return False
    try:
        with open(p, "rb") as f:
            return f.read(len(ROS1_MAGIC)) == ROS1_MAGIC
    except OSError:
        return False


def _ros2_folder(path: Path) -> Path:
    """A ROS2 bag is its folder; a .db3 file inside one stands for the folder."""
    p = Path(path)
    if p.is_file() and p.suffix == ".db3" and (p.parent / "metadata.yaml").is_file():
        return p.parent
    return p


def probe_ros2(path: Path) -> bool:
    p = _ros2_folder(Path(path))
    if not p.is_dir() or not (p / "metadata.yaml").is_file():
        return False
    try:
        head = (p / "metadata.yaml").read_text(errors="replace")[:4096]
    except OSError:
        return False
    return "rosbag2_bagfile_information" in head


def open_ros1(path: str | Path, **options) -> Ros1BagSource:
    return Ros1BagSource(path, **options)


def open_ros2(path: str | Path, **options) -> Ros2BagSource:
    return Ros2BagSource(_ros2_folder(Path(path)), **options)


def register_source() -> None:
    base.register("rosbag1", probe_ros1, open_ros1)
    base.register("rosbag2", probe_ros2, open_ros2)


__all__ = ["Ros1BagSource", "Ros2BagSource", "Ros1Scanner", "parse_header", "probe_ros1", "probe_ros2",
           "open_ros1", "open_ros2", "register_source"]
