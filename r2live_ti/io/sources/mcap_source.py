"""MCAP recordings (`.mcap`): ROS2 CDR and ROS1 encodings, streamed with bounded memory.

The file is walked record by record with our own framing loop over `mcap.records` parsers, not
with `mcap`'s seeking reader (which reads the summary at the end first and recovers nothing from
a file cut short) nor its `StreamReader` generator (which cannot continue past the first
exception). The loop checks every declared length against the bytes present, validates chunk
CRCs, and on damage:

- a chunk that fails its CRC or cannot be decompressed is skipped and counted
  ("damaged_chunk"), reading continues after it;
- a record whose header is garbage is skipped by re-synchronising: the next offset where a
  well-formed record starts (known opcode, length that fits, body that parses, and a following
  record that also looks right) is searched for;
- a record that runs past the end of the file (a recording cut short) is salvaged as far as
  possible: an uncompressed chunk yields its complete inner messages, a zstd/lz4 chunk the
  messages in its complete compressed blocks; the report is marked truncated with the byte
  offset of the incomplete record.

Messages are deserialised with rosbags' generated code built from the schemas stored in the file
(ros2msg, ros1msg, ros2idl; 2-3x faster than the mcap_ros2/mcap_ros1 dynamic decoders, which are
the fallback), and Livox CustomMsg with a NumPy view (`common.fast_deserializer`).
Channels with a schema-less or non-ROS encoding (json, protobuf, ...) are listed but ignored,
their messages counted as "unsupported_encoding". Metadata records named "calibration" (JSON or
YAML values) become `calibration()`; every metadata record is available from `metadata()`.

Topic listings (`topics()`) use the summary at the end of a healthy file (statistics and message
indexes: no message is read); a file without a usable summary is scanned once.
"""
from __future__ import annotations

import io
import logging
import re
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (Channel, Chunk, ChunkIndex, DataEnd, Footer, Header, MessageIndex, Metadata,
                          MetadataIndex, Schema, Statistics)

from ...errors import DatasetError
from . import base
from .base import DamageReport
from .common import (ContainerSource, ResyncMixin, RawMessage, TopicStats, fast_deserializer, merge_dicts, normalize_type,
                     parse_calibration_values)

log = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
_HDR = struct.Struct("<BQ")
_MSG_HEAD = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
_KNOWN_OPS = {int(op) for op in Opcode}
_RESYNC_BLOCK = 1 << 20
# candidate record start: opcode 0x01..0x0f then a little-endian u64 length below 2**40
_CANDIDATE = re.compile(rb"(?=[\x01-\x0f][\x00-\xff]{5}\x00{3})", re.DOTALL)
_MAX_SMALL_RECORD = 16 << 20  # schema/channel/metadata records considered when re-syncing
_CALIBRATION_NAMES = ("calibration", "r2live_calibration")


@dataclass
class _Msg:
    """A message record as found in the file (inside a chunk or not)."""

    channel_id: int
    log_time: int
    data: bytes | memoryview
    offset: int  # byte offset of the message record, or of its chunk


