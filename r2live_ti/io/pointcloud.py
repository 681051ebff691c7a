"""sensor_msgs/PointCloud2 decoding into `LidarScan`: field layout, per-point time detection,
azimuth time synthesis, and the point filter shared with the Livox decoder.

Layout: `fields` (name, offset, datatype 1..8, count), `point_step`, `row_step`, `is_bigendian`,
`height` x `width` are turned into one NumPy structured dtype read straight from the message
bytes (strided over rows), so no per-point Python code runs.

Per-point time (seconds relative to the header stamp), first matching field wins, in the order of
`TIME_FIELD_NAMES`:

| field          | typical sensor                        | type | read as                    |
|----------------|---------------------------------------|------|----------------------------|
| `t`            | Ouster                                | u32  | ns relative                |
| `offset_time`  | Livox (livox_ros_driver2 PointCloud2) | u32  | ns relative                |
| `time_offset`  | generic                               | any  | relative                   |
| `time`         | Velodyne                              | f32  | s relative (may be < 0)    |
| `timestamp`    | Hesai, RoboSense, Livox driver2       | f64  | absolute s (or absolute ns)|
| `time_stamp`   | generic                               | any  | absolute or relative       |

The unit and absolute/relative reading are not trusted blindly: for each field there is an ordered
list of candidate readings (integer fields: ns, then us; float fields: s, then ns; relative or
absolute first depending on the name) and the first whose median offset lies within
`MAX_PLAUSIBLE_OFFSET_S` of the header stamp, with a spread of at most `MAX_PLAUSIBLE_SPAN_S`, is
used. The choice is cached per topic and re-checked on every scan.

Stamp rule: the scan keeps the header stamp, unless some (kept) point lies before it (Velodyne's
`time` is negative when the driver stamps the end of the sweep); then `stamp_ns` moves to the
earliest point (rounded to the ns) and every offset is shifted so that the earliest is 0 (offsets
are clipped at 0, so absolute point times are preserved to within 1 ns); the move is counted as
`repaired["lidar_stamp_moved_to_first_point"]`.

No usable time field (none, one constant over a scan of >= 100 points, or values that fit no
reading): offsets are synthesised from the azimuth (spinning LiDAR: each ring, or the whole cloud
without a ring field, sweeps 2*pi in `sweep_s` seconds starting at its first stored point, in the
rotation direction the stored order shows, clockwise on a tie), `time_synthesised=True` and the
report warns (with "no per-point time" when the field is absent).

Dropped points (counted in `report.repaired`): non-finite x/y/z ("nan_points_dropped"), exact
zeros ("zero_range_points_dropped"), range outside [lidar_min_range_m, lidar_max_range_m]
("out_of_range_points_dropped"), non-finite time ("nan_time_points_dropped").
"""
from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from ..config import IoConfig
from ..errors import DecodeError
from ..types import LidarScan

log = logging.getLogger(__name__)

# sensor_msgs/PointField datatype codes -> NumPy base type
POINTFIELD_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
DATATYPE_NAMES = {1: "int8", 2: "uint8", 3: "int16", 4: "uint16", 5: "int32", 6: "uint32",
                  7: "float32", 8: "float64"}

TIME_FIELD_NAMES = ("t", "offset_time", "time_offset", "time", "timestamp", "time_stamp")
_ABSOLUTE_FIRST = ("timestamp", "time_stamp")
INTENSITY_FIELD_NAMES = ("intensity", "reflectivity")
RING_FIELD_NAMES = ("ring", "line", "channel")

MAX_PLAUSIBLE_OFFSET_S = 1.0  # |median point time - header stamp| above this = wrong reading
MAX_PLAUSIBLE_SPAN_S = 2.0  # a sweep longer than this = wrong reading
DEFAULT_SWEEP_S = 0.1  # spinning LiDAR revolution time assumed when synthesising (10 Hz)
MIN_POINTS_FOR_CONSTANT_TIME_CHECK = 100  # a time field constant over this many points carries no time


@dataclass(frozen=True)
class PointFieldSpec:
    """One entry of PointCloud2.fields."""

    name: str
    offset: int  # bytes from the start of the point
    datatype: int  # 1..8 (sensor_msgs/PointField constants)
    count: int

    @property
    def itemsize(self) -> int:
        return np.dtype(POINTFIELD_DTYPES[self.datatype]).itemsize if self.datatype in POINTFIELD_DTYPES else 0

    @property
    def is_float(self) -> bool:
        return self.datatype in (7, 8)


