"""Machinery shared by the container sources (MCAP, ROS1 bag, ROS2 bag).

A container source only knows how to walk its file and hand out raw messages
(`RawMessage`: topic, type, log time, a zero-argument deserialiser). Everything else is here:

- `select_topics`: which topic plays which role (imu, lidar, camera, ground_truth), from the
  message types, overridden by the caller or by `IoConfig.*_topic`.
- `RecordPipeline`: deserialise -> `messages.decode_message` -> stamp checks -> time-order
  buffer -> start/end window. Per-message damage is skipped and counted, never raised.
- `TimeOrderBuffer`: sorts records by their own stamp within a bounded window (records are
  written in log-time order, but carry header stamps that may lag by a scan period), drops and
  counts what still arrives too late, skips duplicates (same topic, same stamp) and reports
  forward time jumps larger than `IoConfig.max_time_jump_s`.
- `ContainerSource`: the common `Source` implementation the three containers subclass.
- `fast_deserializer`: Livox CustomMsg (ROS1 or CDR bytes) -> points as a NumPy structured view.
- `parse_calibration_values`: JSON/YAML strings in metadata records -> Python values.

Damage counters used (DamageReport.skipped): undecodable, duplicate_stamp, out_of_order,
bad_stamp, unsupported_encoding, unknown_channel / unknown_connection, damaged_chunk (bytes
jumped over while re-synchronising are named in the error text). Time jumps lose nothing and are counted
under repaired["time_jump"] (DamageReport has no counter for notes), with a warning each.
"""
from __future__ import annotations

import dataclasses
import heapq
import json
import logging
import struct
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator

import numpy as np
import yaml

from ...config import IoConfig
from ...errors import DatasetError
from ...types import ROLES, Record, TopicInfo
from .base import DamageReport

log = logging.getLogger(__name__)

# Records are sorted by stamp within this window (s) behind the newest stamp seen: a LiDAR scan is
# stamped at its start but logged after its end (~0.1 s later), images may lag by a few frames.
REORDER_WINDOW_S = 0.5
# ... and never more than this many records are held (bounded memory whatever the stamps do).
REORDER_MAX_RECORDS = 20_000
# Detailed error lines per (topic, reason); further ones are only counted.
MAX_DETAILED_ERRORS = 5
# Time-jump warnings per topic; further jumps are only counted.
MAX_JUMP_WARNINGS = 5

_ROLE_TO_CONFIG = {"imu": "imu_topic", "lidar": "lidar_topic", "camera": "camera_topic",
                   "ground_truth": "ground_truth_topic"}


# ------------------------------------------------------------------------------------------
# Raw messages and topic listings
# ------------------------------------------------------------------------------------------

@dataclass
class RawMessage:
    """One message as the container stores it, not yet decoded.

    `deserialize()` returns the attribute-access message object (rosbags dataclass, mcap_ros2
    dynamic message, genpy message); it may raise anything on damaged bytes.
    """

    topic: str
    msgtype: str  # normalised ROS2 name, e.g. "sensor_msgs/msg/Imu"
    log_ns: int
    deserialize: Callable[[], Any]
    offset: int | None = None  # byte offset in the file, for error messages, when known


@dataclass
class TopicStats:
    """Mutable per-topic tally used while scanning a container (log times, ns)."""

    topic: str
    msgtype: str
    count: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    details: dict = dataclasses.field(default_factory=dict)

    def add(self, log_ns: int, n: int = 1) -> None:
        self.count += n
        self.first_ns = log_ns if self.first_ns is None else min(self.first_ns, log_ns)
        self.last_ns = log_ns if self.last_ns is None else max(self.last_ns, log_ns)


def _role_of(msgtype: str) -> str | None:
    from .. import messages  # noqa: PLC0415 - sources import the decoders lazily

    return messages.role_of(msgtype)


def normalize_type(msgtype: str) -> str:
    from .. import messages  # noqa: PLC0415

    return messages.normalize_type(msgtype)