class McapScanner(ResyncMixin):
    """Sequential, damage-tolerant walk over the records of one MCAP file.

    `records()` yields `Schema`, `Channel`, `Metadata` and `_Msg` objects in file order (chunks
    are opened and their inner records yielded in place). Damage goes to `report` (see module
    docstring). Memory is bounded by the largest record (<= `max_record_bytes`).
    """

    def __init__(self, path: Path, report: DamageReport, *, max_record_bytes: int):
        self.path = Path(path)
        self.report = report
        self.max_record_bytes = int(max_record_bytes)
        self.size = self.path.stat().st_size
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.messages_read = 0
        self.complete = False  # the data section ended properly (DataEnd or Footer seen)

    # -- public walk -------------------------------------------------------------------------
    def records(self) -> Iterator[Any]:
        with open(self.path, "rb") as f:
            if f.read(8) != MAGIC:
                raise DatasetError(f"{self.path}: not an MCAP file (bad magic bytes)")
            pos = 8
            while pos is not None:
                pos = yield from self._step(f, pos)

    def _step(self, f, pos: int):
        """Handle the record at `pos`; returns the next position or None at the end."""
        if pos >= self.size:
            self._cut_short(pos, None)
            return None
        if self.size - pos < 9:
            self._cut_short(pos, f"a record header needs 9 bytes, {self.size - pos} present")
            return None
        f.seek(pos)
        op, length = _HDR.unpack(f.read(9))
        if op not in _KNOWN_OPS or length > self.max_record_bytes:
            why = f"unknown opcode 0x{op:02x}" if op not in _KNOWN_OPS else f"declared length {length} over the limit"
            return self._resync(f, pos, why)
        end = pos + 9 + length
        if end > self.size:
            return (yield from self._overrun(f, pos, op, length))
        body = f.read(length)
        try:
            rec = _parse(op, body)
        except Exception as exc:  # noqa: BLE001 - any parse failure of a framed record is damage
            return self._resync(f, pos, f"{_op_name(op)} record does not parse ({type(exc).__name__}: {exc})")
        if isinstance(rec, Chunk):
            yield from self._chunk(rec, pos)
        elif isinstance(rec, (DataEnd, Footer)):
            self.complete = True
            return None
        elif rec is not None:
            if isinstance(rec, _Msg):
                rec.offset = pos
            yield from self._emit(rec, pos)
        return end

    def _emit(self, rec, offset: int):
        if isinstance(rec, Schema):
            self.schemas[rec.id] = rec
            yield rec
        elif isinstance(rec, Channel):
            self.channels[rec.id] = rec
            yield rec
        elif isinstance(rec, _Msg):
            self.messages_read += 1
            yield rec
        elif isinstance(rec, Metadata):
            yield rec

    # -- chunks ------------------------------------------------------------------------------
    def _chunk(self, chunk: Chunk, pos: int):
        if chunk.uncompressed_size > self.max_record_bytes:
            self._damaged_chunk(pos, f"declares {chunk.uncompressed_size} uncompressed bytes (limit "
                                     f"{self.max_record_bytes}, io.max_message_bytes)")
            return
        try:
            data = _decompress(chunk.compression, chunk.data, chunk.uncompressed_size)
        except Exception as exc:  # noqa: BLE001
            self._damaged_chunk(pos, f"cannot be decompressed ({type(exc).__name__}: {exc})")
            return
        if len(data) != chunk.uncompressed_size:
            self._damaged_chunk(pos, f"decompresses to {len(data)} bytes, declares {chunk.uncompressed_size}")
            return
        if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
            self._damaged_chunk(pos, "fails its CRC check")
            return
        end, err = yield from self._inner(data, pos)
        if err:
            self.report.error(f"chunk at byte {pos}: {err}; the rest of the chunk was skipped")
            self.report.skip("damaged_chunk")

    def _inner(self, data: bytes | memoryview, chunk_pos: int):
        """Yield the records inside a chunk; returns (bytes consumed, error text or None)."""
        view = memoryview(data)
        n, p = len(view), 0
        while p < n:
            if n - p < 9:
                return p, f"{n - p} stray bytes at the end"
            op, length = _HDR.unpack_from(view, p)
            if p + 9 + length > n:
                return p, f"inner {_op_name(op)} record declares {length} bytes, {n - p - 9} present"
            body = view[p + 9:p + 9 + length]
            try:
                rec = _parse_inner(op, body, chunk_pos)
            except Exception as exc:  # noqa: BLE001
                return p, f"inner {_op_name(op)} record does not parse ({type(exc).__name__}: {exc})"
            if rec is not None:
                yield from self._emit(rec, chunk_pos)
            p += 9 + length
        return p, None

    def _damaged_chunk(self, pos: int, why: str) -> None:
        self.report.skip("damaged_chunk")
        self.report.error(f"chunk at byte {pos} {why}; its messages were skipped")

    # -- damage ------------------------------------------------------------------------------
    def _overrun(self, f, pos: int, op: int, length: int):
        """A record that runs past the end of the file: salvage, then decide truncated vs corrupt."""
        avail = self.size - pos - 9
        resume = pos + 1
        if op == Opcode.CHUNK:
            resume = yield from self._partial_chunk(f, pos, avail)
        nxt = self._find_record(f, resume)
        if nxt is not None:
            self.report.error(f"{_op_name(op)} record at byte {pos} declares {length} bytes, more than the file "
                              f"holds: damaged; resumed at byte {nxt}")
            return nxt
        self._cut_short(pos, f"the {_op_name(op)} record there declares {length} bytes, {avail} present")
        return None

    def _partial_chunk(self, f, pos: int, avail: int):
        """Salvage the complete records of a chunk cut short; returns where to look next."""
        f.seek(pos + 9)
        body = f.read(min(avail, self.max_record_bytes))
        try:
            head = _chunk_head(body)
        except Exception:  # noqa: BLE001 - too little of the chunk header survived
            return pos + 1
        comp, rec_start, rec_len = head
        recs = body[rec_start:rec_start + rec_len]
        try:
            data, used = _decompress_partial(comp, recs)
        except Exception as exc:  # noqa: BLE001
            self.report.error(f"chunk at byte {pos} cut short and its start cannot be decompressed: {exc}")
            return pos + 9 + min(avail, rec_start + len(recs))
        consumed, _err = yield from self._inner(data, pos)
        if comp == "":
            used = consumed
        return pos + 9 + rec_start + used

    def _find_record(self, f, start: int) -> int | None:
        """First offset >= start where a plausible record begins (see `_plausible`)."""
        block = start
        while block < self.size - 8:
            f.seek(block)
            buf = f.read(_RESYNC_BLOCK + 16)
            for m in _CANDIDATE.finditer(buf):
                if m.start() >= _RESYNC_BLOCK:
                    break
                cand = block + m.start()
                if self._plausible(f, cand):
                    return cand
            block += _RESYNC_BLOCK
        return None

    def _plausible(self, f, pos: int) -> bool:
        """A record at `pos` with a known opcode, a length that fits, a body that parses (only
        the header for chunks and messages), and a well-framed record after it (or EOF)."""
        f.seek(pos)
        op, length = _HDR.unpack(f.read(9))
        end = pos + 9 + length
        if op not in _KNOWN_OPS or end > self.size or length > self.max_record_bytes:
            return False
        if op in (Opcode.FOOTER, Opcode.DATA_END):
            return length == (20 if op == Opcode.FOOTER else 4)
        if not self._plausible_body(f, op, length):
            return False
        if end == self.size:
            return True
        f.seek(end)
        tail = f.read(9)
        if len(tail) < 9:
            return False
        op2, len2 = _HDR.unpack(tail)
        return op2 in _KNOWN_OPS and end + 9 + len2 <= self.size

    def _plausible_body(self, f, op: int, length: int) -> bool:
        try:
            if op == Opcode.MESSAGE:
                head = f.read(_MSG_HEAD.size)
                return length >= _MSG_HEAD.size and _MSG_HEAD.unpack(head)[0] in self.channels
            if op == Opcode.CHUNK:
                comp, rec_start, rec_len = _chunk_head(f.read(min(length, 64)))
                return rec_start + rec_len == length
            if length > _MAX_SMALL_RECORD:
                return False
            rec = _parse(op, f.read(length), strict=True)
        except Exception:  # noqa: BLE001
            return False
        if isinstance(rec, Channel) and rec.schema_id and rec.schema_id not in self.schemas:
            return False
        return True

    def _cut_short(self, pos: int, detail: str | None) -> None:
        self.report.truncated = True
        where = f"inside the record at byte {pos}: {detail}" if detail else f"at byte {pos} without a footer"
        self.report.error(f"{self.path.name}: recording cut short (truncated) {where}; "
                          f"{self.messages_read} complete messages before it were read")


