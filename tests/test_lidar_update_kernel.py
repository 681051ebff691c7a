"""Fused LiDAR pass (kernels/lidar_update.py) vs the NumPy reference; plane fit, reduction,
Jacobian (central differences), noise model eq. (15), rejections, Gauss-Newton convergence."""
from __future__ import annotations

import numpy as np
import pytest

from r2live_ti.config import Config, replace
from r2live_ti.geometry import exp_so3, log_so3
from r2live_ti.map import REJECT_REASONS, VoxelMap
from r2live_ti.map.reference import plane_fit


def room_scene(rng, n, half=8.0, height=4.0, noise=0.003):
    """Points on the 6 faces of a box room with tilted walls (m), f32."""
    f = rng.integers(0, 6, n)
    u, v = rng.uniform(-1, 1, (2, n))
    p = np.zeros((n, 3))
    x, y = u * half, v * half
    z = (v * 0.5 + 0.5) * height
    p[f == 0] = np.c_[x, y, np.zeros(n)][f == 0]
    p[f == 1] = np.c_[x, y, np.full(n, height) + 0.1 * x][f == 1]           # tilted ceiling
    p[f == 2] = np.c_[np.full(n, -half) + 0.2 * z, x, z][f == 2]
    p[f == 3] = np.c_[np.full(n, half), x, z][f == 3]
    p[f == 4] = np.c_[x, np.full(n, -half) - 0.1 * z, z][f == 4]
    p[f == 5] = np.c_[x, np.full(n, half), z][f == 5]
    return (p + rng.normal(0, noise, (n, 3))).astype(np.float32)


def cfg_with(**lidar):
    return replace(Config(), map={"capacity_voxels": 50_000}, lidar=lidar) if lidar else \
        replace(Config(), map={"capacity_voxels": 50_000})


def build(backend, cloud, cfg):
    m = VoxelMap(cfg.map, cfg.lidar, backend=backend)
    m.insert(cloud, np.zeros(3))
    return m


@pytest.fixture(scope="module")
def scene(ti_cpu):
    rng = np.random.default_rng(11)
    cloud = room_scene(rng, 120_000)
    cfg = cfg_with()
    # scan points in the IMU frame of a pose (R_true, p_true) in the room
    R_true = exp_so3(np.array([0.02, -0.03, 0.4]))
    p_true = np.array([0.5, -0.7, 1.2])
    pts_G = room_scene(rng, 8000)
    pts_I = ((pts_G - p_true) @ R_true).astype(np.float32)
    return {"cfg": cfg, "tmap": build("taichi", cloud, cfg), "nmap": build("numpy", cloud, cfg),
            "pts_I": pts_I, "R": R_true, "p": p_true}


def assert_parity(a, b, rtol=1e-6):
    assert a.n_inliers == b.n_inliers and a.n_queried == b.n_queried
    assert a.rejected == b.rejected
    scale = np.abs(b.A).max()
    np.testing.assert_allclose(a.A, b.A, rtol=rtol, atol=rtol * scale)
    np.testing.assert_allclose(a.b, b.b, rtol=rtol, atol=rtol * np.abs(b.b).max())
    np.testing.assert_allclose(a.sq_sum, b.sq_sum, rtol=rtol)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fused_pass_parity_random_planar_scenes(scene, seed):
    rng = np.random.default_rng(100 + seed)
    dR = exp_so3(rng.normal(0, 0.02, 3))
    R, p = scene["R"] @ dR, scene["p"] + rng.normal(0, 0.05, 3)
    a = scene["tmap"].lidar_normal_equations(scene["pts_I"], R, p, debug=True)
    b = scene["nmap"].lidar_normal_equations(scene["pts_I"], R, p, debug=True)
    assert a.n_inliers > 0.8 * len(scene["pts_I"])
    assert_parity(a, b)
    np.testing.assert_array_equal(a.valid, b.valid)
    v = a.valid
    np.testing.assert_allclose(a.residual_m[v], b.residual_m[v], atol=1e-9)
    np.testing.assert_allclose(a.normal_G[v], b.normal_G[v], atol=1e-7)
    np.testing.assert_allclose(a.weight[v], b.weight[v], rtol=1e-9)