def select_topics(stats: Iterable[TopicStats], *, roles: Iterable[str] | None = None,
                  overrides: dict[str, str] | None = None, io_config: IoConfig | None = None,
                  report: DamageReport | None = None) -> dict[str, str]:
    """Choose one topic per role; returns {role: topic}.

    Order of precedence: `overrides` (the opener's `topics=`), then `IoConfig.<role>_topic`,
    then detection from the message types. When several topics share a role, the one with the
    most messages wins, ties broken by name order (so /cam0 before /cam1), and a warning names
    the others and the config key that picks one explicitly. An override naming a topic that is
    absent, or whose type cannot play that role, raises `DatasetError`.
    """
    io_config = io_config or IoConfig()
    wanted = tuple(ROLES if roles is None else roles)
    for r in wanted:
        if r not in ROLES:
            raise DatasetError(f"unknown role {r!r}; roles are {', '.join(ROLES)}")
    by_topic = {s.topic: s for s in stats}
    chosen: dict[str, str] = {}
    for role in wanted:
        forced = (overrides or {}).get(role) or getattr(io_config, _ROLE_TO_CONFIG[role])
        if forced:
            chosen[role] = _check_forced(role, forced, by_topic)
            continue
        candidates = sorted((s for s in by_topic.values() if _role_of(s.msgtype) == role),
                            key=lambda s: (-s.count, s.topic))
        if not candidates:
            if roles is not None and report is not None:
                report.warn(f"no {role} topic found (topics: {', '.join(sorted(by_topic)) or 'none'})")
            continue
        chosen[role] = candidates[0].topic
        if len(candidates) > 1 and report is not None:
            others = ", ".join(c.topic for c in candidates[1:])
            report.warn(f"several {role} topics: using {candidates[0].topic} ({candidates[0].count} messages), "
                        f"ignoring {others}; set io.{_ROLE_TO_CONFIG[role]} to choose another")
    return chosen


def _check_forced(role: str, topic: str, by_topic: dict[str, TopicStats]) -> str:
    if topic not in by_topic:
        raise DatasetError(f"{role} topic {topic!r} is not in the recording; topics are: "
                           f"{', '.join(sorted(by_topic)) or 'none'} (fix io.{_ROLE_TO_CONFIG[role]})")
    have = _role_of(by_topic[topic].msgtype)
    if have != role:
        raise DatasetError(f"topic {topic!r} carries {by_topic[topic].msgtype}, which cannot be the {role} "
                           f"(it would be {have or 'ignored'}); fix io.{_ROLE_TO_CONFIG[role]}")
    return topic


def topic_infos(stats: Iterable[TopicStats], selected: dict[str, str]) -> list[TopicInfo]:
    """`TopicInfo` per topic, in name order; only the selected topic of each role carries it.

    A topic whose type has a role but that was not selected gets role None and
    `details["candidate_role"]`.
    """
    role_by_topic = {t: r for r, t in selected.items()}
    out = []
    for s in sorted(stats, key=lambda s: s.topic):
        details = dict(s.details)
        role = role_by_topic.get(s.topic)
        cand = _role_of(s.msgtype)
        if role is None and cand is not None:
            details["candidate_role"] = cand
        out.append(TopicInfo(topic=s.topic, msgtype=s.msgtype, count=s.count, role=role,
                             first_ns=s.first_ns, last_ns=s.last_ns, details=details))
    return out


# ------------------------------------------------------------------------------------------
# Damage bookkeeping with bounded error lists
# ------------------------------------------------------------------------------------------

class DamageLog:
    """Counts per-message damage in a `DamageReport` and keeps the error list short."""

    def __init__(self, report: DamageReport):
        self.report = report
        self._detailed: Counter = Counter()

    def skip(self, reason: str, topic: str, text: str) -> None:
        """Count one skipped message; the first few per (topic, reason) also get an error line."""
        self.report.skip(reason)
        key = (topic, reason)
        self._detailed[key] += 1
        n = self._detailed[key]
        if n <= MAX_DETAILED_ERRORS:
            self.report.error(f"{topic}: {text}")
        elif n == MAX_DETAILED_ERRORS + 1:
            self.report.error(f"{topic}: more {reason} messages; only counted from here on")

    def note(self, reason: str, n: int = 1) -> None:
        """Count an event that loses nothing (e.g. a time jump): `report.note` when the report has
        one, else it goes with the repairs so it still shows in `as_dict()`."""
        note = getattr(self.report, "note", None)
        if callable(note):
            note(reason, n)
        else:
            self.report.repair(reason, n)