def _op_name(op: int) -> str:
    try:
        return Opcode(op).name
    except ValueError:
        return f"opcode 0x{op:02x}"


def _parse(op: int, body: bytes | memoryview, *, strict: bool = False):
    """Record body -> record object (None for those we do not need). `strict`: the fields must
    use the whole body (newer format versions may append fields, so only when re-syncing)."""
    if op == Opcode.MESSAGE:
        return _parse_message(body, -1)
    stream = ReadDataStream(io.BytesIO(bytes(body)))
    parsers = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.CHUNK: Chunk, Opcode.METADATA: Metadata,
               Opcode.HEADER: Header, Opcode.DATA_END: DataEnd, Opcode.FOOTER: Footer,
               Opcode.MESSAGE_INDEX: MessageIndex, Opcode.CHUNK_INDEX: ChunkIndex,
               Opcode.STATISTICS: Statistics, Opcode.METADATA_INDEX: MetadataIndex}
    cls = parsers.get(op)
    if cls is None:
        return None
    rec = cls.read(stream)
    if strict and stream.count != len(body):
        raise ValueError(f"record body is {len(body)} bytes, fields use {stream.count}")
    if isinstance(rec, Chunk) and len(rec.data) > 0 and rec.uncompressed_size == 0:
        raise ValueError("chunk with data but zero uncompressed size")
    return rec


