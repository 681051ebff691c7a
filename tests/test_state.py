"""Error-state layout, boxplus/boxminus and the covariance accessors (estimator/state.py)."""
from __future__ import annotations

import numpy as np
import pytest

from r2live_ti.errors import EstimatorError
from r2live_ti.estimator.state import (DIM, LAYOUT, POSE_NAMES, FilterState, NavState, indices,
                                       initial_covariance)
from r2live_ti.geometry import exp_so3, log_so3


def random_nav(rng, t_s=1.5) -> NavState:
    return NavState(exp_so3(rng.normal(size=3)), rng.normal(size=3) * 5, exp_so3(rng.normal(size=3) * 0.3),
                    rng.normal(size=3) * 0.1, rng.normal(size=3), rng.normal(size=3) * 0.01,
                    rng.normal(size=3) * 0.1, t_s)


def random_spd(rng, n=DIM) -> np.ndarray:
    B = rng.normal(size=(n, n))
    return B @ B.T + 0.1 * np.eye(n)


def test_layout_is_the_paper_order():
    # eq. (4): [dr_GI, dp_GI, dr_IC, dp_IC, dv_G, db_g, db_a], three entries each
    order = ["r_GI", "p_GI", "r_IC", "p_IC", "v_G", "b_g", "b_a"]
    assert list(LAYOUT) == order
    assert [LAYOUT[n].start for n in order] == [0, 3, 6, 9, 12, 15, 18]
    assert DIM == 21
    assert indices(["v_G", "r_GI"]).tolist() == [12, 13, 14, 0, 1, 2]
    with pytest.raises(KeyError):
        indices("q_GI")


def test_boxplus_boxminus_are_inverse():
    rng = np.random.default_rng(1)
    for _ in range(20):
        x = random_nav(rng)
        d = rng.normal(size=DIM) * 0.5
        np.testing.assert_allclose(x.boxplus(d).boxminus(x), d, atol=1e-9)
        y = random_nav(rng)
        z = y.boxplus(x.boxminus(y))
        np.testing.assert_allclose(z.R_GI, x.R_GI, atol=1e-9)
        np.testing.assert_allclose(z.R_IC, x.R_IC, atol=1e-9)
        np.testing.assert_allclose(z.p_GI, x.p_GI, atol=1e-12)
        np.testing.assert_allclose(z.b_a, x.b_a, atol=1e-12)


def test_boxplus_is_right_perturbation():
    rng = np.random.default_rng(2)
    x = random_nav(rng)
    d = np.zeros(DIM)
    d[0:3] = [0.1, -0.2, 0.05]
    y = x.boxplus(d)
    np.testing.assert_allclose(y.R_GI, x.R_GI @ exp_so3([0.1, -0.2, 0.05]), atol=1e-12)
    np.testing.assert_allclose(log_so3(x.R_GI.T @ y.R_GI), d[0:3], atol=1e-12)
    assert y.t_s == x.t_s


def test_nav_state_is_immutable_and_checks_finiteness():
    x = NavState.identity()
    with pytest.raises(ValueError):
        x.p_GI[0] = 1.0
    assert x.is_finite()
    assert not x.with_(v_G=np.array([np.nan, 0, 0])).is_finite()


def test_marginal_and_blocks_by_name():
    rng = np.random.default_rng(3)
    P = random_spd(rng)
    fs = FilterState(NavState.identity(), P)
    idx = [3, 4, 5, 12, 13, 14]
    np.testing.assert_allclose(fs.marginal(["p_GI", "v_G"]), P[np.ix_(idx, idx)])
    np.testing.assert_allclose(fs.marginal(POSE_NAMES), P[:6, :6])
    np.testing.assert_allclose(fs.block("r_GI", "b_g"), P[0:3, 15:18])
    np.testing.assert_allclose(fs.std("b_a"), np.sqrt(np.diag(P)[18:21]))
    with pytest.raises(ValueError):
        fs.P[0, 0] = 1.0  # read-only view


