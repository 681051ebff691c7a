"""Typed, validated configuration: one small frozen section per subsystem, loaded from YAML.

Every parameter is declared with `param(default, unit, doc)`; the loader rejects unknown keys
and wrong types with a `ConfigError` naming the key, the file and the expected type, and
`dump_yaml` writes the full default configuration with each parameter's unit and meaning.

Adding a parameter: add a `param(...)` field to its section. Adding a section: write a frozen
dataclass of params and add it as a field of `Config` with `section(...)`.
"""
from __future__ import annotations

import dataclasses
import math
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import yaml

from .errors import ConfigError

_MISSING = dataclasses.MISSING


def param(default: Any, unit: str, doc: str, *, choices: tuple | None = None,
          min: float | None = None, max: float | None = None, length: int | None = None):  # noqa: A002
    """A documented config parameter. `unit` is "-" for dimensionless values and flags."""
    meta = {"unit": unit, "doc": doc, "choices": choices, "min": min, "max": max, "length": length}
    if isinstance(default, (list, dict)):
        frozen = tuple(tuple(r) if isinstance(r, list) else r for r in default) if isinstance(default, list) else default
        return field(default_factory=lambda: frozen, metadata=meta)
    return field(default=default, metadata=meta)


def section(cls, doc: str):
    return field(default_factory=cls, metadata={"doc": doc, "section": True})


# --------------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class RuntimeConfig:
    arch: str = param("cpu", "-", "Taichi backend for the kernels", choices=("cpu", "cuda", "vulkan", "metal", "auto"))
    cpu_threads: int = param(0, "threads", "CPU threads for Taichi kernels (0 = all cores)", min=0)
    deterministic: bool = param(True, "-", "run the sliding window synchronously so runs are repeatable")


@dataclass(frozen=True)
class IoConfig:
    imu_topic: str = param("", "-", "IMU topic; empty = detect from message types")
    lidar_topic: str = param("", "-", "LiDAR topic; empty = detect from message types")
    camera_topic: str = param("", "-", "camera topic; empty = detect from message types (first camera)")
    ground_truth_topic: str = param("", "-", "ground-truth pose/odometry topic; empty = detect")
    accel_in_g: str = param("auto", "-", "accelerometer units: auto (detect from the static magnitude), 'g' or 'm_s2'",
                            choices=("auto", "g", "m_s2"))
    lidar_min_range_m: float = param(0.1, "m", "points closer than this to the LiDAR are dropped", min=0.0)
    lidar_max_range_m: float = param(200.0, "m", "points farther than this are dropped", min=0.0)
    max_time_jump_s: float = param(1.0, "s", "a forward jump in a stream's stamps larger than this is reported as a time jump", min=0.0)
    max_message_bytes: int = param(256 * 1024 * 1024, "bytes", "messages declaring more data than this are rejected as damaged", min=1)
    lidar_sweep_s: float = param(0.1, "s", "sweep period assumed when per-point time is synthesised from azimuth", min=0.001)


@dataclass(frozen=True)
class ImuConfig:
    rate_hz: float = param(200.0, "Hz", "nominal IMU rate (used to size gaps)", min=1.0)
    gyro_noise_density: float = param(2.44e-4, "rad/s/sqrt(Hz)", "gyroscope white noise density (BMI088: 0.014 deg/s/sqrt(Hz) = 2.44e-4)", min=0.0)
    accel_noise_density: float = param(1.72e-3, "m/s^2/sqrt(Hz)", "accelerometer white noise density (BMI088: 175 ug/sqrt(Hz) = 1.72e-3)", min=0.0)
    gyro_random_walk: float = param(2.0e-5, "rad/s^2/sqrt(Hz)", "gyroscope bias random walk density", min=0.0)
    accel_random_walk: float = param(3.0e-4, "m/s^3/sqrt(Hz)", "accelerometer bias random walk density", min=0.0)
    gravity_m_s2: float = param(9.81, "m/s^2", "magnitude of gravity", min=0.0)
    init_window_s: float = param(1.0, "s", "length of the stationary window used for static initialisation", min=0.05)
    init_max_gyro_std_rad_s: float = param(0.02, "rad/s", "max gyro standard deviation for a window to count as at rest", min=0.0)
    init_max_accel_std_m_s2: float = param(0.15, "m/s^2", "max accelerometer standard deviation for a window to count as at rest", min=0.0)
    max_gap_s: float = param(0.1, "s", "IMU gaps longer than this are bridged by holding the last sample and flagged", min=0.0)
    init_timeout_s: float = param(10.0, "s", "static initialisation fails (InitializationError) when no window of IMU data within this span is at rest", min=0.1)
    init_gravity_tolerance: float = param(0.1, "-", "max relative difference between the static accelerometer magnitude and gravity_m_s2 before initialisation fails (units/scale check)", min=0.0, max=1.0)