# ------------------------------------------------------------------------------------------
# Time ordering
# ------------------------------------------------------------------------------------------

class TimeOrderBuffer:
    """Re-orders records by `stamp_ns` within a bounded window; see the module docstring.

    `push(record)` returns the records that can be released (stamp at least `window_ns` behind
    the newest stamp, or the oldest ones once more than `max_records` are held); `flush()`
    returns the rest. Released stamps never decrease. A record older than the last released
    one is dropped as "out_of_order"; one with the same topic and stamp as a record already
    held or just released is dropped as "duplicate_stamp".
    """

    def __init__(self, damage: DamageLog, *, window_ns: int, max_records: int = REORDER_MAX_RECORDS,
                 max_jump_ns: int | None = None):
        self.damage = damage
        self.window_ns = int(window_ns)
        self.max_records = int(max_records)
        self.max_jump_ns = max_jump_ns
        self._heap: list[tuple[int, int, Record]] = []
        self._seq = 0
        self._newest_ns: int | None = None
        self._released_ns: int | None = None
        # per topic: stamps held or equal to the last release (a set, and a heap to evict them)
        self._stamps: dict[str, set[int]] = {}
        self._stamp_heaps: dict[str, list[int]] = {}
        self._topic_max_ns: dict[str, int] = {}
        self._jumps: Counter = Counter()

    def push(self, rec: Record) -> list[Record]:
        t, topic = rec.stamp_ns, rec.topic
        seen = self._stamps.setdefault(topic, set())
        if t in seen:
            self.damage.skip("duplicate_stamp", topic, f"duplicate stamp {t} ns skipped")
            return []
        if self._released_ns is not None and t < self._released_ns:
            lag_s = (self._released_ns - t) * 1e-9
            self.damage.skip("out_of_order", topic,
                             f"message stamped {t} ns arrived {lag_s:.3f} s after newer data was released; skipped "
                             "(if a whole topic is affected, its stamps are in another clock than the others)")
            return []
        self._check_jump(topic, t)
        seen.add(t)
        heapq.heappush(self._stamp_heaps.setdefault(topic, []), t)
        heapq.heappush(self._heap, (t, self._seq, rec))
        self._seq += 1
        self._newest_ns = t if self._newest_ns is None else max(self._newest_ns, t)
        return self._release(self._newest_ns - self.window_ns)

    def flush(self) -> list[Record]:
        out = self._release(None)
        for topic, n in self._jumps.items():
            if n > MAX_JUMP_WARNINGS:
                self.damage.report.warn(f"{n} time jumps on {topic} in total")
        return out

    def _check_jump(self, topic: str, t: int) -> None:
        prev = self._topic_max_ns.get(topic)
        if prev is None or t > prev:
            self._topic_max_ns[topic] = t
        if prev is None or self.max_jump_ns is None or t - prev <= self.max_jump_ns:
            return
        self.damage.note("time_jump")
        self._jumps[topic] += 1
        if self._jumps[topic] <= MAX_JUMP_WARNINGS:
            self.damage.report.warn(f"time jump of {(t - prev) * 1e-9:.3f} s on {topic} "
                                    f"(from {prev} ns to {t} ns)")

    def _forget_before(self, t: int) -> None:
        """Stamps below the release point can no longer be accepted anyway: stop tracking them."""
        for topic, h in self._stamp_heaps.items():
            seen = self._stamps[topic]
            while h and h[0] < t:
                seen.discard(heapq.heappop(h))

    def _release(self, upto_ns: int | None) -> list[Record]:
        out: list[Record] = []
        heap = self._heap
        while heap and (upto_ns is None or heap[0][0] <= upto_ns or len(heap) > self.max_records):
            t, _, rec = heapq.heappop(heap)
            if self._released_ns is None or t > self._released_ns:
                self._forget_before(t)
            self._released_ns = t
            out.append(rec)
        return out


