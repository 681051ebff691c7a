"""Camera reprojection model (estimator/models/camera_reproj.py): H_s^c and F_Ps vs central
differences on the manifold, the normal equations vs a naive dense H^T Sigma^-1 H, gating and
validity, and one iterated update with the camera alone pulling a perturbed pose back."""
from __future__ import annotations

import numpy as np
import pytest

from r2live_ti.errors import EstimatorError
from r2live_ti.estimator.esikf import iterated_update
from r2live_ti.estimator.models.camera_reproj import (CHI2_95_2DOF, FULL_COLS, POSE_COLS, CameraReprojModel,
                                                      reprojection_jacobians)
from r2live_ti.estimator.state import DIM, FilterState, NavState, indices, initial_covariance
from r2live_ti.estimator.vision.camera_model import CameraModel
from r2live_ti.estimator.vision.landmarks import VisibleLandmarks
from r2live_ti.geometry import exp_so3, log_so3, numerical_jacobian_manifold

# the camera looks along the IMU x axis (z_C = x_I, x_C = -y_I, y_C = -z_I)
R_IC0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def camera(distorted: bool = True) -> CameraModel:
    if distorted:
        return CameraModel(640, 480, 400.0, 410.0, 320.5, 239.5, "radtan", (-0.2, 0.05, 1e-3, -5e-4))
    return CameraModel(640, 480, 400.0, 400.0, 319.5, 239.5)


def nav(rng, t_s: float = 1.0) -> NavState:
    return NavState(exp_so3(rng.normal(size=3) * 0.3), rng.normal(size=3),
                    R_IC0 @ exp_so3(rng.normal(size=3) * 0.05), np.array([0.05, -0.02, 0.03]),
                    rng.normal(size=3), np.zeros(3), np.zeros(3), t_s)


def landmarks_in_view(rng, cam: CameraModel, x: NavState, n: int, depth=(3.0, 12.0)) -> np.ndarray:
    """World points that project inside the image at pose x (uniform pixels, random depth)."""
    px = np.stack([rng.uniform(30, cam.width - 30, n), rng.uniform(30, cam.height - 30, n)], axis=1)
    rays = cam.unproject(px)
    p_C = rays / rays[:, 2:3] * rng.uniform(*depth, n)[:, None]
    p_I = p_C @ x.R_IC.T + x.p_IC
    return p_I @ x.R_GI.T + x.p_GI


def visible(cam, x, P_G, cov_std_m=0.0, pixel_noise=0.0, rng=None) -> VisibleLandmarks:
    px, *_ = reprojection_jacobians(cam, P_G, x.R_GI, x.p_GI, x.R_IC, x.p_IC)
    if pixel_noise:
        px = px + rng.normal(size=px.shape) * pixel_noise
    n = P_G.shape[0]
    cov = np.repeat((cov_std_m ** 2 * np.eye(3))[None], n, axis=0)
    return VisibleLandmarks(np.arange(n), np.arange(n), px, cam.pixel_to_normalized(px), P_G, cov)


def plus12(x: NavState, d: np.ndarray) -> NavState:
    dx = np.zeros(DIM)
    dx[FULL_COLS] = d
    return x.boxplus(dx)


def test_h_matches_central_differences_on_the_manifold():
    rng = np.random.default_rng(1)
    cam = camera()
    x = nav(rng)
    P_G = landmarks_in_view(rng, cam, x, 6)
    _, _, H, F = reprojection_jacobians(cam, P_G, x.R_GI, x.p_GI, x.R_IC, x.p_IC)
    for k in range(P_G.shape[0]):
        def f(s, k=k):
            return reprojection_jacobians(cam, P_G[k:k + 1], s.R_GI, s.p_GI, s.R_IC, s.p_IC)[0][0]
        Hn = numerical_jacobian_manifold(f, x, plus12, dim=12, eps=1e-6)
        np.testing.assert_allclose(H[k], Hn, rtol=1e-5, atol=1e-4 * np.abs(Hn).max())
        Fn = numerical_jacobian_manifold(
            lambda P, k=k: reprojection_jacobians(cam, P[None], x.R_GI, x.p_GI, x.R_IC, x.p_IC)[0][0],
            P_G[k], lambda P, d: P + d, dim=3)
        np.testing.assert_allclose(F[k], Fn, rtol=1e-5, atol=1e-4 * np.abs(Fn).max())
    assert np.abs(H[:, :, 6:]).max() > 1.0          # extrinsic columns are not trivially zero