@dataclass(frozen=True)
class LidarConfig:
    point_stride: int = param(1, "-", "keep every n-th point of a scan before downsampling", min=1)
    downsample_voxel_m: float = param(0.3, "m", "voxel size of the per-scan downsampling filter used for the update", min=0.0)
    max_points_per_update: int = param(4000, "points", "at most this many points enter one ESIKF update", min=10)
    map_insert_voxel_m: float = param(0.1, "m", "voxel size of the per-scan downsampling of the points inserted into the odometry map (finer than downsample_voxel_m keeps the map dense; 0 = insert the update points)", min=0.0)
    knn: int = param(5, "points", "neighbours used to fit a local plane", min=3, max=10)
    plane_max_dist_m: float = param(0.1, "m", "max distance of a neighbour to its fitted plane", min=0.0)
    max_knn_dist_m: float = param(1.0, "m", "neighbours farther than this from the query are not used", min=0.0)
    range_noise_m: float = param(0.02, "m", "LiDAR range noise standard deviation (eq. 15)", min=0.0)
    bearing_noise_rad: float = param(1.5e-3, "rad", "LiDAR beam bearing noise (divergence) standard deviation; with range_noise_m it gives the point covariance of eq. (15)", min=0.0)
    max_residual_m: float = param(0.5, "m", "points with a larger point-to-plane residual are rejected as outliers", min=0.0)
    robust_cauchy_c: float = param(0.0, "sigma", "Cauchy robust weight of the point-to-plane residuals: w = 1/sigma^2 / (1 + (e / (c sigma))^2) with sigma of eq. (15), re-evaluated every ESIKF iteration; 0 = plain least squares. 1-2 halves the registration error at the true pose on the simulated building; c = 0.5 diverged there (too few effective correspondences once the prior is a few cm off)", min=0.0)
    robust_from_iteration: int = param(1, "-", "ESIKF iteration (1-based) from which the Cauchy weight (robust_cauchy_c) is applied; earlier iterations are plain least squares from the IMU prior", min=1)
    deskew: bool = param(True, "-", "motion-compensate each point by IMU back-propagation to the scan end")
    extrinsic_R_IL: list = param([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], "-", "rotation of the LiDAR frame in the IMU frame (3x3); overridden by the recording's calibration when present", length=3)
    extrinsic_p_IL: list = param([0.0, 0.0, 0.0], "m", "position of the LiDAR in the IMU frame", length=3)
    model: str = param("", "-", "LiDAR model hint (e.g. avia, velodyne32) used by map.resolution auto only when no first scan can be measured (Livox names pick the fine map, others the coarse); empty = the recording's calibration lidar.model")


@dataclass(frozen=True)
class MapConfig:
    resolution: str = param("auto", "-", "odometry-map resolution: auto = chosen once from the first scans (r2live_ti/map/resolution.py): the fine_* values when the measured planar-patch radius of a scan is at most auto_max_patch_m (dense solid-state scans), else voxel_size_m, capacity_voxels and lidar.max_knn_dist_m (sparse spinning LiDARs); the choice is logged and written to report.json (map_resolution) and config.yaml. fixed = voxel_size_m, capacity_voxels and lidar.max_knn_dist_m as given. A voxel_size_m other than the default 0.5 m counts as fixed. Applied by pipeline.run (r2live-mapper run); a VoxelMap built directly from the config uses voxel_size_m", choices=("auto", "fixed"))
    voxel_size_m: float = param(0.5, "m", "edge of an odometry-map voxel (the coarse resolution of map.resolution auto, for sparse spinning LiDARs)", min=0.01)
    fine_voxel_size_m: float = param(0.25, "m", "voxel edge that map.resolution auto picks for dense scans (simulated Avia building 350 m: ATE 0.068 m vs 0.163 m at 0.5 m)", min=0.01)
    fine_knn_dist_m: float = param(0.5, "m", "lidar.max_knn_dist_m that map.resolution auto picks with fine_voxel_size_m (twice the voxel edge, as 1.0 m at 0.5 m)", min=0.0)
    fine_capacity_voxels: int = param(400_000, "voxels", "capacity_voxels that map.resolution auto picks with fine_voxel_size_m (the 350 m building fills 160k; 96 MB pool at 20 points per voxel)", min=1024)
    auto_max_patch_m: float = param(0.15, "m", "map.resolution auto picks the fine values when the median planar-patch radius of the first scans (distance within which a point's neighbours in its own scan span a plane) is at most this. Measured per scan: simulated Avia building/tunnel/demo 0.036-0.069 m, simulated 1800-column 32-ring indoors 0.038-0.073 m; nuScenes HDL-32E keyframes 0.26-0.43 m (median of 5 consecutive: 0.32-0.40), the 3000-point synthetic scans of tests/test_estimator.py 0.41-0.43 m", min=0.0)
    auto_probe_scans: int = param(5, "scans", "first LiDAR scans measured by map.resolution auto", min=1)
    points_per_voxel: int = param(20, "points", "max points kept in one voxel", min=1, max=64)
    insert_min_dist_m: float = param(0.1, "m", "a new point closer than this to a stored one in its voxel is not inserted", min=0.0)
    capacity_voxels: int = param(200_000, "voxels", "hash-table capacity; voxels far from the sensor are evicted when full", min=1024)
    evict_radius_m: float = param(150.0, "m", "voxels farther than this from the sensor are evicted", min=1.0)
    knn_neighbours: int = param(7, "voxels", "voxels searched for nearest neighbours: 7 (own + face neighbours) or 27", choices=(7, 27))
    plane_min_eig_ratio: float = param(0.01, "-", "a neighbour patch is rejected as collinear when lambda_mid < this * lambda_max", min=0.0, max=1.0)
    plane_max_eig_ratio: float = param(0.3, "-", "a neighbour patch is rejected as not planar when lambda_min > this * lambda_mid", min=0.0, max=1.0)
    dense_voxel_m: float = param(0.05, "m", "voxel size of the dense coloured map exported to map.ply", min=0.005)
    dense_tile_m: float = param(20.0, "m", "edge of a dense-map tile streamed to disk", min=1.0)
    dense_max_tiles_in_memory: int = param(64, "tiles", "dense-map tiles kept in memory; beyond this the least recently touched (then farthest) tiles are flushed to dense_tiles/", min=1)
    dense_max_voxels_in_memory: int = param(4_000_000, "voxels", "dense-map voxels kept in memory (about 44 bytes each, up to 1.5x while merging); beyond this tiles are flushed to disk", min=1000)


