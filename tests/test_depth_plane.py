"""LidarDepthLookup's plane-fit depth (camera.depth_plane_fit): the ray cut with a plane through the
front-surface LiDAR points of the 2 x 2 z-buffer cells around its pixel, against a per-ray NumPy
reference and against the cell mean on slanted, noisy planes."""
from __future__ import annotations

import numpy as np
import pytest

from r2live_ti.estimator.vio import LidarDepthLookup
from test_livo_scenario import _camera           # the 640 x 480 pinhole of the z-buffer tests


def _slanted_plane(rng, slant_deg: float, n: int = 60000, noise_m: float = 0.02):
    """Camera-frame points on the plane through (0, 0, 5) m tilted slant_deg about y, with range
    noise; and the plane's (normal, point) to cut rays with."""
    nrm = np.array([np.sin(np.radians(slant_deg)), 0.0, -np.cos(np.radians(slant_deg))])
    dirs = np.column_stack([rng.uniform(-0.8, 0.8, n), rng.uniform(-0.6, 0.6, n), np.ones(n)])
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    t = (nrm @ np.array([0.0, 0.0, 5.0])) / (dirs @ nrm)
    keep = (t > 0.5) & (t < 30.0)
    r = t[keep] + rng.normal(0.0, noise_m, keep.sum())
    return nrm, dirs[keep] * r[:, None]


def _rays(rng, n: int = 2000) -> np.ndarray:
    U = np.column_stack([rng.uniform(-0.7, 0.7, n), rng.uniform(-0.5, 0.5, n), np.ones(n)])
    return U / np.linalg.norm(U, axis=1, keepdims=True)


