"""Synthetic sliding-window problems with ground truth (helper for test_window*.py and
benchmarks/bench_window.py; not a test module).

A smooth analytic trajectory (R(t) = Exp(theta(t)), p(t) polynomial/trigonometric), IMU samples
derived from it analytically (gyro = Jr(theta) theta_dot + b_g, accel = R^T (a_G - g) + b_a),
random landmarks ahead of the camera, noisy normalised-plane observations taken at the TRUE
exposure time t_k - (td_true - td_used) while the keyframe states sit at t_k, and image-plane
velocities from central differences of the true projection.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from r2live_ti.config import Config
from r2live_ti.estimator.preintegration import ImuNoise, KeyframeState, Preintegration
from r2live_ti.estimator.vision.camera_model import CameraModel
from r2live_ti.estimator.window import KeyframeInput
from r2live_ti.geometry.so3 import exp_so3, jr

G_G = np.array([0.0, 0.0, -9.81])
# side-looking camera (lateral motion gives parallax): x_C = x_I, y_C = -z_I, z_C = y_I
R_IC_TRUE = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
P_IC_TRUE = np.array([0.05, -0.02, 0.03])
B_G_TRUE = np.array([0.002, -0.001, 0.0015])
B_A_TRUE = np.array([0.03, -0.02, 0.01])
CAMERA = CameraModel(640, 480, 400.0, 400.0, 320.0, 240.0)


def theta(t):
    t = np.asarray(t, np.float64)
    return np.stack([0.05 * np.sin(0.9 * t), 0.04 * np.cos(0.7 * t) - 0.04, 0.25 * np.sin(0.5 * t)], -1)


def theta_dot(t):
    t = np.asarray(t, np.float64)
    return np.stack([0.045 * np.cos(0.9 * t), -0.028 * np.sin(0.7 * t), 0.125 * np.cos(0.5 * t)], -1)


def position(t):
    t = np.asarray(t, np.float64)
    return np.stack([1.0 * t + 0.1 * np.sin(1.3 * t), 0.3 * np.sin(0.8 * t), 0.05 * np.cos(1.1 * t)], -1)


def velocity(t):
    t = np.asarray(t, np.float64)
    return np.stack([1.0 + 0.13 * np.cos(1.3 * t), 0.24 * np.cos(0.8 * t), -0.055 * np.sin(1.1 * t)], -1)


def accel_G(t):
    t = np.asarray(t, np.float64)
    return np.stack([-0.169 * np.sin(1.3 * t), -0.192 * np.sin(0.8 * t), -0.0605 * np.cos(1.1 * t)], -1)


def true_state(t: float) -> KeyframeState:
    return KeyframeState(t, exp_so3(theta(t)), position(t), velocity(t), B_G_TRUE, B_A_TRUE)


def imu_samples(t0: float, t1: float, rate_hz: float = 400.0):
    """Midpoint-held IMU inputs over [t0, t1]: (dt (n,), gyro (n, 3), accel (n, 3))."""
    n = max(1, int(round((t1 - t0) * rate_hz)))
    edges = np.linspace(t0, t1, n + 1)
    tm = 0.5 * (edges[:-1] + edges[1:])
    R = exp_so3(theta(tm))
    gyro = np.einsum("nij,nj->ni", jr(theta(tm)), theta_dot(tm)) + B_G_TRUE
    accel = np.einsum("nji,nj->ni", R, accel_G(tm) - G_G) + B_A_TRUE
    return np.diff(edges), gyro, accel


def project(state: KeyframeState, P_G: np.ndarray, R_IC=R_IC_TRUE, p_IC=P_IC_TRUE):
    """Normalised coords (L, 2) and depth (L,) of P_G seen from `state`."""
    p_I = (P_G - state.p_GI) @ state.R_GI
    p_C = (p_I - p_IC) @ R_IC
    return p_C[:, :2] / p_C[:, 2:3], p_C[:, 2]


@dataclass
class SynthWindow:
    """Truth and the noisy inputs of one synthetic window."""

    config: Config
    times: np.ndarray
    truth: list
    inputs: list                      # KeyframeInput, in order
    landmarks: dict                   # id -> (P_G noisy init, cov_G)
    P_true: dict                      # id -> P_G truth
    td_true: float
    td_used: float
    sigma_px: float
    extra: dict = field(default_factory=dict)


def make_window(seed: int = 0, K: int = 10, n_landmarks: int = 150, dt_kf: float = 0.1,
                sigma_px: float = 0.5, pose_std=(0.003, 0.02), lm_std_m: float = 0.05,
                td_true: float = 0.0, td_used: float = 0.0, with_imu: bool = True,
                imu_noise: bool = False, config: Config | None = None, t_start: float = 1.0,
                outlier_fraction: float = 0.0, pose_error: str = "independent") -> SynthWindow:
    """A K-keyframe window with ~all landmarks seen by every keyframe (seeded)."""
    rng = np.random.default_rng(seed)
    cfg = config or Config()
    times = t_start + dt_kf * np.arange(K)
    truth = [true_state(t) for t in times]
    # 1. landmarks in a slab ahead of the middle keyframe, visible from all keyframes
    mid = truth[K // 2]
    ids, P_list = [], []
    lm_id = 1000
    while len(P_list) < n_landmarks:
        d = rng.uniform(4.0, 12.0)
        xy = rng.uniform([-0.55, -0.4], [0.55, 0.4])
        p_C = np.array([xy[0] * d, xy[1] * d, d])
        P = mid.R_GI @ (R_IC_TRUE @ p_C + P_IC_TRUE) + mid.p_GI
        ok = True
        for s in truth:
            q, z = project(s, P[None])
            px = CAMERA.normalized_to_pixel(q)
            ok &= bool(z[0] > 0.5 and CAMERA.in_image(px, 5.0)[0])
        if ok:
            ids.append(lm_id)
            P_list.append(P)
        lm_id += 1
    ids = np.array(ids, np.int64)
    P_true = np.array(P_list)
    # 2. keyframe inputs
    noise = ImuNoise.from_config(cfg.imu)
    inputs = []
    cov_pose = np.diag([pose_std[0] ** 2] * 3 + [pose_std[1] ** 2] * 3)
    # pose errors of the "filter": independent per keyframe, or a smooth drift (common offset plus
    # a linear trend, as a filter's errors are correlated in time), both with std pose_std
    if pose_error == "drift":
        a0, a1 = rng.normal(0, 1, (2, 6)) / np.sqrt(2.0)
        ramp = np.linspace(-1.0, 1.0, K)[:, None] * np.sqrt(3.0)
        err = (a0[None] + a1[None] * ramp) * np.r_[[pose_std[0]] * 3, [pose_std[1]] * 3][None]
    else:
        err = rng.normal(0, 1, (K, 6)) * np.r_[[pose_std[0]] * 3, [pose_std[1]] * 3][None]
    for k, (t, s) in enumerate(zip(times, truth)):
        t_exp = t - (td_true - td_used)                    # true exposure time of this image
        se = true_state(t_exp)
        xy, _ = project(se, P_true)
        h = 1e-4
        vel = (project(true_state(t_exp + h), P_true)[0] - project(true_state(t_exp - h), P_true)[0]) / (2 * h)
        xy = xy + rng.normal(0.0, sigma_px / CAMERA.fx, xy.shape)
        if outlier_fraction > 0:
            bad = rng.random(len(xy)) < outlier_fraction
            xy[bad] += rng.normal(0.0, 30.0 / CAMERA.fx, (int(bad.sum()), 2))
        dr, dp = err[k, :3], err[k, 3:]
        est = KeyframeState(t, s.R_GI @ exp_so3(dr), s.p_GI + dp, s.v_G + rng.normal(0, 0.02, 3),
                            B_G_TRUE + rng.normal(0, 5e-4, 3), B_A_TRUE + rng.normal(0, 0.01, 3))
        pre = None
        if with_imu and k > 0:
            pre = Preintegration(inputs[-1].state.b_g, inputs[-1].state.b_a, noise)
            dts, gyro, acc = imu_samples(times[k - 1], t)
            if imu_noise:
                gyro = gyro + rng.normal(0, noise.gyro_noise_density / np.sqrt(dts[:, None]), gyro.shape)
                acc = acc + rng.normal(0, noise.accel_noise_density / np.sqrt(dts[:, None]), acc.shape)
            pre.integrate_many(dts, gyro, acc)
        inputs.append(KeyframeInput(k, est, cov_pose, ids.copy(), xy, vel, td_used, pre))
    # 3. front-end landmarks: error mostly along the ray of the middle camera (triangulation
    #    depth error, std lm_std_m), ~1 px across it; the prior covariance says the same
    c_mid = mid.p_GI + mid.R_GI @ P_IC_TRUE
    lms = {}
    for i, P in zip(ids, P_true):
        u = (P - c_mid) / np.linalg.norm(P - c_mid)
        lat = np.linalg.norm(P - c_mid) * sigma_px / CAMERA.fx
        cov = lm_std_m ** 2 * np.outer(u, u) + lat ** 2 * (np.eye(3) - np.outer(u, u))
        lms[int(i)] = (P + rng.multivariate_normal(np.zeros(3), cov), cov)
    return SynthWindow(cfg, times, truth, inputs, lms, {int(i): P for i, P in zip(ids, P_true)},
                       td_true, td_used, sigma_px)


def window_config(**window) -> Config:
    """Config with camera.pixel_noise_px and window overrides."""
    from r2live_ti.config import replace

    px = window.pop("pixel_noise_px", 0.5)
    return replace(Config(), window=window, camera={"pixel_noise_px": px})
