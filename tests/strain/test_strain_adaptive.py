"""The adaptive gauge: per-vertex radii in the operator, and their choice by intersecting confidence intervals."""

from __future__ import annotations

import numpy as np
import pytest

from espi3d.strain import StrainConfig, build_gauge_operator, gauge_strain, select_gauge

NM = 1e6  # nm per mm


def _plane(n=121, size=6.0, seed=0):
    """A jittered square of points in z = 0, spacing 0.05 mm; normals +z."""
    rng = np.random.default_rng(seed)
    x = np.linspace(-size / 2, size / 2, n)
    X, Y = np.meshgrid(x, x, indexing="ij")
    pts = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    pts[:, :2] += rng.uniform(-0.2, 0.2, (len(pts), 2)) * (size / (n - 1))
    return pts, np.tile([0.0, 0.0, 1.0], (len(pts), 1))


def _ring_field(pts, width_mm=0.15, amp_nm=40.0):
    """u_x = amp * erf-like step of x: a strain ridge exx ~ amp/width at x = 0 (about 3e-4)."""
    x = pts[:, 0]
    u = np.zeros_like(pts)
    u[:, 0] = amp_nm * np.tanh(x / width_mm)
    return u, amp_nm / width_mm / NM / np.cosh(x / width_mm) ** 2


def test_constant_radius_array_is_the_scalar_gauge():
    pts, nrm = _plane(61)
    a = build_gauge_operator(pts, nrm, 0.5)
    b = build_gauge_operator(pts, nrm, np.full(len(pts), 0.5))
    assert (a.L1 != b.L1).nnz == 0 and (a.L2 != b.L2).nnz == 0
    assert np.array_equal(a.support, b.support) and np.array_equal(a.basis, b.basis)
    assert np.all(b.radius_mm[b.valid] == 0.5)


def test_mixed_radii_fit_each_vertex_with_its_own_gauge():
    pts, nrm = _plane(81)
    radius = np.where(pts[:, 0] < 0, 0.3, 0.8)
    mixed = build_gauge_operator(pts, nrm, radius)
    # u_x = c x^3: a linear fit over a gauge of radius r is off by ~ c r^2 / 2, so the two radii differ
    u = np.stack([(pts[:, 0] ** 3) * 100.0, np.zeros(len(pts)), np.zeros(len(pts))], 1)
    alone = {r: gauge_strain(build_gauge_operator(pts, nrm, r), u)["E"][:, 0] for r in (0.3, 0.8)}
    e = gauge_strain(mixed, u)["E"][:, 0]
    inner = (np.abs(pts[:, 0]) < 2.0) & (np.abs(pts[:, 1]) < 2.0)
    for r, other in ((0.3, 0.8), (0.8, 0.3)):
        sel = inner & (radius == r) & mixed.valid
        # the same fit up to the support subsample (each radius thinned by its own voxel): far
        # closer to its own radius's operator than to the other's
        own = np.abs(e[sel] - alone[r][sel])
        gap = np.abs(alone[other][sel] - alone[r][sel])
        assert np.median(own) < 0.1 * np.median(gap)
    assert set(np.unique(mixed.radius_mm[mixed.valid])) == {0.3, 0.8}


@pytest.fixture(scope="module")
def ridge():
    pts, nrm = _plane()
    u, exx = _ring_field(pts)
    rng = np.random.default_rng(3)
    sigma = 1.0  # nm, independent: the propagated sigma is then honest
    noisy = u + rng.normal(0.0, sigma, u.shape)
    radii = StrainConfig(gauge_mm=1.0, min_gauge_mm=0.25).radii_mm()
    chosen = select_gauge(pts, nrm, noisy, np.full_like(u, sigma), radii, threshold=2.0)
    return pts, nrm, noisy, exx, radii, chosen


def test_radii_of_the_config():
    assert StrainConfig().radii_mm() == [1.0]
    r = StrainConfig(gauge_mm=1.0, min_gauge_mm=0.25).radii_mm()
    assert np.allclose(r, [1.0, 2 ** -0.5, 0.5, 2 ** -1.5, 0.25])


def test_select_gauge_shrinks_at_a_ridge_and_grows_where_smooth(ridge):
    pts, _, _, _, radii, chosen = ridge
    inner = np.abs(pts[:, 1]) < 1.5
    at_ridge = inner & (np.abs(pts[:, 0]) < 0.1)
    smooth = inner & (np.abs(pts[:, 0]) > 1.9) & (np.abs(pts[:, 0]) < 2.1)
    # at the ridge (0.15 mm wide) a 1 mm gauge would halve the peak strain: small gauges win
    assert np.median(chosen[at_ridge]) <= 0.5
    # far from it the field is uniform and the largest gauge agrees with every smaller one; at
    # 2 sigma some intervals miss each other by chance (15-20 % of this flat band stop early)
    assert np.mean(chosen[smooth] == max(radii)) > 0.7


def test_adaptive_gauge_beats_the_fixed_one_at_the_ridge(ridge):
    pts, nrm, noisy, exx, radii, chosen = ridge
    inner = (np.abs(pts[:, 1]) < 1.5) & (np.abs(pts[:, 0]) < 1.9)
    sg = np.full_like(noisy, 1.0)
    errs = {}
    for name, r in (("fixed", 1.0), ("adaptive", chosen)):
        e = gauge_strain(build_gauge_operator(pts, nrm, r), noisy, sg)["E"][:, 0] - exx
        errs[name] = float(np.sqrt(np.nanmean(e[inner] ** 2)))
    assert errs["adaptive"] < 0.5 * errs["fixed"], errs