# ------------------------------------------------------------------------------------------
# Decoding pipeline
# ------------------------------------------------------------------------------------------

class RecordPipeline:
    """Raw messages of the selected topics -> records in time order (see module docstring)."""

    def __init__(self, report: DamageReport, io_config: IoConfig, *, start_s: float | None = None,
                 end_s: float | None = None, reorder_window_s: float = REORDER_WINDOW_S):
        from ..messages import DecodeContext  # noqa: PLC0415

        self.report = report
        self.io_config = io_config
        self.damage = DamageLog(report)
        self.ctx = DecodeContext(io_config=io_config, report=report)
        self.start_s = start_s
        self.end_s = end_s
        self.buffer = TimeOrderBuffer(self.damage, window_ns=int(reorder_window_s * 1e9),
                                      max_jump_ns=int(io_config.max_time_jump_s * 1e9))
        self._first_ns: int | None = None
        self._done = False

    def run(self, raw: Iterable[RawMessage]) -> Iterator[Record]:
        """Yield decoded records in stamp order; stops early once past `end_s`."""
        for msg in raw:
            rec = self.decode(msg)
            if rec is None:
                continue
            yield from self._window(self.buffer.push(rec))
            if self._done:
                return
        yield from self._window(self.buffer.flush())

    def decode(self, msg: RawMessage) -> Record | None:
        """One raw message -> record, or None (ignored type or damage, counted)."""
        from ..messages import decode_message  # noqa: PLC0415
        from ...errors import DecodeError  # noqa: PLC0415

        where = f" at byte {msg.offset}" if msg.offset is not None else ""
        try:
            obj = msg.deserialize()
        except Exception as exc:  # noqa: BLE001 - any failure of a third-party deserialiser is damage
            self.damage.skip("undecodable", msg.topic, f"message logged at {msg.log_ns} ns{where} cannot be "
                             f"deserialised as {msg.msgtype}: {type(exc).__name__}: {exc}")
            return None
        try:
            rec = decode_message(msg.msgtype, obj, msg.topic, ctx=self.ctx)
        except DecodeError as exc:
            self.damage.skip("undecodable", msg.topic, f"message logged at {msg.log_ns} ns{where}: {exc}")
            return None
        except (ValueError, TypeError, AttributeError, IndexError, KeyError, OverflowError) as exc:
            # malformed content the decoder did not anticipate: still per-message damage
            self.damage.skip("undecodable", msg.topic, f"message logged at {msg.log_ns} ns{where} is malformed: "
                             f"{type(exc).__name__}: {exc}")
            return None
        if rec is None:
            return None
        return self._check_stamp(rec, msg)

    def _check_stamp(self, rec: Record, msg: RawMessage) -> Record | None:
        if rec.stamp_ns < 0:
            self.damage.skip("bad_stamp", msg.topic, f"negative stamp {rec.stamp_ns} ns skipped")
            return None
        if rec.stamp_ns == 0 and msg.log_ns > 0:
            # a driver that leaves header.stamp empty: the log time is the best we have
            self.report.repair("zero_stamp_replaced_by_log_time")
            self.report.warn(f"{msg.topic}: messages with header stamp 0; using their log time instead")
            rec = dataclasses.replace(rec, stamp_ns=msg.log_ns)
        if not rec.topic:
            rec = dataclasses.replace(rec, topic=msg.topic)
        return rec

    def _window(self, recs: list[Record]) -> Iterator[Record]:
        for rec in recs:
            if self._first_ns is None:
                self._first_ns = rec.stamp_ns
            rel_s = (rec.stamp_ns - self._first_ns) * 1e-9
            if self.start_s is not None and rel_s < self.start_s:
                continue
            if self.end_s is not None and rel_s > self.end_s:
                self._done = True
                return
            yield rec


# ------------------------------------------------------------------------------------------
# Fast deserialisation of Livox CustomMsg (NumPy views instead of one object per point)
# ------------------------------------------------------------------------------------------

