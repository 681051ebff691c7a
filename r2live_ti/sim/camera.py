"""Simulated global-shutter pinhole camera with radial-tangential (OpenCV "radtan") distortion.

Model (OpenCV convention, pixel centres at integer coordinates, (0, 0) = centre of the top-left
pixel): a point X_C = (x, y, z) in the camera frame (z forward, x right, y down) projects to
x' = x / z, y' = y / z, r^2 = x'^2 + y'^2,
    x'' = x' (1 + k1 r^2 + k2 r^4) + 2 p1 x' y' + p2 (r^2 + 2 x'^2)
    y'' = y' (1 + k1 r^2 + k2 r^4) + p1 (r^2 + 2 y'^2) + 2 p2 x' y'
    u = fx x'' + cx,  v = fy y'' + cy
which is what cv2.projectPoints computes with dist = (k1, k2, p1, p2) (tested). `unproject`
inverts the distortion with Newton iterations (exact to ~1e-12 in the normalised plane).

Rendering (`CameraModel.render`): every pixel centre is unprojected once into a unit ray in C
(computed once per camera model and process, uploaded once per RayCaster, with its 16 x 16 pixel
tiling, see tiles.py); each frame the kernels cull the world's quads per tile, rotate the rays
into G with R_GC, cast them from p_GC, shade the texture albedo with a fixed world light (Lambertian +
ambient, so appearance does not depend on the viewpoint), applies exposure, cos^4 vignetting and
sensor noise (read noise + photon noise, seeded from `rng`) and writes mono8 or bgr8.
"""
from __future__ import annotations

import functools
import logging
from dataclasses import dataclass, replace

import numpy as np