def _parse_inner(op: int, body: memoryview, chunk_pos: int):
    if op == Opcode.MESSAGE:
        return _parse_message(body, chunk_pos)
    if op in (Opcode.SCHEMA, Opcode.CHANNEL):
        return _parse(op, body)
    return None  # anything else inside a chunk is not ours to interpret


def _parse_message(body: bytes | memoryview, offset: int) -> _Msg:
    if len(body) < _MSG_HEAD.size:
        raise ValueError(f"message record of {len(body)} bytes, at least {_MSG_HEAD.size} needed")
    channel_id, _seq, log_time, _pub = _MSG_HEAD.unpack_from(body, 0)
    return _Msg(channel_id, log_time, body[_MSG_HEAD.size:], offset)


def _chunk_head(body: bytes) -> tuple[str, int, int]:
    """(compression, offset of the records in the body, declared records length)."""
    (clen,) = struct.unpack_from("<I", body, 28)
    comp = bytes(body[32:32 + clen]).decode()
    if comp not in ("", "zstd", "lz4"):
        raise ValueError(f"unknown chunk compression {comp!r}")
    (rlen,) = struct.unpack_from("<Q", body, 32 + clen)
    return comp, 40 + clen, rlen


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        zstandard = _need("zstandard", "zstd")
        return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    if compression == "lz4":
        lz4frame = _need("lz4.frame", "lz4")
        return lz4frame.decompress(data)
    raise ValueError(f"unsupported chunk compression {compression!r}")


def _decompress_partial(compression: str, data: bytes) -> tuple[bytes, int]:
    """Decompress what can be of a cut-short stream; returns (output, compressed bytes used)."""
    if compression == "":
        return data, len(data)
    if compression == "zstd":
        dobj = _need("zstandard", "zstd").ZstdDecompressor().decompressobj()
    else:
        dobj = _need("lz4.frame", "lz4").LZ4FrameDecompressor()
    out = dobj.decompress(data)
    used = len(data) - len(dobj.unused_data) if dobj.eof else len(data)
    return out, used


def _need(module: str, what: str):
    import importlib  # noqa: PLC0415

    try:
        return importlib.import_module(module)
    except ImportError as exc:
        raise ValueError(f"chunk compressed with {what} but Python package {module.split('.')[0]!r} is "
                         f"missing (pip install {module.split('.')[0]})") from exc


# ------------------------------------------------------------------------------------------
# Summary (fast topic listing of healthy files)
# ------------------------------------------------------------------------------------------

@dataclass
class _Summary:
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    statistics: Statistics | None
    chunk_indexes: list[ChunkIndex]
    metadata_indexes: list[MetadataIndex]


def read_summary(path: Path) -> _Summary | None:
    """The summary section of a complete file, or None when absent/damaged (then scan)."""
    size = path.stat().st_size
    if size < 8 + 9 + 20 + 8:
        return None
    with open(path, "rb") as f:
        f.seek(size - 8 - 29)
        tail = f.read(37)
        if tail[-8:] != MAGIC or tail[0] != Opcode.FOOTER:
            return None
        footer = _parse(Opcode.FOOTER, tail[9:29])
        if footer.summary_start == 0 or footer.summary_start >= size - 37:
            return None
        f.seek(footer.summary_start)
        data = f.read(size - 37 - footer.summary_start)
        if footer.summary_crc:
            crc = zlib.crc32(tail[:25], zlib.crc32(data))  # summary .. footer up to its crc field
            if crc != footer.summary_crc:
                return None
    s = _Summary({}, {}, None, [], [])
    p = 0
    try:
        while p < len(data):
            op, length = _HDR.unpack_from(data, p)
            rec = _parse(op, data[p + 9:p + 9 + length])
            p += 9 + length
            if isinstance(rec, Schema):
                s.schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                s.channels[rec.id] = rec
            elif isinstance(rec, Statistics):
                s.statistics = rec
            elif isinstance(rec, ChunkIndex):
                s.chunk_indexes.append(rec)
            elif isinstance(rec, MetadataIndex):
                s.metadata_indexes.append(rec)
    except Exception:  # noqa: BLE001 - a damaged summary: fall back to a scan
        return None
    return s


