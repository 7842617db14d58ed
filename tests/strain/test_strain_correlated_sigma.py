"""The strain sigma under spatially correlated displacement errors (the phase filter's footprint)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from espi3d.strain import build_gauge_operator, gauge_strain
from espi3d.strain.core import correlation_factor, residual_correlation_length

H = 0.05       # grid spacing, mm
SIZE = 5.0     # plane side, mm
ELL = 0.15     # correlation length of the errors, mm: rho(d) = exp(-d^2 / 2 ELL^2)
GAUGE = 0.6    # gauge radius, mm: ~64 support points ~0.13 mm apart, so neighbours are correlated
SIGMA_NM = 5.0
REALISATIONS = 24


def _grid():
    n = int(round(SIZE / H)) + 1
    x = np.arange(n) * H - SIZE / 2
    X, Y = np.meshgrid(x, x, indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    return n, pts, np.tile([0.0, 0.0, 1.0], (len(pts), 1))


def _correlated(rng, n, ell_mm=ELL):
    """(n*n,) unit-variance Gaussian field on the grid with correlation exp(-d^2 / 2 ell^2).

    White noise filtered by a Gaussian of sd s has correlation exp(-d^2 / 4 s^2): s = ell / sqrt 2.
    The variance of the filtered field is the sum of the squared kernel (the filter of a delta).
    """
    s_px = ell_mm / math.sqrt(2.0) / H
    delta = np.zeros((n, n))
    delta[n // 2, n // 2] = 1.0
    norm = math.sqrt(np.sum(gaussian_filter(delta, s_px, mode="wrap") ** 2))
    return (gaussian_filter(rng.standard_normal((n, n)), s_px, mode="wrap") / norm).ravel()


@pytest.fixture(scope="module")
def plane():
    n, pts, nrm = _grid()
    op = build_gauge_operator(pts, nrm, GAUGE)
    return n, pts, op


def _coverage(op, n, pts, seeds):
    """Shares of E11, E22, E12 errors within 1 and 2 sigma (true strain 0) over realisations."""
    z = []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        u = SIGMA_NM * np.stack([_correlated(rng, n) for _ in range(3)], 1)
        res = gauge_strain(op, u, np.full_like(u, SIGMA_NM))
        z.append((res["E"] / res["E_sigma"])[op.valid].ravel())
    z = np.abs(np.concatenate(z))
    return float(np.mean(z <= 1.0)), float(np.mean(z <= 2.0))


def test_correlated_errors_are_covered_by_the_sigma(plane):
    n, pts, op = plane
    F = correlation_factor(op, pts, ELL)
    assert np.all(np.isfinite(F[op.valid])) and np.all(np.isnan(F[~op.valid]))
    # support points ~0.13 mm apart against a 0.15 mm correlation: a few times the variance
    assert 2.0 < np.median(F[op.valid]) < 10.0
    honest = dataclasses.replace(op, variance_factor=F)
    one, two = _coverage(honest, n, pts, range(REALISATIONS))
    # 68.3 % / 95.4 % for an honest Gaussian sigma; each realisation holds ~20 independent
    # gauges, so 24 of them give the shares to about +-2 % (1 sd)
    assert abs(one - 0.683) < 0.05, one
    assert abs(two - 0.954) < 0.03, two
    # taken as independent, the same errors escape the sigma far more often
    naive_one, _ = _coverage(op, n, pts, range(3))
    assert naive_one < 0.55, naive_one


def test_factor_is_one_for_independent_errors(plane):
    n, pts, op = plane
    F = correlation_factor(op, pts, 0.0)
    assert np.all(F[op.valid] == 1.0)
    # a correlation far shorter than the support spacing changes nothing
    F_short = correlation_factor(op, pts, 0.005)
    np.testing.assert_allclose(F_short[op.valid], 1.0, atol=1e-6)


def test_residual_field_gives_the_correlation_length():
    n, pts, _ = _grid()
    rng = np.random.default_rng(7)
    # a 4-tuple's one redundant residual is filtered phase noise: chi2 = r^2 of a correlated field
    chi2 = np.stack([_correlated(rng, n) ** 2 for _ in range(2)])
    ell = residual_correlation_length(pts, chi2, max_lag_mm=GAUGE)
    assert ell is not None and abs(ell / ELL - 1.0) < 0.15, ell
    # independent residuals: no bin is correlated enough to fit
    white = rng.standard_normal((1, len(pts))) ** 2
    assert residual_correlation_length(pts, white, max_lag_mm=GAUGE) is None


@pytest.fixture(scope="module")
def plane_half(plane):
    from espi3d.strain.core import gauge_support, half_gauge_support

    n, pts, op = plane
    nrm = np.tile([0.0, 0.0, 1.0], (len(pts), 1))
    plan = gauge_support(pts, GAUGE)
    op = build_gauge_operator(pts, nrm, GAUGE, plan=plan)
    half = build_gauge_operator(pts, nrm, GAUGE / math.sqrt(2.0), plan=half_gauge_support(plan))
    # the same support points: one read of the displacement serves both fits
    assert np.array_equal(op.support, half.support)
    return n, pts, op, half


def test_smoothing_bias_flags_a_ridge_and_covers_its_error(plane_half):
    from espi3d.strain.core import add_smoothing_bias

    n, pts, op, half = plane_half
    x = pts[:, 0]
    # a strain ridge 0.2 mm wide (the cornea's limbal ring under a 0.6 mm gauge): u_x = A tanh(x / w)
    width, amp = 0.1, 30.0
    u = np.zeros_like(pts)
    u[:, 0] = amp * np.tanh(x / width)
    true_exx = amp / width / 1e6 / np.cosh(x / width) ** 2
    sg = np.full_like(u, 0.5)
    rng = np.random.default_rng(3)
    u_noisy = u + sg * rng.standard_normal(u.shape)
    plain = gauge_strain(op, u_noisy, sg)
    res = add_smoothing_bias(plain, gauge_strain(half, u_noisy, sg), op.basis, half.basis)
    err = np.abs(res["E"][:, 0] - true_exx)
    ridge = op.valid & (np.abs(x) < 0.3)
    flat = op.valid & (np.abs(x) > 1.5)
    # the 0.6 mm gauge halves the ridge's peak strain: its error is many noise sigmas
    assert np.median(err[ridge] / plain["E_sigma"][ridge, 0]) > 5.0
    flagged = res["bias_sigma"][:, 0] > 0
    assert flagged[ridge].mean() > 0.8
    # away from the ridge only noise differs between the two gauges: z = 2 flags ~5 %
    assert flagged[flat].mean() < 0.1
    # with the bias in the sigma much of the ridge's error is covered (not all: a feature a sixth
    # of the gauge wide is smoothed more than the r^2 rule of a smooth field extrapolates)
    before = np.mean(err[ridge] <= 2 * plain["E_sigma"][ridge, 0])
    after = np.mean(err[ridge] <= 2 * res["E_sigma"][ridge, 0])
    assert before < 0.1 and after > 0.35, (before, after)
    # the strain itself is the larger gauge's, unchanged
    assert np.array_equal(res["E"], plain["E"], equal_nan=True)


def test_smoothing_bias_needs_significance():
    from espi3d.strain.core import smoothing_bias_variance

    E = np.array([[1.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    half = np.zeros((2, 3))
    var = np.full((2, 3), 0.5)
    var_half = np.full((2, 3), 1.0)   # var_d = 0.5, sigma_d 0.71
    b2 = smoothing_bias_variance(E, var, half, var_half, z=2.0)
    # |d| = 1 < 2 sigma_d: nothing; |d| = 3: 4 (d^2 - var_d) = 34
    np.testing.assert_allclose(b2, [[0, 0, 0], [34.0, 0, 0]])