def test_parity_with_27_neighbours_and_k_variants(ti_cpu):
    rng = np.random.default_rng(12)
    cloud = room_scene(rng, 40_000)
    for knn, nb in ((3, 27), (8, 7)):
        cfg = replace(Config(), map={"capacity_voxels": 20_000, "knn_neighbours": nb}, lidar={"knn": knn})
        tm, nm = build("taichi", cloud, cfg), build("numpy", cloud, cfg)
        q = room_scene(rng, 3000)
        R = exp_so3(np.array([0.01, 0.0, -0.02]))
        assert_parity(tm.lidar_normal_equations(q, R, np.zeros(3)), nm.lidar_normal_equations(q, R, np.zeros(3)))


def test_closed_form_plane_fit_vs_eigh(ti_cpu):
    from r2live_ti.kernels.lidar_update import plane_fit_batch
    rng = np.random.default_rng(13)
    patches = []
    for i in range(3000):
        n = rng.normal(size=3)
        n /= np.linalg.norm(n)
        u = np.cross(n, rng.normal(size=3))
        u /= np.linalg.norm(u)
        v = np.cross(n, u)
        kind = i % 3
        a = rng.uniform(-0.3, 0.3, 5)
        b = rng.uniform(-0.3, 0.3, 5) * (1e-3 if kind == 1 else 1.0)   # near-collinear patches
        h = rng.normal(0, 0.002 if kind != 2 else 0.05, 5)             # noisy / non-planar
        c = rng.uniform(-50, 50, 3)
        patches.append(c + a[:, None] * u + b[:, None] * v + h[:, None] * n)
    patches = np.array(patches, np.float32)
    out = np.zeros((len(patches), 10))
    plane_fit_batch(patches, out)
    c_ref, lam_ref, n_ref = plane_fit(patches)
    np.testing.assert_allclose(out[:, :3], c_ref, rtol=0, atol=1e-9)
    scale = lam_ref[:, 2:3]
    np.testing.assert_allclose(out[:, 3:6], lam_ref, rtol=0, atol=1e-9 * scale.max())
    n_k = out[:, 6:9]
    np.testing.assert_allclose(np.linalg.norm(n_k, axis=1), 1.0, atol=1e-12)
    # where the smallest eigenvalue is separated, the normal equals eigh's up to sign
    gap = (lam_ref[:, 1] - lam_ref[:, 0]) / lam_ref[:, 2]
    sep = gap > 1e-6
    assert sep.sum() > 2500
    cosang = np.abs(np.einsum("ij,ij->i", n_k[sep], n_ref[sep]))
    assert np.all(cosang > 1 - 1e-8), cosang.min()
    # the kernel's residual of its own normal: (C - lam0 I) n ~ 0, also on near-collinear patches
    d = patches.astype(np.float64) - out[:, None, :3]
    cov = np.einsum("mki,mkj->mij", d, d) / 5
    res = np.einsum("mij,mj->mi", cov, n_k) - out[:, 3:4] * n_k
    assert np.all(np.linalg.norm(res, axis=1) <= 1e-9 * lam_ref[:, 2] + 1e-15)


def _fit(patches):
    from r2live_ti.kernels.lidar_update import plane_fit_batch
    patches = np.ascontiguousarray(patches, np.float32)
    out = np.zeros((len(patches), 10))
    plane_fit_batch(patches, out)
    return out


