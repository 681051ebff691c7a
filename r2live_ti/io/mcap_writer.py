"""Ros2McapWriter: records (or raw ROS2 message dicts) -> a ROS2-profile MCAP file (CDR encoding)
that plain `mcap` + `mcap_ros2` (and Foxglove, rosbags, ros2 bag) read.

- Byte-identical output for identical input: the header's library string is the fixed
  `LIBRARY`, log/publish times are the record stamps, sequence numbers count per topic, metadata
  keys are sorted; nothing reads the wall clock.
- Atomic: data goes to `<path>.tmp`, which `close()` renames onto `path`; leaving the `with`
  block by an exception (or calling `abort()`) deletes the temporary file instead, so a partial
  recording never appears under the final name.
- Compression: "zstd" (default), "lz4" or None. If the requested codec's Python package is
  missing, the writer falls back (zstd -> lz4 -> none), logs a warning and records the codec
  actually used in `self.compression`.
- Metadata convention: `add_json_metadata(name, obj)` stores one MCAP metadata record `name`
  with the single key "json" holding `json.dumps(obj, sort_keys=True)`; `read_json_metadata`
  reverses it. The simulator writes "calibration" (the calibration dict of common.md), "simulation"
  and "faults" this way.
- Ground truth with true biases (`PoseStamped` with gyro_bias/accel_bias): `write` also writes
  `<topic>/bias` (geometry_msgs/msg/TwistStamped, see messages.py) just before the pose.
"""
from __future__ import annotations

import json
import logging
import os
from pathlib import Path

from mcap import writer as _mcap_writer
from mcap.well_known import SchemaEncoding

from .messages import BiasSample, encode_record, bias_topic_for, normalize_type
from .schemas import msgdef
from ..types import PoseStamped

log = logging.getLogger(__name__)

LIBRARY = "r2live_ti"
METADATA_JSON_KEY = "json"
_CODECS = {"zstd": "ZSTD", "lz4": "LZ4", None: "NONE", "none": "NONE"}


def available_compression() -> list[str]:
    """Codecs the installed mcap can write ("zstd", "lz4"; none is always possible)."""
    out = []
    if getattr(_mcap_writer, "zstandard", None) is not None:
        out.append("zstd")
    if getattr(_mcap_writer, "lz4", None) is not None:
        out.append("lz4")
    return out


def _resolve_compression(requested: str | None) -> str | None:
    if requested not in _CODECS:
        raise ValueError(f"compression must be 'zstd', 'lz4' or None, got {requested!r}")
    requested = None if requested == "none" else requested
    have = available_compression()
    if requested is None or requested in have:
        return requested
    fallback = next((c for c in ("zstd", "lz4") if c in have), None)
    log.warning("MCAP compression %r unavailable (Python package missing); writing %s instead",
                requested, fallback or "uncompressed chunks")
    return fallback


def read_json_metadata(data: dict) -> object:
    """The object stored by `add_json_metadata` (from an MCAP metadata record's dict)."""
    return json.loads(data[METADATA_JSON_KEY])