def test_propagate_cov_and_update():
    rng = np.random.default_rng(4)
    P = random_spd(rng)
    F = np.eye(DIM) + 0.1 * rng.normal(size=(DIM, DIM))
    Q = random_spd(rng) * 1e-3
    fs = FilterState(NavState.identity(), P)
    fs.propagate_cov(F, Q)
    np.testing.assert_allclose(fs.P, F @ P @ F.T + Q, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(fs.P, fs.P.T)
    x = random_nav(rng)
    P2 = random_spd(rng)
    fs.update(x, P2)
    assert fs.nav is x
    np.testing.assert_allclose(fs.P, P2)
    with pytest.raises(EstimatorError):
        fs.update(x, np.eye(6))


def test_set_block_decorrelates():
    rng = np.random.default_rng(5)
    fs = FilterState(NavState.identity(), random_spd(rng))
    fs.set_block("r_IC", np.zeros((3, 3)))
    s = LAYOUT["r_IC"]
    assert np.all(fs.P[s, :] == 0.0) and np.all(fs.P[:, s] == 0.0)
    assert fs.check().psd


def test_check_and_repair():
    fs = FilterState(NavState.identity(), initial_covariance(1e-3, 1e-3, 0.05, 1e-3, 0.05, 0.01, 0.01))
    h = fs.check()
    assert h.ok and h.min_eig == pytest.approx(1e-6)
    bad = np.eye(DIM)
    bad[0, 1] = bad[1, 0] = 2.0  # eigenvalue -1
    fs.update(fs.nav, bad)
    assert not fs.check().psd
    fs.repair_psd()
    assert fs.check().psd
    fs.update(fs.nav, np.full((DIM, DIM), np.nan))
    h = fs.check()
    assert not h.finite and not h.ok


def test_initial_covariance_layout():
    P = initial_covariance(1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0)
    d = np.sqrt(np.diag(P))
    assert d[LAYOUT["p_GI"]].tolist() == [1.0] * 3
    assert d[LAYOUT["r_GI"]].tolist() == [2.0] * 3
    assert d[LAYOUT["v_G"]].tolist() == [3.0] * 3
    assert d[LAYOUT["b_g"]].tolist() == [4.0] * 3
    assert d[LAYOUT["b_a"]].tolist() == [5.0] * 3
    assert d[LAYOUT["r_IC"]].tolist() == [6.0] * 3
    assert d[LAYOUT["p_IC"]].tolist() == [7.0] * 3


def test_boxplus_boxminus_equal_the_general_so3_forms():
    # the single-rotation fast paths inside boxplus/boxminus vs exp_so3 / log_so3 / SVD projection
    from r2live_ti.geometry import normalize_rotation

    rng = np.random.default_rng(21)
    for scale in (0.0, 1e-8, 1e-3, 0.1, 1.0, 3.0):
        for _ in range(10):
            x, d = random_nav(rng), rng.normal(size=DIM) * scale
            y = x.boxplus(d)
            np.testing.assert_allclose(y.R_GI, normalize_rotation(x.R_GI @ exp_so3(d[0:3])), rtol=0, atol=1e-12)
            np.testing.assert_allclose(y.R_IC, normalize_rotation(x.R_IC @ exp_so3(d[6:9])), rtol=0, atol=1e-12)
            np.testing.assert_array_equal(y.v_G, x.v_G + d[12:15])
            assert not y.R_GI.flags.writeable and not y.b_a.flags.writeable
            z = random_nav(rng)
            ref = np.concatenate([log_so3(z.R_GI.T @ x.R_GI), x.p_GI - z.p_GI, log_so3(z.R_IC.T @ x.R_IC),
                                  x.p_IC - z.p_IC, x.v_G - z.v_G, x.b_g - z.b_g, x.b_a - z.b_a])
            np.testing.assert_allclose(x.boxminus(z), ref, rtol=0, atol=1e-12)


def test_propagate_cov_equals_the_dense_formula():
    rng = np.random.default_rng(22)
    P0, F, Q = random_spd(rng), rng.normal(size=(DIM, DIM)), random_spd(rng)
    fs = FilterState(NavState.identity(), P0)          # stores 0.5 (P0 + P0^T)
    fs.propagate_cov(F, Q)
    ref = F @ (0.5 * (P0 + P0.T)) @ F.T + Q
    np.testing.assert_array_equal(fs.P, 0.5 * (ref + ref.T))   # the same operations: bit for bit
    np.testing.assert_array_equal(fs.P, fs.P.T)
