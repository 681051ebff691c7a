"""Pinhole camera with radial-tangential (OpenCV "plumb bob") or equidistant (OpenCV fisheye) distortion.

Conventions (OpenCV): camera frame C has z forward, x right, y down; pixel (0, 0) is the centre of
the top-left pixel. A point p_C = (X, Y, Z) has normalised coordinates x_n = (X/Z, Y/Z); the lens
maps x_n to distorted normalised coordinates x_d, and the pixel is u = fx x_d + cx, v = fy y_d + cy
(the pin-hole model pi(.) of R2LIVE eq. (S7) when there is no distortion).

radtan (k1, k2, p1, p2[, k3]), r^2 = x^2 + y^2, radial = 1 + k1 r^2 + k2 r^4 + k3 r^6:
    x_d = x radial + 2 p1 x y + p2 (r^2 + 2 x^2),   y_d = y radial + p1 (r^2 + 2 y^2) + 2 p2 x y
equidistant (k1..k4), r = |x_n|, theta = atan(r), theta_d = theta (1 + k1 th^2 + k2 th^4 + k3 th^6 + k4 th^8):
    x_d = (theta_d / r) x_n
These are exactly cv2.projectPoints and cv2.fisheye.projectPoints (tested). `undistort` inverts
the lens by Newton iterations to ~1e-12 in the normalised plane (cv2.undistortPoints with its
default 5 fixed-point iterations is only approximate towards the corners; with a convergence
criterion it agrees with ours).

All arrays are float64, vectorised over a leading axis: points (N, 3), pixels and normalised
coordinates (N, 2), Jacobians (N, 2, 3) or (N, 2, 2).
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ...errors import CalibrationError

log = logging.getLogger(__name__)

__all__ = ["CameraModel", "DISTORTION_MODELS", "normalise_distortion_model"]

DISTORTION_MODELS = ("none", "radtan", "equidistant")
_ALIASES = {"radtan": "radtan", "radial-tangential": "radtan", "radial_tangential": "radtan",
            "plumb_bob": "radtan", "plumb-bob": "radtan", "pinhole-radtan": "radtan",
            "equidistant": "equidistant", "equi": "equidistant", "fisheye": "equidistant",
            "kannala_brandt": "equidistant", "kannala-brandt": "equidistant", "pinhole-equi": "equidistant",
            "none": "none", "": "none"}
_N_COEFFS = {"none": (0,), "radtan": (4, 5), "equidistant": (4,)}
_NEWTON_ITERS = 30
_NEWTON_TOL = 1e-14
_MIN_Z = 1e-9          # points closer than this to the image plane (or behind it) do not project
_SERIES_R = 1e-4       # below this normalised radius the fisheye Jacobian uses its series


def normalise_distortion_model(name: str) -> str:
    """Canonical distortion model name ("none" | "radtan" | "equidistant") for common aliases."""
    key = str(name).strip().lower()
    if key not in _ALIASES:
        raise CalibrationError(f"unknown camera distortion model {name!r}; supported: radtan "
                               "(radial-tangential, plumb_bob), equidistant (fisheye), none")
    return _ALIASES[key]


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics in pixels, distortion coefficients dimensionless (OpenCV order)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion_model: str = "none"
    distortion: tuple = field(default=())

    def __post_init__(self):
        model = normalise_distortion_model(self.distortion_model)
        object.__setattr__(self, "distortion_model", model)
        d = tuple(float(v) for v in self.distortion)
        if model == "none":
            if any(d):
                raise CalibrationError(f"distortion model 'none' with non-zero coefficients {d}; "
                                       "set distortion_model to radtan or equidistant")
            d = ()
        elif not d:
            d = (0.0,) * _N_COEFFS[model][0]
        object.__setattr__(self, "distortion", d)
        self._validate()

    def _validate(self) -> None:
        vals = (self.fx, self.fy, self.cx, self.cy) + self.distortion
        if not all(math.isfinite(float(v)) for v in vals):
            raise CalibrationError(f"camera intrinsics/distortion must be finite, got {vals}")
        if self.fx <= 0 or self.fy <= 0:
            raise CalibrationError(f"camera focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise CalibrationError(f"camera image size must be positive, got {self.width}x{self.height}")
        if len(self.distortion) not in _N_COEFFS[self.distortion_model]:
            raise CalibrationError(f"{self.distortion_model} distortion expects {_N_COEFFS[self.distortion_model]} "
                                   f"coefficients, got {len(self.distortion)}: {self.distortion}")

    # 1. constructors ------------------------------------------------------------------------
    @classmethod
    def from_calibration(cls, calibration: dict, camera: str | None = None) -> "CameraModel":
        """From the canonical calibration dict ("camera": {...}), a named entry of its "cameras"
        (EuRoC source: intrinsics, distortion_model, distortion_coefficients, resolution), or an
        EuRoC/Kalibr sensor.yaml mapping itself."""
        if not isinstance(calibration, dict):
            raise CalibrationError(f"camera calibration must be a mapping, got {type(calibration).__name__}")
        if camera is not None:
            cams = calibration.get("cameras") or {}
            if camera not in cams:
                raise CalibrationError(f"camera {camera!r} not in the calibration; available: {sorted(cams)}")
            return cls._from_entry(cams[camera], f"cameras.{camera}")
        if isinstance(calibration.get("camera"), dict):
            return cls._from_entry(calibration["camera"], "camera")
        if "intrinsics" in calibration:
            return cls._from_entry(calibration, "sensor.yaml")
        raise CalibrationError("no camera calibration: expected a 'camera' entry with model, distortion_model, "
                               "width, height, intrinsics [fx, fy, cx, cy], distortion (or set camera.intrinsics "
                               "in the config)")

    @classmethod
    def _from_entry(cls, e: dict, where: str) -> "CameraModel":
        model = str(e.get("model", e.get("camera_model", "pinhole"))).lower()
        if model != "pinhole":
            raise CalibrationError(f"{where}: camera model {model!r} is not supported (only pinhole)")
        intr = e.get("intrinsics")
        if not isinstance(intr, (list, tuple)) or len(intr) != 4:
            raise CalibrationError(f"{where}: 'intrinsics' must be [fx, fy, cx, cy], got {intr!r}")
        if "width" in e and "height" in e:
            size = (e["width"], e["height"])
        elif isinstance(e.get("resolution"), (list, tuple)) and len(e["resolution"]) == 2:
            size = tuple(e["resolution"])
        else:
            raise CalibrationError(f"{where}: image size missing (width/height or resolution [w, h])")
        dist = e.get("distortion", e.get("distortion_coefficients", []))
        dmodel = e.get("distortion_model", "radtan" if dist else "none")
        try:
            return cls(int(size[0]), int(size[1]), *(float(v) for v in intr),
                       distortion_model=dmodel, distortion=tuple(float(v) for v in (dist or [])))
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"{where}: non-numeric camera calibration ({exc})") from exc

    @classmethod
    def from_sensor_yaml(cls, path: str | Path) -> "CameraModel":
        """From an EuRoC/ASL camN/sensor.yaml file (the `%YAML:1.0` header is tolerated)."""
        p = Path(path)
        try:
            text = p.read_text(encoding="utf-8", errors="replace")
        except OSError as exc:
            raise CalibrationError(f"cannot read camera calibration {p}: {exc.strerror or exc}") from exc
        lines = [ln for ln in text.splitlines() if not ln.lstrip().startswith("%YAML")]
        try:
            data = yaml.safe_load("\n".join(lines))
        except yaml.YAMLError as exc:
            raise CalibrationError(f"{p}: not valid YAML ({str(exc).splitlines()[0]})") from exc
        return cls.from_calibration(data if isinstance(data, dict) else {})

    @classmethod
    def from_config(cls, camera_config: Any, calibration: dict | None = None) -> "CameraModel":
        """From config.CameraConfig (`intrinsics`, `distortion_model`, `distortion`, image size) when
        `intrinsics` is set, else from the recording's `calibration` dict."""
        intr = tuple(getattr(camera_config, "intrinsics", ()) or ())
        if not intr:
            if calibration is None:
                raise CalibrationError("no camera calibration in the recording and camera.intrinsics is empty; "
                                       "set camera.intrinsics, camera.image_width_px and camera.image_height_px")
            return cls.from_calibration(calibration)
        if len(intr) != 4:
            raise CalibrationError(f"camera.intrinsics must be [fx, fy, cx, cy], got {list(intr)}")
        w, h = int(camera_config.image_width_px), int(camera_config.image_height_px)
        if (w <= 0 or h <= 0) and calibration is not None and isinstance(calibration.get("camera"), dict):
            w, h = int(calibration["camera"].get("width", 0)), int(calibration["camera"].get("height", 0))
        if w <= 0 or h <= 0:
            raise CalibrationError("camera.intrinsics is set but the image size is unknown; set "
                                   "camera.image_width_px and camera.image_height_px")
        dist = tuple(camera_config.distortion or ())
        dmodel = camera_config.distortion_model if dist else "none"
        return cls(w, h, *intr, distortion_model=dmodel, distortion=dist)

    def scaled(self, sx: float, sy: float | None = None) -> "CameraModel":
        """The same lens seen through an image resized by (sx, sy) (pixel centres kept consistent)."""
        sy = sx if sy is None else sy
        return CameraModel(int(round(self.width * sx)), int(round(self.height * sy)), self.fx * sx, self.fy * sy,
                           (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5,
                           self.distortion_model, self.distortion)

    def cropped(self, x0: int, y0: int, width: int, height: int) -> "CameraModel":
        """The camera of the sub-image [y0:y0+height, x0:x0+width]."""
        return CameraModel(width, height, self.fx, self.fy, self.cx - x0, self.cy - y0,
                           self.distortion_model, self.distortion)

    # 2. matrices for OpenCV -----------------------------------------------------------------
    @property
    def K(self) -> np.ndarray:  # noqa: N802
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        """OpenCV distortion vector ((0,) * 4 for "none")."""
        return np.array(self.distortion if self.distortion else (0.0,) * 4, dtype=np.float64)

    @property
    def focal_px(self) -> float:
        """Mean focal length (px): converts normalised-plane distances to pixels."""
        return 0.5 * (self.fx + self.fy)

    # 3. lens: normalised <-> distorted normalised ----------------------------------------------
    def distort(self, xy_n) -> np.ndarray:
        """Undistorted normalised (N, 2) -> distorted normalised (N, 2)."""
        return self._distort(_as2(xy_n), jacobian=False)[0]

    def distort_jacobian(self, xy_n) -> tuple[np.ndarray, np.ndarray]:
        """(distorted (N, 2), d x_d / d x_n (N, 2, 2))."""
        return self._distort(_as2(xy_n), jacobian=True)

    def _distort(self, xy: np.ndarray, jacobian: bool):
        if self.distortion_model == "radtan":
            return _radtan(xy, self.distortion, jacobian)
        if self.distortion_model == "equidistant":
            return _equidistant(xy, self.distortion, jacobian)
        J = np.broadcast_to(np.eye(2), (len(xy), 2, 2)).copy() if jacobian else None
        return xy.copy(), J

    def undistort(self, xy_d, return_converged: bool = False):
        """Distorted normalised (N, 2) -> undistorted normalised (N, 2), by Newton iterations.
        With `return_converged`, also a bool mask of points whose inversion converged."""
        xy_d = _as2(xy_d)
        if self.distortion_model == "equidistant":
            out, ok = _undistort_equidistant(xy_d, self.distortion)
        elif self.distortion_model == "radtan":
            out, ok = self._undistort_newton(xy_d)
        else:
            out, ok = xy_d.copy(), np.ones(len(xy_d), bool)
        return (out, ok) if return_converged else out

    def _undistort_newton(self, xy_d: np.ndarray):
        if self.distortion_model == "radtan":
            return _undistort_radtan(xy_d, self.distortion)
        x = xy_d.copy()
        err = np.full(len(x), np.inf)
        for _ in range(_NEWTON_ITERS):
            f, J = self._distort(x, jacobian=True)
            e = f - xy_d
            err = np.abs(e).max(axis=1) if len(e) else err
            if not len(e) or err.max() < _NEWTON_TOL:
                break
            x = x - _solve2(J, e)
        ok = np.isfinite(x).all(axis=1) & (err < 1e-9)
        return x, ok

    # 4. pixels ------------------------------------------------------------------------------
    def normalized_to_pixel(self, xy_n) -> np.ndarray:
        """Undistorted normalised (N, 2) -> pixels (N, 2)."""
        d = self.distort(xy_n)
        return np.stack([self.fx * d[:, 0] + self.cx, self.fy * d[:, 1] + self.cy], axis=1)

    def pixel_to_normalized(self, px, return_converged: bool = False):
        """Pixels (N, 2) -> undistorted normalised (N, 2) (the inverse of `normalized_to_pixel`)."""
        px = _as2(px)
        d = np.stack([(px[:, 0] - self.cx) / self.fx, (px[:, 1] - self.cy) / self.fy], axis=1)
        return self.undistort(d, return_converged)

    def unproject(self, px) -> np.ndarray:
        """Pixels (N, 2) -> unit bearing vectors in C (N, 3)."""
        xy = self.pixel_to_normalized(px)
        rays = np.concatenate([xy, np.ones((len(xy), 1))], axis=1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def project(self, points_C) -> np.ndarray:
        """Points in C (N, 3), m -> pixels (N, 2); NaN for points with Z <= 1e-9 m."""
        return self._project(points_C, jacobian=False)[0]

    def project_jacobian(self, points_C) -> tuple[np.ndarray, np.ndarray]:
        """(pixels (N, 2), d px / d p_C (N, 2, 3) in px/m), analytic (eq. (S10) with the lens)."""
        return self._project(points_C, jacobian=True)

    def project_uv(self, points_C) -> tuple[np.ndarray, np.ndarray]:
        """`project` as two (N,) arrays (u, v) in px (NaN for Z <= 1e-9 m): the same arithmetic on
        1-D columns, without the (N, 2) packing (for the large LiDAR point sets)."""
        P = np.asarray(points_C, dtype=np.float64).reshape(-1, 3)
        return self.project_xyz(P[:, 0], P[:, 1], P[:, 2])

    def project_xyz(self, X: np.ndarray, Y: np.ndarray, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`project_uv` of points given as three (N,) coordinate columns in C (m)."""
        front = Z > _MIN_Z
        zs = np.where(front, Z, 1.0)
        x, y = X / zs, Y / zs
        if self.distortion_model == "radtan":
            xd, yd = _radtan_xy(x, y, self.distortion)[:2]
        elif self.distortion_model == "equidistant":
            d = _equidistant(np.stack([x, y], axis=1), self.distortion, False)[0]
            xd, yd = d[:, 0], d[:, 1]
        else:
            xd, yd = x, y
        u, v = self.fx * xd + self.cx, self.fy * yd + self.cy
        if not front.all():
            u[~front] = np.nan
            v[~front] = np.nan
        return u, v

    def _project(self, points_C, jacobian: bool):
        if not jacobian:
            u, v = self.project_uv(points_C)
            px = np.empty((u.size, 2))
            px[:, 0], px[:, 1] = u, v
            return px, None
        P = np.asarray(points_C, dtype=np.float64).reshape(-1, 3)
        z = P[:, 2]
        front = z > _MIN_Z
        zs = np.where(front, z, 1.0)
        xy = P[:, :2] / zs[:, None]
        d, Jd = self._distort(xy, jacobian)
        px = np.stack([self.fx * d[:, 0] + self.cx, self.fy * d[:, 1] + self.cy], axis=1)
        px[~front] = np.nan
        if not jacobian:
            return px, None
        Jn = np.zeros((len(P), 2, 3))                     # d x_n / d p_C
        Jn[:, 0, 0] = Jn[:, 1, 1] = 1.0 / zs
        Jn[:, :, 2] = -xy / zs[:, None]
        J = np.array([self.fx, self.fy])[None, :, None] * (Jd @ Jn)
        J[~front] = np.nan
        return px, J

    def in_image(self, px, border_px: float = 0.0) -> np.ndarray:
        """Bool mask of pixels inside [border, size - 1 - border] (NaN -> False)."""
        px = _as2(px)
        with np.errstate(invalid="ignore"):
            return ((px[:, 0] >= border_px) & (px[:, 0] <= self.width - 1 - border_px)
                    & (px[:, 1] >= border_px) & (px[:, 1] <= self.height - 1 - border_px))

    def to_dict(self) -> dict:
        """The canonical calibration "camera" entry."""
        return {"model": "pinhole", "distortion_model": self.distortion_model, "width": int(self.width),
                "height": int(self.height), "intrinsics": [self.fx, self.fy, self.cx, self.cy],
                "distortion": list(self.distortion)}


# --------------------------------------------------------------------------------------------
# Lens functions (vectorised)
# --------------------------------------------------------------------------------------------

def _as2(a) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    return a.reshape(-1, 2)


def _solve2(J: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Batched 2x2 solve J dx = e (singular -> zero step)."""
    a, b, c, d = J[:, 0, 0], J[:, 0, 1], J[:, 1, 0], J[:, 1, 1]
    det = a * d - b * c
    ok = np.abs(det) > 1e-300
    det = np.where(ok, det, 1.0)
    dx = np.stack([(d * e[:, 0] - b * e[:, 1]) / det, (-c * e[:, 0] + a * e[:, 1]) / det], axis=1)
    dx[~ok] = 0.0
    return dx


def _radtan_xy(x: np.ndarray, y: np.ndarray, coeffs: tuple):
    """Radial-tangential distortion of 1-D columns: (x_d, y_d, r^2, radial factor)."""
    k1, k2, p1, p2 = coeffs[:4]
    k3 = coeffs[4] if len(coeffs) > 4 else 0.0
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return xd, yd, r2, radial


def _radtan_jac(x, y, r2, radial, coeffs: tuple):
    """Entries (J00, J01 = J10, J11) of d x_d / d x_n of the radial-tangential model."""
    k1, k2, p1, p2 = coeffs[:4]
    k3 = coeffs[4] if len(coeffs) > 4 else 0.0
    drad = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)         # d radial / d r^2
    j00 = radial + 2.0 * x * x * drad + 2.0 * p1 * y + 6.0 * p2 * x
    j01 = 2.0 * x * y * drad + 2.0 * p1 * x + 2.0 * p2 * y
    j11 = radial + 2.0 * y * y * drad + 6.0 * p1 * y + 2.0 * p2 * x
    return j00, j01, j11


def _radtan(xy: np.ndarray, coeffs: tuple, jacobian: bool):
    x, y = xy[:, 0], xy[:, 1]
    xd, yd, r2, radial = _radtan_xy(x, y, coeffs)
    out = np.stack([xd, yd], axis=1)
    if not jacobian:
        return out, None
    J = np.empty((len(xy), 2, 2))
    J[:, 0, 0], J[:, 0, 1], J[:, 1, 1] = _radtan_jac(x, y, r2, radial, coeffs)
    J[:, 1, 0] = J[:, 0, 1]
    return out, J


def _undistort_radtan(xy_d: np.ndarray, coeffs: tuple):
    """Newton inversion of the radial-tangential model on 1-D columns (the steps of the generic
    loop in CameraModel._undistort_newton with _solve2, without the (N, 2, 2) Jacobian arrays)."""
    xd0, yd0 = xy_d[:, 0].copy(), xy_d[:, 1].copy()
    x, y = xd0.copy(), yd0.copy()
    err = np.full(len(x), np.inf)
    for _ in range(_NEWTON_ITERS):
        fx, fy, r2, radial = _radtan_xy(x, y, coeffs)
        e0, e1 = fx - xd0, fy - yd0
        err = np.maximum(np.abs(e0), np.abs(e1)) if len(x) else err
        if not len(x) or err.max() < _NEWTON_TOL:
            break
        a, b, d = _radtan_jac(x, y, r2, radial, coeffs)
        det = a * d - b * b                              # _solve2 with c = b
        ok = np.abs(det) > 1e-300
        det = np.where(ok, det, 1.0)
        dx, dy = (d * e0 - b * e1) / det, (-b * e0 + a * e1) / det
        x, y = x - np.where(ok, dx, 0.0), y - np.where(ok, dy, 0.0)
    out = np.stack([x, y], axis=1)
    ok = np.isfinite(out).all(axis=1) & (err < 1e-9)
    return out, ok


def _theta_d(th: np.ndarray, k: tuple) -> tuple[np.ndarray, np.ndarray]:
    """theta_d(theta) and d theta_d / d theta of the equidistant model."""
    t2 = th * th
    poly = 1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3])))
    dpoly = 1.0 + t2 * (3 * k[0] + t2 * (5 * k[1] + t2 * (7 * k[2] + t2 * 9 * k[3])))
    return th * poly, dpoly