def _reference(look: LidarDepthLookup, P_C: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Per ray, in plain NumPy: the points whose pixel falls in the ray's 2 x 2 block of cells, the
    near band of the nearest of them, lstsq of 1 / Z on (1, x, y), the same acceptance tests."""
    cam, cs = look.camera, look.cell_px
    nc, nr = look._ncols, look._zmin.size // look._ncols
    px_pts = cam.project(P_C)
    cell = (px_pts[:, 1].astype(int) // cs) * nc + px_pts[:, 0].astype(int) // cs
    out = np.full(len(U), np.nan)
    for k, u in enumerate(U):
        q = cam.project(u[None] / u[2])[0]
        c0 = int(np.clip(np.floor(q[0] / cs - 0.5), 0, nc - 2))
        r0 = int(np.clip(np.floor(q[1] / cs - 0.5), 0, nr - 2))
        block = {(r0 + i) * nc + c0 + j for i in (0, 1) for j in (0, 1)}
        m = np.isin(cell, list(block))
        if not m.any():
            continue
        Z = P_C[m, 2]
        near = Z <= Z.min() + max(look.near_band_m, look.near_band_rel * Z.min())
        S, Zs = P_C[m][near], Z[near]
        x, y = S[:, 0] / Zs, S[:, 1] / Zs
        if Zs.size < 6 or np.linalg.eigvalsh(np.cov(np.vstack([x, y]), bias=True))[0] * cam.focal_px ** 2 < 1.0:
            continue
        coef, *_ = np.linalg.lstsq(np.column_stack([np.ones_like(x), x, y]), 1.0 / Zs, rcond=None)
        w = coef @ np.array([1.0, u[0] / u[2], u[1] / u[2]])
        band = max(look.near_band_m, look.near_band_rel * Zs.min())
        if w > 0 and Zs.min() - band <= 1.0 / w <= Zs.max() + band:
            out[k] = (1.0 / w) / u[2]
    return out


@pytest.mark.parametrize("lazy", [False, True])
def test_plane_fit_depth_equals_a_per_ray_reference(lazy):
    """Fast: the batched fit (eager and lazy z-buffer) gives the reference's depths to 1e-9 m, and the
    cell mean wherever the reference finds no plane."""
    rng = np.random.default_rng(7)
    _, P = _slanted_plane(rng, 60.0, n=30000)
    look = LidarDepthLookup(_camera(), keep_scans=1, cell_px=8, lazy=lazy, plane_fit=True)
    look.add_points(P)
    look.prepare(np.eye(3), np.zeros(3))
    U = _rays(rng, 400)
    got = look.lookup_rays(np.zeros(3), U)
    cell_mean = look.lookup_rays(np.zeros(3), U, plane=False)
    ref = _reference(look, P, U)
    has_cell = np.isfinite(cell_mean)
    fit = has_cell & np.isfinite(ref)
    assert fit.sum() > 200 and (has_cell & ~np.isfinite(ref)).sum() > 10    # both branches occur
    np.testing.assert_allclose(got[fit], ref[fit], rtol=0, atol=1e-9)
    np.testing.assert_array_equal(got[has_cell & ~np.isfinite(ref)], cell_mean[has_cell & ~np.isfinite(ref)])
    assert np.array_equal(np.isfinite(got), has_cell)                       # the plane never adds a ray


@pytest.mark.parametrize("slant_deg", [30.0, 60.0, 75.0])
def test_plane_fit_depth_beats_the_cell_mean_on_slanted_noisy_planes(slant_deg):
    """Fast: 2 cm range noise; the cell mean's error grows with the slope across the 8 px cell, the
    plane's stays near the noise averaged over the patch (median |error| measured 0.24 / 0.41 /
    0.55 cm against 1.5 / 3.1 / 2.6 cm for the cell mean at 30 / 60 / 75 deg). Both lean to the
    front at grazing angles (the near band keeps a point more readily when its noise is negative):
    median -0.01 / -0.20 / -0.32 cm, the cell mean -0.01 / -0.45 / -0.68 cm."""
    rng = np.random.default_rng(3)
    nrm, P = _slanted_plane(rng, slant_deg)
    look = LidarDepthLookup(_camera(), keep_scans=1, cell_px=8, lazy=True, plane_fit=True)
    look.add_points(P)
    look.prepare(np.eye(3), np.zeros(3))
    U = _rays(rng)
    true = (nrm @ np.array([0.0, 0.0, 5.0])) / (U @ nrm)
    plane = look.lookup_rays(np.zeros(3), U)
    cell = look.lookup_rays(np.zeros(3), U, plane=False)
    ok = np.isfinite(plane) & np.isfinite(cell)
    e_plane, e_cell = np.abs(plane - true)[ok], np.abs(cell - true)[ok]
    assert ok.sum() > 1000
    assert np.median(e_plane) < 0.01
    assert np.median(e_plane) < 0.35 * np.median(e_cell)
    bias_plane, bias_cell = np.median((plane - true)[ok]), np.median((cell - true)[ok])
    assert abs(bias_plane) < 0.005 and abs(bias_plane) <= abs(bias_cell) + 1e-4


def test_plane_fit_depth_takes_the_front_surface_and_the_single_ray_call():
    """Fast: a box face 2 m away (x / z in [0.1, 0.5]) in front of a 4 m wall seen around it: a ray
    on the face 2 px from its border, whose 2 x 2 cells hold wall points too, gets the face's depth
    (the near band leaves the wall out), a ray on the wall the wall's; __call__ answers as
    lookup_rays does."""
    rng = np.random.default_rng(0)
    look = LidarDepthLookup(_camera(), keep_scans=2, cell_px=8, plane_fit=True)
    xy = rng.uniform(-1.5, 1.5, (40000, 2))
    wall = np.column_stack([xy, np.full(len(xy), 4.0)])
    look.add_points(wall[(xy[:, 0] / 4.0 < 0.1) | (xy[:, 0] / 4.0 > 0.5)])       # the wall around the face
    face = np.column_stack([rng.uniform(0.2, 1.0, 20000), rng.uniform(-1.0, 1.0, 20000), np.full(20000, 2.0)])
    look.add_points(face + rng.normal(0.0, 0.02, face.shape) * [0, 0, 1])
    look.prepare(np.eye(3), np.zeros(3))
    U = np.array([[(362.0 - 320.0) / 400.0, 0.1, 1.0], [-0.3, 0.2, 1.0]])     # u = 362 px: cells 44 (wall), 45
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    d = look.lookup_rays(np.zeros(3), U)
    assert d[0] == pytest.approx(2.0 / U[0, 2], abs=0.01)
    assert d[1] == pytest.approx(4.0 / U[1, 2], abs=1e-6)                 # noise-free wall: exact
    assert look(np.zeros(3), U[0]) == d[0] and look(np.zeros(3), U[1]) == d[1]