@dataclass(frozen=True)
class FilterConfig:
    error_state: str = param("so3", "-", "error-state formulation: so3 (R2LIVE); right_invariant (DRI SE_2(3)) is reserved and not implemented yet",
                             choices=("so3", "right_invariant"))
    max_iterations: int = param(4, "-", "max ESIKF iterations per update", min=1, max=50)
    convergence_eps: float = param(1e-3, "-", "stop iterating when every |dx| entry is below this (rad or m)", min=0.0)
    init_pos_std_m: float = param(1e-3, "m", "initial position standard deviation", min=0.0)
    init_rot_std_rad: float = param(1e-3, "rad", "initial attitude standard deviation", min=0.0)
    init_vel_std_m_s: float = param(0.05, "m/s", "initial velocity standard deviation", min=0.0)
    init_gyro_bias_std: float = param(1e-3, "rad/s", "initial gyro bias standard deviation", min=0.0)
    init_accel_bias_std: float = param(0.05, "m/s^2", "initial accelerometer bias standard deviation", min=0.0)
    init_ext_rot_std_rad: float = param(0.01, "rad", "initial camera-IMU rotation standard deviation", min=0.0)
    init_ext_pos_std_m: float = param(0.01, "m", "initial camera-IMU translation standard deviation", min=0.0)
    estimate_extrinsic: bool = param(True, "-", "estimate the camera-IMU extrinsic online; the camera update corrects it only with camera.anchor_landmarks (calibration runs) or camera.extrinsic_from_fixed_landmarks, see there")
    min_lidar_inliers: int = param(30, "points", "a scan with fewer valid point-to-plane correspondences does not update the state (flagged too_few_correspondences)", min=1)
    degenerate_min_info: float = param(400.0, "1/m^2", "a frame is flagged degenerate when the smallest eigenvalue of the position part of the LiDAR information block is below this (400 = 5 cm from LiDAR alone)", min=0.0)
    map_evict_every_scans: int = param(10, "scans", "evict map voxels farther than map.evict_radius_m every this many scans (0 = never)", min=0)
    lidar_noise_scale: float = param(1.0, "-", "multiplier on the point-to-plane variances of eq. (15) (accounts for the map-plane uncertainty the point model leaves out)", min=1e-3)
    lidar_gate_sigmas: float = param(3.0, "-", "adaptive outlier gate: |e| <= this * sqrt(range_noise^2 + predicted pose uncertainty at the point's range), clipped to [lidar_gate_min_m, lidar.max_residual_m]; 0 = use lidar.max_residual_m only", min=0.0)
    lidar_gate_min_m: float = param(0.05, "m", "smallest adaptive outlier gate", min=0.0)
    degenerate_min_eig_ratio: float = param(0.02, "-", "relative degeneracy: a direction of the position part of the LiDAR information whose eigenvalue is below this fraction of the largest is unobserved; the frame is flagged degenerate (0 = off)", min=0.0, max=1.0)
    restrict_degenerate_update: bool = param(True, "-", "drop the unobserved directions (degenerate_min_eig_ratio) from the LiDAR update so a corridor's axis is left to the IMU prior instead of pulling velocity and accelerometer bias (esikf.restrict_to_observed); LIO only (with a camera the direction is observed)")
    degenerate_relock_scans: int = param(10, "scans", "after a LiDAR gap (no update for 0.5 s, e.g. a blackout) the first this many scans update unrestricted (restrict_degenerate_update waits): re-locking onto the map needs every direction, and a scan matched from a drifted pose can look degenerate without being so", min=0)
    gravity_align_window_s: float = param(20.0, "s", "after this long with LiDAR updates (and a heading change of gravity_align_min_yaw_deg), re-estimate gravity in the map frame and the accelerometer bias from the velocity innovations (estimator/gravity.py; corrects the tilt the static initialiser takes from the bias; LIO only); 0 = off", min=0.0)
    gravity_align_min_yaw_deg: float = param(90.0, "deg", "heading span needed before the gravity alignment (separates the bias from the tilt)", min=0.0)


