"""The displacement stage's per-state checks and operators give exactly the numbers of the plain NumPy formulas.

References are the formulas the checks used before their one-pass versions (row norms, the
normalised residual rows of the signed residual, residual quantiles from one partition);
equality is bitwise.
"""

import numpy as np
import pytest
from scipy import special

from espi3d.consistency import row_norms, signed_residual_nm
from espi3d.displacement import _residual_ratios


def _rows(rng, n, k):
    a = rng.normal(0, 1, (n, k)) * rng.choice([1.0, 1e-8, 1e8, 3e150], (n, k))  # 3e150: squares overflow
    a[rng.random((n, k)) < 0.02] = np.nan
    a[rng.random((n, k)) < 0.05] = 0.0
    a[:3] = 0.0  # zero rows
    return a


@pytest.mark.parametrize("k", [3, 4])
def test_row_norms_equal_numpy(k):
    a = _rows(np.random.default_rng(k), 300_000, k)
    assert np.array_equal(row_norms(a), np.linalg.norm(a, axis=1), equal_nan=True)
    view = a[::3]  # a strided view, as a state of the (B, N, 3) buffers is not
    assert np.array_equal(row_norms(view), np.linalg.norm(view, axis=1), equal_nan=True)


def _signed_reference(residuals_nm, sel):
    z = np.full(len(residuals_nm), np.nan)
    r = residuals_nm[sel]
    norm = np.linalg.norm(r, axis=1, keepdims=True)
    rh = r / np.where(norm > 0, norm, 1.0)
    _, v = np.linalg.eigh(rh.T @ rh)
    z[sel] = r @ v[:, -1]
    return z


@pytest.mark.parametrize("n", [50, 200_000])
def test_signed_residual_equals_the_plain_formula(n):
    rng = np.random.default_rng(n)
    r = rng.normal(0, 3, (n, 4)) + np.linspace(0, 5, n)[:, None] * [1.0, -1.0, 0.5, -0.5]  # a coherent part
    r[rng.random(n) < 0.01] = 0.0
    sel = rng.random(n) < 0.7
    assert np.array_equal(signed_residual_nm(r, sel), _signed_reference(r, sel), equal_nan=True)
    scale = np.array([4.2, 0.0, 3.1, 5.0])  # each camera's noise in nm; 0 where unknown
    assert np.array_equal(signed_residual_nm(r, sel, column_scale=scale), _signed_reference(r * scale, sel),
                          equal_nan=True)


def _ratio_reference(chi2, dof, q):
    sel = (dof > 0) & np.isfinite(chi2)
    z = -special.ndtri(np.clip(special.chdtrc(dof[sel], chi2[sel]), 1e-300, 1.0) / 2.0)
    return float(np.quantile(z, q) / -special.ndtri((1.0 - q) / 2.0))


@pytest.mark.parametrize("n", [700, 1100, 1500, 80_000])  # full mapping, windows overlapping, apart, large
def test_residual_ratios_from_one_partition(n):
    rng = np.random.default_rng(n)
    chi2 = rng.chisquare(1, n) * rng.choice([1.0, 4.0, 400.0], n)
    chi2 = np.where(rng.random(n) < 0.3, np.round(chi2, 1), chi2)  # ties
    chi2[rng.random(n) < 0.02] = np.nan
    dof = np.where(rng.random(n) < 0.2, -1, 1)
    for qs in [(0.9, 0.5), (0.5, 0.9), (0.9, 0.91), (0.001, 0.999, 0.5)]:
        assert _residual_ratios(chi2, dof, qs) == [_ratio_reference(chi2, dof, q) for q in qs]
    assert all(np.isnan(_residual_ratios(chi2, np.full(n, -1), (0.9, 0.5))))


@pytest.mark.parametrize("k", [3, 4])
def test_weighted_normal_matrices_equal_numpy(k):
    from espi3d.displacement import _masked_rows, _weighted_normal

    rng = np.random.default_rng(10 + k)
    E = rng.normal(0, 1, (100_000, k, 3)) * rng.choice([1.0, 1e-6, 1e6], (100_000, k, 1))
    w = rng.uniform(0.01, 100.0, (100_000, k)) * (rng.random((100_000, k)) < 0.9)
    idx = np.flatnonzero(rng.random(100_000) < 0.8)
    Ew, normal = _weighted_normal(E, w, idx)
    used = w > 0
    masked, ref_masked = _masked_rows(E, used, idx), E[idx] * used[idx][..., None]
    assert np.array_equal(masked, ref_masked) and np.array_equal(np.signbit(masked), np.signbit(ref_masked))
    ref = E[idx] * w[idx][..., None]
    assert np.array_equal(Ew, ref) and np.array_equal(np.signbit(Ew), np.signbit(ref))
    assert np.array_equal(normal, np.einsum("nki,nkj->nij", ref, E[idx]))


def _inflation_reference(cell_of, n_cells, chi2, dof, min_count=10):
    sel = (dof > 0) & np.isfinite(chi2)
    num = np.bincount(cell_of[sel], weights=chi2[sel] / dof[sel], minlength=n_cells)
    cnt = np.bincount(cell_of[sel], minlength=n_cells)
    loc = np.where(cnt >= min_count, num / np.maximum(cnt, 1), 1.0)
    return np.sqrt(np.maximum(loc, 1.0))[cell_of]


def test_local_inflation_equals_bincount():
    from espi3d.displacement import _local_inflation

    rng = np.random.default_rng(7)
    n, n_cells = 200_000, 3000
    cell_of = rng.integers(0, n_cells, n)
    cell_of[cell_of == 5] = 6  # an empty cell
    chi2 = rng.chisquare(1, n) * rng.choice([0.5, 1.0, 30.0], n)
    chi2[rng.random(n) < 0.02] = np.nan
    dof = rng.choice([-1, 0, 1, 2], n)
    assert np.array_equal(_local_inflation(cell_of, n_cells, chi2, dof),
                          _inflation_reference(cell_of, n_cells, chi2, dof))


def test_rejection_and_measured_equal_numpy():
    from espi3d.displacement import _measured, _reject

    rng = np.random.default_rng(8)
    n = 50_000
    u = rng.normal(0, 100, (3, n, 3))
    u[rng.random((3, n, 3)) < 0.05] = np.nan
    for first in (0, 1):
        assert np.array_equal(_measured(u, first), np.isfinite(u[first:]).all(axis=2).any(axis=0))
    chi2 = rng.chisquare(1, n) * rng.choice([1.0, 100.0], n)
    chi2[rng.random(n) < 0.02] = np.nan
    dof = rng.choice([-1, 0, 1, 2], n)
    u1, su1 = u[0].copy(), u[1].copy()
    bad = (dof > 0) & (chi2 / np.maximum(dof, 1) > 25.0)
    assert _reject(u1, su1, chi2, dof, 25.0) == bad.sum() > 0
    ref_u, ref_su = u[0].copy(), u[1].copy()
    ref_u[bad] = np.nan
    ref_su[bad] = np.nan
    assert np.array_equal(u1, ref_u, equal_nan=True) and np.array_equal(su1, ref_su, equal_nan=True)
