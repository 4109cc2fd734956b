"""Foot-terrain model (paper eq. 2) and the T6 force-bound rows."""

import math

import numpy as np
import pytest

from wbcl_jax import terramechanics as tm

R = 0.02


def test_shear_factor_is_the_papers_ratio():
    xi = np.linspace(-0.05, 0.05, 11)
    K = 0.015
    e = np.exp(-1.43 * xi / K)
    np.testing.assert_allclose(np.asarray(tm.shear_factor(xi, K)), (1 - e) / (1 + e), rtol=1e-5, atol=1e-7)


def test_normal_force_formula_and_fz_max():
    soil = tm.get_soil("dry_sand")
    d = 0.03
    expect = math.pi * R**2 * (soil.k_c / R + soil.k_phi) * d**soil.m
    assert float(tm.normal_force(d, 0.0, soil, R)) == pytest.approx(expect, rel=1e-5)
    assert float(tm.normal_force(d, 0.1, soil, R)) == pytest.approx(expect + soil.b_N * 0.1, rel=1e-5)
    assert tm.fz_max(soil, R) == pytest.approx(float(tm.normal_force(soil.delta_max, 0.0, soil, R)), rel=1e-5)
    assert tm.fz_max(soil, R, delta_max=0.02) < tm.fz_max(soil, R)  # less sinkage, less bearing
    assert float(tm.normal_force(-0.01, 0.0, soil, R)) == 0.0  # no tension out of the ground


def test_tangential_force_saturates_and_is_odd():
    soil = tm.get_soil("clay")
    FN = 80.0
    big = float(tm.tangential_force(FN, 1.0, 0.0, soil, R))
    assert big == pytest.approx(math.pi * R**2 * soil.a + soil.mu * FN, rel=1e-4)
    small = float(tm.tangential_force(FN, 0.001, 0.0, soil, R))
    assert 0 < small < big
    assert float(tm.tangential_force(FN, -0.001, 0.0, soil, R)) == pytest.approx(-small, rel=1e-6)


@pytest.mark.parametrize("name", ["hard", "dry_sand", "lete_sand", "lunar_simulant"])
def test_bound_rows_match_the_papers_bounds(name):
    soil = tm.get_soil(name)
    mu = 0.7 if soil.mu is None else soil.mu
    xi_max = 0.02
    co = tm.bound_coeffs(soil, R, xi_max)
    stance = np.array([1, 1, 0, 1, 0, 1], bool)
    S, f, mask = (np.asarray(a) for a in tm.force_bound_rows(co, mu, stance))
    assert S.shape == (36, 18) and mask.tolist() == np.repeat(stance, 6).tolist()
    rng = np.random.default_rng(0)
    s = 1.0 if soil.rigid else np.tanh(0.715 * xi_max / soil.K)
    for _ in range(200):
        F = rng.uniform([-60, -60, -20], [60, 60, co.fz_max * 1.2], size=(6, 3))
        ok_rows = (S @ F.reshape(-1) <= f + 1e-4).reshape(6, 6)
        fxy = math.sqrt(0.5) * (math.pi * R**2 * soil.a + mu * F[:, 2]) * s
        ok_paper = (np.abs(F[:, 0]) <= fxy) & (np.abs(F[:, 1]) <= fxy) & (F[:, 2] >= 0) \
            & (F[:, 2] <= tm.fz_max(soil, R))
        np.testing.assert_array_equal(ok_rows.all(axis=1), ok_paper)


def test_friction_override_scales_the_cone():
    co = tm.bound_coeffs(tm.get_soil("hard"), R, 0.02)
    st = np.ones(6, bool)
    S1, _, _ = tm.force_bound_rows(co, 0.8, st)
    S2, _, _ = tm.force_bound_rows(co, 0.4, st)
    # row +Fx of foot 0: [1, 0, -mu/sqrt2]
    assert float(S1[0, 2]) == pytest.approx(-0.8 / math.sqrt(2), rel=1e-6)
    assert float(S2[0, 2]) == pytest.approx(-0.4 / math.sqrt(2), rel=1e-6)


def test_presets_and_validation():
    assert "ASSUMED" in tm.get_soil("snow_assumed").source
    for n, s in tm.SOILS.items():
        assert s.source, n
        assert tm.fz_max(s, R) > 0
    with pytest.raises(ValueError, match="unknown soil"):
        tm.get_soil("mud")
    with pytest.raises(ValueError, match="mu"):
        tm.SoilParams("x", 1.0, 1.0, 1.0, 0.0, -0.1, 0.01)
    with pytest.raises(ValueError, match="fz_max"):
        tm.SoilParams("x", 1.0, 1.0, 1.0, 0.0, 0.5, 0.0, rigid=True)
