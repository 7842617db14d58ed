"""The residual tests' null distributions: on random noise fields they flag at the rate their limit claims."""

import numpy as np
import pytest
from scipy import ndimage

from espi3d.consistency import (alpha_per_test, check_geometry, residual_ratio_test, systematic_residual_test,
                                tolerance_nm)
from espi3d.displacement import cell_grid, residual_ratio

N_PX, STEP_MM = 160, 0.05  # an 8 x 8 mm patch of vertices 50 um apart: 16 cells of 2 mm
# default runs: 100 trials at a 10 % rate (binomial 3-sigma band 1-19 %; the estimator before the
# jackknife's F distribution flagged 2x its rate); the slow runs: 400 trials at 5 % (band 2-8 %)
FAST = (0.10, 100)
SLOW = (0.05, 400)


@pytest.fixture(scope="module")
def patch():
    yy, xx = np.mgrid[0:N_PX, 0:N_PX] * STEP_MM
    pts = np.stack([xx.ravel() + 0.011, yy.ravel() + 0.017, np.full(N_PX * N_PX, 0.3)], axis=1)
    cell_of, _ = cell_grid(pts, 2.0)
    return pts, cell_of, check_geometry(pts, cell_of, radius_mm=1.0)


def _field(rng, corr_px, std_nm=4.0):
    w = rng.normal(size=(N_PX, N_PX))
    if corr_px > 0:
        w = ndimage.gaussian_filter(w, corr_px)  # the phase filter's correlation
    return (w * (std_nm / w.std())).ravel()


def _binomial_band(p, n, k=3.0):
    se = np.sqrt(p * (1 - p) / n)
    return p - k * se, p + k * se


@pytest.mark.parametrize("corr_px, rate", [
    (2.0, FAST),
    pytest.param(1.5, SLOW, marks=pytest.mark.slow),
    pytest.param(3.0, SLOW, marks=pytest.mark.slow),
])
def test_pure_noise_flags_at_the_stated_rate(patch, corr_px, rate):
    _, _, geom = patch
    alpha, trials = rate
    rng = np.random.default_rng(int(10 * corr_px))
    p = np.array([systematic_residual_test(_field(rng, corr_px), geom, tolerance_nm=0.0, alpha=alpha).p_value
                  for _ in range(trials)])
    lo, hi = _binomial_band(alpha, trials)
    assert lo <= np.mean(p < alpha) <= hi
    # and the p-values are uniform over the whole range, not only at alpha
    assert lo <= np.mean(p > 1 - alpha) <= hi


@pytest.mark.parametrize("rate", [FAST, pytest.param(SLOW, marks=pytest.mark.slow)])
def test_coherent_residual_at_the_tolerance_flags_at_the_stated_rate(patch, rate):
    _, cell_of, geom = patch
    alpha, trials = rate
    rng = np.random.default_rng(7)
    tol = 1.0  # nm: each cell offset by +-tol, the boundary of the null hypothesis
    flagged = []
    for _ in range(trials):
        z = _field(rng, 2.0) + tol * rng.choice([-1.0, 1.0], cell_of.max() + 1)[cell_of]
        flagged.append(systematic_residual_test(z, geom, tolerance_nm=tol, alpha=alpha).p_value < alpha)
    lo, hi = _binomial_band(alpha, trials)
    assert lo <= np.mean(flagged) <= hi


def test_coherent_residual_well_beyond_the_tolerance_is_flagged_and_measured(patch):
    _, cell_of, geom = patch
    rng = np.random.default_rng(8)
    tol, amp = 1.0, 6.0  # 16 cells: the limit at alpha = 1e-3 is 3-4x the tolerance
    for _ in range(8):
        z = _field(rng, 2.0) + amp * rng.choice([-1.0, 1.0], cell_of.max() + 1)[cell_of]
        t = systematic_residual_test(z, geom, tolerance_nm=tol, alpha=1e-3)
        assert t.p_value < 1e-3 and t.systematic_nm > t.limit_nm
        assert t.systematic_nm == pytest.approx(amp, rel=0.15)  # the estimate is of the coherent RMS
        assert t.noise_nm == pytest.approx(4.0, rel=0.05)  # the noise measured beside it


def test_measured_noise_correlation_matches_the_filter(patch):
    _, _, geom = patch
    rng = np.random.default_rng(9)
    corr = 2.0
    n_corr = np.mean([systematic_residual_test(_field(rng, corr), geom, tolerance_nm=0.0, alpha=0.1).n_correlated
                      for _ in range(10)])
    # Gaussian-filtered white noise: rho(r) = exp(-r^2 / (4 s^2)), its integral 4 pi s^2 vertices
    assert n_corr == pytest.approx(1 + 4 * np.pi * corr**2, rel=0.12)


def test_ratio_test_flags_white_noise_at_the_stated_rate():
    rng = np.random.default_rng(11)
    n = 4000
    alpha, trials = SLOW  # cheap: 400 trials
    p = []
    for _ in range(trials):
        chi2 = rng.normal(size=n) ** 2
        p.append(residual_ratio_test(residual_ratio(chi2, np.ones(n, int)), n, 1.0, tolerance_over_noise=0.0,
                                     alpha=alpha).p_value)
    lo, hi = _binomial_band(alpha, trials)
    assert lo <= np.mean(np.array(p) < alpha) <= hi


def test_tolerance_and_bonferroni():
    assert tolerance_nm(100.0, pct=2.0, floor_nm=3.0) == 3.0
    assert tolerance_nm(1000.0, pct=2.0, floor_nm=3.0) == pytest.approx(20.0)
    assert tolerance_nm(float("nan"), pct=2.0, floor_nm=3.0) == 3.0
    assert alpha_per_test(1e-3, 22) == pytest.approx(1e-3 / 22)