def naive_normal_equations(model: CameraReprojModel, x: NavState, m: int):
    """Dense stacked H (2N x m), block-diagonal Sigma, computed one feature at a time."""
    rows_H, rows_e, blocks = [], [], []
    for k in range(len(model)):
        px, p_C, H, F = reprojection_jacobians(model.camera, model.P_G[k:k + 1], x.R_GI, x.p_GI, x.R_IC, x.p_IC)
        if not (p_C[0, 2] > model.min_depth_m and model.camera.in_image(px)[0]):
            continue
        rows_H.append(H[0, :, :m])
        rows_e.append(px[0] - model.z[k])
        blocks.append(model.sigma2 * np.eye(2) + F[0] @ model.cov_G[k] @ F[0].T)
    Hs, es = np.vstack(rows_H), np.concatenate(rows_e)
    Sig = np.zeros((es.size, es.size))
    for i, B in enumerate(blocks):
        Sig[2 * i:2 * i + 2, 2 * i:2 * i + 2] = B
    Si = np.linalg.inv(Sig)
    return Hs.T @ Si @ Hs, Hs.T @ Si @ es, es @ Si @ es, len(blocks)


@pytest.mark.parametrize("extrinsic", [True, False])
def test_normal_equations_equal_the_dense_computation(extrinsic):
    rng = np.random.default_rng(2)
    cam = camera()
    x = nav(rng)
    P_G = landmarks_in_view(rng, cam, x, 40)
    vis = visible(cam, x, P_G, cov_std_m=0.05, pixel_noise=0.7, rng=rng)
    # evaluate at a slightly different state so residuals are non-trivial
    x1 = plus12(x, rng.normal(size=12) * 2e-3)
    model = CameraReprojModel(cam, vis, 0.8, huber_px=None, chi2_gate=None, estimate_extrinsic=extrinsic)
    ne = model.normal_equations(x1)
    m = 12 if extrinsic else 6
    A, b, sq, n = naive_normal_equations(model, x1, m)
    np.testing.assert_array_equal(ne.cols, FULL_COLS if extrinsic else POSE_COLS)
    np.testing.assert_allclose(ne.A, A, rtol=1e-9, atol=1e-9 * np.abs(A).max())
    np.testing.assert_allclose(ne.b, b, rtol=1e-9, atol=1e-9 * np.abs(b).max())
    assert ne.sq_sum == pytest.approx(sq, rel=1e-9)
    assert ne.n == 2 * n and n == 40


def test_landmark_covariance_inflates_the_noise():
    rng = np.random.default_rng(3)
    cam = camera(False)
    x = nav(rng)
    P_G = landmarks_in_view(rng, cam, x, 30)
    tight = CameraReprojModel(cam, visible(cam, x, P_G, 0.0), 1.0, None, None).normal_equations(x)
    loose = CameraReprojModel(cam, visible(cam, x, P_G, 0.2), 1.0, None, None).normal_equations(x)
    # eq. (20): a landmark uncertainty can only lower the information
    assert np.linalg.eigvalsh(tight.A - loose.A)[0] > -1e-6 * np.abs(tight.A).max()
    assert np.trace(loose.A) < 0.8 * np.trace(tight.A)


