"""`inspect(path)`: what a recording holds and whether it is healthy, as a plain dict.

Generic over the `Source` protocol (so EuRoC folders work through `open_source`), with a fast
path for the container sources (MCAP, ROS1/ROS2 bags): those can verify the whole file without
decoding it (`scan()`), decode the first messages of any one topic (`records_of`) and hand out
raw messages (`raw_of`, for PointCloud2 field lists).

Times in the result: `start_ns` is the earliest message time of the recording (int ns); each
topic's `first_s` / `last_s` are seconds after it and `span_s` = last - first. For containers
these are log (receive) times, from the index or the scan; for other sources the times the
source reports.
"""
from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from ..config import IoConfig
from ..types import CameraFrame, ImuSample, LidarScan, PoseStamped, TopicInfo
from .sources import open_source

log = logging.getLogger(__name__)

SAMPLES = {"imu": 400, "lidar": 3, "camera": 2, "ground_truth": 2}
LIVOX_FIELDS = ["offset_time:uint32", "x:float32", "y:float32", "z:float32", "reflectivity:uint8",
                "tag:uint8", "line:uint8"]


def inspect(path: str | Path, io_config: IoConfig | None = None, *, verify: bool = True) -> dict:
    """Describe a recording (see module docstring for the time conventions).

    Returns {"path", "format", "start_ns", "topics": [{"topic", "type", "count", "rate_hz",
    "role", "first_s", "last_s", "span_s", ... per-role details}], "warnings", "errors",
    "truncated", "damage", "calibration"}. Lidar topics add "point_fields", "time_field",
    "time_synthesised" and "points_per_msg_median"; IMU topics "accel_units" and
    "accel_norm_median_m_s2"; camera topics "width", "height", "encoding".
    `verify`: read the whole file once to find damage (containers only; otherwise their index
    is trusted).
    """
    src = open_source(path, io_config=io_config)
    try:
        if verify and callable(getattr(src, "scan", None)):
            src.scan()
        infos = src.topics()
        samples = _sample(src, infos)
        start_ns = min((t.first_ns for t in infos if t.first_ns is not None), default=None)
        topics = [_topic_entry(src, t, samples.get(t.topic, []), start_ns) for t in infos]
        report = src.report
        return {"path": str(path), "format": getattr(src, "kind", type(src).__name__), "start_ns": start_ns,
                "topics": topics, "warnings": list(report.warnings), "errors": list(report.errors),
                "truncated": bool(report.truncated), "damage": report.as_dict(),
                "calibration": src.calibration()}
    finally:
        src.close()


def _role(t: TopicInfo) -> str | None:
    return t.role or t.details.get("candidate_role")


def _sample(src, infos: list[TopicInfo]) -> dict[str, list]:
    """{topic: first decoded records} for every topic with a (candidate) role."""
    wanted = {t.topic: SAMPLES[_role(t)] for t in infos if _role(t) in SAMPLES and t.count}
    if callable(getattr(src, "records_of", None)):
        return {topic: src.records_of(topic, n) for topic, n in wanted.items()}
    out: dict[str, list] = {topic: [] for topic in wanted}
    for rec in src:  # generic path: the source's own time-ordered stream
        bucket = out.get(rec.topic)
        if bucket is not None and len(bucket) < wanted[rec.topic]:
            bucket.append(rec)
        if all(len(out[t]) >= wanted[t] for t in wanted):
            break
    return out


def _topic_entry(src, t: TopicInfo, recs: list, start_ns: int | None) -> dict:
    first = None if t.first_ns is None or start_ns is None else round((t.first_ns - start_ns) * 1e-9, 9)
    last = None if t.last_ns is None or start_ns is None else round((t.last_ns - start_ns) * 1e-9, 9)
    entry = {"topic": t.topic, "type": t.msgtype, "count": int(t.count), "rate_hz": round(t.rate_hz, 3),
             "role": t.role, "first_s": first, "last_s": last,
             "span_s": None if first is None else round(last - first, 9)}
    entry.update({k: v for k, v in t.details.items() if k not in entry})
    role = _role(t)
    if role == "lidar":
        entry.update(_lidar_details(src, t, recs))
    elif role == "imu":
        entry.update(_imu_details(recs, t.topic, src.report.warnings))
    elif role == "camera":
        entry.update(_camera_details(recs))
    elif role == "ground_truth":
        poses = [r for r in recs if isinstance(r, PoseStamped)]
        entry["has_velocity"] = bool(poses) and poses[0].v_GI is not None
    return entry


def _lidar_details(src, t: TopicInfo, recs: list) -> dict:
    scans = [r for r in recs if isinstance(r, LidarScan)]
    out = {"points_per_msg_median": float(np.median([s.num_points for s in scans])) if scans else None,
           "time_synthesised": any(s.time_synthesised for s in scans) if scans else None,
           "point_fields": None, "time_field": None}
    if "CustomMsg" in t.msgtype:
        out["point_fields"], out["time_field"] = list(LIVOX_FIELDS), "offset_time"
        return out
    raw = src.raw_of(t.topic, 1) if callable(getattr(src, "raw_of", None)) else []
    if raw:
        from .pointcloud import describe_cloud  # noqa: PLC0415

        desc = describe_cloud(raw[0])
        if "error" in desc:
            out["layout_error"] = desc["error"]
        else:
            out["point_fields"], out["time_field"] = desc["point_fields"], desc["time_field"]
            out["intensity_field"], out["ring_field"] = desc["intensity_field"], desc["ring_field"]
    elif scans:  # a source without raw messages: describe what the records carry
        s = scans[0]
        out["point_fields"] = ["x", "y", "z", "intensity"] + (["ring"] if s.ring is not None else [])
        out["time_field"] = None if s.time_synthesised else "time_offset_s"
    return out


def _imu_details(recs: list, topic: str, warnings: list[str]) -> dict:
    """Units as decided by the decoder (its warning names the topic), median |a| after scaling."""
    imu = [r for r in recs if isinstance(r, ImuSample)]
    if not imu:
        return {"accel_units": None, "accel_norm_median_m_s2": None}
    in_g = any(w.startswith(f"{topic}: accelerometer reports g units") for w in warnings)
    norms = np.linalg.norm(np.stack([r.accel_m_s2 for r in imu]), axis=1)
    return {"accel_units": "g" if in_g else "m_s2", "accel_norm_median_m_s2": round(float(np.median(norms)), 4),
            "samples_decoded": len(imu)}


def _camera_details(recs: list) -> dict:
    frames = [r for r in recs if isinstance(r, CameraFrame)]
    if not frames:
        return {"width": None, "height": None, "encoding": None}
    f = frames[0]
    return {"width": f.width, "height": f.height, "encoding": f.encoding}


__all__ = ["inspect"]