@dataclass(frozen=True)
class TimeRule:
    """How one time field maps to seconds relative to the header stamp."""

    field: str
    absolute: bool  # value is a time in the recording clock (else relative to the header stamp)
    scale_s: float  # seconds per unit of the field (1.0, 1e-6 or 1e-9)

    def describe(self) -> str:
        unit = {1.0: "s", 1e-6: "us", 1e-9: "ns"}.get(self.scale_s, f"x{self.scale_s:g} s")
        return f"{self.field}: {'absolute' if self.absolute else 'relative'} {unit}"


@dataclass(frozen=True)
class CloudLayout:
    """The parsed, validated layout of one PointCloud2 field list (cacheable per topic)."""

    fields: tuple[PointFieldSpec, ...]
    point_step: int
    bigendian: bool
    dtype: np.dtype  # structured dtype of the used fields, itemsize = point_step
    time_field: PointFieldSpec | None
    intensity_field: str | None
    ring_field: str | None


def _attr(obj, name, default=None):
    if isinstance(obj, dict):
        return obj.get(name, default)
    return getattr(obj, name, default)


def parse_fields(fields) -> tuple[PointFieldSpec, ...]:
    """PointCloud2.fields (attribute objects or dicts) as PointFieldSpec tuples."""
    out = []
    for f in fields or ():
        try:
            count = int(_attr(f, "count", 1))
            out.append(PointFieldSpec(str(_attr(f, "name")), int(_attr(f, "offset")), int(_attr(f, "datatype")),
                                      count if count > 0 else 1))  # some publishers write count 0 for scalars
        except (TypeError, ValueError) as exc:
            raise DecodeError(f"PointCloud2 field entry {f!r} is malformed ({exc})") from exc
    return tuple(out)


def _pick(by_name: dict, names) -> PointFieldSpec | None:
    for n in names:
        spec = by_name.get(n)
        if spec is not None and spec.datatype in POINTFIELD_DTYPES and spec.count == 1:
            return spec
    return None


def make_layout(fields, point_step: int, bigendian: bool) -> CloudLayout:
    """Validate the field list and build the structured dtype of the fields we read."""
    specs = parse_fields(fields)
    by_name = {}
    for s in specs:
        by_name.setdefault(s.name, s)
    for axis in ("x", "y", "z"):
        s = by_name.get(axis)
        if s is None:
            raise DecodeError(f"PointCloud2 has no '{axis}' field (fields: {[f.name for f in specs]})")
        if s.datatype not in POINTFIELD_DTYPES or s.count != 1:
            raise DecodeError(f"PointCloud2 field '{axis}' has datatype {s.datatype} count {s.count}; "
                              "expected one number of type 1..8")
    used = [by_name["x"], by_name["y"], by_name["z"]]
    time_f = _pick(by_name, TIME_FIELD_NAMES)
    inten = _pick(by_name, INTENSITY_FIELD_NAMES)
    ring = _pick(by_name, RING_FIELD_NAMES)
    used += [s for s in (time_f, inten, ring) if s is not None]
    for s in used:
        if s.offset < 0 or s.offset + s.itemsize * s.count > point_step:
            raise DecodeError(f"PointCloud2 field '{s.name}' (offset {s.offset}, {s.itemsize * s.count} bytes) "
                              f"runs past point_step {point_step}")
    order = ">" if bigendian else "<"
    dtype = np.dtype({"names": [s.name for s in used],
                      "formats": [order + POINTFIELD_DTYPES[s.datatype] for s in used],
                      "offsets": [s.offset for s in used], "itemsize": point_step})
    return CloudLayout(specs, point_step, bool(bigendian), dtype, time_f,
                       inten.name if inten else None, ring.name if ring else None)


def _as_buffer(data) -> np.ndarray:
    if isinstance(data, np.ndarray):
        return np.ascontiguousarray(data).view(np.uint8).reshape(-1)
    if isinstance(data, (bytes, bytearray, memoryview)):
        return np.frombuffer(data, np.uint8)
    try:
        return np.asarray(data, dtype=np.uint8).reshape(-1)
    except (TypeError, ValueError) as exc:
        raise DecodeError(f"PointCloud2 data of type {type(data).__name__} is not a byte buffer") from exc