# One CustomPoint as serialised: ROS1 packs it in 19 bytes; CDR aligns each point's u32 to 4 bytes,
# so consecutive points are 20 bytes apart (the last one may lack its padding byte).
_LIVOX_FIELDS = [("offset_time", "<u4"), ("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("reflectivity", "u1"),
                 ("tag", "u1"), ("line", "u1")]
LIVOX_ROS1_DTYPE = np.dtype(_LIVOX_FIELDS)
LIVOX_CDR_DTYPE = np.dtype({"names": [n for n, _ in _LIVOX_FIELDS], "formats": [f for _, f in _LIVOX_FIELDS],
                            "offsets": [0, 4, 8, 12, 16, 17, 18], "itemsize": 20})
_LIVOX_TYPES = ("livox_ros_driver/msg/CustomMsg", "livox_ros_driver2/msg/CustomMsg")
_layout_cache: dict[tuple[str, str], bool] = {}


def fast_deserializer(msgtype: str, encoding: str, msgdef_text: str) -> Callable[[bytes], Any] | None:
    """A NumPy deserialiser for Livox CustomMsg ("ros1" or "cdr" encoding) when the stored message
    definition has exactly the public layout; None otherwise (use the generic deserialiser).

    The generic ones build one Python object per point (~0.1 s for a 24 000-point Avia scan); this
    one returns an attribute object whose `points` is a structured array (a view of the bytes),
    which `messages.decode_message` accepts as it is.
    """
    if msgtype not in _LIVOX_TYPES or encoding not in ("ros1", "cdr"):
        return None
    key = (msgtype, msgdef_text)
    if key not in _layout_cache:
        _layout_cache[key] = _livox_layout_matches(msgtype, msgdef_text)
    if not _layout_cache[key]:
        return None
    return _livox_ros1 if encoding == "ros1" else _livox_cdr


def _livox_layout_matches(msgtype: str, text: str) -> bool:
    from rosbags.typesys import get_types_from_msg  # noqa: PLC0415

    from ..schemas import livox_types  # noqa: PLC0415

    ref = livox_types()
    point = msgtype.replace("CustomMsg", "CustomPoint")
    try:
        got = get_types_from_msg(text, msgtype)
    except Exception:  # noqa: BLE001 - an unparsable definition: let the generic path report it
        return False
    return got.get(msgtype) == ref[msgtype] and got.get(point) == ref[point]


def _ns(**kw):
    from types import SimpleNamespace  # noqa: PLC0415

    return SimpleNamespace(**kw)


def _livox_ros1(data: bytes) -> Any:
    """ROS1: Header (seq u32, stamp u32 sec + u32 nsec, frame_id), timebase u64, point_num u32,
    lidar_id u8, rsvd u8[3], points (u32 count + count x 19 bytes)."""
    buf = memoryview(data)
    seq, sec, nsec, flen = struct.unpack_from("<IIII", buf, 0)
    p = 16 + flen
    timebase, point_num, lidar_id = struct.unpack_from("<QIB", buf, p)
    p += 8 + 4 + 1 + 3
    (n,) = struct.unpack_from("<I", buf, p)
    p += 4
    if p + n * LIVOX_ROS1_DTYPE.itemsize != len(buf):
        raise ValueError(f"CustomMsg of {len(buf)} bytes cannot hold {n} points after a {p}-byte head")
    pts = np.frombuffer(buf, LIVOX_ROS1_DTYPE, count=n, offset=p)
    header = _ns(seq=seq, stamp=_ns(sec=sec, nanosec=nsec), frame_id=bytes(buf[16:16 + flen]).decode(errors="replace"))
    return _ns(header=header, timebase=timebase, point_num=point_num, lidar_id=lidar_id, points=pts)


def _livox_cdr(data: bytes) -> Any:
    """CDR (little endian): 4-byte encapsulation, then Header (i32 sec, u32 nanosec, string),
    timebase u64 (8-aligned), point_num u32, lidar_id u8, rsvd u8[3], points (u32 count, points
    20 bytes apart). Alignment is relative to the byte after the encapsulation header."""
    buf = memoryview(data)
    if len(buf) < 4 or bytes(buf[:2]) != b"\x00\x01":
        raise ValueError("not little-endian CDR")
    body = buf[4:]
    sec, nsec, slen = struct.unpack_from("<iII", body, 0)
    p = 12 + slen
    p += -p % 8
    timebase, point_num, lidar_id = struct.unpack_from("<QIB", body, p)
    p += 8 + 4 + 1 + 3
    p += -p % 4
    (n,) = struct.unpack_from("<I", body, p)
    p += 4
    rest = len(body) - p
    if n and not (n * 20 - 1 <= rest <= n * 20 + 3) or (not n and rest > 3):
        raise ValueError(f"CustomMsg of {len(buf)} bytes cannot hold {n} points after a {p}-byte head")
    raw = bytes(body[p:p + n * 20]).ljust(n * 20, b"\x00")
    pts = np.frombuffer(raw, LIVOX_CDR_DTYPE, count=n)
    frame = bytes(body[12:12 + max(slen - 1, 0)]).decode(errors="replace")
    header = _ns(stamp=_ns(sec=sec, nanosec=nsec), frame_id=frame)
    return _ns(header=header, timebase=timebase, point_num=point_num, lidar_id=lidar_id, points=pts)


# ------------------------------------------------------------------------------------------
# Calibration values stored as strings
# ------------------------------------------------------------------------------------------

def parse_value(text: str) -> Any:
    """A metadata string -> JSON/YAML value when it looks like one, else the string itself."""
    s = text.strip()
    if not s:
        return text
    if s[0] in "[{\"" or s in ("true", "false", "null") or _looks_numeric(s):
        try:
            return json.loads(s)
        except ValueError:
            pass
    if "\n" in s or ": " in s or s.startswith("%YAML"):
        try:
            val = yaml.safe_load(s)
        except yaml.YAMLError:
            return text
        if isinstance(val, (dict, list)):
            return val
    return text


def _looks_numeric(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def parse_calibration_values(data: dict[str, str]) -> dict:
    """Metadata key/values -> calibration dict. Values are parsed with `parse_value`; a record
    holding the whole calibration under one key ("json", "yaml", "data", "calibration") is
    unwrapped."""
    parsed = {k: parse_value(v) for k, v in data.items()}
    if len(parsed) == 1:
        (key, val), = parsed.items()
        if key in ("json", "yaml", "data", "calibration", "value") and isinstance(val, dict):
            return val
    return parsed


def merge_dicts(base: dict, extra: dict) -> dict:
    """Recursive merge; `extra` wins on conflicts."""
    out = dict(base)
    for k, v in extra.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge_dicts(out[k], v)
        else:
            out[k] = v
    return out


# ------------------------------------------------------------------------------------------
# The common Source implementation
# ------------------------------------------------------------------------------------------

class ContainerSource:
    """Base of the MCAP and bag sources. Subclasses provide:

    - `_scan_stats() -> list[TopicStats]` (fast path from an index when there is one),
    - `_raw_messages(topics: set[str]) -> Iterator[RawMessage]` in file/log order,
    - optionally `_stored_calibration() -> dict` and `close()`.
    """

    kind = "container"

    def __init__(self, path: str | Path, *, io_config: IoConfig | None = None,
                 roles: tuple[str, ...] | None = None, topics: dict[str, str] | None = None,
                 start_s: float | None = None, end_s: float | None = None,
                 reorder_window_s: float = REORDER_WINDOW_S):
        self.path = Path(path)
        self.io_config = io_config or IoConfig()
        self.report = DamageReport()
        self._roles = roles
        self._overrides = dict(topics or {})
        self._start_s = start_s
        self._end_s = end_s
        self._reorder_window_s = reorder_window_s
        self._stats: list[TopicStats] | None = None
        self._selected: dict[str, str] | None = None
        self._calibration: dict | None = None

    def _check_overrides(self) -> None:
        """Called by subclasses once they can list topics: a bad topic override fails at open."""
        if self._overrides or any(getattr(self.io_config, k) for k in _ROLE_TO_CONFIG.values()):
            self.selected_topics()

    # -- Source protocol -------------------------------------------------------------------
    def topics(self) -> list[TopicInfo]:
        return topic_infos(self._get_stats(), self.selected_topics())

    def selected_topics(self) -> dict[str, str]:
        """{role: topic} for the roles this source yields."""
        if self._selected is None:
            self._selected = select_topics(self._get_stats(), roles=self._roles, overrides=self._overrides,
                                           io_config=self.io_config, report=self.report)
        return dict(self._selected)

    def calibration(self) -> dict:
        if self._calibration is None:
            cal = dict(self._stored_calibration())
            sel = self.selected_topics()
            if sel and "topics" not in cal:
                cal["topics"] = dict(sel)
            self._calibration = cal
        return dict(self._calibration)

    def __iter__(self) -> Iterator[Record]:
        wanted = self._wanted_topics()
        pipe = RecordPipeline(self.report, self.io_config, start_s=self._start_s, end_s=self._end_s,
                              reorder_window_s=self._reorder_window_s)
        raw = self._raw_messages(wanted) if wanted else iter(())
        try:
            yield from pipe.run(raw)
        finally:
            close = getattr(raw, "close", None)
            if close is not None:
                close()

    def _wanted_topics(self) -> set[str]:
        """The selected topics, plus the simulator's true-bias topic beside the ground truth
        (`<gt>/bias`, absorbed by the decoder into the poses)."""
        from ..messages import bias_topic_for  # noqa: PLC0415

        sel = self.selected_topics()
        wanted = set(sel.values())
        gt = sel.get("ground_truth")
        if gt is not None:
            bias = bias_topic_for(gt)
            if any(s.topic == bias for s in self._get_stats()):
                wanted.add(bias)
        return wanted

    def records_of(self, topic: str, limit: int) -> list[Record]:
        """Up to `limit` decoded records of one topic (any topic with a decodable type), in file
        order, without the time-order buffer; damage goes to this source's report. For inspect."""
        return self._take(topic, limit, RecordPipeline(self.report, self.io_config).decode)

    def raw_of(self, topic: str, limit: int) -> list[Any]:
        """Up to `limit` deserialised (not decoded) messages of one topic; undeserialisable ones are
        skipped. For inspect (e.g. to read PointCloud2 field lists)."""
        def deserialize(msg):
            try:
                return msg.deserialize()
            except Exception:  # noqa: BLE001 - counted by the decoding pass, not here
                return None

        return self._take(topic, limit, deserialize)

    def _take(self, topic: str, limit: int, convert: Callable[[Any], Any]) -> list[Any]:
        """The first `limit` non-None `convert(msg)` of one topic's raw messages, file order."""
        out: list[Any] = []
        raw = self._raw_messages({topic})
        try:
            for msg in raw:
                item = convert(msg)
                if item is not None:
                    out.append(item)
                    if len(out) >= limit:
                        break
        finally:
            close = getattr(raw, "close", None)
            if close is not None:
                close()
        return out

    def close(self) -> None:  # subclasses release handles
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    # -- hooks ---------------------------------------------------------------------------
    def _get_stats(self) -> list[TopicStats]:
        if self._stats is None:
            self._stats = self._scan_stats()
        return self._stats

    def _scan_stats(self) -> list[TopicStats]:
        raise NotImplementedError

    def _raw_messages(self, topics: set[str]) -> Iterator[RawMessage]:
        raise NotImplementedError

    def _stored_calibration(self) -> dict:
        return {}

    def __repr__(self) -> str:
        return f"{type(self).__name__}({str(self.path)!r})"


class ResyncMixin:
    """Skipping damage in a record stream: the scanners (MCAP, ROS1 bag) supply `report`,
    `_find_record(f, start) -> offset | None` (next plausible record) and `_cut_short(pos, why)`."""

    def _resync(self, f, pos: int, why: str) -> int | None:
        """Offset of the next readable record after damage at `pos`, or None (reported either way)."""
        nxt = self._find_record(f, pos + 1)
        if nxt is None:
            self.report.error(f"damaged record at byte {pos} ({why}); nothing readable after it")
            self._cut_short(pos, why)
            return None
        self.report.error(f"damaged record at byte {pos} ({why}); skipped {nxt - pos} bytes to byte {nxt}")
        return nxt
