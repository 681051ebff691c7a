"""Frozen sensor records shared by sources, the simulator, the estimator and the exporters.

Stamps are int64 nanoseconds in the recording's own clock (DESIGN.md section 3). Arrays are
read-only NumPy arrays; points are float32, everything else float64. Each record names the topic
(or sensor id) it came from, so several cameras or LiDARs can coexist.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Union

import numpy as np


def _frozen(a, dtype, shape_tail: tuple[int, ...] | None = None, name: str = "array") -> np.ndarray:
    arr = np.ascontiguousarray(a, dtype=dtype)
    if shape_tail is not None and arr.shape[arr.ndim - len(shape_tail):] != shape_tail:
        raise ValueError(f"{name} must have shape (..., {', '.join(map(str, shape_tail))}), got {arr.shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class ImuSample:
    """One IMU reading in the IMU frame I. Units: rad/s and m/s^2 (sources convert g to m/s^2)."""

    stamp_ns: int
    gyro_rad_s: np.ndarray  # (3,)
    accel_m_s2: np.ndarray  # (3,)
    topic: str = ""

    def __post_init__(self):
        object.__setattr__(self, "stamp_ns", int(self.stamp_ns))
        object.__setattr__(self, "gyro_rad_s", _frozen(self.gyro_rad_s, np.float64, (3,), "gyro_rad_s"))
        object.__setattr__(self, "accel_m_s2", _frozen(self.accel_m_s2, np.float64, (3,), "accel_m_s2"))


@dataclass(frozen=True, eq=False)
class LidarScan:
    """One LiDAR sweep in the LiDAR frame L.

    `stamp_ns` is the scan's reference time (the start of the sweep); point j was measured at
    `stamp_ns + time_offset_s[j] * 1e9`. `time_offset_s` is float32 seconds, >= 0 for well-formed
    scans. `time_synthesised` says the offsets were not in the data but estimated (e.g. from
    azimuth). `intensity` is float32 (zeros when the sensor gives none); `ring` is the laser line
    index or None.
    """

    stamp_ns: int
    points_xyz: np.ndarray  # (N, 3) float32, metres, LiDAR frame
    time_offset_s: np.ndarray  # (N,) float32, seconds after stamp_ns
    intensity: np.ndarray | None = None  # (N,) float32
    ring: np.ndarray | None = None  # (N,) uint16
    topic: str = ""
    time_synthesised: bool = False

    def __post_init__(self):
        object.__setattr__(self, "stamp_ns", int(self.stamp_ns))
        pts = _frozen(self.points_xyz, np.float32, (3,), "points_xyz").reshape(-1, 3)
        object.__setattr__(self, "points_xyz", pts)
        n = pts.shape[0]
        t = _frozen(self.time_offset_s, np.float32, None, "time_offset_s").reshape(-1)
        if t.shape[0] != n:
            raise ValueError(f"time_offset_s has {t.shape[0]} entries for {n} points")
        object.__setattr__(self, "time_offset_s", t)
        inten = np.zeros(n, np.float32) if self.intensity is None else self.intensity
        inten = _frozen(inten, np.float32, None, "intensity").reshape(-1)
        if inten.shape[0] != n:
            raise ValueError(f"intensity has {inten.shape[0]} entries for {n} points")
        object.__setattr__(self, "intensity", inten)
        if self.ring is not None:
            ring = _frozen(self.ring, np.uint16, None, "ring").reshape(-1)
            if ring.shape[0] != n:
                raise ValueError(f"ring has {ring.shape[0]} entries for {n} points")
            object.__setattr__(self, "ring", ring)

    @property
    def num_points(self) -> int:
        return int(self.points_xyz.shape[0])

    @property
    def end_stamp_ns(self) -> int:
        """Stamp of the last point of the sweep (the deskew target)."""
        if self.num_points == 0:
            return self.stamp_ns
        return self.stamp_ns + int(round(float(self.time_offset_s.max()) * 1e9))


@dataclass(frozen=True, eq=False)
class CameraFrame:
    """One camera image. `image` is uint8 (H, W) for mono or (H, W, 3) in `encoding` order."""

    stamp_ns: int
    image: np.ndarray
    encoding: str = "mono8"  # mono8 | bgr8 | rgb8
    topic: str = ""

    def __post_init__(self):
        object.__setattr__(self, "stamp_ns", int(self.stamp_ns))
        img = np.ascontiguousarray(self.image)
        if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
            raise ValueError(f"image must be uint8 (H, W) or (H, W, 3), got {img.dtype} {img.shape}")
        img.setflags(write=False)
        object.__setattr__(self, "image", img)
        if self.encoding not in ("mono8", "bgr8", "rgb8"):
            raise ValueError(f"unsupported encoding {self.encoding!r}")

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    def gray(self) -> np.ndarray:
        """The image as mono8."""
        if self.image.ndim == 2:
            return self.image
        import cv2  # noqa: PLC0415
        code = cv2.COLOR_BGR2GRAY if self.encoding == "bgr8" else cv2.COLOR_RGB2GRAY
        return cv2.cvtColor(self.image, code)


@dataclass(frozen=True, eq=False)
class PoseStamped:
    """A pose of the body/IMU frame I in the world G (ground truth or an estimate).

    x_G = R_GI x_I + p_GI. Optional velocity v_GI (m/s, in G) and the true IMU biases (simulator).
    """

    stamp_ns: int
    p_GI: np.ndarray  # (3,)
    quat_GI_xyzw: np.ndarray  # (4,) unit quaternion, x y z w order
    v_GI: np.ndarray | None = None  # (3,)
    gyro_bias: np.ndarray | None = None  # (3,) rad/s
    accel_bias: np.ndarray | None = None  # (3,) m/s^2
    topic: str = ""

    def __post_init__(self):
        object.__setattr__(self, "stamp_ns", int(self.stamp_ns))
        object.__setattr__(self, "p_GI", _frozen(self.p_GI, np.float64, (3,), "p_GI"))
        q = np.asarray(self.quat_GI_xyzw, np.float64)
        nq = float(np.linalg.norm(q))
        if q.shape != (4,) or not np.isfinite(nq) or nq < 1e-9:
            raise ValueError(f"quat_GI_xyzw must be a non-zero 4-vector, got {q}")
        object.__setattr__(self, "quat_GI_xyzw", _frozen(q / nq, np.float64, (4,), "quat_GI_xyzw"))
        for name in ("v_GI", "gyro_bias", "accel_bias"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, _frozen(v, np.float64, (3,), name))


Record = Union[ImuSample, LidarScan, CameraFrame, PoseStamped]

ROLES = ("imu", "lidar", "camera", "ground_truth")


@dataclass(frozen=True)
class TopicInfo:
    """What a source knows about one topic (filled by `inspect`)."""

    topic: str
    msgtype: str
    count: int
    role: str | None  # one of ROLES or None when ignored
    first_ns: int | None = None
    last_ns: int | None = None
    details: dict = field(default_factory=dict)  # e.g. {"point_fields": [...], "time_field": "t"}

    @property
    def rate_hz(self) -> float:
        if self.count < 2 or self.first_ns is None or self.last_ns is None or self.last_ns <= self.first_ns:
            return 0.0
        return (self.count - 1) / ((self.last_ns - self.first_ns) * 1e-9)
