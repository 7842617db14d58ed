"""The displacement stage's fast paths give exactly the numbers of the plain formulas they replace.

Each reference below is the straightforward NumPy / SciPy / Python formula the stage used before
(order-statistic window for the residual quantiles, Numba sampling plan and sampler, operator cache,
one-key cell numbering); equality is bitwise (``np.array_equal``), not a tolerance.
"""

import math

import numpy as np
import pytest
from scipy import stats

from espi3d.displacement import (OperatorCache, _unique_rows, cell_grid, prepare_solver, residual_ratio,
                                 solve_states)
from espi3d.matching import sample_map, sample_map_scaled, sampling_plan


def _ratio_reference(chi2, dof, quantile=0.9):
    sel = (dof > 0) & np.isfinite(chi2)
    if not sel.any():
        return float("nan")
    p = stats.chi2.sf(chi2[sel], dof[sel])
    z = stats.norm.isf(np.clip(p, 1e-300, 1.0) / 2.0)
    return float(np.quantile(z, quantile) / stats.norm.isf((1.0 - quantile) / 2.0))


@pytest.mark.parametrize("n", [50, 1500, 60_000])
@pytest.mark.parametrize("mixed_dof", [False, True])
def test_residual_ratio_equals_the_full_mapping(n, mixed_dof):
    rng = np.random.default_rng(n)
    chi2 = rng.chisquare(1, n) * rng.choice([1.0, 4.0, 400.0], n)
    chi2 = np.where(rng.random(n) < 0.3, np.round(chi2, 1), chi2)  # ties
    chi2[rng.random(n) < 0.01] = 1e9  # p clipped at 1e-300: equal |z| at the top
    chi2[rng.random(n) < 0.02] = np.nan
    dof = np.ones(n, dtype=np.int64)
    dof[rng.random(n) < 0.2] = -1
    if mixed_dof:
        dof[rng.random(n) < 0.3] = 2
    for q in (0.001, 0.5, 0.9, 0.999):
        assert residual_ratio(chi2, dof, q) == _ratio_reference(chi2, dof, q)


def _plan_reference(xy, shape):
    h, w = shape
    finite = np.isfinite(xy).all(axis=1)
    x = np.where(finite, xy[:, 0], -10.0)
    y = np.where(finite, xy[:, 1], -10.0)
    inside = finite & (x >= 0) & (y >= 0) & (x < w) & (y < h)
    fr, fc = y - 0.5, x - 0.5
    r0, c0 = np.floor(fr).astype(np.int64), np.floor(fc).astype(np.int64)
    tr, tc = fr - r0, fc - c0
    rows = np.stack([r0, r0, r0 + 1, r0 + 1], axis=1)
    cols = np.stack([c0, c0 + 1, c0, c0 + 1], axis=1)
    weight = np.stack([(1 - tr) * (1 - tc), (1 - tr) * tc, tr * (1 - tc), tr * tc], axis=1)
    in_bounds = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w) & inside[:, None]
    index = np.clip(rows, 0, h - 1) * w + np.clip(cols, 0, w - 1)
    nearest = np.clip(np.floor(y).astype(np.int64), 0, h - 1) * w + np.clip(np.floor(x).astype(np.int64), 0, w - 1)
    return index, weight, in_bounds, nearest, inside


def _sample_reference(values, plan, valid, jump):
    # the sampler written out in Python, point by point
    flat = values.reshape(-1).astype(np.float64)
    vf = None if valid is None else valid.reshape(-1) != 0
    out = np.empty(len(plan.nearest))
    for i in range(len(out)):
        if not plan.inside[i]:
            out[i] = np.nan
            continue
        v = [float(flat[plan.index[i, j]]) for j in range(4)]
        ok = [bool(plan.in_bounds[i, j]) and math.isfinite(v[j]) and (vf is None or vf[plan.index[i, j]])
              for j in range(4)]
        good = [v[j] for j in range(4) if ok[j]]
        spread = max(good) - min(good) if good else np.inf
        wt = plan.weight[i]
        if len(good) == 4 and spread <= jump:
            out[i] = wt[0] * v[0] + wt[1] * v[1] + wt[2] * v[2] + wt[3] * v[3]
        elif len(good) == 3 and spread <= jump:
            opp = 3 - ok.index(False)
            ro, co = opp // 2, opp % 2
            vo, v_col, v_row = v[opp], v[ro * 2 + (1 - co)], v[(1 - ro) * 2 + co]
            tc, tr = wt[1] + wt[3], wt[2] + wt[3]
            out[i] = vo + (tc - co) / (1 - 2 * co) * (v_col - vo) + (tr - ro) / (1 - 2 * ro) * (v_row - vo)
        else:
            x = float(flat[plan.nearest[i]])
            out[i] = x if math.isfinite(x) and (vf is None or vf[plan.nearest[i]]) else np.nan
    return out