def read_points(msg, layout: CloudLayout, max_bytes: int) -> tuple[np.ndarray, bool]:
    """The used fields of every point as a flat structured array (native byte order), plus
    whether row_step had to be repaired. Raises DecodeError on inconsistent sizes."""
    height, width = int(msg.height), int(msg.width)
    row_step, step = int(msg.row_step), layout.point_step
    if height < 0 or width < 0:
        raise DecodeError(f"PointCloud2 declares negative size {height}x{width}")
    repaired = False
    if row_step < width * step:
        if height > 1:
            raise DecodeError(f"PointCloud2 row_step {row_step} is smaller than width*point_step "
                              f"{width}*{step}={width * step}")
        row_step, repaired = width * step, True
    declared = row_step * height
    if declared > max_bytes:
        raise DecodeError(f"PointCloud2 declares {declared} bytes ({height}x{width} points), more than "
                          f"io.max_message_bytes={max_bytes}; raise it if the recording is genuine")
    buf = _as_buffer(msg.data)
    if buf.size < declared:
        raise DecodeError(f"PointCloud2 declares {declared} bytes ({height} rows x row_step {row_step}) "
                          f"but its data has only {buf.size} bytes (truncated message)")
    native = np.dtype([(n, layout.dtype.fields[n][0].newbyteorder("=")) for n in layout.dtype.names])
    out = np.empty(height * width, native)
    if height * width == 0:
        return out, repaired
    arr = np.ndarray(shape=(height, width), dtype=layout.dtype, buffer=buf, offset=0, strides=(row_step, step))
    for n in layout.dtype.names:
        out[n] = arr[n].reshape(-1)
    return out, repaired


# --------------------------------------------------------------------------------------------
# Per-point time
# --------------------------------------------------------------------------------------------

def time_rule_candidates(spec: PointFieldSpec) -> list[TimeRule]:
    """Readings of a time field to try, most likely first."""
    scales = (1.0, 1e-9) if spec.is_float else (1e-9, 1e-6)
    abs_first = spec.name in _ABSOLUTE_FIRST
    modes = (True, False) if abs_first else (False, True)
    return [TimeRule(spec.name, a, s) for s in scales for a in modes]


def offsets_for_rule(values: np.ndarray, rule: TimeRule, stamp_ns: int) -> np.ndarray:
    """Per-point time in seconds relative to `stamp_ns` (float64)."""
    if not rule.absolute:
        return values.astype(np.float64) * rule.scale_s
    if values.dtype.kind in "iu":  # exact integer arithmetic in ns
        ns_per_unit = int(round(rule.scale_s * 1e9))
        return (values.astype(np.int64) * ns_per_unit - int(stamp_ns)).astype(np.float64) * 1e-9
    if rule.scale_s == 1.0:  # subtract whole seconds first: keeps the f64 difference exact-ish
        sec, frac_ns = divmod(int(stamp_ns), 1_000_000_000)
        return (values.astype(np.float64) - float(sec)) - frac_ns * 1e-9
    stamp_units = int(stamp_ns) / (rule.scale_s * 1e9)
    return (values.astype(np.float64) - stamp_units) * rule.scale_s


def is_plausible(offsets_s: np.ndarray) -> bool:
    """Offsets look like one sweep near the header stamp."""
    finite = offsets_s[np.isfinite(offsets_s)]
    if finite.size == 0:
        return False
    med = float(np.median(finite))
    return abs(med) <= MAX_PLAUSIBLE_OFFSET_S and float(finite.max() - finite.min()) <= MAX_PLAUSIBLE_SPAN_S


def select_time_rule(spec: PointFieldSpec, values: np.ndarray, stamp_ns: int,
                     cached: TimeRule | None = None) -> tuple[TimeRule | None, np.ndarray | None]:
    """The first plausible reading of a time field (the cached one tried first)."""
    candidates = time_rule_candidates(spec)
    if cached is not None and cached.field == spec.name:
        candidates = [cached] + [c for c in candidates if c != cached]
    for rule in candidates:
        off = offsets_for_rule(values, rule, stamp_ns)
        if is_plausible(off):
            return rule, off
    return None, None


