"""Simulated 6-axis IMU (default: the Bosch BMI088 inside the Livox Avia) driven by a Trajectory.

Measurement model (IMU = body frame I, gravity g = [0, 0, -9.81] m/s^2 in G):
    omega_m = omega_I + b_g + n_g
    a_m     = R_GI^T (a_G - g) + b_a + n_a        (at rest and level: a_m = [0, 0, +9.81])
with discrete white noise n ~ N(0, (density * sqrt(rate))^2) per axis and bias random walks
b_{k+1} = b_k + N(0, (rw * sqrt(dt))^2) per axis and sample. Initial biases are drawn once per
recording (`initial_gyro_bias_std`, `initial_accel_bias_std`) from the same seeded generator.

Noise densities (datasheet BMI088): gyro 0.014 deg/s/sqrt(Hz) = 2.44e-4 rad/s/sqrt(Hz),
accelerometer 175 ug/sqrt(Hz) = 1.72e-3 m/s^2/sqrt(Hz). The datasheet gives no random walk; we use
gyro 2.0e-5 rad/s^2/sqrt(Hz) and accel 3.0e-4 m/s^3/sqrt(Hz) (the values of config.ImuConfig;
typical Allan-variance results for this class of MEMS IMU, and a slightly pessimistic choice).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from ..errors import ConfigError
from .trajectory import Trajectory

GRAVITY_M_S2 = 9.81


@dataclass(frozen=True)
class ImuNoise:
    """IMU noise model in SI units (the canonical calibration "imu" block plus initial biases)."""

    rate_hz: float = 200.0
    gyro_noise_density: float = math.radians(0.014)      # rad/s/sqrt(Hz)
    accel_noise_density: float = 175e-6 * GRAVITY_M_S2  # m/s^2/sqrt(Hz)
    gyro_random_walk: float = 2.0e-5                     # rad/s^2/sqrt(Hz)
    accel_random_walk: float = 3.0e-4                    # m/s^3/sqrt(Hz)
    initial_gyro_bias_std: float = 2.0e-3                # rad/s
    initial_accel_bias_std: float = 2.0e-2               # m/s^2

    def __post_init__(self):
        for k, v in asdict(self).items():
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"ImuNoise.{k} must be a finite number >= 0, got {v!r}")
        if self.rate_hz <= 0:
            raise ConfigError(f"ImuNoise.rate_hz must be > 0, got {self.rate_hz}")

    @classmethod
    def noiseless(cls, rate_hz: float = 200.0) -> "ImuNoise":
        return cls(rate_hz, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    def calibration(self) -> dict:
        """The canonical calibration "imu" block."""
        return {"gyro_noise_density": self.gyro_noise_density,
                "accel_noise_density": self.accel_noise_density,
                "gyro_random_walk": self.gyro_random_walk,
                "accel_random_walk": self.accel_random_walk, "rate_hz": self.rate_hz}


def ideal_imu(traj: Trajectory, t_s, gravity_m_s2: float = GRAVITY_M_S2) -> tuple[np.ndarray, np.ndarray]:
    """Noise- and bias-free (omega_I (M,3) rad/s, specific force f_I (M,3) m/s^2) at times t_s."""
    st = traj.evaluate(t_s)
    g = np.array([0.0, 0.0, -gravity_m_s2])
    f_I = np.einsum("mji,mj->mi", st.R_GI, st.a_G - g)  # R_GI^T (a_G - g)
    return st.omega_I, f_I


@dataclass(frozen=True)
class ImuBatch:
    """IMU samples at true times t_s, with the true biases in effect at each sample."""

    t_s: np.ndarray           # (M,)
    gyro_rad_s: np.ndarray    # (M, 3)
    accel_m_s2: np.ndarray    # (M, 3)
    gyro_bias: np.ndarray     # (M, 3)
    accel_bias: np.ndarray    # (M, 3)


class ImuSimulator:
    """Stateful, chunked IMU generator: call `generate(t_s)` with consecutive, increasing chunks
    of sample times; the bias random walk continues across calls. Deterministic in `rng`, and the
    output does not depend on how the sample times are split into chunks."""

    def __init__(self, traj: Trajectory, noise: ImuNoise, rng: np.random.Generator,
                 gravity_m_s2: float = GRAVITY_M_S2):
        self.traj, self.noise, self.rng, self.gravity_m_s2 = traj, noise, rng, float(gravity_m_s2)
        self.bias_g = rng.normal(0.0, noise.initial_gyro_bias_std, 3)
        self.bias_a = rng.normal(0.0, noise.initial_accel_bias_std, 3)
        self.initial_gyro_bias = self.bias_g.copy()
        self.initial_accel_bias = self.bias_a.copy()

    def generate(self, t_s) -> ImuBatch:
        """Samples at the sorted times t_s (s); the first bias step is taken from the last call."""
        t = np.atleast_1d(np.asarray(t_s, np.float64))
        m = t.size
        nz = self.noise
        dt = 1.0 / nz.rate_hz
        omega, f = ideal_imu(self.traj, t, self.gravity_m_s2)
        # one (m, 12) draw, row k = sample k: chunking the times does not change the stream
        z = self.rng.normal(0.0, 1.0, (m, 12))
        # 1. bias random walks: b_k = b_{k-1} + rw sqrt(dt) N(0, 1)
        steps = z[:, :6] * math.sqrt(dt)
        bg = self.bias_g + np.cumsum(steps[:, :3] * nz.gyro_random_walk, axis=0)
        ba = self.bias_a + np.cumsum(steps[:, 3:] * nz.accel_random_walk, axis=0)
        if m:
            self.bias_g, self.bias_a = bg[-1].copy(), ba[-1].copy()
        # 2. white noise: sigma_d = density sqrt(rate)
        white = z[:, 6:] * math.sqrt(nz.rate_hz)
        gyro = omega + bg + white[:, :3] * nz.gyro_noise_density
        accel = f + ba + white[:, 3:] * nz.accel_noise_density
        return ImuBatch(t, gyro, accel, bg, ba)


__all__ = ["GRAVITY_M_S2", "ImuNoise", "ImuBatch", "ImuSimulator", "ideal_imu"]