from ..errors import ConfigError
from . import tiles
from .raycast import RayCaster, Shading

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class CameraModel:
    """Pinhole + radtan camera. Units: pixels; distortion coefficients dimensionless."""

    width: int = 640
    height: int = 512
    fx: float = 430.0
    fy: float = 430.0
    cx: float = 319.5
    cy: float = 255.5
    k1: float = -0.12
    k2: float = 0.02
    p1: float = 1.0e-4
    p2: float = -2.0e-4
    max_range_m: float = 200.0
    shading: Shading = Shading()  # photometry; its pixel_angle_rad is replaced by 1 / max(fx, fy)

    def __post_init__(self):
        if self.width <= 0 or self.height <= 0 or self.fx <= 0 or self.fy <= 0:
            raise ConfigError(f"camera: width/height/fx/fy must be positive, got {self.width}x{self.height}, "
                              f"fx={self.fx}, fy={self.fy}")

    # 1. calibration ------------------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:  # noqa: N802
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        """OpenCV distortion vector (k1, k2, p1, p2)."""
        return np.array([self.k1, self.k2, self.p1, self.p2])

    def to_calibration(self) -> dict:
        """The "camera" entry of the shared calibration dict."""
        return {"model": "pinhole", "distortion_model": "radtan", "width": int(self.width),
                "height": int(self.height), "intrinsics": [self.fx, self.fy, self.cx, self.cy],
                "distortion": [self.k1, self.k2, self.p1, self.p2]}

    @classmethod
    def from_calibration(cls, cam: dict, **kwargs) -> "CameraModel":
        if cam.get("distortion_model", "radtan") != "radtan":
            raise ConfigError(f"simulated camera supports radtan only, got {cam.get('distortion_model')!r}")
        fx, fy, cx, cy = cam["intrinsics"]
        k1, k2, p1, p2 = (list(cam.get("distortion", [0, 0, 0, 0])) + [0, 0, 0, 0])[:4]
        return cls(int(cam["width"]), int(cam["height"]), fx, fy, cx, cy, k1, k2, p1, p2, **kwargs)

    # 2. geometry ---------------------------------------------------------------------------
    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Normalised undistorted (N, 2) -> normalised distorted (N, 2)."""
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + self.k1 * r2 + self.k2 * r2 * r2
        xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x)
        yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y
        return np.stack([xd, yd], axis=1)

    def _distort_jacobian(self, xy: np.ndarray) -> np.ndarray:
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        radial = 1.0 + self.k1 * r2 + self.k2 * r2 * r2
        drad = 2.0 * self.k1 + 4.0 * self.k2 * r2  # d radial / d(r2) * 2
        j = np.empty((xy.shape[0], 2, 2))
        j[:, 0, 0] = radial + x * drad * x + 2.0 * self.p1 * y + 6.0 * self.p2 * x
        j[:, 0, 1] = x * drad * y + 2.0 * self.p1 * x + 2.0 * self.p2 * y
        j[:, 1, 0] = y * drad * x + 2.0 * self.p1 * x + 2.0 * self.p2 * y
        j[:, 1, 1] = radial + y * drad * y + 6.0 * self.p1 * y + 2.0 * self.p2 * x
        return j

    def project(self, points_C) -> np.ndarray:
        """Pixels (N, 2) of camera-frame points (N, 3); NaN for points with z <= 0."""
        p = np.asarray(points_C, np.float64).reshape(-1, 3)
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = p[:, :2] / z[:, None]
        d = self.distort(xy)
        uv = np.stack([self.fx * d[:, 0] + self.cx, self.fy * d[:, 1] + self.cy], axis=1)
        uv[z <= 0] = np.nan
        return uv

    def undistort_normalised(self, pixels, iterations: int = 12) -> np.ndarray:
        """Pixels (N, 2) -> undistorted normalised coordinates (N, 2) by Newton iterations."""
        uv = np.asarray(pixels, np.float64).reshape(-1, 2)
        target = np.stack([(uv[:, 0] - self.cx) / self.fx, (uv[:, 1] - self.cy) / self.fy], axis=1)
        xy = target.copy()
        for _ in range(iterations):
            r = self.distort(xy) - target
            j = self._distort_jacobian(xy)
            det = j[:, 0, 0] * j[:, 1, 1] - j[:, 0, 1] * j[:, 1, 0]
            step = np.stack([j[:, 1, 1] * r[:, 0] - j[:, 0, 1] * r[:, 1],
                             j[:, 0, 0] * r[:, 1] - j[:, 1, 0] * r[:, 0]], axis=1) / det[:, None]
            xy -= step
            if np.max(np.abs(step)) < 1e-14:
                break
        return xy

    def unproject(self, pixels) -> np.ndarray:
        """Unit rays (N, 3) in C through the given pixels."""
        xy = self.undistort_normalised(pixels)
        rays = np.column_stack([xy, np.ones(xy.shape[0])])
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def pixel_rays(self) -> np.ndarray:
        """Unit rays (H * W, 3) through every pixel centre, row-major (row = v, column = u)."""
        v, u = np.mgrid[0:self.height, 0:self.width]
        return self.unproject(np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64))

    # 3. rendering --------------------------------------------------------------------------
    def render(self, caster: RayCaster, R_GC, p_GC, rng: np.random.Generator, exposure: float = 1.0,
               *, encoding: str = "mono8", noise: bool = True, method: str = "tiles") -> np.ndarray:
        """Render the world seen from pose (R_GC, p_GC): uint8 (H, W) mono8 or (H, W, 3) bgr8.

        `exposure` scales the brightness (1.0 = nominal, < 1 darker); `noise=False` gives the
        noise-free image. One integer is drawn from `rng` per frame (noise seed). `method`:
        "tiles" (culled per-tile candidate lists, default) or "grid" (grid walk per pixel; the
        same image, slower; for checks and benchmarks).
        """
        if encoding not in ("mono8", "bgr8"):
            raise ConfigError(f"camera encoding must be mono8 or bgr8, got {encoding!r}")
        seed = int(rng.integers(0, 2**31 - 1))
        sh = replace(self.shading, exposure=float(self.shading.exposure * exposure),
                     pixel_angle_rad=1.0 / max(self.fx, self.fy))  # texture footprint of one pixel
        if not noise:
            sh = replace(sh, read_sigma_dn=0.0, shot_gain=0.0)
        key = ("pinhole", self.width, self.height, self.fx, self.fy, self.cx, self.cy,
               self.k1, self.k2, self.p1, self.p2)
        table = caster.ray_table(key, lambda: _pixel_rays_f32(self), tiling=lambda: _pixel_tiling(self))
        out = caster.render(table, R_GC, p_GC, sh, seed, colour=encoding == "bgr8", max_range_m=self.max_range_m,
                            method=method)
        shape = (self.height, self.width, 3) if encoding == "bgr8" else (self.height, self.width)
        return out.reshape(shape)


@functools.lru_cache(maxsize=4)
def _pixel_rays_f32(camera: CameraModel) -> np.ndarray:
    """camera.pixel_rays() as f32, computed once per camera model and process (read-only)."""
    rays = camera.pixel_rays().astype(np.float32)
    rays.setflags(write=False)
    return rays


@functools.lru_cache(maxsize=4)
def _pixel_tiling(camera: CameraModel) -> tiles.Tiling:
    """The camera kernel's tiling (16 x 16 pixel tiles and their cones) of `_pixel_rays_f32`."""
    return tiles.build_tiling(_pixel_rays_f32(camera), (camera.width, camera.height))


def render(caster: RayCaster, camera: CameraModel, R_GC, p_GC, rng: np.random.Generator,
           exposure: float = 1.0, **kwargs) -> np.ndarray:
    """Module-level form of `CameraModel.render`."""
    return camera.render(caster, R_GC, p_GC, rng, exposure, **kwargs)