def synthesize_time_from_azimuth(points_xyz: np.ndarray, ring: np.ndarray | None = None,
                                 sweep_s: float = DEFAULT_SWEEP_S) -> np.ndarray:
    """Per-point time (s, float64, in [0, sweep_s)) of a spinning LiDAR from its azimuth.

    Each ring (or the whole cloud without rings) starts at its first stored point and sweeps
    2*pi in `sweep_s`; the rotation direction is the majority sign of the azimuth steps between
    consecutive stored points of the ring (clockwise, as Velodyne spins, on a tie).
    """
    n = points_xyz.shape[0]
    if n == 0:
        return np.zeros(0, np.float64)
    yaw = np.arctan2(points_xyz[:, 1].astype(np.float64), points_xyz[:, 0].astype(np.float64))
    if ring is None:
        order, g_sorted, yaw_sorted = np.arange(n), np.zeros(n, np.int64), yaw
    else:
        groups = np.asarray(ring).astype(np.int64)
        order = np.argsort(groups, kind="stable")
        g_sorted, yaw_sorted = groups[order], yaw[order]
    starts = np.flatnonzero(np.r_[True, g_sorted[1:] != g_sorted[:-1]])
    group_id = np.cumsum(np.r_[False, g_sorted[1:] != g_sorted[:-1]])
    step = np.mod(np.diff(yaw_sorted) + np.pi, 2.0 * np.pi) - np.pi  # wrapped to [-pi, pi)
    same = g_sorted[1:] == g_sorted[:-1]
    votes = np.zeros(starts.size, np.float64)
    np.add.at(votes, group_id[1:][same], np.sign(step[same]))
    direction = np.where(votes > 0, 1.0, -1.0)[group_id]
    yaw0 = yaw_sorted[starts][group_id]
    travel = np.mod(direction * (yaw_sorted - yaw0), 2.0 * np.pi)
    t_sorted = travel / (2.0 * np.pi) * sweep_s
    out = np.empty(n, np.float64)
    out[order] = t_sorted
    return out


# --------------------------------------------------------------------------------------------
# Shared finishing step (PointCloud2 and Livox CustomMsg)
# --------------------------------------------------------------------------------------------

def finish_scan(xyz: np.ndarray, offsets_s: np.ndarray, stamp_ns: int, *, intensity=None, ring=None,
                topic: str = "", synthesised: bool = False, io_config: IoConfig, report) -> LidarScan:
    """Drop invalid points (counted), apply the stamp rule, build the LidarScan.

    `offsets_s` are float64 seconds relative to `stamp_ns` and may be negative.
    """
    xyz = np.asarray(xyz, np.float32).reshape(-1, 3)
    offsets_s = np.asarray(offsets_s, np.float64).reshape(-1)
    keep = _valid_mask(xyz, offsets_s, io_config, report)
    if not keep.all():
        xyz, offsets_s = xyz[keep], offsets_s[keep]
        intensity = None if intensity is None else np.asarray(intensity)[keep]
        ring = None if ring is None else np.asarray(ring)[keep]
    if offsets_s.size and offsets_s.min() < 0.0:  # stamp rule (module docstring)
        shift_ns = int(np.rint(offsets_s.min() * 1e9))
        stamp_ns = int(stamp_ns) + shift_ns
        offsets_s = np.maximum(offsets_s - shift_ns * 1e-9, 0.0)
        report.repair("lidar_stamp_moved_to_first_point")
    inten = None if intensity is None else np.asarray(intensity).astype(np.float32)
    rng = None if ring is None else np.asarray(ring).astype(np.uint16)
    return LidarScan(stamp_ns=int(stamp_ns), points_xyz=xyz, time_offset_s=offsets_s.astype(np.float32),
                     intensity=inten, ring=rng, topic=topic, time_synthesised=synthesised)


def _valid_mask(xyz: np.ndarray, offsets_s: np.ndarray, io_config: IoConfig, report) -> np.ndarray:
    finite = np.isfinite(xyz).all(axis=1)
    r2 = np.einsum("ij,ij->i", xyz.astype(np.float64), xyz.astype(np.float64))
    zero = finite & (r2 == 0.0)
    lo, hi = io_config.lidar_min_range_m, io_config.lidar_max_range_m
    out_of_range = finite & ~zero & ((r2 < lo * lo) | (r2 > hi * hi))
    bad_time = finite & ~zero & ~out_of_range & ~np.isfinite(offsets_s)
    for reason, mask in (("nan_points_dropped", ~finite), ("zero_range_points_dropped", zero),
                         ("out_of_range_points_dropped", out_of_range), ("nan_time_points_dropped", bad_time)):
        n = int(np.count_nonzero(mask))
        if n:
            report.repair(reason, n)
    return finite & ~zero & ~out_of_range & ~bad_time


# --------------------------------------------------------------------------------------------
# PointCloud2 -> LidarScan
# --------------------------------------------------------------------------------------------