@dataclass(frozen=True)
class CameraConfig:
    enabled: bool = param(True, "-", "use the camera when the recording has one")
    max_features: int = param(150, "features", "feature budget per image", min=10)
    grid_cols: int = param(8, "-", "columns of the detection grid", min=1)
    grid_rows: int = param(6, "-", "rows of the detection grid", min=1)
    min_feature_dist_px: float = param(20.0, "px", "minimum distance between features", min=1.0)
    klt_window_px: int = param(21, "px", "KLT window size", min=5)
    klt_levels: int = param(3, "-", "KLT pyramid levels", min=0)
    fb_max_err_px: float = param(1.0, "px", "max forward-backward KLT error", min=0.0)
    pixel_noise_px: float = param(1.0, "px", "reprojection noise standard deviation", min=0.0)
    time_offset_s: float = param(0.0, "s", "initial camera time offset: camera stamp minus true exposure time in the IMU clock (positive = stamps late); the recording's calibration overrides it")
    intrinsics: list = param([], "px", "fx, fy, cx, cy; empty = from the recording's calibration")
    distortion_model: str = param("radtan", "-", "lens distortion model used with `intrinsics`",
                                  choices=("radtan", "equidistant", "none"))
    distortion: list = param([], "-", "distortion coefficients used with `intrinsics` (radtan: k1, k2, p1, p2[, k3]; equidistant: k1..k4); empty = none")
    image_width_px: int = param(0, "px", "image width used with `intrinsics` (0 = from the recording's calibration)", min=0)
    image_height_px: int = param(0, "px", "image height used with `intrinsics` (0 = from the recording's calibration)", min=0)
    detector: str = param("gftt", "-", "corner detector: gftt (Shi-Tomasi) or fast", choices=("gftt", "fast"))
    gftt_quality: float = param(0.01, "-", "Shi-Tomasi quality level (fraction of the strongest corner response)", min=1e-6, max=1.0)
    fast_threshold: int = param(20, "grey levels", "FAST intensity threshold", min=1, max=255)
    ransac_threshold_px: float = param(1.0, "px", "RANSAC epipolar inlier threshold (converted to the normalised plane with the focal length)", min=0.0)
    keyframe_parallax_px: float = param(20.0, "px", "a frame becomes a keyframe when the mean parallax to the last keyframe exceeds this. 20 against 10: on the simulated demo the camera moves a median 11 px per frame, so at 10 px 149 of 260 frames were keyframes; bench_livo, 2 threads, quiet: demo per-image 7.7 -> 4.2 ms median (p95 9.9 -> 9.0). LIVO ATE, 1 thread, 20 vs 10: tunnel 20 s seeds 1/2/3 0.0079/0.0158/0.0172 vs 0.0049/0.0188/0.0247 m, demo seeds 3/4/5 0.0066/0.0087/0.0063 vs 0.0061/0.0071/0.0077 m, demo LiDAR blocked 3 s 0.0102/0.0157/0.0072 vs 0.0116/0.0137/0.0101 m (blocked/clean 1.55/1.80/1.14x vs 1.90/1.93/1.31x), building 150 s 0.0317 vs 0.0336 m (15 px on the 9 seed runs: between the two)", min=0.0)
    keyframe_min_tracked_ratio: float = param(0.5, "-", "a frame becomes a keyframe when fewer than this fraction of the last keyframe's tracks survive", min=0.0, max=1.0)
    triangulation_min_parallax_deg: float = param(1.0, "deg", "min angle between the rays of a landmark before it is triangulated", min=0.0)
    triangulation_max_reproj_px: float = param(3.0, "px", "a triangulated landmark is rejected when one of its reprojection errors exceeds this", min=0.0)
    landmark_min_depth_m: float = param(0.1, "m", "triangulated landmarks must be at least this far in front of every camera", min=0.0)
    landmark_max_depth_m: float = param(200.0, "m", "triangulated landmarks farther than this from a camera are rejected", min=0.0)
    landmark_max_unseen_frames: int = param(30, "frames", "landmarks not observed for this many frames are dropped", min=1)
    max_landmarks: int = param(3000, "landmarks", "landmark store capacity; the least recently seen are dropped beyond it", min=10)
    depth_prior_std_m: float = param(0.1, "m", "depth standard deviation of a landmark placed by the LiDAR-map depth prior", min=0.0)
    anchor_landmarks: bool = param(False, "-", "with filter.estimate_extrinsic, landmarks are kept in the camera frame of the image that positioned them (its IMU pose held fixed) and follow the current camera-IMU extrinsic. Turn on when the extrinsic is uncertain (calibrating it online): without it the camera update holds the extrinsic (see extrinsic_from_fixed_landmarks; with that on, a landmark placed with a wrong extrinsic confirms it and 2 deg / 5 cm stay at 1.8 deg / 4 cm). Off by default: with an accurate extrinsic the anchored model lets the extrinsic absorb pose errors (the anchor poses are treated as exact), demo LIVO ATE 0.024 vs 0.0085 m")
    landmark_pose_cov: bool = param(False, "-", "add the IMU pose covariance of a landmark's anchor image to its covariance Sigma_Ps (eq. 20): the landmark then carries the pose uncertainty it was positioned with")
    depth_prior_over_triangulation: bool = param(True, "-", "a landmark placed on the LiDAR map (at the first keyframe with LiDAR depth for it) keeps that position instead of being re-placed or re-triangulated from the filter's poses (whose monocular scale drifts where the LiDAR is degenerate)")
    extrinsic_from_fixed_landmarks: bool = param(False, "-", "with filter.estimate_extrinsic on and anchor_landmarks off, let the camera update also correct the camera-IMU extrinsic from landmarks held fixed in G. Off by default: such a landmark was positioned with the same extrinsic, so the update's extrinsic information is spurious, and the extrinsic absorbs landmark-depth and pose errors instead (simulated building 150 s: p_IC wandered 2.4 cm back along the optical axis, absorbing the LiDAR-depth landmarks' ~5 cm foreground bias; LIVO ATE 0.090 m vs 0.045 m with the extrinsic held, LIO 0.053 m; tunnel 35 s 0.247 vs 0.234 m). The extrinsic is estimated online with anchor_landmarks (the calibration mode)")
    redetect_ratio: float = param(0.7, "-", "front end: an ordinary (non-key) frame detects new corners only when fewer than this fraction of max_features tracks are left (keyframes always fill the budget; only keyframes position landmarks, so a corner found on an ordinary frame is of no use before the next keyframe). 1.0 with redetect_every 1 = whenever a feature is missing (the behaviour before): detection on 95 % instead of 40 % of the tunnel images, tracking about 1.4x slower", min=0.0, max=1.0)
    redetect_every: int = param(4, "frames", "front end: ... or when this many frames passed since the last detection (while the budget is not full)", min=1)
    klt_max_iterations: int = param(30, "-", "front end: KLT iterations per pyramid level at most", min=1)
    klt_epsilon_px: float = param(0.01, "px", "front end: KLT stops at a level when the update is smaller than this", min=0.0)
    klt_backward_levels: int = param(0, "-", "front end: pyramid levels of the backward (forward-backward check) KLT pass, which starts at the previous positions (0 = the full-resolution image only: a backward pass 0.25x the time, about 1.4 ms less per image); -1 = klt_levels (the behaviour before). The one-level check passes a few more gross mismatches on its own (a replaced 250x200 patch: 4 vs 2 of 18 tracks without RANSAC, 1 vs 1 with it); simulated runs (bench_livo, 3 seeds, LIVO ATE): tunnel 35 s 0.014 / 0.028 / 0.025 m vs 0.019 / 0.027 / 0.042 m, demo 14 s 0.007 / 0.007 / 0.008 m vs 0.007 / 0.008 / 0.008 m", min=-1)
    klt_levels_predicted: int = param(-1, "-", "front end: pyramid levels of the forward KLT pass when it starts from the gyro's rotation prediction (whose error is then the translation's parallax only: median 2-3 px, p99 8-11 px on the simulated tunnel / demo); -1 = klt_levels. 2 saves ~0.35 ms per image and moves 0.07-0.10 % of the tracks by > 0.1 px, but is not adopted: LIVO ATE with klt_backward_levels 0, 3 seeds, tunnel 35 s 0.023 / 0.027 / 0.034 m vs 0.014 / 0.028 / 0.025 m, demo 14 s 0.007 / 0.007 / 0.009 m vs 0.007 / 0.007 / 0.008 m", min=-1)
    gate: str = param("fit", "-", "camera update outlier gate (chi-square gate_chi2, decided at the prior): fit = on the residuals left after a Huber-robust fit of the pose from the prior to all features (independent of how confident the prior covariance is); prior = on the innovation e^T (Sigma + H P H^T)^-1 e, which trusts P: after a 3 s LiDAR blackout (demo seed 3) the over-confident P (1 mm position std against 4 cm drift) made it reject the landmarks that disagreed with the drifted pose; none = no gate (Huber weights only, after the front end's RANSAC and forward-backward checks)", choices=("fit", "prior", "none"))
    gate_chi2: float = param(100.0, "-", "threshold of the camera gate on e^T Sigma^-1 e (2 dof): 100 = 10 sigma, gross mismatches only; moderate outliers are Huber-weighted (window.huber_px), and wrong LiDAR depths at depth edges are undone at placement (depth_prior_max_std_m). A tighter gate rejects, during a LiDAR blackout, the old landmarks that disagree with the drifted pose. bench_livo LIVO ATE, demo seed 3, LiDAR blocked 3 s / clean, with the 0.2 m cap: 1.88x at 100, 1.94x at 50; without the cap: 2.4x at 5.991, 2.10x at 13.8, 1.99x at 50, 1.94x at 100 (the innovation gate, gate prior, at 5.991: 2.65x). Building 150 s LIVO scatters 0.029-0.046 m over these settings with no trend (seed 1, 120 s: 0.0097-0.0107 m)", min=0.0)
    depth_prior_std_from_map: bool = param(True, "-", "the along-ray std of a landmark placed on the LiDAR depth (Sigma_Ps, eq. 20) from the map around it: depth_prior_std_min_m combined with the depth change across one z-buffer cell (the feature may sit anywhere in the cell whose mean depth it gets: slope x cell / sqrt(12)), measured from the neighbouring cells; depth_prior_std_m where no neighbour has a depth. False: depth_prior_std_m for every such landmark")
    depth_prior_std_min_m: float = param(0.02, "m", "depth_prior_std_from_map: the floor of the along-ray std (the LiDAR range noise, 2 cm on the simulated Avia, and the residual near-surface bias of the cell mean, 1.2 cm on the simulated building)", min=0.0)
    depth_prior_max_std_m: float = param(0.2, "m", "depth_prior_std_from_map: a LiDAR placement whose along-ray std exceeds this is refused while the landmarks are placed (a depth edge: the neighbouring cells disagree by more than ~0.7 m); the landmark stays pending and can be triangulated at the same keyframe (LiDAR-blocked demo seeds 3/4/5 0.0122/0.0111/0.0082 m against 0.0123/0.0112/0.0086 when it was undone after placement, tunnel 20 s seeds 1/2/3 0.0043/0.0153/0.0307 against 0.0049/0.0231/0.0382 m); 0 = keep every placement. Measured std of LiDAR placements on the simulated demo: median 2.6 cm, p90 10 cm, p99 47 cm. With gate_chi2 100, demo LiDAR blocked 3 s / clean 1.94x -> 1.88x (seeds 4 / 5: 1.62x -> 1.64x, 1.17x -> 1.15x); building 150 s 0.046 -> 0.037 m", min=0.0)
    depth_plane_fit: bool = param(True, "-", "the LiDAR depth of a new landmark where its ray cuts a plane fitted to the LiDAR points of the 2 x 2 z-buffer cells around its pixel (their front surface; >= 6 points spread >= 1 px each way), instead of the mean depth of its 8 px cell (kept where no plane fits; depth edges are still refused by the cell-slope std, depth_prior_max_std_m). On a slanted surface the cell mean is off by the depth change across the cell. bench_window_e2e, 1 thread, true t_d 20 ms, true vs false: landmark error median building 90 s 1.75 vs 3.48 cm (LiDAR-placed 1.40 vs 3.06; their depth error at placement 0.7 vs 2.8 cm), tunnel 20 s seeds 1-6 0.90 vs 3.99 cm; LIVO ATE tunnel seeds 1-6 mean 0.0066 vs 0.0111 m (better on 5 of 6), building 0.0160 vs 0.0162 m, demo seeds 3-5 (bench_livo) 0.0068 vs 0.0072 m, LiDAR-blocked demo 0.0114 vs 0.0110 m")
    detect_level: int = param(1, "-", "front end: pyramid level the Shi-Tomasi corners are detected on: 0 = full resolution; 1 = the half-resolution image (cv2.pyrDown), each corner moved to the strongest full-resolution response within +- 1 px, minimum distance and feature budget unchanged; where that falls short of the budget (low texture: the real EuRoC images, 6 of 148 detections on the simulated demo) the detection is redone at full resolution. bench_livo, 2 threads, quiet, two alternated pairs: demo per-image 13.0 / 13.1 -> 11.8 / 11.0 ms median (track 7.0 -> 5.2-5.8 ms), tunnel 20 s 8.1 / 6.7 -> 7.2 / 7.0 ms. LIVO ATE, 1 thread, 1 vs 0: demo seeds 3/4/5 0.0061/0.0071/0.0077 vs 0.0064/0.0063/0.0074 m, demo LiDAR blocked 3 s 0.0116/0.0137/0.0101 vs 0.0124/0.0112/0.0091 m (blocked/clean 1.90/1.93/1.31x vs 1.94/1.78/1.23x), tunnel 20 s 0.0049/0.0188/0.0247 vs 0.0033/0.0222/0.0276 m: 4 of 9 better, 5 worse, within the run-to-run spread; EuRoC V1_01 stereo 4.7 s unchanged (1.9 mm)", min=0, max=2)