def test_invalid_features_are_dropped_and_outliers_gated():
    rng = np.random.default_rng(4)
    cam = camera(False)
    x = nav(rng)
    P_G = landmarks_in_view(rng, cam, x, 30)
    vis = visible(cam, x, P_G, 0.0)
    z = vis.px.copy()
    z[:5] += np.array([25.0, -18.0])                    # 5 gross outliers
    p_C = ((P_G - x.p_GI) @ x.R_GI - x.p_IC) @ x.R_IC
    P_bad = P_G.copy()
    # one landmark behind the camera, one that projects outside the image
    P_bad[5] = x.R_GI @ (x.R_IC @ (p_C[5] * np.array([1, 1, -1])) + x.p_IC) + x.p_GI
    P_bad[6] = x.R_GI @ (x.R_IC @ (np.array([30.0, 0.0, 1.0]) * p_C[6, 2]) + x.p_IC) + x.p_GI
    vis = VisibleLandmarks(vis.index, vis.ids, z, vis.xy, P_bad, vis.cov_G)
    gated = CameraReprojModel(cam, vis, 1.0, huber_px=None, chi2_gate=CHI2_95_2DOF)
    ne = gated.normal_equations(x)
    assert gated.n_invalid == 2 and gated.n_gated == 5 and gated.n_used == 23
    assert ne.n == 46 and ne.sq_sum == pytest.approx(0.0, abs=1e-12)
    assert not gated.last_mask[:7].any()
    # without the gate the outliers stay in, Huber-weighted (w = k / r < 1)
    hub = CameraReprojModel(cam, vis, 1.0, huber_px=1.5, chi2_gate=None)
    ne2 = hub.normal_equations(x)
    assert hub.n_used == 28 and np.all(hub.last_weights[:5] < 0.1) and np.all(hub.last_weights[5:] == 1.0)
    assert ne2.sq_sum < 5 * 1.5 * 32.0             # each outlier contributes k r (not r^2 ~ 900)
    # too few usable features -> no measurement
    few = CameraReprojModel(cam, VisibleLandmarks(vis.index[:3], vis.ids[:3], vis.px[:3] * 0 + z[:3], vis.xy[:3],
                                                  P_bad[:3], vis.cov_G[:3]), 1.0, min_features=5)
    assert few.normal_equations(x) is None and few.too_few


def test_innovation_gate_keeps_features_under_a_large_prior():
    """With the prior P in the gate, a pose error the prior explains does not gate everything."""
    rng = np.random.default_rng(5)
    cam = camera(False)
    truth = nav(rng)
    P_G = landmarks_in_view(rng, cam, truth, 60)
    vis = visible(cam, truth, P_G, 0.0)
    x0 = truth.boxplus(np.concatenate([[0.02, -0.01, 0.015], [0.1, -0.08, 0.05], np.zeros(15)]))
    P = initial_covariance(0.2, 0.03, 0.1, 1e-3, 0.05, 1e-4, 1e-4)
    plain = CameraReprojModel(cam, vis, 1.0)
    plain.normal_equations(x0)
    informed = CameraReprojModel(cam, vis, 1.0, prior_cov=P)
    informed.normal_equations(x0)
    assert plain.n_used < 10 and informed.n_used == 60


@pytest.mark.parametrize("extrinsic", [False, True])
def test_camera_only_iterated_update_pulls_the_pose_back(extrinsic):
    rng = np.random.default_rng(6)
    cam = camera()
    truth = nav(rng)
    P_G = landmarks_in_view(rng, cam, truth, 150)
    vis = visible(cam, truth, P_G, 0.0)            # exact landmarks, noise-free pixels
    err = np.zeros(DIM)
    err[0:6] = [0.01, -0.008, 0.012, 0.08, -0.05, 0.06]
    x0 = truth.boxplus(err)
    P = initial_covariance(0.1, 0.02, 0.1, 1e-3, 0.05, 1e-4 if extrinsic else 0.0, 1e-4 if extrinsic else 0.0)
    fs = FilterState(x0, P)
    model = CameraReprojModel(cam, vis, 1.0, estimate_extrinsic=extrinsic, prior_cov=P)
    res = iterated_update(fs, [model], max_iterations=6, eps=1e-6)
    assert res.updated and res.iterations >= 2
    d0 = x0.boxminus(truth)
    d1 = fs.nav.boxminus(truth)
    pose = indices(("r_GI", "p_GI"))
    assert np.linalg.norm(d1[pose]) < 0.05 * np.linalg.norm(d0[pose])
    assert np.linalg.norm(log_so3(truth.R_GI.T @ fs.nav.R_GI)) < 1e-3
    assert res.nis_dof == 300
    # the posterior pose covariance shrinks
    assert np.trace(fs.marginal(("r_GI", "p_GI"))) < 0.1 * np.trace(P[np.ix_(pose, pose)])


def anchored_setup(rng, cam, n=6):
    """Landmarks anchored at pose xa (in its camera frame), seen from a different pose x."""
    from r2live_ti.estimator.models.camera_reproj import LandmarkAnchors

    xa = nav(rng)
    P_G = landmarks_in_view(rng, cam, xa, n, depth=(3.0, 6.0))
    p_I = (P_G - xa.p_GI) @ xa.R_GI
    p_C = (p_I - xa.p_IC) @ xa.R_IC
    anchors = LandmarkAnchors(np.repeat(xa.R_GI[None], n, 0), np.repeat(xa.p_GI[None], n, 0), p_C, np.ones(n, bool))
    return xa, P_G, anchors