def decode_pointcloud2(msg, topic: str, stamp_ns: int, *, io_config: IoConfig, report,
                       layouts: dict | None = None, time_rules: dict | None = None,
                       sweep_s: float = DEFAULT_SWEEP_S) -> LidarScan:
    """Decode one PointCloud2 (attribute object) into a LidarScan (module docstring for rules).

    `layouts` / `time_rules` are optional per-topic caches (dicts owned by the caller).
    """
    layout = _cached_layout(msg, topic, layouts)
    arr, row_fixed = read_points(msg, layout, io_config.max_message_bytes)
    if row_fixed:
        report.repair("cloud_row_step_fixed")
    xyz = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float32)
    inten = arr[layout.intensity_field] if layout.intensity_field else None
    ring = arr[layout.ring_field] if layout.ring_field else None
    offsets, synthesised = None, False
    if layout.time_field is not None and arr.size:
        cached = None if time_rules is None else time_rules.get(topic)
        rule, offsets = select_time_rule(layout.time_field, arr[layout.time_field.name], stamp_ns, cached)
        if rule is None:
            report.warn(f"{topic}: time field '{layout.time_field.name}' has values that fit no reading "
                        "(relative/absolute, s/ns) near the header stamp; per-point time synthesised from azimuth")
        elif arr.size >= MIN_POINTS_FOR_CONSTANT_TIME_CHECK and np.ptp(offsets) == 0.0:
            report.warn(f"{topic}: time field '{layout.time_field.name}' is constant over the scan; "
                        "per-point time synthesised from azimuth")
            offsets = None
        elif time_rules is not None and cached != rule:
            time_rules[topic] = rule
            log.info("%s: per-point time from %s", topic, rule.describe())
    if offsets is None:
        if layout.time_field is None:
            report.warn(f"{topic}: no per-point time field in PointCloud2 (fields: "
                        f"{[f.name for f in layout.fields]}); time synthesised from azimuth over a "
                        f"{sweep_s:g} s sweep")
        offsets, synthesised = synthesize_time_from_azimuth(xyz, ring, sweep_s), True
    return finish_scan(xyz, offsets, stamp_ns, intensity=inten, ring=ring, topic=topic,
                       synthesised=synthesised, io_config=io_config, report=report)


def _cached_layout(msg, topic: str, layouts: dict | None) -> CloudLayout:
    fields = parse_fields(msg.fields)
    key = (topic, fields, int(msg.point_step), bool(msg.is_bigendian))
    if layouts is not None and key in layouts:
        return layouts[key]
    layout = make_layout(fields_as_dicts(fields), int(msg.point_step), bool(msg.is_bigendian))
    if layouts is not None:
        if len(layouts) > 64:
            layouts.clear()
        layouts[key] = layout
    return layout


def fields_as_dicts(fields: tuple[PointFieldSpec, ...]) -> list[dict]:
    return [{"name": f.name, "offset": f.offset, "datatype": f.datatype, "count": f.count} for f in fields]


def describe_cloud(msg) -> dict:
    """Field layout summary of one PointCloud2 for `inspect`: point fields, time/intensity/ring
    fields used. Never raises; a malformed layout yields {"error": "..."}."""
    try:
        specs = parse_fields(msg.fields)
        layout = make_layout(fields_as_dicts(specs), int(msg.point_step), bool(msg.is_bigendian))
    except (DecodeError, AttributeError, TypeError, ValueError) as exc:
        return {"error": str(exc)}
    return {"point_fields": [f"{f.name}:{DATATYPE_NAMES.get(f.datatype, f.datatype)}"
                             + (f"[{f.count}]" if f.count != 1 else "") for f in specs],
            "point_step": layout.point_step, "is_bigendian": layout.bigendian,
            "time_field": layout.time_field.name if layout.time_field else None,
            "intensity_field": layout.intensity_field, "ring_field": layout.ring_field,
            "points": int(msg.height) * int(msg.width)}


__all__ = ["POINTFIELD_DTYPES", "TIME_FIELD_NAMES", "INTENSITY_FIELD_NAMES", "RING_FIELD_NAMES",
           "PointFieldSpec", "TimeRule", "CloudLayout", "parse_fields", "make_layout", "read_points",
           "time_rule_candidates", "offsets_for_rule", "select_time_rule", "synthesize_time_from_azimuth",
           "finish_scan", "decode_pointcloud2", "describe_cloud", "DEFAULT_SWEEP_S"]