@dataclass(frozen=True)
class WindowConfig:
    enabled: bool = param(False, "-", "run the sliding-window factor graph (R2LIVE Section V): turn on when the camera time offset t_d is unknown or suspect. bench_window_e2e, true t_d 20 ms, one seed each: building 90 s, t_d started at 0: t_d error -0.36 ms, LIVO ATE 0.014 m (0.017 m without the window); started at the truth: -0.44 ms, 0.013 m; tunnel 20 s 0.014 m (from the truth) / 0.005 m (from 0) vs 0.007 m; demo 14 s 0.007 m either way")
    keyframes: int = param(10, "keyframes", "window size", min=2)
    max_iterations: int = param(8, "-", "Levenberg-Marquardt iterations per solve", min=1)
    huber_px: float = param(1.5, "px", "Huber threshold of the reprojection factors", min=0.0)
    estimate_time_offset: bool = param(True, "-", "estimate the camera time offset t_d")
    two_pass: bool = param(False, "-", "batch runs (pipeline.run): a first pass with the window only estimates the camera time offset t_d; the results come from a second pass of the filter with the window off and that t_d fixed (report.json calibration_pass: the first pass's t_d and wall time). For recordings whose t_d is unknown: the filter then runs on a converged t_d from its first image instead of a t_d that is wrong until the window converges, and without the window's t_d estimate moving under it. bench_window_e2e (win2_td0 vs win_td0, t_d started at 0, true 20 ms, 1 thread): LIVO ATE tunnel 20 s seeds 1-6 mean 0.0074 vs 0.0138 m (the filter alone on t_d = 0: 0.0127; on the true t_d: 0.0066), demo 14 s seeds 1-5 0.0094 vs 0.0104 m, building 90 s 0.0184 vs 0.0184 m; wall time about 1.8x")
    threaded: bool = param(False, "-", "solve off the filter's critical path (in a worker process or thread, see window.worker; results applied at the next camera update; timing-dependent) instead of synchronously right after each keyframe (deterministic: identical results run to run; the default for batch runs)")
    worker: str = param("process", "-", "how the threaded mode runs the solve: process = a low-priority worker process (SCHED_IDLE / nice 19, spawn start: no Taichi state, no GIL shared with the filter; falls back to a thread if it cannot start or crashes), thread = a worker thread in the filter's process (competes for the GIL: tunnel camera frames 29 -> 41 ms median). Ignored when window.threaded is off", choices=("process", "thread"))
    time_offset_max_change_s: float = param(0.05, "s", "the window's t_d estimate is clipped to the initial camera_time_offset_s +- this; the estimator's IMU lag grows by it so images stay in order as t_d moves", min=0.0)
    fix_lidar_poses: bool = param(False, "-", "hold the keyframe poses at the filter's (LiDAR-inertial) estimate as R2LIVE does; false = soft pose prior with the filter's 6x6 pose covariance, so the camera can correct them within that covariance")
    lidar_pose_cov_scale: float = param(1.0, "-", "the soft LiDAR pose prior of each keyframe uses the filter's 6x6 pose covariance times this: 1 for a consistent filter; the current filter is over-confident (bench_consistency ANEES rot/pos 178/446) and 10 measured better. bench_window_e2e, true t_d 20 ms, LIVO ATE / t_d error at 1 vs 10 vs 100: building 90 s 0.029 / -1.94 ms vs 0.027 / -1.91 ms vs 0.032 / -1.66 ms; tunnel 20 s 0.150 vs 0.148 m; demo 14 s 0.0071 vs 0.0071 m", min=1e-6)
    estimate_extrinsic: bool = param(True, "-", "estimate the camera-IMU extrinsic R_IC, p_IC in the window (prior: the filter's covariance or filter.init_ext_*_std)")
    apply_extrinsic: bool = param(False, "-", "write the window's extrinsic estimate (and its covariance) back into the filter. Off by default: the window's R_IC is weakly observable over a 10-keyframe window and its covariance re-counts image information the filter already used (building 90 s LIVO ATE 0.047/0.033 m applied vs 0.026 m not, extrinsic error 0.4-0.7 deg vs 0.06-0.1 deg)")
    time_offset_prior_std_s: float = param(0.05, "s", "standard deviation of the prior on the camera time offset t_d (centred on the initial value)", min=1e-9)
    velocity_prior_std_m_s: float = param(0.1, "m/s", "prior std of the velocity of a keyframe without an incoming IMU factor (the first one)", min=1e-9)
    gyro_bias_prior_std: float = param(0.01, "rad/s", "prior std of the gyro bias of a keyframe without an incoming IMU factor", min=1e-12)
    accel_bias_prior_std: float = param(0.1, "m/s^2", "prior std of the accelerometer bias of a keyframe without an incoming IMU factor", min=1e-12)
    refine_lidar_landmarks: bool = param(False, "-", "write the window's estimates of LiDAR-placed landmarks back to the front end (false: they keep their LiDAR-depth position, as camera.depth_prior_over_triangulation asks; the window still uses them, with the LiDAR-depth prior). Not robust: bench_window_e2e LIVO ATE with vs without the window: building 0.021 vs 0.027 m (t_d error -0.8 ms), but demo 0.014 vs 0.008 m, and with filter.estimate_extrinsic off while the window estimates its own extrinsic building 0.070 m; with both extrinsics held (consistent) building 0.014 vs 0.015 m, demo 0.012 vs 0.006 m, tunnel 0.144 vs 0.133 m")
    keep_entry_landmark_prior: bool = param(False, "-", "a known landmark whose front-end position is the window's own last estimate (written back by it) keeps the prior it entered the window with; false: that estimate and its covariance become its new prior, counting the window's observations again at every solve. bench_window_e2e with refine_lidar_landmarks: building landmark median 5.47 vs 6.18 cm (without the window 5.68), LIVO ATE 0.024 vs 0.021 m; demo 3.91 vs 5.62 cm, 0.009 vs 0.014 m")
    landmark_prior_min_obs: int = param(2, "observations", "landmarks with fewer window observations keep the front end's full prior (P_G, cov_G); better observed ones get it scaled by landmark_prior_weight", min=0)
    landmark_prior_weight: float = param(0.01, "-", "information scale of the front-end landmark prior for well-observed landmarks (0.01 = std x10; a weak anchor, the front end triangulated from the same images)", min=0.0, max=1.0)
    outlier_gate_px: float = param(10.0, "px", "observations whose reprojection error exceeds this at the start of a solve are left out of it and counted as outliers (0 = no gate)", min=0.0)
    min_depth_m: float = param(0.05, "m", "observations of points closer than this in front of the camera are left out", min=0.0)
    convergence_chi2: float = param(0.01, "-", "Levenberg-Marquardt stops when a step changes the cost (sum of squared whitened residuals) by less than this (0.01 = a step of about 0.1 sigma)", min=0.0)


