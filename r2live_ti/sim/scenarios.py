"""Named simulation scenarios and the simulated sensor rig (extrinsics, rates, noise).

Frames: I = IMU = body (x forward, y left, z up), L = LiDAR, C = camera (z along the optical axis,
x right, y down). Extrinsics are poses of the sensor in I: x_I = R_IS x_S + p_IS.

Default rig (Livox Avia-like, the R2LIVE handheld device):
- IMU: BMI088 noise (imu.ImuNoise), 200 Hz.
- LiDAR "avia": p_IL = [0.04, 0.02, -0.03] m, R_IL = I (the Avia's own IMU; FAST-LIO's Avia
  extrinsic is a pure translation of this size). "velodyne32" / "ouster64": mounted 0.12 m above
  the IMU and yawed by 1 deg. 10 Hz, first sweep starting `lidar_phase_s` after t = 0.
- Camera: 640 x 512 pinhole-radtan (camera.CameraModel defaults unless `camera_calibration` gives a
  calibration "camera" dict), bgr8 (or mono8), looking forward
  (z_C = x_I, x_C = -y_I, y_C = -z_I), rotated from that nominal mount by a fixed small rotation
  Exp([0.010, -0.015, 0.005]) rad, p_IC = [0.06, -0.03, 0.04] m. 20 Hz, first exposure
  `camera_phase_s` after t = 0; time offset from the faults (`time_offset:S`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import ConfigError
from ..geometry import exp_so3
from .imu import GRAVITY_M_S2, ImuNoise
from .trajectory import MotionProfile

LIDAR_MODELS = ("avia", "velodyne32", "ouster64")

# nominal forward-looking camera: columns are x_C, y_C, z_C expressed in I
R_IC_NOMINAL = np.array([[0.0, 0.0, 1.0],
                         [-1.0, 0.0, 0.0],
                         [0.0, -1.0, 0.0]])


def _rz(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def lidar_extrinsic(model: str) -> tuple[np.ndarray, np.ndarray]:
    """(R_IL, p_IL) of the default mount for a LiDAR model."""
    if model not in LIDAR_MODELS:
        raise ConfigError(f"unknown lidar model {model!r}; choose one of {', '.join(LIDAR_MODELS)}")
    if model == "avia":
        return np.eye(3), np.array([0.04, 0.02, -0.03])
    return _rz(math.radians(1.0)), np.array([0.0, 0.0, 0.12])


def transform(R: np.ndarray, p: np.ndarray) -> list:
    """4x4 homogeneous transform as a nested list (calibration dict format)."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T.tolist()


@dataclass(frozen=True)
class SensorRig:
    """Everything about the sensors that is not the world or the motion."""

    lidar_model: str = "avia"
    lidar_rate_hz: float = 10.0
    lidar_phase_s: float = 0.0123
    lidar_range_noise_m: float = 0.02
    R_IL: np.ndarray | None = None  # None: lidar_extrinsic(lidar_model)
    p_IL: np.ndarray | None = None
    camera_rate_hz: float = 20.0
    camera_encoding: str = "bgr8"  # bgr8 (colours for the dense map) or mono8
    camera_calibration: dict | None = None  # calibration "camera" dict; None = CameraModel defaults
    camera_phase_s: float = 0.0071
    R_IC: np.ndarray = field(default_factory=lambda: R_IC_NOMINAL @ exp_so3([0.010, -0.015, 0.005]))
    p_IC: np.ndarray = field(default_factory=lambda: np.array([0.06, -0.03, 0.04]))
    imu: ImuNoise = field(default_factory=ImuNoise)
    gravity_m_s2: float = GRAVITY_M_S2

    def __post_init__(self):
        R, p = lidar_extrinsic(self.lidar_model)  # validates the model name
        if self.R_IL is None:
            object.__setattr__(self, "R_IL", R)
        if self.p_IL is None:
            object.__setattr__(self, "p_IL", p)
        for name in ("R_IL", "R_IC"):
            M = np.asarray(getattr(self, name), np.float64)
            if M.shape != (3, 3) or not np.allclose(M.T @ M, np.eye(3), atol=1e-9) or np.linalg.det(M) < 0:
                raise ConfigError(f"SensorRig.{name} must be a 3x3 rotation matrix")
            object.__setattr__(self, name, M)
        for name in ("p_IL", "p_IC"):
            v = np.asarray(getattr(self, name), np.float64)
            if v.shape != (3,):
                raise ConfigError(f"SensorRig.{name} must be a 3-vector")
            object.__setattr__(self, name, v)
        if self.camera_encoding not in ("bgr8", "mono8"):
            raise ConfigError(f"SensorRig.camera_encoding must be bgr8 or mono8, got {self.camera_encoding!r}")
        for name in ("lidar_rate_hz", "camera_rate_hz"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"SensorRig.{name} must be > 0")

    def with_lidar(self, model: str) -> "SensorRig":
        """The same rig with another LiDAR at that model's default mount."""
        R, p = lidar_extrinsic(model)
        return replace(self, lidar_model=model, R_IL=R, p_IL=p)


@dataclass(frozen=True)
class Scenario:
    """A world, a way of moving through it, and a default length."""

    name: str
    world: str
    description: str
    motion: MotionProfile = field(default_factory=MotionProfile)
    default_duration_s: float | None = None  # None: the whole path


SCENARIOS: dict[str, Scenario] = {
    "demo": Scenario("demo", "demo", "two rooms and a doorway, ~20 s of walking (the README demo)",
                     MotionProfile(speed_m_s=1.1), 20.0),
    "building": Scenario("building", "building",
                         "multi-room building, corridors, hall and an outdoor facade loop; "
                         "the whole >= 300 m walk ending near its start", MotionProfile(speed_m_s=1.3)),
    "tunnel": Scenario("tunnel", "tunnel", "narrow 3 m corridor, geometrically degenerate along its axis",
                       MotionProfile(speed_m_s=1.2)),
    "aggressive": Scenario("aggressive", "aggressive",
                           "handheld shaking in a cluttered room, peak rate ~300 deg/s (paper Exp. 1)",
                           MotionProfile(speed_m_s=0.6, shake=True, shake_rate_scale=0.8)),
}


def get_scenario(scenario: "str | Scenario") -> Scenario:
    if isinstance(scenario, Scenario):
        return scenario
    if scenario not in SCENARIOS:
        raise ConfigError(f"unknown scenario {scenario!r}; choose one of {', '.join(SCENARIOS)}")
    return SCENARIOS[scenario]


__all__ = ["LIDAR_MODELS", "R_IC_NOMINAL", "SensorRig", "Scenario", "SCENARIOS", "get_scenario",
           "lidar_extrinsic", "transform"]
