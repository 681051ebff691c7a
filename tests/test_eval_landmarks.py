"""eval.landmarks: along-ray surface error, re-expression with the true camera pose, and the
pose / structure decomposition (analytic worlds: a plane and a step)."""
from __future__ import annotations

import numpy as np
import pytest

from r2live_ti.eval.landmarks import decompose_errors, landmark_surface_errors, reexpress_in_true_frame
from r2live_ti.geometry import exp_so3


def _plane_cast(o, d):
    """Range along unit rays d from o to the plane z = 0 (inf when parallel or behind)."""
    t = -o[:, 2] / d[:, 2]
    return np.where(t > 0, t, np.inf)


def _step_cast(o, d):
    """Plane z = 0 for x < 0 and a raised plane z = 1 for x >= 0 (seen from above)."""
    t1 = (1.0 - o[:, 2]) / d[:, 2]
    x1 = o[:, 0] + t1 * d[:, 0]
    return np.where((t1 > 0) & (x1 >= 0.0), t1, _plane_cast(o, d))


def _scene(rng, n=50):
    c = np.column_stack([rng.uniform(-1, 1, n), rng.uniform(-1, 1, n), np.full(n, 3.0)])
    target = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-2, 2, n), np.zeros(n)])
    u = (target - c) / np.linalg.norm(target - c, axis=1, keepdims=True)
    return c, u, _plane_cast(c, u)


def test_surface_error_is_the_range_difference_along_the_ray():
    rng = np.random.default_rng(0)
    c, u, hit = _scene(rng)
    dz = rng.normal(0, 0.05, hit.size)
    err = landmark_surface_errors(c + (hit + dz)[:, None] * u, c, _plane_cast)
    np.testing.assert_allclose(err.errors_m, np.abs(dz), atol=1e-12)


def test_reexpress_removes_the_camera_pose_error():
    """A landmark placed relative to a wrong camera pose comes back to where the same camera-frame
    point lies from the true pose."""
    rng = np.random.default_rng(1)
    n = 20
    R_t = np.array([exp_so3(rng.normal(0, 1, 3)) for _ in range(n)])
    p_t = rng.normal(0, 2, (n, 3))
    R_e = np.array([R @ exp_so3(rng.normal(0, 0.05, 3)) for R in R_t])
    p_e = p_t + rng.normal(0, 0.1, (n, 3))
    p_C = rng.normal(0, 1, (n, 3)) + [0, 0, 4]
    P_est = np.einsum("nij,nj->ni", R_e, p_C) + p_e
    P_true = np.einsum("nij,nj->ni", R_t, p_C) + p_t
    np.testing.assert_allclose(reexpress_in_true_frame(P_est, R_e, p_e, R_t, p_t), P_true, atol=1e-12)


def test_decomposition_splits_pose_and_depth_exactly():
    rng = np.random.default_rng(2)
    c, u, hit = _scene(rng, 200)
    depth_err = rng.normal(0, 0.04, hit.size)
    P_struct = c + (hit + depth_err)[:, None] * u
    pose = rng.normal(0, 0.02, (hit.size, 3))
    dec = decompose_errors(P_struct + pose, P_struct, c, _plane_cast)
    assert dec.valid.all() and not dec.discontinuity.any()
    np.testing.assert_allclose(dec.depth_err_m, depth_err, atol=1e-12)
    np.testing.assert_allclose(dec.pose, pose, atol=1e-12)
    np.testing.assert_allclose(dec.total, pose + depth_err[:, None] * u, atol=1e-12)
    s = dec.summary()
    assert s["share_pose"] + s["share_structure"] + s["share_cross"] == pytest.approx(1.0, abs=1e-9)
    assert s["depth_abs_median_m"] == pytest.approx(np.median(np.abs(depth_err)))
    assert s["depth_mean_m"] == pytest.approx(np.mean(depth_err))
    assert 0.5 < s["share_structure"] / (np.mean(depth_err ** 2) / np.mean(np.sum(dec.total ** 2, 1))) < 1.5


def test_probe_flags_depth_discontinuities_only_near_the_edge():
    n = 40
    c = np.tile([0.0, 0.0, 5.0], (n, 1))
    x = np.linspace(-1.0, 1.0, n)                       # targets on the lower plane's level (z = 0) ...
    target = np.column_stack([x, np.zeros(n), np.where(x >= 0, 1.0, 0.0)])   # ... or on the step (z = 1)
    u = (target - c) / np.linalg.norm(target - c, axis=1, keepdims=True)
    hit = _step_cast(c, u)
    dec = decompose_errors(c + hit[:, None] * u, c + hit[:, None] * u, c, _step_cast, probe_rad=0.01)
    near = np.abs(x) < 0.03                               # within ~1 probe step (0.01 rad x 4-5 m)
    far = np.abs(x) > 0.15
    assert dec.discontinuity[near].all() and not dec.discontinuity[far].any()
    np.testing.assert_allclose(dec.depth_err_m, 0.0, atol=1e-12)
    assert dec.pixel_sens_m[near].min() > 0.5             # the step is 1 m high


def test_bad_shapes_raise():
    with pytest.raises(ValueError):
        decompose_errors(np.zeros((3, 3)), np.zeros((2, 3)), np.zeros((3, 3)), _plane_cast)