@dataclass(frozen=True)
class OutputConfig:
    write_map: bool = param(True, "-", "write map.ply")
    trajectory_formats: list = param(["tum", "kitti", "euroc"], "-", "trajectory files to write")
    report_html: bool = param(True, "-", "write report.html with plots")


@dataclass(frozen=True)
class Config:
    runtime: RuntimeConfig = section(RuntimeConfig, "Taichi runtime")
    io: IoConfig = section(IoConfig, "input decoding and topic selection")
    imu: ImuConfig = section(ImuConfig, "IMU noise model and initialisation")
    lidar: LidarConfig = section(LidarConfig, "LiDAR measurement model (point-to-plane)")
    map: MapConfig = section(MapConfig, "odometry voxel map and dense map")
    filter: FilterConfig = section(FilterConfig, "error-state iterated Kalman filter")
    camera: CameraConfig = section(CameraConfig, "visual front end and camera update")
    window: WindowConfig = section(WindowConfig, "sliding-window factor graph")
    output: OutputConfig = section(OutputConfig, "results folder")


# --------------------------------------------------------------------------------------------
# Loading and validation
# --------------------------------------------------------------------------------------------

def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def _check_value(key: str, value: Any, f: dataclasses.Field, tp, where: str) -> Any:
    meta = f.metadata
    origin = typing.get_origin(tp)
    if origin is typing.Union:  # Optional[X]
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        tp = args[0]
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: key '{key}' expects bool (true/false), got {type(value).__name__} {value!r}")
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: key '{key}' expects int, got {type(value).__name__} {value!r}")
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: key '{key}' expects float, got {type(value).__name__} {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{where}: key '{key}' must be finite, got {value!r}")
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: key '{key}' expects str, got {type(value).__name__} {value!r}")
    elif tp is list:
        value = _check_list(key, value, meta, where)
    if meta.get("choices") and value not in meta["choices"]:
        raise ConfigError(f"{where}: key '{key}' must be one of {list(meta['choices'])}, got {value!r}")
    if meta.get("min") is not None and isinstance(value, (int, float)) and value < meta["min"]:
        raise ConfigError(f"{where}: key '{key}' must be >= {meta['min']}, got {value!r}")
    if meta.get("max") is not None and isinstance(value, (int, float)) and value > meta["max"]:
        raise ConfigError(f"{where}: key '{key}' must be <= {meta['max']}, got {value!r}")
    return value


def _check_list(key: str, value: Any, meta: dict, where: str) -> tuple:
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{where}: key '{key}' expects a list, got {type(value).__name__} {value!r}")
    if meta.get("length") is not None and len(value) != meta["length"]:
        raise ConfigError(f"{where}: key '{key}' expects a list of {meta['length']} entries, got {len(value)}")
    out = []
    for v in value:
        if isinstance(v, (list, tuple)):
            if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v):
                raise ConfigError(f"{where}: key '{key}' expects numbers in its rows, got {v!r}")
            out.append(tuple(float(x) for x in v))
        elif isinstance(v, bool):
            raise ConfigError(f"{where}: key '{key}' expects numbers or strings, got {v!r}")
        else:
            out.append(float(v) if isinstance(v, (int, float)) else v)
    return tuple(out)