class Ros2McapWriter:
    """Write records as ROS2 CDR messages into an MCAP file (module docstring)."""

    def __init__(self, path, *, compression: str | None = "zstd", chunk_size: int = 1024 * 1024,
                 image_format: str | None = None):
        self.path = Path(path)
        self.tmp_path = self.path.with_name(self.path.name + ".tmp")
        self.compression = _resolve_compression(compression)
        self.image_format = image_format  # None (raw Image) or "jpeg"/"png" for CameraFrames
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._stream = open(self.tmp_path, "wb")
        self._writer = _mcap_writer.Writer(self._stream, chunk_size=int(chunk_size),
                                           compression=getattr(_mcap_writer.CompressionType, _CODECS[self.compression]))
        self._writer.start(profile="ros2", library=LIBRARY)
        self._schemas: dict[str, tuple[int, object]] = {}  # ros2 type -> (schema id, encoder)
        self._channels: dict[str, tuple[int, str]] = {}  # topic -> (channel id, ros2 type)
        self._sequence: dict[str, int] = {}
        self.message_count = 0
        self._closed = False

    # -- context manager ------------------------------------------------------------------
    def __enter__(self) -> "Ros2McapWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # -- writing --------------------------------------------------------------------------
    def write(self, topic: str, record, frame_id: str = "", *, image_format: str | None = None) -> None:
        """Encode a record (messages.encode_record) and write it with log_time = its stamp."""
        if isinstance(record, PoseStamped) and record.gyro_bias is not None and record.accel_bias is not None:
            bias = BiasSample(record.stamp_ns, record.gyro_bias, record.accel_bias)
            self.write_raw(bias_topic_for(topic), *encode_record(bias, frame_id), record.stamp_ns)
        fmt = image_format if image_format is not None else self.image_format
        ros2_type, msg = encode_record(record, frame_id, image_format=fmt)
        self.write_raw(topic, ros2_type, msg, int(msg["header"]["stamp"]["sec"]) * 1_000_000_000
                       + int(msg["header"]["stamp"]["nanosec"]))

    def write_raw(self, topic: str, ros2_type: str, msg_dict: dict, stamp_ns: int) -> None:
        """Write a message dict of a ROS2 type (any type rosbags or our schemas define)."""
        self._check_open()
        stamp_ns = int(stamp_ns)
        if stamp_ns < 0:
            raise ValueError(f"{topic}: MCAP log times are unsigned; stamp {stamp_ns} ns is negative")
        ros2_type = normalize_type(ros2_type)
        schema_id, encoder = self._schema(ros2_type)
        channel = self._channels.get(topic)
        if channel is None:
            cid = self._writer.register_channel(topic=topic, message_encoding="cdr", schema_id=schema_id)
            channel = self._channels[topic] = (cid, ros2_type)
        elif channel[1] != ros2_type:
            raise ValueError(f"topic {topic} already carries {channel[1]}; cannot also write {ros2_type}")
        seq = self._sequence.get(topic, 0)
        self._sequence[topic] = seq + 1
        self._writer.add_message(channel_id=channel[0], log_time=stamp_ns, publish_time=stamp_ns,
                                 sequence=seq, data=encoder(msg_dict))
        self.message_count += 1

    def _schema(self, ros2_type: str):
        entry = self._schemas.get(ros2_type)
        if entry is None:
            from mcap_ros2._dynamic import serialize_dynamic  # noqa: PLC0415 - the encoder mcap_ros2's Writer uses

            text = msgdef(ros2_type, ros_version=2)
            schema_id = self._writer.register_schema(ros2_type, SchemaEncoding.ROS2, text.encode())
            entry = self._schemas[ros2_type] = (schema_id, serialize_dynamic(ros2_type, text)[ros2_type])
        return entry

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """An MCAP metadata record (string keys and values; written in sorted key order)."""
        self._check_open()
        bad = [k for k, v in data.items() if not isinstance(k, str) or not isinstance(v, str)]
        if bad:
            raise TypeError(f"metadata {name!r}: keys and values must be str (offending keys: {bad}); "
                            "use add_json_metadata for structured data")
        self._writer.add_metadata(name, {k: data[k] for k in sorted(data)})

    def add_json_metadata(self, name: str, obj) -> None:
        """Store a JSON-serialisable object as metadata `name` = {"json": <json text>}."""
        self.add_metadata(name, {METADATA_JSON_KEY: json.dumps(obj, sort_keys=True, separators=(",", ":"))})

    # -- finishing ------------------------------------------------------------------------
    def close(self) -> None:
        """Finish the file and move it onto `path` atomically. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
            self._stream.flush()
            os.fsync(self._stream.fileno())
        finally:
            self._stream.close()
        os.replace(self.tmp_path, self.path)

    def abort(self) -> None:
        """Discard everything written; `path` is left untouched."""
        if self._closed:
            return
        self._closed = True
        self._stream.close()
        try:
            os.remove(self.tmp_path)
        except FileNotFoundError:
            pass

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: writer is closed")


__all__ = ["Ros2McapWriter", "LIBRARY", "METADATA_JSON_KEY", "available_compression", "read_json_metadata"]