def test_anchored_landmarks_jacobian_matches_central_differences():
    from r2live_ti.estimator.models.camera_reproj import anchored_points

    rng = np.random.default_rng(7)
    cam = camera()
    xa, P_G, anchors = anchored_setup(rng, cam)
    np.testing.assert_allclose(anchored_points(anchors, xa.R_IC, xa.p_IC)[0], P_G, atol=1e-9)
    # a second pose, rotated ~3 deg and moved 5 cm from the anchor, still seeing the landmarks
    x = NavState(xa.R_GI @ exp_so3(np.array([0.03, -0.04, 0.02])), xa.p_GI + np.array([0.05, -0.03, 0.02]),
                 xa.R_IC, xa.p_IC, xa.v_G, xa.b_g, xa.b_a, xa.t_s)
    vis = visible(cam, x, P_G, cov_std_m=0.01)
    model = CameraReprojModel(cam, vis, 1.0, huber_px=None, chi2_gate=None, anchors=anchors, min_features=1)
    e, H, _, valid = model.linearize(x)
    assert valid.all() and np.abs(e).max() < 1e-6          # the anchored landmarks reproject exactly

    def f(s):
        return model.linearize(s)[0].reshape(-1)
    Hn = numerical_jacobian_manifold(f, x, plus12, dim=12, eps=1e-6)
    np.testing.assert_allclose(H.reshape(-1, 12), Hn, rtol=1e-5, atol=1e-4 * np.abs(Hn).max())
    assert np.abs(H[:, :, 6:]).max() > 1.0


def test_anchored_landmarks_carry_no_extrinsic_information_at_the_anchor_pose():
    """At the anchor pose the landmark moves with the extrinsic: the extrinsic columns vanish
    (a landmark positioned with a wrong extrinsic cannot confirm it), unlike a fixed P_G."""
    rng = np.random.default_rng(8)
    cam = camera()
    xa, P_G, anchors = anchored_setup(rng, cam)
    vis = visible(cam, xa, P_G)
    fixed = CameraReprojModel(cam, vis, 1.0, chi2_gate=None, min_features=1).linearize(xa)[1]
    anch = CameraReprojModel(cam, vis, 1.0, chi2_gate=None, anchors=anchors, min_features=1).linearize(xa)[1]
    assert np.abs(fixed[:, :, 6:]).max() > 1.0
    np.testing.assert_allclose(anch[:, :, 6:], 0.0, atol=1e-8 * np.abs(fixed).max())
    np.testing.assert_allclose(anch[:, :, :6], fixed[:, :, :6])   # the pose columns are unchanged


def test_fit_gate_keeps_good_features_under_an_over_confident_prior():
    """Gate "fit": with a pose error 5x the prior's std (an over-confident P) the innovation gate
    rejects most good features, the gate on the residuals after the robust fit only the outliers."""
    rng = np.random.default_rng(11)
    cam = camera(False)
    truth = nav(rng)
    P_G = landmarks_in_view(rng, cam, truth, 60, depth=(3.0, 8.0))
    vis = visible(cam, truth, P_G, 0.0, pixel_noise=0.3, rng=rng)
    z = vis.px.copy()
    z[:5] += np.array([30.0, -25.0])                    # 5 gross outliers
    vis = VisibleLandmarks(vis.index, vis.ids, z, vis.xy, vis.P_G, vis.cov_G)
    x0 = truth.boxplus(np.concatenate([[0.004, -0.006, 0.005], [0.05, -0.04, 0.03], np.zeros(15)]))
    P = initial_covariance(0.01, np.radians(0.1), 0.1, 1e-3, 0.05, 1e-4, 1e-4)
    prior = CameraReprojModel(cam, vis, 1.0, prior_cov=P, gate="prior", estimate_extrinsic=False)
    prior.normal_equations(x0)
    fit = CameraReprojModel(cam, vis, 1.0, prior_cov=P, gate="fit", estimate_extrinsic=False)
    fit.normal_equations(x0)
    assert prior.n_gated > 30
    assert fit.n_gated == 5 and not fit.gate_mask[:5].any() and fit.gate_mask[5:].all()
    with pytest.raises(EstimatorError):
        CameraReprojModel(cam, vis, 1.0, gate="robust")