def _build(cls, data: dict, prefix: str, where: str):
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: '{prefix.rstrip('.') or 'top level'}' must be a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key '{prefix}{unknown[0]}'; known keys in "
                          f"'{prefix.rstrip('.') or 'top level'}': {', '.join(fields)}")
    kwargs = {}
    for name, value in data.items():
        f = fields[name]
        if f.metadata.get("section"):
            kwargs[name] = _build(hints[name], value if value is not None else {}, f"{prefix}{name}.", where)
        else:
            kwargs[name] = _check_value(f"{prefix}{name}", value, f, hints[name], where)
    return cls(**kwargs)


def from_dict(data: dict | None, where: str = "<dict>") -> Config:
    """Build a validated Config from a (partial) nested mapping; missing keys keep defaults."""
    return _build(Config, data or {}, "", where)


def load_config(path: str | Path | None = None, overrides: dict | None = None) -> Config:
    """Load a YAML config file (partial files are fine), then apply nested `overrides`."""
    data: dict = {}
    where = "<defaults>"
    if path is not None:
        p = Path(path)
        where = str(p)
        try:
            text = p.read_text()
        except OSError as exc:
            raise ConfigError(f"cannot read config file {p}: {exc.strerror or exc}") from exc
        try:
            data = yaml.safe_load(text) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"{p}: not valid YAML ({str(exc).splitlines()[0]})") from exc
    merged = _merge(data, overrides or {})
    return from_dict(merged, where)