# ------------------------------------------------------------------------------------------
# Decoders per channel
# ------------------------------------------------------------------------------------------

class _Decoders:
    """message bytes -> message object, per channel; None (with the reason) for what we ignore.

    ROS2 CDR and ROS1 messages are deserialised with rosbags' generated code, built from the
    schema stored in the file (ros2msg, ros1msg or ros2idl text): about 3x faster than the
    mcap_ros2 / mcap_ros1 dynamic decoders, which remain the fallback for a schema rosbags
    cannot use. Livox CustomMsg goes through `common.fast_deserializer` (NumPy points).
    """

    def __init__(self):
        self._cache: dict[int, tuple[str, Callable | None, str]] = {}
        self._stores: dict[str, Any] = {}  # message encoding -> rosbags typestore of this file's schemas
        self._factories = None

    def for_channel(self, ch: Channel, schema: Schema | None) -> tuple[str, Callable | None, str]:
        """(normalised type, decoder or None, why not)."""
        hit = self._cache.get(ch.id)
        if hit is not None:
            return hit
        msgtype = normalize_type(schema.name) if schema is not None else ""
        fn, why = None, ""
        if schema is None:
            why = f"schema-less channel ({ch.message_encoding or 'no'} encoding)"
        elif ch.message_encoding not in ("cdr", "ros1"):
            why = f"{ch.message_encoding or 'unknown'} encoding not supported"
        else:
            text = schema.data.decode(errors="replace")
            if schema.encoding in ("ros2msg", "ros1msg"):
                fn = fast_deserializer(msgtype, ch.message_encoding, text)
            fn = fn or self._rosbags(ch.message_encoding, schema.encoding, text, msgtype)
            if fn is None:
                fn, why = self._mcap_factory(ch, schema)
        self._cache[ch.id] = (msgtype, fn, why)
        return self._cache[ch.id]

    def _rosbags(self, encoding: str, schema_encoding: str, text: str, msgtype: str) -> Callable | None:
        from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore  # noqa: PLC0415

        try:
            if schema_encoding == "ros2idl":
                sep = "=" * 80 + "\n"
                parts = [p.split("\n", 1)[1] for p in text.split(sep)[1:]] if text.startswith(sep) else [text]
                typs: dict = {}
                for part in parts:
                    typs.update(get_types_from_idl(part))
            elif schema_encoding in ("ros2msg", "ros1msg"):
                typs = get_types_from_msg(text, msgtype)
            else:
                return None
            store = self._stores.get(encoding)
            if store is None:
                store = self._stores[encoding] = get_typestore(Stores.EMPTY)
            have = store.fielddefs
            if any(k in have and have[k] != v for k, v in typs.items()):
                return None  # two schemas disagree on a type: let the per-schema dynamic decoder handle it
            store.register({k: v for k, v in typs.items() if k not in have})
            if msgtype not in store.fielddefs:
                return None
        except Exception:  # noqa: BLE001 - a schema rosbags cannot parse: fall back
            return None
        deser = store.deserialize_cdr if encoding == "cdr" else store.deserialize_ros1
        return lambda data: deser(data, msgtype)

    def _mcap_factory(self, ch: Channel, schema: Schema) -> tuple[Callable | None, str]:
        if self._factories is None:
            from mcap_ros1.decoder import DecoderFactory as Ros1Factory  # noqa: PLC0415
            from mcap_ros2.decoder import DecoderFactory as Ros2Factory  # noqa: PLC0415

            self._factories = (Ros2Factory(), Ros1Factory())
        try:
            fn = next((d for d in (fac.decoder_for(ch.message_encoding, schema) for fac in self._factories)
                       if d is not None), None)
        except Exception as exc:  # noqa: BLE001 - a schema the generator cannot parse
            return None, f"schema {schema.name!r} cannot be parsed: {exc}"
        return fn, "" if fn else f"{ch.message_encoding} with {schema.encoding} schema not supported"