def test_plane_fit_degenerate_patches(ti_cpu):
    """The iterative smallest eigenvalue on the cases where it converges slowly or not at all:
    an exact plane (lam0 = 0), a disc (lam1 = lam2), an isotropic patch (triple root), exact
    collinear points (lam0 = lam1 = 0) and coincident points (a near-zero matrix)."""
    rng = np.random.default_rng(21)
    ang = np.arange(6) * np.pi / 3
    disc = np.c_[np.cos(ang), np.sin(ang), np.zeros(6)] * 0.2
    octa = np.vstack([np.eye(3), -np.eye(3)]) * 0.25
    flat = np.c_[rng.uniform(-0.3, 0.3, (6, 2)), np.full(6, 0.5)]
    line = np.c_[rng.uniform(-0.3, 0.3, 6), np.zeros(6), np.zeros(6)]
    same = np.tile([[12.5, -3.25, 1.75]], (6, 1))
    R = exp_so3(np.array([0.3, -0.2, 0.5]))
    cases = np.array([disc + 5.0, octa - 2.0, flat, line, same, disc @ R.T + 20.0])
    out = _fit(cases)
    _, lam_ref, n_ref = plane_fit(cases.astype(np.float32))
    # a root's attainable accuracy from the polynomial: ~eps of the largest when simple, ~sqrt(eps)
    # for lam1 = lam2 (discs), ~cbrt(eps) for a triple root (isotropic patch)
    tol = np.array([1e-7, 1e-4, 1e-12, 1e-12, 1e-12, 1e-7])[:, None]
    scale = np.maximum(lam_ref[:, 2:3], 1e-30)
    assert np.all(np.abs(out[:, 3:6] - lam_ref) <= tol * scale), np.abs(out[:, 3:6] - lam_ref) / scale
    assert np.all(np.diff(out[:, 3:6], axis=1) >= 0.0)                      # ascending
    for i in (0, 2, 5):                                                      # planes: the normal
        assert out[i, 9] == 1.0
        assert abs(abs(out[i, 6:9] @ n_ref[i]) - 1.0) < 1e-12
    np.testing.assert_allclose(np.abs(out[0, 6:9]), [0.0, 0.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(np.abs(out[2, 6:9]), [0.0, 0.0, 1.0], atol=1e-12)
    assert abs(out[0, 3]) <= 1e-15 and abs(out[2, 3]) <= 1e-15               # exact planes
    # the pass's tests (point_row): isotropic -> not planar, collinear / coincident -> degenerate
    prm = Config().map
    lam0, lam1, lam2 = out[1, 3:6]
    assert lam1 >= prm.plane_min_eig_ratio * lam2 and lam0 > prm.plane_max_eig_ratio * lam1
    np.testing.assert_allclose(out[1, 3:6], 0.25 ** 2 / 3, rtol=1e-4)
    lam0, lam1, lam2 = out[3, 3:6]
    assert lam2 > 1e-3 and lam1 < prm.plane_min_eig_ratio * lam2
    assert out[4, 5] <= 1e-12


def test_plane_fit_eigenvalues_across_ratios(ti_cpu):
    """Smallest-to-middle eigenvalue ratios from 1e-8 to 1 (the pass accepts <= 0.3): eigenvalues
    match eigh to 1e-13 of the largest and the normal matches wherever lam0 is separated."""
    rng = np.random.default_rng(22)
    m = 4000
    ratio = 10.0 ** rng.uniform(-8, 0, m)
    sd = np.c_[np.full(m, 0.3), rng.uniform(0.1, 0.3, m), np.zeros(m)]
    sd[:, 2] = np.sqrt(ratio) * sd[:, 1]
    Q = np.linalg.qr(rng.normal(size=(m, 3, 3)))[0]
    pts = np.einsum("mij,mkj->mki", Q, rng.normal(size=(m, 8, 3)) * sd[:, None, :])
    pts = pts + rng.uniform(-30, 30, (m, 1, 3))
    out = _fit(pts)
    _, lam_ref, n_ref = plane_fit(pts.astype(np.float32))
    err = np.abs(out[:, 3:6] - lam_ref) / lam_ref[:, 2:3]
    assert err.max() <= 1e-13, err.max(axis=0)
    sep = (lam_ref[:, 1] - lam_ref[:, 0]) > 1e-3 * lam_ref[:, 2]
    assert sep.sum() > 0.8 * m
    cosang = np.abs(np.einsum("ij,ij->i", out[sep, 6:9], n_ref[sep]))
    assert np.all(cosang > 1 - 1e-10), cosang.min()


def test_reduction_kernel_vs_numpy(ti_cpu):
    from r2live_ti.kernels.lidar_update import NSLOT, reduce_rows
    from r2live_ti.map.voxel_map import unpack_result
    import taichi as ti
    rng = np.random.default_rng(14)
    m = 20_011
    H, e, w = rng.normal(size=(m, 6)), rng.normal(size=m) * 0.1, rng.uniform(100, 3000, m)
    n_chunks = 64
    chunk = -(-m // n_chunks)
    partial = ti.ndarray(ti.f64, (n_chunks, NSLOT))
    res = np.zeros(NSLOT)
    reduce_rows(H, e, w, partial, res, n_chunks, chunk)
    out = unpack_result(res, m)
    np.testing.assert_allclose(out.A, (H * w[:, None]).T @ H, rtol=1e-12)
    np.testing.assert_allclose(out.b, H.T @ (w * e), rtol=1e-11)
    assert out.n_inliers == m
    np.testing.assert_allclose(out.sq_sum, np.sum(w * e * e), rtol=1e-12)


def _single_point_H(vmap, p_I, R, p):
    ne = vmap.lidar_normal_equations(p_I[None, :], R, p, debug=True)
    assert ne.n_inliers == 1
    w, e = ne.weight[0], ne.residual_m[0]
    return ne.b / (w * e), ne.normal_G[0], ne.plane_d_m[0], e, ne


@pytest.mark.parametrize("backend", ["taichi", "numpy"])
def test_jacobian_vs_central_differences(scene, backend):
    vmap = scene["tmap"] if backend == "taichi" else scene["nmap"]
    R, p = scene["R"] @ exp_so3(np.array([0.01, -0.01, 0.02])), scene["p"] + np.array([0.03, -0.02, 0.01])
    rng = np.random.default_rng(15)
    checked = 0
    for idx in rng.permutation(len(scene["pts_I"]))[:40]:
        p_I = scene["pts_I"][idx].astype(np.float64)
        ne = vmap.lidar_normal_equations(p_I[None, :], R, p, debug=True)
        if ne.n_inliers != 1 or abs(ne.residual_m[0]) < 1e-3:
            continue
        H, n, d, e, _ = _single_point_H(vmap, p_I, R, p)
        assert abs(np.linalg.norm(H[3:]) - 1.0) < 1e-9   # H = [.., n^T]: a unit normal

        def resid(dx):  # eq. (12) with the plane held fixed, state R Exp(dr), p + dp
            return n @ (R @ exp_so3(dx[:3]) @ p_I + p + dx[3:]) + d

        assert abs(resid(np.zeros(6)) - e) < 1e-9
        h = 1e-6
        num = np.array([(resid(h * ei) - resid(-h * ei)) / (2 * h) for ei in np.eye(6)])
        np.testing.assert_allclose(H, num, rtol=1e-6, atol=1e-7 * max(1.0, np.abs(num).max()))
        checked += 1
    assert checked >= 20


def test_noise_model_eq15(ti_cpu):
    """w = 1/(s_r^2 cos^2 + (rho s_b)^2 sin^2) for a point on the plane z = 0 seen from height h."""
    rng = np.random.default_rng(16)
    g = np.stack(np.meshgrid(np.arange(-20, 20, 0.12), np.arange(-20, 20, 0.12)), -1).reshape(-1, 2)
    ground = np.c_[g + rng.uniform(-0.02, 0.02, g.shape), np.zeros(len(g))].astype(np.float32)
    cfg = replace(Config(), map={"capacity_voxels": 50_000}, lidar={"range_noise_m": 0.03, "bearing_noise_rad": 0.004})
    h = 2.0
    sr, sb = 0.03, 0.004
    for backend in ("taichi", "numpy"):
        m = build(backend, ground, cfg)
        pts_I = np.array([[0.0, 0.1, -h], [h * np.tan(np.deg2rad(60)), 0.05, -h], [9.0, 3.0, -h]], np.float32)
        ne = m.lidar_normal_equations(pts_I, np.eye(3), np.array([0.0, 0.0, h]), debug=True)
        assert ne.valid.all()
        rho = np.linalg.norm(pts_I.astype(np.float64), axis=1)
        cos = h / rho   # plane normal (0, 0, 1) vs beam direction
        expected = 1.0 / (sr ** 2 * cos ** 2 + (rho * sb) ** 2 * (1 - cos ** 2))
        np.testing.assert_allclose(ne.weight, expected, rtol=2e-3)   # fitted normal ~ (0, 0, 1)
        # LiDAR origin offset from the IMU: the range is measured from origin_I
        o_I = np.array([0.0, 0.0, -1.0])
        ne2 = m.lidar_normal_equations(pts_I, np.eye(3), np.array([0.0, 0.0, h]), origin_I=o_I, debug=True)
        ray = pts_I.astype(np.float64) - o_I
        rho2 = np.linalg.norm(ray, axis=1)
        cos2 = (h - 1.0) / rho2
        expected2 = 1.0 / (sr ** 2 * cos2 ** 2 + (rho2 * sb) ** 2 * (1 - cos2 ** 2))
        np.testing.assert_allclose(ne2.weight, expected2, rtol=2e-3)
        assert not np.allclose(ne2.weight, ne.weight, rtol=1e-2)


def test_rejection_reasons(ti_cpu):
    rng = np.random.default_rng(17)
    line = np.c_[np.arange(0, 10, 0.11), np.zeros(91), np.zeros(91)].astype(np.float32) + 0.25
    # a 3-D lattice (0.3 m): the 5 nearest to an off-lattice query span a tetrahedron-like patch
    # (lambda_min / lambda_mid = 0.46 > 0.3 and a point 0.14 m off the best plane)
    lat = np.stack(np.meshgrid(*[np.arange(5) * 0.3] * 3), -1).reshape(-1, 3)
    blob = (np.array([30.0, 30.0, 30.0]) + lat).astype(np.float32)
    gx, gy = np.meshgrid(np.arange(-60, -40, 0.11), np.arange(-5, 5, 0.11))
    ground = np.c_[gx.ravel(), gy.ravel(), np.zeros(gx.size)].astype(np.float32) + 0.01
    cloud = np.concatenate([line, blob, ground])
    cfg = replace(Config(), map={"capacity_voxels": 20_000, "insert_min_dist_m": 0.05})
    queries = np.array([[5.0, 0.26, 0.25],      # on the line -> degenerate (collinear)
                        [30.69, 30.69, 30.69],  # inside the lattice -> not planar
                        [-50.0, 0.0, 0.7],      # 0.69 m above the ground -> gated (> 0.5 m)
                        [-50.0, 0.0, 0.05],     # on the ground -> inlier
                        [200.0, 0.0, 0.0]], np.float32)   # nowhere -> few neighbours
    for backend in ("taichi", "numpy"):
        m = build(backend, cloud, cfg)
        ne = m.lidar_normal_equations(queries, np.eye(3), np.zeros(3), debug=True)
        assert ne.rejected == {"few_neighbours": 1, "degenerate": 1, "not_planar": 1, "gated": 1}
        assert list(ne.valid) == [False, False, False, True, False]
        assert set(ne.rejected) == set(REJECT_REASONS)
        np.testing.assert_allclose(abs(ne.residual_m[2]), 0.69, atol=0.01)


def test_gauss_newton_converges_on_synthetic_room(scene):
    for backend in ("taichi", "numpy"):
        vmap = scene["tmap"] if backend == "taichi" else scene["nmap"]
        R = scene["R"] @ exp_so3(np.array([0.02, -0.03, 0.035]))   # ~2.7 deg
        p = scene["p"] + np.array([0.3, -0.25, 0.15])
        for _ in range(15):
            ne = vmap.lidar_normal_equations(scene["pts_I"], R, p)
            dx = -np.linalg.solve(ne.A, ne.b)
            R, p = R @ exp_so3(dx[:3]), p + dx[3:]
        assert np.linalg.norm(p - scene["p"]) < 2e-3
        assert np.rad2deg(np.linalg.norm(log_so3(scene["R"].T @ R))) < 0.02


def test_one_round_trip_and_repeatable(scene):
    vmap = scene["tmap"]
    before = vmap.stats["syncs"]
    a = vmap.lidar_normal_equations(scene["pts_I"], scene["R"], scene["p"])
    b = vmap.lidar_normal_equations(scene["pts_I"], scene["R"], scene["p"])
    assert vmap.stats["syncs"] - before == 2
    assert a.A.tobytes() == b.A.tobytes() and a.b.tobytes() == b.b.tobytes()
    np.testing.assert_allclose(a.A, a.A.T, rtol=0, atol=0)


def test_empty_inputs(ti_cpu):
    cfg = cfg_with()
    for backend in ("taichi", "numpy"):
        m = VoxelMap(cfg.map, cfg.lidar, backend=backend)
        ne = m.lidar_normal_equations(np.zeros((0, 3), np.float32), np.eye(3), np.zeros(3))
        assert ne.n_inliers == 0 and ne.n_queried == 0 and not ne.A.any()
        ne = m.lidar_normal_equations(np.ones((10, 3), np.float32), np.eye(3), np.zeros(3))
        assert ne.n_inliers == 0 and ne.rejected["few_neighbours"] == 10
        m.insert(room_scene(np.random.default_rng(18), 5000), np.zeros(3))
        bad = np.array([[np.nan, 0.0, 0.0], [np.inf, 1.0, 1.0], [1e12, 0.0, 0.0]], np.float32)
        ne = m.lidar_normal_equations(bad, np.eye(3), np.zeros(3), debug=True)
        assert ne.n_inliers == 0 and ne.rejected["few_neighbours"] == 3 and not ne.valid.any()
        with pytest.raises(ValueError, match="shape"):
            m.lidar_normal_equations(np.ones((10, 2), np.float32), np.eye(3), np.zeros(3))


def test_cauchy_weight_parity_and_formula(scene):
    """Cauchy IRLS weight w_c = w / (1 + e^2 w / c^2) (lidar.robust_cauchy_c): kernel = reference,
    and both equal the formula applied to the plain pass's own weights and residuals."""
    rng = np.random.default_rng(19)
    R, p = scene["R"] @ exp_so3(rng.normal(0, 0.01, 3)), scene["p"] + rng.normal(0, 0.03, 3)
    plain = scene["tmap"].lidar_normal_equations(scene["pts_I"], R, p, debug=True)
    for c in (1.0, 2.5):
        prm_c = scene["tmap"].params.replace(robust_c=c)
        a = scene["tmap"].lidar_normal_equations(scene["pts_I"], R, p, debug=True, params=prm_c)
        b = scene["nmap"].lidar_normal_equations(scene["pts_I"], R, p, debug=True, params=prm_c)
        assert_parity(a, b)
        v = plain.valid
        np.testing.assert_array_equal(a.valid, v)
        e, w = plain.residual_m[v], plain.weight[v]
        np.testing.assert_allclose(a.weight[v], w / (1.0 + e * e * w / (c * c)), rtol=1e-12)
        assert np.all(a.weight[v] <= w) and a.weight[v].sum() < w.sum()


def test_cauchy_weight_resists_off_plane_outliers(scene):
    """A tenth of the scan 0.15-0.3 m off its surfaces (inside the 0.5 m gate): plain least
    squares is pulled away from the true pose, the Cauchy-weighted Gauss-Newton much less."""
    rng = np.random.default_rng(20)
    pts = scene["pts_I"].astype(np.float64).copy()
    bad = rng.random(len(pts)) < 0.1
    pts[bad] += rng.uniform(0.15, 0.3, (bad.sum(), 1)) * np.array([0.0, 0.0, 1.0]) @ scene["R"]
    pts = pts.astype(np.float32)
    err = {}
    for c in (0.0, 1.0):
        prm = scene["tmap"].params.replace(robust_c=c)
        R, p = scene["R"], scene["p"].copy()
        for _ in range(8):
            ne = scene["tmap"].lidar_normal_equations(pts, R, p, params=prm)
            dx = -np.linalg.solve(ne.A, ne.b)
            R, p = R @ exp_so3(dx[:3]), p + dx[3:]
        err[c] = np.linalg.norm(p - scene["p"])
    assert err[0.0] > 5e-3                     # the outliers do bias plain least squares
    assert err[1.0] < 0.3 * err[0.0], err


def test_visit_order_only_changes_rounding(scene):
    """The pass visits the points in map-voxel order at the first call's pose (cached per scan);
    a scan first seen at another pose gives the same inliers and the same sums up to rounding."""
    vmap = scene["tmap"]
    R, p = scene["R"], scene["p"]
    R_far = R @ exp_so3(np.array([0.0, 0.0, 1.3]))                # a very different first pose
    vmap.lidar_normal_equations(scene["pts_I"][::-1].copy(), R, p)  # reset the order cache
    a = vmap.lidar_normal_equations(scene["pts_I"], R, p)
    vmap.lidar_normal_equations(scene["pts_I"][::-1].copy(), R, p)
    vmap.lidar_normal_equations(scene["pts_I"], R_far, p + 1.0)
    b = vmap.lidar_normal_equations(scene["pts_I"], R, p)         # cached order of R_far
    assert a.n_inliers == b.n_inliers and a.rejected == b.rejected
    np.testing.assert_allclose(b.A, a.A, rtol=1e-12, atol=1e-12 * np.abs(a.A).max())
    np.testing.assert_allclose(b.b, a.b, rtol=1e-10, atol=1e-12 * np.abs(a.b).max())


def test_order_cache_sees_in_place_changes(scene):
    """The per-scan visit order is cached by the points' bits: a caller changing its array in place
    gets the pass over the new values (the same sums as a fresh first call), not a stale copy."""
    vmap, R, p = scene["tmap"], scene["R"], scene["p"]
    pts = scene["pts_I"].copy()
    a = vmap.lidar_normal_equations(pts, R, p)
    pts[:500] += np.float32(0.05)                                   # in place, same shape
    b = vmap.lidar_normal_equations(pts, R, p)
    vmap.lidar_normal_equations(scene["pts_I"][::-1].copy(), R, p)  # reset the order cache
    c = vmap.lidar_normal_equations(pts.copy(), R, p)
    assert b.A.tobytes() == c.A.tobytes() and b.b.tobytes() == c.b.tobytes()
    assert a.A.tobytes() != b.A.tobytes()
