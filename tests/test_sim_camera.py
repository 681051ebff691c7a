"""Simulated camera: OpenCV-consistent radtan model, markers drawn where project() says, photometry."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from r2live_ti.errors import ConfigError
from r2live_ti.sim import textures as tx
from r2live_ti.sim.camera import CameraModel
from r2live_ti.sim.raycast import RayCaster
from r2live_ti.sim.world import Material, WorldBuilder, build_world

# camera looking along +x of G: z_C = x_G, x_C = -y_G, y_C = -z_G
R_GC_FWD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
CAMERAS = [CameraModel(),
           CameraModel(640, 512, 420.0, 425.0, 322.0, 251.0, -0.28, 0.07, 8e-4, -5e-4),
           CameraModel(320, 240, 260.0, 260.0, 159.5, 119.5, 0.05, -0.01, 0.0, 0.0)]


@pytest.mark.parametrize("cam", CAMERAS)
def test_project_matches_opencv(cam):
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-1.5, 1.5, 500), rng.uniform(-1.2, 1.2, 500), rng.uniform(1.0, 4.0, 500)])
    ref, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, cam.dist)
    assert np.allclose(cam.project(pts), ref[:, 0], atol=1e-9)
    assert np.all(np.isnan(cam.project(np.array([[0.1, 0.2, -1.0]]))))


@pytest.mark.parametrize("cam", CAMERAS)
def test_unproject_inverts_project_and_matches_opencv(cam):
    rays = cam.pixel_rays()
    assert rays.shape == (cam.width * cam.height, 3)
    assert np.allclose(np.linalg.norm(rays, axis=1), 1.0)
    v, u = np.mgrid[0:cam.height, 0:cam.width]
    px = np.stack([u.ravel(), v.ravel()], axis=1).astype(np.float64)
    assert np.abs(cam.project(rays) - px).max() < 1e-6
    sub = px[::97]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    ref = cv2.undistortPoints(sub.reshape(-1, 1, 2), cam.K, cam.dist, criteria=crit)[:, 0]
    assert np.abs(cam.undistort_normalised(sub) - ref).max() < 1e-6


def _marker_world(cam: CameraModel, targets_px: np.ndarray, depth_m: float = 5.0, radius_m: float = 0.06):
    """A white wall at x = depth_m with small black-dot markers placed on the rays of target pixels."""
    bld = WorldBuilder("markers", 0)
    white = Material(tx.UNIFORM, (0.9, 0.9, 0.9), (0, 0, 0), 1.0, (0, 0, 0, 0))
    bld.quad((depth_m, 20.0, -20.0), (0, -40.0, 0), (0, 0, 40.0), white)
    rays_G = cam.unproject(targets_px) @ R_GC_FWD.T
    centres = rays_G * ((depth_m - 0.01) / rays_G[:, :1])
    half = 0.2
    for c in centres:
        dot = Material(tx.DOT, (0.9, 0.9, 0.9), (0.02, 0.02, 0.02), 1.0, (half, half, radius_m, 0))
        bld.quad(c + np.array([0.0, half, -half]), (0, -2 * half, 0), (0, 0, 2 * half), dot)
    return bld.build(np.zeros((2, 3))), centres


def _dot_centroids(img: np.ndarray, guess_px: np.ndarray, win: int = 12) -> np.ndarray:
    out = []
    for u, v in np.round(guess_px).astype(int):
        patch = img[v - win:v + win + 1, u - win:u + win + 1].astype(np.float64)
        border = np.concatenate([patch[0], patch[-1], patch[:, 0], patch[:, -1]])
        patch = np.maximum(np.median(border) - patch, 0.0)  # darkness above the local background
        patch[patch < 3.0] = 0.0
        vv, uu = np.mgrid[-win:win + 1, -win:win + 1]
        out.append([u + (patch * uu).sum() / patch.sum(), v + (patch * vv).sum() / patch.sum()])
    return np.array(out)


@pytest.mark.parametrize("cam", CAMERAS[:2])
def test_markers_appear_where_project_puts_them(ti_cpu, cam):
    w, h = cam.width, cam.height
    targets = np.array([[40.0, 40.0], [w - 41.0, 40.0], [w / 2 + 0.3, h / 2 - 0.4], [40.0, h - 41.0],
                        [w - 41.0, h - 41.0], [200.6, 150.2], [500.3, 380.7]])
    world, centres = _marker_world(cam, targets)
    rc = RayCaster(world)
    img = cam.render(rc, R_GC_FWD, np.zeros(3), np.random.default_rng(0), noise=False)
    assert img.shape == (h, w) and img.dtype == np.uint8
    predicted = cam.project(centres @ R_GC_FWD)  # p_C = R_GC^T p_G with p_GC = 0
    assert np.abs(predicted - targets).max() < 1e-6
    found = _dot_centroids(img, predicted)
    err = np.linalg.norm(found - predicted, axis=1)
    assert err.max() < 0.1, err  # noise-free render; measured <= 0.04 px
    # the test can tell: ignoring the distortion would misplace the corner markers by pixels
    pinhole = CameraModel(w, h, cam.fx, cam.fy, cam.cx, cam.cy, 0.0, 0.0, 0.0, 0.0)
    assert np.linalg.norm(pinhole.project(centres @ R_GC_FWD) - found, axis=1).max() > 3.0


def test_colour_exposure_noise_and_determinism(ti_cpu):
    cam = CameraModel(160, 128, 110.0, 110.0, 79.5, 63.5, -0.1, 0.01, 0.0, 0.0)
    bld = WorldBuilder("red", 0)
    red = Material(tx.CHECKER, (0.8, 0.2, 0.1), (0.4, 0.1, 0.05), 0.5)
    bld.quad((4.0, 10.0, -10.0), (0, -20.0, 0), (0, 0, 20.0), red)
    rc = RayCaster(bld.build(np.zeros((2, 3))))
    bgr = cam.render(rc, R_GC_FWD, np.zeros(3), np.random.default_rng(0), encoding="bgr8", noise=False)
    assert bgr.shape == (128, 160, 3)
    b, g, r = (bgr[..., k].astype(float).mean() for k in range(3))
    assert r > g > b  # a red wall in BGR order
    clean = cam.render(rc, R_GC_FWD, np.zeros(3), np.random.default_rng(0), noise=False).astype(float)
    dark = cam.render(rc, R_GC_FWD, np.zeros(3), np.random.default_rng(0), 0.5, noise=False).astype(float)
    assert dark.mean() / clean.mean() == pytest.approx(0.5, abs=0.02)
    noisy = cam.render(rc, R_GC_FWD, np.zeros(3), np.random.default_rng(0)).astype(float)
    sh = cam.shading
    expected = np.sqrt(sh.read_sigma_dn ** 2 + sh.shot_gain * clean)
    ratio = (noisy - clean).std() / np.sqrt((expected ** 2).mean())
    assert 0.85 < ratio < 1.15
    again = cam.render(rc, R_GC_FWD, np.zeros(3), np.random.default_rng(0))
    other = cam.render(rc, R_GC_FWD, np.zeros(3), np.random.default_rng(1))
    assert np.array_equal(again, noisy.astype(np.uint8)) and not np.array_equal(again, other)


def test_building_views_are_rich_in_corners(ti_cpu):
    world = build_world("building", 0)
    rc = RayCaster(world)
    cam = CameraModel()
    rng = np.random.default_rng(0)
    counts = []
    for k in (20, 150, 420):
        p = world.waypoints[k]
        fwd = world.waypoints[k + 1] - p
        z = fwd / np.linalg.norm(fwd)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        img = cam.render(rc, np.stack([x, np.cross(z, x), z], axis=1), p, rng)
        corners = cv2.goodFeaturesToTrack(img, maxCorners=500, qualityLevel=0.01, minDistance=10)
        counts.append(0 if corners is None else len(corners))
    assert min(counts) >= 150, counts


def test_calibration_round_trip_and_validation():
    cam = CAMERAS[1]
    calib = cam.to_calibration()
    assert calib["distortion_model"] == "radtan" and calib["intrinsics"] == [420.0, 425.0, 322.0, 251.0]
    back = CameraModel.from_calibration(calib)
    assert back.K.tolist() == cam.K.tolist() and back.dist.tolist() == cam.dist.tolist()
    with pytest.raises(ConfigError):
        CameraModel(width=0)
    with pytest.raises(ConfigError):
        CameraModel().render(None, np.eye(3), np.zeros(3), np.random.default_rng(0), encoding="rgb16")