def _equidistant(xy: np.ndarray, k: tuple, jacobian: bool):
    r = np.hypot(xy[:, 0], xy[:, 1])
    small = r < _SERIES_R
    rs = np.where(small, 1.0, r)
    th = np.arctan(rs)
    thd, dthd = _theta_d(th, k)
    s = np.where(small, 1.0 + (k[0] - 1.0 / 3.0) * r * r, thd / rs)      # theta_d / r
    out = xy * s[:, None]
    if not jacobian:
        return out, None
    # x_d = s(r) x_n: J = s I + (s'(r) / r) x_n x_n^T, s'(r) = (theta_d' theta'(r) r - theta_d) / r^2
    g = np.where(small, 2.0 * (k[0] - 1.0 / 3.0), (dthd * rs / (1.0 + rs * rs) - thd) / rs ** 3)
    J = s[:, None, None] * np.eye(2)[None] + g[:, None, None] * xy[:, :, None] * xy[:, None, :]
    return out, J


def _undistort_equidistant(xy_d: np.ndarray, k: tuple):
    """Solve theta_d(theta) = |x_d| by Newton, then x_n = x_d tan(theta) / theta_d."""
    thd = np.hypot(xy_d[:, 0], xy_d[:, 1])
    th = np.minimum(thd, math.pi / 2 - 1e-6)
    err = np.zeros_like(thd)
    for _ in range(_NEWTON_ITERS):
        f, df = _theta_d(th, k)
        e = f - thd
        err = np.abs(e)
        if not len(e) or err.max() < _NEWTON_TOL:
            break
        th = th - e / np.where(np.abs(df) > 1e-12, df, 1e-12)
    ok = (err < 1e-9) & (th >= 0.0) & (th < math.pi / 2) & (_theta_d(th, k)[1] > 0.0)
    small = thd < 1e-12
    scale = np.where(small, 1.0, np.tan(th) / np.where(small, 1.0, thd))
    return xy_d * scale[:, None], ok
