"""CameraModel: projection and undistortion against OpenCV, analytic Jacobians against central
differences, construction from calibration dicts, EuRoC sensor.yaml and the config."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from r2live_ti.config import CameraConfig
from r2live_ti.errors import CalibrationError
from r2live_ti.estimator.vision.camera_model import CameraModel
from r2live_ti.geometry import numerical_jacobian

EUROC = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "euroc_v1_01_micro"
# EuRoC V1_01 cam0 (sensor.yaml): strong barrel distortion, a real calibration
RADTAN = CameraModel(752, 480, 458.654, 457.296, 367.215, 248.375, "radtan",
                     (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05))
RADTAN5 = CameraModel(640, 480, 500.0, 505.0, 321.0, 238.0, "radtan", (-0.2, 0.05, 1e-3, -5e-4, 0.01))
FISHEYE = CameraModel(752, 480, 290.0, 291.0, 370.0, 240.0, "equidistant", (0.1, -0.05, 0.01, -0.002))
PINHOLE = CameraModel(640, 512, 430.0, 431.0, 319.5, 255.5)
CV_ITER = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)


def _points(rng, n, half_fov_tan, z=(0.5, 8.0)):
    xy = rng.uniform(-1.0, 1.0, (n, 2)) * np.asarray(half_fov_tan)
    depth = rng.uniform(*z, (n, 1))
    return np.hstack([xy, np.ones((n, 1))]) * depth


def _in_image_pixels(cam, rng, n, margin=2.0):
    return np.column_stack([rng.uniform(margin, cam.width - 1 - margin, n),
                            rng.uniform(margin, cam.height - 1 - margin, n)])


@pytest.mark.parametrize("cam", [RADTAN, RADTAN5, PINHOLE], ids=["radtan4", "radtan5", "none"])
def test_project_matches_cv2_projectPoints(cam):
    rng = np.random.default_rng(1)
    P = _points(rng, 400, (0.8, 0.55))
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), cam.K, cam.dist_coeffs)
    np.testing.assert_allclose(cam.project(P), ref[:, 0], atol=1e-9)


def test_project_matches_cv2_fisheye():
    rng = np.random.default_rng(2)
    P = _points(rng, 400, (1.6, 1.0))
    ref, _ = cv2.fisheye.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), FISHEYE.K, FISHEYE.dist_coeffs)
    np.testing.assert_allclose(FISHEYE.project(P), ref[:, 0], atol=1e-9)


@pytest.mark.parametrize("cam", [RADTAN, RADTAN5], ids=["radtan4", "radtan5"])
def test_undistort_matches_cv2_undistortPoints(cam):
    rng = np.random.default_rng(3)
    px = _in_image_pixels(cam, rng, 500)
    ours, ok = cam.pixel_to_normalized(px, return_converged=True)
    assert ok.all()
    ref = cv2.undistortPoints(px.reshape(-1, 1, 2), cam.K, cam.dist_coeffs, criteria=CV_ITER)[:, 0]
    np.testing.assert_allclose(ours, ref, atol=1e-9)
    # and it inverts the forward model (OpenCV's default 5 iterations does not, near the corners)
    np.testing.assert_allclose(cam.normalized_to_pixel(ours), px, atol=1e-8)


def test_undistort_matches_cv2_fisheye():
    rng = np.random.default_rng(4)
    px = _in_image_pixels(FISHEYE, rng, 500)
    ours, ok = FISHEYE.pixel_to_normalized(px, return_converged=True)
    assert ok.all()
    ref = cv2.fisheye.undistortPoints(px.reshape(-1, 1, 2), FISHEYE.K, FISHEYE.dist_coeffs, criteria=CV_ITER)[:, 0]
    np.testing.assert_allclose(ours, ref, atol=1e-9)
    np.testing.assert_allclose(FISHEYE.normalized_to_pixel(ours), px, atol=1e-8)


@pytest.mark.parametrize("cam", [RADTAN, RADTAN5, FISHEYE, PINHOLE], ids=["radtan4", "radtan5", "fisheye", "none"])
def test_project_jacobian_vs_central_differences(cam):
    rng = np.random.default_rng(5)
    P = _points(rng, 30, (0.7, 0.5), z=(0.8, 5.0))
    P = np.vstack([P, [[1e-6, -2e-6, 2.0], [0.0, 0.0, 1.5]]])     # near the axis (fisheye series branch)
    px, J = cam.project_jacobian(P)
    np.testing.assert_allclose(px, cam.project(P), atol=1e-12)
    for k in range(len(P)):
        num = numerical_jacobian(lambda p: cam.project(p[None])[0], P[k], eps=1e-6)
        np.testing.assert_allclose(J[k], num, rtol=1e-6, atol=1e-5 * np.abs(num).max())


@pytest.mark.parametrize("cam", [RADTAN, FISHEYE], ids=["radtan", "fisheye"])
def test_distort_jacobian_vs_central_differences(cam):
    rng = np.random.default_rng(6)
    xy = np.vstack([rng.uniform(-0.8, 0.8, (20, 2)), [[3e-5, -1e-5], [0.0, 0.0]]])
    _, J = cam.distort_jacobian(xy)
    for k in range(len(xy)):
        num = numerical_jacobian(lambda v: cam.distort(v[None])[0], xy[k], eps=1e-7)
        np.testing.assert_allclose(J[k], num, atol=1e-7)


def test_behind_camera_and_in_image():
    px = RADTAN.project([[0.1, 0.1, -1.0], [0.0, 0.0, 0.0], [0.0, 0.0, 2.0]])
    assert np.isnan(px[:2]).all() and np.isfinite(px[2]).all()
    np.testing.assert_allclose(px[2], [RADTAN.cx, RADTAN.cy])
    inside = RADTAN.in_image(np.array([[0.0, 0.0], [751.0, 479.0], [751.5, 10.0], [np.nan, 3.0]]))
    assert inside.tolist() == [True, True, False, False]


def test_unproject_is_unit_ray_through_pixel():
    rng = np.random.default_rng(7)
    px = _in_image_pixels(RADTAN, rng, 50)
    rays = RADTAN.unproject(px)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(RADTAN.project(rays * 3.7), px, atol=1e-8)


def test_scaled_and_cropped_cameras_follow_the_image():
    rng = np.random.default_rng(8)
    P = _points(rng, 50, (0.6, 0.4))
    sx, sy = 640 / 752, 512 / 480
    s = RADTAN.scaled(sx, sy)
    assert (s.width, s.height) == (640, 512)
    px = RADTAN.project(P)
    np.testing.assert_allclose(s.project(P), np.column_stack([(px[:, 0] + 0.5) * sx - 0.5,
                                                              (px[:, 1] + 0.5) * sy - 0.5]), atol=1e-9)
    c = RADTAN.cropped(56, 20, 640, 440)
    np.testing.assert_allclose(c.project(P), px - [56, 20], atol=1e-9)


def test_from_canonical_calibration_dict_and_round_trip():
    cal = {"camera": {"model": "pinhole", "distortion_model": "equidistant", "width": 752, "height": 480,
                      "intrinsics": [290.0, 291.0, 370.0, 240.0], "distortion": [0.1, -0.05, 0.01, -0.002]}}
    cam = CameraModel.from_calibration(cal)
    assert cam == FISHEYE
    assert CameraModel.from_calibration({"camera": cam.to_dict()}) == cam


def test_from_euroc_sensor_yaml_and_source_calibration():
    yaml_path = EUROC / "mav0" / "cam0" / "sensor.yaml"
    if not yaml_path.is_file():
        pytest.skip(f"EuRoC micro recording not found at {EUROC} (../shared/data beside the repository)")
    from r2live_ti.io.sources.euroc_source import EurocSource

    from_yaml = CameraModel.from_sensor_yaml(yaml_path)
    assert from_yaml == RADTAN                                    # numbers as printed in sensor.yaml
    cal = EurocSource(EUROC).calibration()
    assert CameraModel.from_calibration(cal) == RADTAN            # canonical "camera" entry (cam0)
    cam1 = CameraModel.from_calibration(cal, camera="cam1")
    assert cam1.width == 752 and cam1.distortion_model == "radtan" and cam1 != RADTAN


def test_from_config_overrides_or_falls_back():
    cfg = CameraConfig(intrinsics=(430.0, 431.0, 319.5, 255.5), image_width_px=640, image_height_px=512)
    assert CameraModel.from_config(cfg) == PINHOLE
    cfg2 = CameraConfig(intrinsics=(500.0, 505.0, 321.0, 238.0), distortion=(-0.2, 0.05, 1e-3, -5e-4, 0.01),
                        image_width_px=640, image_height_px=480)
    assert CameraModel.from_config(cfg2) == RADTAN5
    assert CameraModel.from_config(CameraConfig(), {"camera": FISHEYE.to_dict()}) == FISHEYE
    with pytest.raises(CalibrationError, match="camera.intrinsics"):
        CameraModel.from_config(CameraConfig())
    with pytest.raises(CalibrationError, match="image size"):
        CameraModel.from_config(CameraConfig(intrinsics=(1.0, 1.0, 0.0, 0.0)))


@pytest.mark.parametrize("entry, match", [
    ({"model": "omni", "intrinsics": [1, 1, 0, 0], "width": 2, "height": 2}, "only pinhole"),
    ({"intrinsics": [1, 1, 0], "width": 2, "height": 2}, "fx, fy, cx, cy"),
    ({"intrinsics": [1, 1, 0, 0]}, "image size"),
    ({"intrinsics": [1, 1, 0, 0], "width": 2, "height": 2, "distortion_model": "equidistant",
      "distortion": [0.1, 0.2]}, "expects"),
    ({"intrinsics": [1, 1, 0, 0], "width": 2, "height": 2, "distortion_model": "mei"}, "unknown camera distortion"),
    ({"intrinsics": [-1, 1, 0, 0], "width": 2, "height": 2}, "positive"),
    ({"intrinsics": [1, float("nan"), 0, 0], "width": 2, "height": 2}, "finite"),
])
def test_bad_calibration_raises_calibration_error(entry, match):
    with pytest.raises(CalibrationError, match=match):
        CameraModel.from_calibration({"camera": entry})


def test_missing_calibration_says_how_to_fix():
    with pytest.raises(CalibrationError, match="camera.intrinsics"):
        CameraModel.from_calibration({"imu": {}})
    with pytest.raises(CalibrationError, match="available"):
        CameraModel.from_calibration({"cameras": {"cam0": {}}}, camera="cam7")