def _merge(a: dict, b: dict) -> dict:
    if not isinstance(a, dict):
        return b
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def to_dict(cfg) -> dict:
    """Plain nested dict (lists, not tuples) of a config or section."""
    out = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = to_dict(v)
        elif isinstance(v, tuple):
            out[f.name] = [list(x) if isinstance(x, tuple) else x for x in v]
        else:
            out[f.name] = v
    return out


def replace(cfg: Config, **sections) -> Config:
    """Copy of `cfg` with whole sections or nested dict overrides replaced, validated again."""
    return from_dict(_merge(to_dict(cfg), sections), "<replace>")


def dump_yaml(cfg: Config | None = None) -> str:
    """The configuration as YAML, each parameter preceded by a comment with its unit and meaning."""
    cfg = cfg or Config()
    lines = ["# r2live_ti configuration. Every key is optional; omitted keys keep these defaults.",
             "# Units are given per key ('-' = dimensionless or a flag)."]
    for sf in dataclasses.fields(cfg):
        sec = getattr(cfg, sf.name)
        lines += ["", f"# {sf.metadata.get('doc', '')}", f"{sf.name}:"]
        for f in dataclasses.fields(sec):
            m = f.metadata
            extra = f" One of: {', '.join(map(str, m['choices']))}." if m.get("choices") else ""
            lines.append(f"  # [{m['unit']}] {m['doc']}.{extra}")
            value = to_dict(sec)[f.name]
            dumped = yaml.safe_dump({f.name: value}, default_flow_style=True, width=1000).strip()
            lines.append(f"  {dumped[1:-1] if dumped.startswith('{') else dumped}")
    return "\n".join(lines) + "\n"


def parameter_docs(cfg: Config | None = None) -> dict[str, dict]:
    """{"section.key": {"unit", "doc", "default"}} for every parameter (used by docs and tests)."""
    cfg = cfg or Config()
    out = {}
    for sf in dataclasses.fields(cfg):
        sec = getattr(cfg, sf.name)
        for f in dataclasses.fields(sec):
            out[f"{sf.name}.{f.name}"] = {"unit": f.metadata["unit"], "doc": f.metadata["doc"],
                                          "default": to_dict(sec)[f.name]}
    return out


__all__ = ["Config", "ConfigError", "load_config", "from_dict", "to_dict", "dump_yaml", "replace",
           "parameter_docs", "param", "section", "Optional"]