# ------------------------------------------------------------------------------------------
# The source
# ------------------------------------------------------------------------------------------

class McapSource(ContainerSource):
    """`Source` over one MCAP file. See the module docstring for damage handling."""

    kind = "mcap"

    def __init__(self, path: str | Path, **options):
        super().__init__(path, **options)
        if not self.path.is_file():
            raise DatasetError(f"{self.path}: not a file")
        with open(self.path, "rb") as f:
            if f.read(8) != MAGIC:
                raise DatasetError(f"{self.path}: not an MCAP file (bad magic bytes); is it a ROS1 bag?")
        self._summary = read_summary(self.path)
        self._metadata: dict[str, dict] | None = None
        self.scan_report: DamageReport | None = None
        self._decoders = _Decoders()
        self._check_overrides()

    # -- hooks ---------------------------------------------------------------------------
    def _scan_stats(self) -> list[TopicStats]:
        if self._summary is not None:
            stats = self._stats_from_summary(self._summary)
            if stats is not None:
                return stats
        return self.scan()

    def scan(self) -> list[TopicStats]:
        """Read the whole file once (no message decoding): counts, log-time spans, metadata,
        damage (into `scan_report`; errors and truncation are copied to `report`)."""
        rep = DamageReport()
        sc = McapScanner(self.path, rep, max_record_bytes=self._max_record())
        by_ch: dict[int, TopicStats] = {}
        meta: dict[str, dict] = {}
        for rec in sc.records():
            if isinstance(rec, _Msg):
                st = by_ch.get(rec.channel_id)
                if st is None:  # its channel record was lost to damage
                    rep.skip("unknown_channel")
                    continue
                st.add(rec.log_time)
            elif isinstance(rec, Channel) and rec.id not in by_ch:
                by_ch[rec.id] = self._new_stats(rec, sc.schemas)
            elif isinstance(rec, Metadata):
                meta[rec.name] = merge_dicts(meta.get(rec.name, {}), parse_calibration_values(rec.metadata))
        self.scan_report = rep
        self.report.truncated = self.report.truncated or rep.truncated
        for e in rep.errors:
            self.report.error(e)
        self._metadata = meta
        self._stats = _merge_by_topic(by_ch.values())
        return self._stats

    def _new_stats(self, ch: Channel, schemas: dict[int, Schema]) -> TopicStats:
        schema = schemas.get(ch.schema_id)
        msgtype, fn, why = self._decoders.for_channel(ch, schema)
        st = TopicStats(topic=ch.topic, msgtype=msgtype)
        st.details["message_encoding"] = ch.message_encoding
        if fn is None:
            st.details["ignored"] = why
        return st

    def _stats_from_summary(self, s: _Summary) -> list[TopicStats] | None:
        if s.statistics is None:
            return None
        by_ch = {cid: self._new_stats(ch, s.schemas) for cid, ch in s.channels.items()}
        spans = _spans_from_message_indexes(self.path, s.chunk_indexes)
        for cid, st in by_ch.items():
            n = s.statistics.channel_message_counts.get(cid, 0)
            if n and cid not in spans:
                return None  # unchunked or unindexed file: no per-topic times without a scan
            if n:
                st.count = n
                st.first_ns, st.last_ns = spans[cid]
        return _merge_by_topic(by_ch.values())

    def _max_record(self) -> int:
        return max(int(self.io_config.max_message_bytes), 1 << 20)

    def _raw_messages(self, topics: set[str]) -> Iterator[RawMessage]:
        sc = McapScanner(self.path, self.report, max_record_bytes=self._max_record())
        wanted: dict[int, tuple[str, str, Callable]] = {}
        ignored: set[int] = set()
        for rec in sc.records():
            if isinstance(rec, Channel):
                wanted.pop(rec.id, None)
                ignored.discard(rec.id)
                msgtype, fn, _why = self._decoders.for_channel(rec, sc.schemas.get(rec.schema_id))
                if fn is None:
                    ignored.add(rec.id)
                elif rec.topic in topics:
                    wanted[rec.id] = (rec.topic, msgtype, fn)
            elif isinstance(rec, _Msg):
                hit = wanted.get(rec.channel_id)
                if hit is not None:
                    topic, msgtype, fn = hit
                    yield RawMessage(topic, msgtype, rec.log_time, _bind(fn, rec.data),
                                     offset=rec.offset if rec.offset >= 0 else None)
                elif rec.channel_id in ignored:
                    self.report.skip("unsupported_encoding")
                elif rec.channel_id not in sc.channels:
                    self.report.skip("unknown_channel")

    def metadata(self) -> dict[str, dict]:
        """Every metadata record, by name, with JSON/YAML values parsed."""
        if self._metadata is None:
            s = self._summary
            if s is not None and s.metadata_indexes:
                self._metadata = _metadata_from_index(self.path, s.metadata_indexes)
            elif s is not None and s.statistics is not None and s.statistics.metadata_count == 0:
                self._metadata = {}
            else:
                self.scan()
        return dict(self._metadata or {})

    def _stored_calibration(self) -> dict:
        meta = self.metadata()
        cal: dict = {}
        for name in _CALIBRATION_NAMES:
            if name in meta:
                cal = merge_dicts(cal, meta[name])
        return cal