@pytest.fixture(scope="module")
def image_case():
    rng = np.random.default_rng(3)
    h, w = 40, 56
    yy, xx = np.mgrid[0:h, 0:w]
    # a smooth phase with a 2.5 rad step (not interpolated across), NaNs and masked pixels
    phase = (0.05 * xx + 0.08 * yy + np.where(xx > 30, 2.5, 0.0)).astype(np.float32)
    phase[rng.random((h, w)) < 0.03] = np.nan
    mask = (rng.random((h, w)) > 0.1).astype(np.uint8)
    xy = np.concatenate([rng.uniform(-2, w + 2, (3000, 1)), rng.uniform(-2, h + 2, (3000, 1))], axis=1)
    xy = np.concatenate([xy, [[np.nan, 3.0], [0.0, 0.0], [w, h], [w - 1e-9, h - 1e-9], [np.inf, 1.0], [1e30, 2.0]]])
    return phase, mask, xy, (h, w)


def test_sampling_plan_equals_the_numpy_formula(image_case):
    _, _, xy, shape = image_case
    with np.errstate(invalid="ignore"):  # the int casts of the infinite and huge coordinates
        plan = sampling_plan(xy, shape)
        ref = _plan_reference(xy, shape)
    for got, want in zip((plan.index, plan.weight, plan.in_bounds, plan.nearest, plan.inside), ref):
        assert got.dtype == want.dtype and np.array_equal(got, want)


def test_samplers_equal_the_python_reference(image_case):
    phase, mask, xy, shape = image_case
    with np.errstate(invalid="ignore"):
        plan = sampling_plan(xy, shape)
    for valid in (None, mask, mask > 0):
        ref = _sample_reference(phase, plan, valid, np.pi)
        assert np.array_equal(sample_map(phase, plan, valid, jump_rad=np.pi), ref, equal_nan=True)
        use = np.arange(len(xy)) % 3 != 0
        out = sample_map_scaled(phase, plan, valid, use, 84.7, np.empty(len(xy)), jump_rad=np.pi)
        assert np.array_equal(out, np.where(use, ref * 84.7, np.nan), equal_nan=True)
    # no jump test
    assert np.array_equal(sample_map(phase, plan, mask, jump_rad=None), _sample_reference(phase, plan, mask, np.inf),
                          equal_nan=True)


def test_operator_cache_gives_the_uncached_solution():
    rng = np.random.default_rng(5)
    k, n, n_states = 4, 3000, 6
    E = rng.normal(size=(k, n, 3))
    E[..., 2] += 2.0
    matched = rng.random((k, n)) > 0.15
    solver = prepare_solver(E, matched, rng.uniform(0.5, 2.0, (k, n)), max_condition=50.0)
    d = rng.normal(0, 100, (n_states, k, n))
    # the same pixels lost in most states (a masked region), a few more in some
    lost = rng.random((k, n)) < 0.1
    for s in range(n_states):
        d[s][lost | (rng.random((k, n)) < 0.02 * s)] = np.nan
    sig = rng.uniform(2, 6, (n_states, k, 1))
    cache = OperatorCache(n, k)
    for s0 in range(0, n_states, 2):
        a = solve_states(solver, d[s0:s0 + 2], sig[s0:s0 + 2], return_residuals=True)
        b = solve_states(solver, d[s0:s0 + 2], sig[s0:s0 + 2], return_residuals=True, cache=cache)
        for x, y in zip(a, b):
            assert np.array_equal(x, y, equal_nan=True)
    assert (cache.code >= 0).sum() > 0.1 * n  # the cache was used


def test_cell_numbering_equals_numpy_unique_rows():
    rng = np.random.default_rng(9)
    pts = rng.normal(0, 6.0, (20_000, 3))
    for cell in (0.7, 2.0):
        want_keys, want_of = np.unique(np.floor(pts / cell).astype(np.int64), axis=0, return_inverse=True)
        keys, of = _unique_rows(np.floor(pts / cell).astype(np.int64))
        assert np.array_equal(keys, want_keys) and np.array_equal(of, want_of.ravel())
        assert np.array_equal(cell_grid(pts, cell)[0], want_of.ravel())


def test_singular_values_on_two_threads_equal_one_call():
    from espi3d.displacement import _singular_values

    A = np.random.default_rng(2).normal(size=(5001, 4, 3))
    assert np.array_equal(_singular_values(A, min_split=100), np.linalg.svd(A, compute_uv=False))


def test_redundant_rows_equal_the_numpy_test():
    from espi3d.displacement import _redundant_rows

    rng = np.random.default_rng(4)
    r = rng.normal(size=(20_000, 4))
    r[rng.random(r.shape) < 0.05] = 0.0
    r[rng.random(len(r)) < 0.3] = 0.0  # unused rows
    for bad in (np.nan, np.inf, 5e-324, 1e308):
        r[rng.random(r.shape) < 0.01] = bad
    dof = rng.integers(-1, 3, len(r))
    want = (dof > 0) & np.isfinite(r).all(axis=1) & (np.abs(r).sum(axis=1) > 0)
    assert np.array_equal(_redundant_rows(r, dof), want)
