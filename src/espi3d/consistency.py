"""Consistency tests of the displacement stage's 4-tuple residuals, with limits from the measured noise.

A 4-tuple (or any tuple of ``m > 3`` cameras) gives ``m - 3`` more equations than unknowns; its
residual ``r = d - E u`` (nm, Eq. 2) is what the cameras disagree on. On a correct run it is the
phase noise plus small systematic parts (the reconstructed mesh is a few micrometres off the
surface, so the cameras sample slightly different points; the phase filter's curvature bias
differs between the cameras). A swapped camera, a wrong pose or a wrong sensitivity vector make
the equations contradict each other by an amount that grows with the displacement and varies
smoothly over the surface.

Two tests, each per state, with limits set by a false-alarm probability rather than by a constant
tuned on one specimen:

* **Systematic (coherent) residual** (:func:`systematic_residual_test`). The signed residual of
  every over-determined vertex (its residual vector projected on the state's dominant residual
  direction, nm) is averaged in cubic cells (2 mm: many noise correlation lengths). Under noise
  alone a cell mean ``m_c`` is normal with variance ``v_c = sigma^2 / n_c^2 sum_{i,j in c} rho(r_ij)``,
  where ``sigma`` and the correlation function ``rho(r)`` are *measured on the state's own
  residuals* (pairs of vertices up to half a cell apart, after removing the cell means; the
  phase filter makes the noise correlated over its window's footprint, which is why the
  variance is not ``sigma^2 / n_c``). ``T = sum_c m_c^2 / v_c`` is then chi-square with one
  degree of freedom per cell. A correct run is not pure noise, though: the mesh errors and the
  filter bias leave a coherent residual of a few nm, and with thousands of vertices per cell
  any coherent residual is statistically significant (a pure-noise limit flags every
  reconstructed mesh: the false alarm of issue 18). The test is therefore of the *amplitude*:
  the null hypothesis is a coherent residual of RMS at most ``tolerance_nm`` (the accuracy a
  state is held to, ``max(2 % of mean |u|, 3 nm)``), under which ``T`` is at most noncentral
  chi-square with noncentrality ``tolerance^2 sum_c 1 / v_c``; a state is flagged when ``T``
  exceeds that distribution's ``1 - alpha`` quantile. The estimate ``sqrt((T - n_cells) /
  sum_c 1/v_c)`` (nm) and the same transform of the quantile are reported as the statistic and
  its limit.
* **Residual ratio** (:func:`residual_ratio_test`): the robust RMS of the normalised residuals
  against the phase stage's ``noise_rad`` (:func:`espi3d.displacement.residual_ratio`, about 1
  when the noise estimate is right). Its null value with the tolerated systematic residual is
  ``sqrt(1 + (tolerance / sigma_d)^2)``; the spread of a sample 0.9 quantile is
  ``0.884 / sqrt(n_eff)`` of it, ``n_eff`` the number of redundant vertices divided by the
  measured number of vertices per noise correlation area. It says whether ``noise_rad`` can be
  trusted; the displacement stage flags it only where sigma rests on ``noise_rad``
  (``noise_source="phase"``): by default the stage measures the noise on the residuals and
  scales sigma by it, and the phase stage's estimate is off by 0.5-1.3x on correct runs.

``alpha`` is the run's false-alarm probability divided by the number of tests that flag
(Bonferroni over states and tests), so a correct run raises no flag with probability
``>= 1 - 1e-3``.

A wrong wavelength cannot be seen by either test, nor by anything in the phase data: it scales
every ``d_k`` by the same factor ``c``, so ``u`` scales by ``c`` (``P (c d) = c u``), the residual by
``c`` and the noise ``sigma_d = noise_rad lambda / 2 pi`` by ``c``: the normalised residuals, their
coherence and every figure of both tests are unchanged (see :func:`wavelength_scaling_note`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

__all__ = [
    "CheckGeometry",
    "check_geometry",
    "signed_residual_nm",
    "SystematicTest",
    "systematic_residual_test",
    "RatioTest",
    "residual_ratio_test",
    "tolerance_nm",
    "alpha_per_test",
    "wavelength_scaling_note",
]

# spread of the sample 0.9 quantile of |z| (standard normal) relative to its value 1.645:
# sqrt(q (1 - q)) / (2 phi(1.645) * 1.645)
_RHO_END = 0.05
_GROUPS = 8  # jackknife groups of cells
_RHO_MARGIN = 1
_Q90_REL_SE = math.sqrt(0.9 * 0.1) / (2.0 * 0.10313564 * 1.6448536)


@dataclass(frozen=True)
class CheckGeometry:
    """Vertex pairs that measure the noise correlation, fixed for all states of a run.

    Attributes
    ----------
    cell_of : (N,) int ndarray
        Cell of every vertex.
    n_cells : int
    anchors : (A,) int ndarray
        Vertices whose neighbourhoods are summed (up to ``anchors_per_cell`` per cell).
    sample : (M,) int ndarray
        The vertices neighbours are drawn from (all, or a random subset of large meshes).
    pair_anchor : (P,) int ndarray
        Index into ``anchors`` of each pair.
    pair_vertex : (P,) int ndarray
        The neighbour vertex of each pair (from ``sample``, never the anchor itself).
    pair_bin : (P,) int ndarray
        Distance bin of each pair.
    pair_same_cell : (P,) bool ndarray
        Anchor and neighbour in the same cell.
    bin_edges_mm : (B + 1,) ndarray
    pair_anchor_vertex : (P,) int ndarray
        ``anchors[pair_anchor]``.
    pair_group_key, pair_anchor_key : (P,) int ndarray
        ``group * B + bin`` (group: the anchor's cell mod ``_GROUPS``) and ``pair_anchor * B + bin``.
    """

    cell_of: np.ndarray
    n_cells: int
    anchors: np.ndarray
    sample: np.ndarray
    pair_anchor: np.ndarray
    pair_vertex: np.ndarray
    pair_bin: np.ndarray
    pair_same_cell: np.ndarray
    bin_edges_mm: np.ndarray
    pair_anchor_vertex: np.ndarray
    pair_group_key: np.ndarray
    pair_anchor_key: np.ndarray


def check_geometry(points_mm: np.ndarray, cell_of: np.ndarray, *, radius_mm: float, n_bins: int = 10,
                   anchors_per_cell: int = 12, max_sample: int = 30000, seed: int = 0) -> CheckGeometry:
    """Anchors and their neighbours within ``radius_mm`` (half a cell: beyond the noise correlation).

    Parameters
    ----------
    points_mm : (N, 3) ndarray
    cell_of : (N,) int ndarray
        Cell of every vertex (:func:`espi3d.displacement.cell_grid`).
    radius_mm : float
        Largest pair distance; the noise correlation must have decayed well within it.
    n_bins : int, optional
        Distance bins of the measured correlation function.
    anchors_per_cell, max_sample : int, optional
        Sizes of the random subsets (fixed seed) that keep the cost independent of the mesh size.
    """
    from scipy.spatial import cKDTree

    pts = np.asarray(points_mm, dtype=np.float64)
    cell_of = np.asarray(cell_of, dtype=np.int64)
    n = len(pts)
    n_cells = int(cell_of.max()) + 1 if n else 0
    rng = np.random.default_rng(seed)
    # up to anchors_per_cell random vertices of each cell: every cell gets its own variance
    order = rng.permutation(n)
    by_cell = order[np.argsort(cell_of[order], kind="stable")]
    starts = np.searchsorted(cell_of[by_cell], np.arange(n_cells))
    rank = np.arange(n) - np.repeat(starts, np.diff(np.append(starts, n)))
    anchors = np.sort(by_cell[rank < anchors_per_cell])
    sample = np.sort(rng.choice(n, max_sample, replace=False)) if n > max_sample else np.arange(n)
    edges = np.linspace(0.0, radius_mm, n_bins + 1)
    tree = cKDTree(pts[sample])
    lists = tree.query_ball_point(pts[anchors], radius_mm)
    lens = np.fromiter((len(x) for x in lists), dtype=np.int64, count=len(lists))
    pa = np.repeat(np.arange(len(anchors)), lens)
    pv = sample[np.concatenate([np.asarray(x, dtype=np.int64) for x in lists])] if lens.sum() else np.zeros(0, np.int64)
    keep = pv != anchors[pa]
    pa, pv = pa[keep], pv[keep]
    dist = np.linalg.norm(pts[anchors[pa]] - pts[pv], axis=1)
    pb = np.minimum((dist / radius_mm * n_bins).astype(np.int64), n_bins - 1)
    av = anchors[pa]
    same = cell_of[av] == cell_of[pv]
    return CheckGeometry(cell_of, n_cells, anchors, sample, pa, pv, pb, same, edges, av,
                         (cell_of[av] % _GROUPS) * n_bins + pb, pa * n_bins + pb)


def signed_residual_nm(residuals_nm: np.ndarray, sel: np.ndarray,
                       column_scale: np.ndarray | None = None) -> np.ndarray:
    """(N,) signed residual (nm): each residual vector projected on the dominant residual direction.

    For a 4-tuple the residual lies along one direction of camera space that varies slowly over
    the surface; a systematic inconsistency keeps its sign over large areas, noise does not.
    NaN outside ``sel``. ``column_scale`` (K,): the residuals are ``residuals_nm * column_scale``
    (normalised residuals and each camera's noise in nm), multiplied only on the rows of ``sel``.
    """
    z = np.full(len(residuals_nm), np.nan)
    if not sel.any():
        return z
    k = np.shape(residuals_nm)[1]
    scale = np.ones(k) if column_scale is None else np.asarray(column_scale, dtype=np.float64).reshape(k)
    # r = (residuals_nm * scale)[sel] and rh = r / |r| (1 for a zero row) in one pass, as NumPy computes them
    r, rh = _gather_unit_rows(np.asarray(residuals_nm, dtype=np.float64), np.flatnonzero(sel), scale,
                              column_scale is not None)
    _, v = np.linalg.eigh(rh.T @ rh)
    z[sel] = r @ v[:, -1]
    return z


@njit(cache=True, nogil=True)
def row_norms(a):  # pragma: no cover - numba
    """(N,) Euclidean norms of the rows of a (N, K) array: ``np.linalg.norm(a, axis=1)``, bit for bit.

    NumPy's reduction adds the squares in column order, ``((a0^2 + a1^2) + a2^2) + ...``; so does
    this loop, in one pass over the rows (tests/matching/test_fast_checks.py).
    """
    n, k = a.shape
    out = np.empty(n)
    for i in range(n):
        acc = a[i, 0] * a[i, 0]
        for j in range(1, k):
            acc += a[i, j] * a[i, j]
        out[i] = np.sqrt(acc)
    return out


@njit(cache=True, nogil=True)
def _gather_unit_rows(a, idx, scale, scaled):  # pragma: no cover - numba
    n, k = len(idx), a.shape[1]
    r = np.empty((n, k))
    rh = np.empty((n, k))
    for i in range(n):
        acc = 0.0
        for j in range(k):
            x = a[idx[i], j] * scale[j] if scaled else a[idx[i], j]
            r[i, j] = x
            acc = x * x if j == 0 else acc + x * x
        norm = np.sqrt(acc)
        if not norm > 0:  # NaN too: np.where(norm > 0, norm, 1.0)
            norm = 1.0
        for j in range(k):
            rh[i, j] = r[i, j] / norm
    return r, rh


@dataclass(frozen=True)
class SystematicTest:
    """Result of :func:`systematic_residual_test` (NaN figures where there are too few cells)."""

    systematic_nm: float
    """Estimated RMS coherent residual over the cells (0 when within the noise)."""
    limit_nm: float
    """The estimate beyond which the state is flagged (tolerance plus the noise's spread)."""
    tolerance_nm: float
    p_value: float
    """Probability of a statistic this large with a coherent residual of exactly the tolerance."""
    statistic: float
    """``T = sum_c m_c^2 / v_c``."""
    n_cells: int
    noise_nm: float
    """Standard deviation of one vertex's signed residual (the measured noise)."""
    n_correlated: float
    """Vertices per noise correlation area (1 + sum of rho over the neighbours; 1 for white noise)."""


def _nan_test(tol: float) -> SystematicTest:
    return SystematicTest(float("nan"), float("nan"), tol, float("nan"), float("nan"), 0, float("nan"), float("nan"))


def systematic_residual_test(z_nm: np.ndarray, geometry: CheckGeometry, *, tolerance_nm: float, alpha: float,
                             min_per_cell: int = 20, outlier_sigma: float = 6.0) -> SystematicTest:
    """Test whether the coherent part of the residual field exceeds ``tolerance_nm`` (module docstring).

    Parameters
    ----------
    z_nm : (N,) ndarray
        Signed residual per vertex (nm, :func:`signed_residual_nm`); NaN where no redundancy.
    geometry : CheckGeometry
    tolerance_nm : float
        RMS coherent residual that is no fault (0: test against pure noise).
    alpha : float
        False-alarm probability of this test.
    min_per_cell : int, optional
        Cells with fewer redundant vertices are left out.
    outlier_sigma : float, optional
        Vertices beyond this many robust standard deviations (an unwrapping error at a rim) are
        left out of the cell means; a systematic error shifts whole cells and is kept.
    """
    g = geometry
    use = np.isfinite(z_nm)
    if use.sum() < 2 * min_per_cell:
        return _nan_test(tolerance_nm)
    zs = z_nm[g.sample]
    zs = zs[np.isfinite(zs)] if np.isfinite(zs).sum() >= min_per_cell else z_nm[use]
    med = float(np.median(zs))
    mad = 1.4826 * float(np.median(np.abs(zs - med)))
    cut = outlier_sigma * mad if mad > 0 else np.inf
    c = g.cell_of
    nb = len(g.bin_edges_mm) - 1
    # cell means, the deviations y from them and their squares per group of cells (cell number mod
    # _GROUPS, interleaved over the surface, for the jackknife); then the pair products of y per
    # group and bin and the anchors' neighbour counts (one Numba pass each: they run every state)
    z = np.ascontiguousarray(z_nm, dtype=np.float64)
    use, counts, means, y, y2, ny = _cell_pass(z, c, g.n_cells, med, cut, _GROUPS)
    prod, npair, cnt_all, cnt_in = _pair_pass(y, use, g.pair_anchor_vertex, g.pair_vertex, g.pair_group_key,
                                              g.pair_anchor_key, g.pair_same_cell, _GROUPS * nb, len(g.anchors) * nb)
    prod, npair = prod.reshape(_GROUPS, nb), npair.reshape(_GROUPS, nb)
    if y2.sum() <= 0 or npair.sum() == 0:
        return _nan_test(tolerance_nm)
    # neighbours of each anchor per bin, in the same cell and in all, scaled from the sample to all vertices
    frac = float(use.sum()) / max(float(use[g.sample].sum()), 1.0)
    na = len(g.anchors)
    cnt_all = cnt_all.reshape(na, nb) * frac
    cnt_in = cnt_in.reshape(na, nb) * frac
    anchor_ok = use[g.anchors]
    cell_a = c[g.anchors]
    n_anchor = np.bincount(cell_a[anchor_ok], minlength=g.n_cells)
    cells = (counts >= min_per_cell) & (n_anchor > 0)
    if cells.sum() < 3 or not anchor_ok.any():
        return _nan_test(tolerance_nm)
    cnt_mean = cnt_in[anchor_ok].mean(axis=0)
    n_cell = float(np.sum(counts**2) / max(np.sum(counts), 1.0))

    def variances(prod_, npair_, y2_, ny_):
        """rho per bin, sigma^2 and the per-cell variances of the means v_c."""
        var_w = y2_ / max(ny_, 1.0)
        rho = _correlation(np.where(npair_ > 0, prod_ / np.maximum(npair_, 1.0), 0.0) / max(var_w, 1e-300),
                           cnt_mean, n_cell)
        s_in = 1.0 + cnt_in @ rho  # sum of rho over an anchor's own cell (itself included)
        s_cell = np.bincount(cell_a[anchor_ok], weights=s_in[anchor_ok], minlength=g.n_cells) / np.maximum(n_anchor, 1)
        s_cell = np.clip(s_cell, 1.0, np.maximum(counts, 1.0))[cells]
        # the deviations from the cell means miss each cell's own mean: var(z) = var(y) + var(mean)
        sigma2 = var_w / max(1.0 - float(np.sum(s_cell) / counts[cells].sum()), 0.05)
        return rho, sigma2, sigma2 * s_cell / counts[cells]

    rho, sigma2, v = variances(prod.sum(0), npair.sum(0), y2.sum(), ny.sum())
    n_corr = float(np.mean(1.0 + cnt_all[anchor_ok] @ rho))
    # the variances are estimated from the same field: their common scale's spread (jackknife over
    # the groups of cells) gives the degrees of freedom of the F distribution that T / n_cells follows
    scale = np.array([np.mean(variances(prod.sum(0) - prod[k], npair.sum(0) - npair[k], y2.sum() - y2[k],
                                        ny.sum() - ny[k])[2] / v) for k in range(_GROUPS) if ny[k] > 0])
    cv2 = (len(scale) - 1) / max(len(scale), 1) * float(np.sum((scale - scale.mean()) ** 2))
    dfd = 2.0 / cv2 if cv2 > 0 else math.inf
    t_stat = float(np.sum(means[cells] ** 2 / v))
    df = int(cells.sum())
    inv = float(np.sum(1.0 / v))
    lam = tolerance_nm**2 * inv
    p, t_crit = _tail(t_stat, df, dfd, lam, alpha)
    return SystematicTest(
        systematic_nm=math.sqrt(max(t_stat - df, 0.0) / inv),
        limit_nm=math.sqrt(max(t_crit - df, 0.0) / inv),
        tolerance_nm=float(tolerance_nm),
        p_value=p,
        statistic=t_stat,
        n_cells=df,
        noise_nm=math.sqrt(sigma2),
        n_correlated=n_corr,
    )


@njit(cache=True, nogil=True)
def _cell_pass(z, cell_of, n_cells, med, cut, n_groups):  # pragma: no cover - numba
    n = len(z)
    use = np.zeros(n, dtype=np.bool_)
    counts = np.zeros(n_cells)
    sums = np.zeros(n_cells)
    for i in range(n):
        if np.isfinite(z[i]) and abs(z[i] - med) <= cut:
            use[i] = True
            counts[cell_of[i]] += 1.0
            sums[cell_of[i]] += z[i]
    means = sums / np.maximum(counts, 1.0)
    y = np.zeros(n)
    y2 = np.zeros(n_groups)
    ny = np.zeros(n_groups)
    for i in range(n):
        if use[i]:
            y[i] = z[i] - means[cell_of[i]]
            k = cell_of[i] % n_groups
            y2[k] += y[i] * y[i]
            ny[k] += 1.0
    return use, counts, means, y, y2, ny


@njit(cache=True, nogil=True)
def _pair_pass(y, use, pa_v, pv, key_g, key_a, same, n_key_g, n_key_a):  # pragma: no cover - numba
    prod = np.zeros(n_key_g)
    npair = np.zeros(n_key_g)
    cnt_all = np.zeros(n_key_a)
    cnt_in = np.zeros(n_key_a)
    for p in range(len(pv)):
        a, b = pa_v[p], pv[p]
        if use[a] and use[b]:
            prod[key_g[p]] += y[a] * y[b]
            npair[key_g[p]] += 1.0
            cnt_all[key_a[p]] += 1.0
            if same[p]:
                cnt_in[key_a[p]] += 1.0
    return prod, npair, cnt_all, cnt_in


def _tail(t_stat: float, df: int, dfd: float, lam: float, alpha: float) -> tuple[float, float]:
    """p-value of ``t_stat`` and the ``1 - alpha`` quantile: ``T / df`` is (noncentral) F(df, dfd, lam),
    chi-square / df when the variances are known (``dfd`` large)."""
    from scipy import stats

    if dfd > 1e5:
        dist = stats.ncx2(df, lam) if lam > 0 else stats.chi2(df)
        return float(dist.sf(t_stat)), float(dist.isf(alpha))
    dist = stats.ncf(df, dfd, lam) if lam > 0 else stats.f(df, dfd)
    return float(dist.sf(t_stat / df)), float(dist.isf(alpha)) * df


def _correlation(rho_raw: np.ndarray, cnt_in: np.ndarray, n_cell: float) -> np.ndarray:
    """Noise correlation per distance bin from that of the deviations from the cell means.

    Removing a cell's mean lowers every pair's covariance by about ``sigma^2 s / n`` (``s`` the
    sum of rho over a vertex's cell, ``n`` the vertices in it) and the variance by as much; both
    are put back (two fixed-point steps). The correlation has ended two bins after it first falls
    below ``_RHO_END``: later bins hold sampling noise only, which summed over their many
    neighbours would make ``v_c`` noisy.
    """
    rho = rho_raw.copy()
    for _ in range(3):
        small = np.flatnonzero(rho < _RHO_END)
        kept = rho.copy()
        if len(small):
            kept[small[0] + _RHO_MARGIN:] = 0.0
        f = (1.0 + float(cnt_in @ kept)) / max(n_cell, 1.0)
        rho = (rho_raw * (1.0 - f) + f)
    small = np.flatnonzero(rho < _RHO_END)
    if len(small):
        rho[small[0] + _RHO_MARGIN:] = 0.0
    return rho


@dataclass(frozen=True)
class RatioTest:
    """Result of :func:`residual_ratio_test`."""

    limit: float
    """The ratio beyond which the state is flagged."""
    expected: float
    """Its null value with the tolerated systematic residual."""
    p_value: float
    n_effective: float
    """Independent redundant vertices (redundant vertices / vertices per correlation area)."""


def residual_ratio_test(ratio: float, n_redundant: int, n_correlated: float, *, tolerance_over_noise: float,
                        alpha: float) -> RatioTest:
    """Test the robust residual ratio (:func:`espi3d.displacement.residual_ratio`) against its null spread.

    Parameters
    ----------
    ratio : float
        The state's 0.9-quantile ratio against the phase stage's noise (1 for noise alone).
    n_redundant : int
        Over-determined vertices.
    n_correlated : float
        Vertices per noise correlation area (:attr:`SystematicTest.n_correlated`).
    tolerance_over_noise : float
        The tolerated systematic residual over the per-camera noise ``sigma_d`` (nm / nm).
    alpha : float
        False-alarm probability of this test.
    """
    from scipy import special

    expected = math.sqrt(1.0 + tolerance_over_noise**2)
    n_eff = max(n_redundant / max(n_correlated, 1.0), 1.0)
    se = _Q90_REL_SE * expected / math.sqrt(n_eff)
    limit = expected + float(-special.ndtri(alpha)) * se
    p = float(special.ndtr(-(ratio - expected) / se)) if np.isfinite(ratio) else float("nan")
    return RatioTest(limit, expected, p, n_eff)


def tolerance_nm(mean_abs_u_nm: float, *, pct: float, floor_nm: float) -> float:
    """The coherent residual a correct state may have: ``max(pct % of mean |u|, floor_nm)``."""
    m = mean_abs_u_nm if np.isfinite(mean_abs_u_nm) else 0.0
    return max(pct / 100.0 * m, floor_nm)


def alpha_per_test(false_alarm_per_run: float, n_tests: int) -> float:
    """Bonferroni: each of ``n_tests`` tests at ``false_alarm_per_run / n_tests``."""
    return false_alarm_per_run / max(int(n_tests), 1)


def wavelength_scaling_note(wavelength_nm: float, wrong_nm: float) -> str:
    """Why a wrong ``wavelength_nm`` is invisible to the residual tests, with the numbers."""
    c = wrong_nm / wavelength_nm
    return (f"wavelength {wrong_nm:g} nm instead of {wavelength_nm:g}: every d_k = delta_phi_k lambda / 2 pi is x{c:.4f}, "
            f"so u = P d is x{c:.4f}, the residual d - E u x{c:.4f} and sigma_d = noise_rad lambda / 2 pi x{c:.4f}; "
            "the normalised residuals r / sigma_d, their coherence and the ratio are unchanged")