def _bind(fn: Callable, data) -> Callable[[], Any]:
    return lambda: fn(bytes(data) if isinstance(data, memoryview) else data)


def _merge_by_topic(stats) -> list[TopicStats]:
    """One entry per topic (a topic may be split over several channels)."""
    out: dict[str, TopicStats] = {}
    for st in stats:
        have = out.get(st.topic)
        if have is None:
            out[st.topic] = st
            continue
        if st.count:
            have.count += st.count
            have.first_ns = st.first_ns if have.first_ns is None else min(have.first_ns, st.first_ns)
            have.last_ns = st.last_ns if have.last_ns is None else max(have.last_ns, st.last_ns)
    return list(out.values())


def _spans_from_message_indexes(path: Path, chunk_indexes: list[ChunkIndex]) -> dict[int, tuple[int, int]]:
    """{channel: (first log time, last log time)} from the message indexes after each chunk."""
    spans: dict[int, tuple[int, int]] = {}
    with open(path, "rb") as f:
        for ci in chunk_indexes:
            if not ci.message_index_offsets:
                continue
            start = min(ci.message_index_offsets.values())
            f.seek(start)
            block = f.read(ci.message_index_length)
            p = 0
            while p + 9 <= len(block):
                op, length = _HDR.unpack_from(block, p)
                if op == Opcode.MESSAGE_INDEX:
                    mi = _parse(op, block[p + 9:p + 9 + length])
                    if mi.records:
                        ts = [t for t, _ in mi.records]
                        lo, hi = min(ts), max(ts)
                        old = spans.get(mi.channel_id)
                        spans[mi.channel_id] = (lo, hi) if old is None else (min(old[0], lo), max(old[1], hi))
                p += 9 + length
    return spans


def _metadata_from_index(path: Path, indexes: list[MetadataIndex]) -> dict[str, dict]:
    out: dict[str, dict] = {}
    with open(path, "rb") as f:
        for mi in indexes:
            f.seek(mi.offset)
            raw = f.read(mi.length)
            try:
                op, length = _HDR.unpack_from(raw, 0)
                rec = _parse(op, raw[9:9 + length])
            except Exception:  # noqa: BLE001 - a damaged metadata record is skipped
                log.warning("%s: metadata record %r at byte %d is damaged", path, mi.name, mi.offset)
                continue
            if isinstance(rec, Metadata):
                out[rec.name] = merge_dicts(out.get(rec.name, {}), parse_calibration_values(rec.metadata))
    return out


# ------------------------------------------------------------------------------------------
# Registry
# ------------------------------------------------------------------------------------------

def probe(path: Path) -> bool:
    """A file that starts with the MCAP magic (any suffix), or any `.mcap` file that is not a
    misnamed ROS1 bag (so a damaged header gets a precise error from the opener)."""
    p = Path(path)
    if not p.is_file():
        return False
    try:
        with open(p, "rb") as f:
            head = f.read(13)
    except OSError:
        return False
    return head[:8] == MAGIC or (p.suffix.lower() == ".mcap" and not head.startswith(b"#ROSBAG"))


def open_mcap(path: str | Path, **options) -> McapSource:
    return McapSource(path, **options)


def register_source() -> None:
    base.register("mcap", probe, open_mcap)


__all__ = ["McapSource", "McapScanner", "read_summary", "probe", "open_mcap", "register_source"]
