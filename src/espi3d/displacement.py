"""Displacement of every surface point, Eq. (2): phases of a 3- or 4-tuple -> u, v, w (nm).

For a vertex matched in ``m >= 3`` cameras (:mod:`espi3d.matching`), the phase changes of a state
give ``d = E u`` (:mod:`espi3d.sensitivity`), ``d_k = delta_phi_k * lambda / (2 pi phase_sign)``
(nm). The estimate is the weighted least-squares solution

    u = P d,     P = (E^T W E)^-1 E^T W                                              (Eq. 2)

which is the exact inverse ``E^-1`` for a 3-tuple; ``P``'s columns are the paper's ``S_k``. The
geometry does not change between states, so ``P`` is computed once per vertex and applied to all
states with one ``einsum``; only vertices that lose a camera in some state (a pixel masked by the
phase stage) get a new ``P`` for that state.

Uncertainty: the phase stage estimates the residual phase noise ``sigma_phi_k(s)`` of every camera
and state (``noise_rad``), optionally scaled per vertex by ``median(modulation) / modulation``.
Each vertex samples one point of each (filtered, hence spatially correlated) phase map, so the
propagated covariance is ``P diag(sigma_d^2) P^T`` with no 1/sqrt(n) from neighbouring pixels;
``sigma_nm`` is the square root of its diagonal. With ``noise_source="auto"`` (default) the
4-tuples' redundancy calibrates the noise actually present: per state, ``noise_rad`` is scaled
so that the median normalised residual is that of pure noise (phase stages tend to misjudge
the noise after filtering, and speckle decorrelation makes it grow with the displacement), and
sigma is raised in 2 mm cells where the cameras disagree more than that (filtering across a
sharp feature). The scale is stored as ``noise_scale`` (S,).

With ``sigma_model="physical"`` (opt-in) sigma also carries what the noise does not: each
camera's phase-filter bias where the phase bends within the filter window (a steep stump's
flanks), measured by re-filtering the unwrapped map, and optionally the mesh error
(:mod:`espi3d.uncertainty`); a vertex-state whose sigma is more than ``drop_sigma_ratio`` x the
state's median, with a bias term of its own, is left without displacement (``dropped_uncertain``
(S,) counts them) and is not counted as measured.

Consistency: a 4-tuple has one more equation than unknowns; its residual ``r = d - E u``
normalised by the noise gives ``chi2 = sum_k r_k^2 / sigma_d,k^2`` with ``m - 3`` degrees of
freedom (``W`` is proportional to the inverse noise covariance). A swapped camera, a
sensitivity vector with the wrong illumination sign or a wrongly projected camera make the
equations contradict each other: the residual grows far above the noise and varies smoothly over
the surface. :mod:`espi3d.consistency` tests both per state, with limits from the noise measured
on the state's own residuals and a tolerance for the few nm of coherent residual a correct run
has (mesh and filter errors), at a stated false-alarm probability per run
(``false_alarm_per_run``). A *global* sign or scale error (``phase_sign``, ``phase_step_rad`` sign, ``wavelength_nm``) scales
``d`` for all cameras alike and is invisible to residuals (``E (c u) = c d``): those are checked
against the phase files' attributes and, for an inflation test, against the sign of the normal
displacement as the pressure rises.

Outliers: a 4-tuple whose calibrated ``chi2 / dof`` exceeds ``max_chi2_per_dof`` (25: 5 sigma for
one degree of freedom) has one phase far off (a phase error at a sharp feature, or a vertex off
the true surface seen at a grazing angle, so that the cameras sample different surface points).
With one redundant equation the faulty camera cannot be identified, so the vertex gets NaN in
that state (counted in ``rejected_inconsistent``); 3-tuples have no such check.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from numba import njit, prange

from . import __version__
from .camera import Camera
from .errors import StageError
from .faults import require_space
from .io import atomic_path
from .matching import (Matching, MatchingConfig, MeshMatching, matching_is_for, matching_sources, open_phase_files,
                       read_matching, run_matching, sample_map_scaled, shape_files)
from .records import recorded
from .sensitivity import sensitivity_vectors

__all__ = [
    "DisplacementConfig",
    "Solver",
    "prepare_solver",
    "solve_states",
    "residual_ratio",
    "residual_coherence",
    "cell_grid",
    "noise_model",
    "apply_sigma_model",
    "calibrate_state",
    "consistency_flags",
    "run_displacement",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DisplacementConfig:
    """Options of the displacement stage, Eq. (2) (defaults fit the paper's rig; matching: :class:`MatchingConfig`)."""

    jump_rad: float = math.pi
    """Neighbouring pixels differing by more are never interpolated across."""
    max_condition: float = 50.0
    """Tuples whose sensitivity matrix has a larger condition number are rejected."""
    max_chi2_per_dof: float = 25.0
    """A 4-tuple whose cameras disagree more (chi2/dof vs the calibrated noise; 5 sigma for 1 dof) gets no
    displacement in that state."""
    noise_model: str = "uniform"
    """"uniform": noise_rad per camera and state; "modulation": also x median(m)/m."""
    interp_noise: str = "correlated"
    """"correlated" (filtered phase: bilinear keeps the noise) or "white"."""
    noise_source: str = "auto"
    """"auto": per-state noise scale measured by the 4-tuple residuals (else noise_rad); "phase": noise_rad
    only."""
    min_redundant: int = 200
    """"auto" calibrates a state's noise only with at least this many 4-tuples."""
    local_noise_cell_mm: float = 2.0
    """"auto" also inflates sigma in cells of this size whose 4-tuples disagree more (0: off)."""
    coherence_cell_mm: float = 2.0
    """Cell size of the residual tests (many noise correlation lengths; the noise correlation is
    measured up to half of it)."""
    false_alarm_per_run: float = 1e-3
    """Probability that a correct run raises a residual flag (split over states and the two residual
    tests; :mod:`espi3d.consistency`)."""
    systematic_tolerance_nm: float = 3.0
    """A coherent 4-tuple residual (RMS over the cells) up to max(this, systematic_tolerance_pct of
    the state's mean |u|) is no fault: mesh and filter errors of a correct run, within its accuracy."""
    systematic_tolerance_pct: float = 2.0
    """See systematic_tolerance_nm (percent of the state's mean |u|)."""
    expect_inflation: bool = True
    """Flag a normal displacement that falls as the pressure rises (sign error)."""
    strict: bool = False
    """Raise instead of warning when a consistency check fails."""
    chunk_bytes: int = 1 << 19
    """Target HDF5 chunk size of u_nm / sigma_nm (balances per-state and per-point reads)."""
    sigma_model: str = "noise"
    """"noise": the phase noise only; "physical": sigma also carries each camera's phase-filter bias and the mesh
    error (:mod:`espi3d.uncertainty`), and the drop rule applies (opt-in: more honest at steep features but it
    drops 1-5 % of the shell, and its second pass over the states costs time; docs/measurements.md)."""
    filter_bias_factor: float = 1.5
    """Factor on the filter bias measured by re-filtering the unwrapped map (which sees the curvature the first
    filter left, less than the true one; calibrated on the default and six_cam_steep_stump rigs)."""
    mesh_error_factor: float = 0.0
    """Standard uncertainty of a vertex's position along its normal over the dense cloud's RMS scatter about the
    mesh's tangent plane (0: no mesh-error term; the scatter is a poor proxy of the mesh error on the rig family,
    docs/measurements.md)."""
    mesh_error_radius_mm: float = 0.15
    """Radius of the dense-cloud neighbourhood of a vertex for that scatter, mm."""
    drop_sigma_ratio: float = 2.5
    """With sigma_model "physical": a vertex-state whose sigma length exceeds this x the state's median over the
    shell, and whose filter-bias and mesh-error terms alone reach drop_bias_ratio x that median, gets no
    displacement (counted as not measured; 0: keep all)."""
    drop_bias_ratio: float = 0.5
    """See drop_sigma_ratio: a vertex whose large sigma is noise alone (no bias term) is kept."""

    def __post_init__(self):
        if self.noise_model not in ("uniform", "modulation"):
            raise ValueError(f"noise_model must be 'uniform' or 'modulation', got {self.noise_model!r}")
        if self.interp_noise not in ("correlated", "white"):
            raise ValueError(f"interp_noise must be 'correlated' or 'white', got {self.interp_noise!r}")
        if self.noise_source not in ("auto", "phase"):
            raise ValueError(f"noise_source must be 'auto' or 'phase', got {self.noise_source!r}")
        if self.sigma_model not in ("physical", "noise"):
            raise ValueError(f"sigma_model must be 'physical' or 'noise', got {self.sigma_model!r}")
        if self.filter_bias_factor < 0 or self.mesh_error_factor < 0 or self.drop_sigma_ratio < 0:
            raise ValueError("filter_bias_factor, mesh_error_factor and drop_sigma_ratio must be >= 0")
        if not 0.0 < self.false_alarm_per_run < 1.0:
            raise ValueError(f"false_alarm_per_run must be in (0, 1), got {self.false_alarm_per_run!r}")


# --- core -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Solver:
    """Per-vertex least-squares operators of Eq. (2), computed once for all states.

    Attributes
    ----------
    E : (N, K, 3) ndarray
        Sensitivity vectors (rows ``e_k``).
    weights : (N, K) ndarray
        Least-squares weights (0 for cameras not in the tuple).
    matched : (N, K) bool ndarray
        Cameras in the vertex's tuple.
    P : (N, 3, K) ndarray
        ``(E^T W E)^-1 E^T W``; zero where not solvable.
    cond : (N,) ndarray
        Condition number of the tuple's sensitivity matrix (inf for fewer than 3 cameras).
    solvable : (N,) bool ndarray
        At least 3 cameras and ``cond <= max_condition``.
    max_condition : float
    """

    E: np.ndarray
    weights: np.ndarray
    matched: np.ndarray
    P: np.ndarray
    cond: np.ndarray
    solvable: np.ndarray
    max_condition: float


def _singular_values(A: np.ndarray, min_split: int = 65536) -> np.ndarray:
    """``np.linalg.svd(A, compute_uv=False)`` of a stack of small matrices, on two threads when it is large.

    Each matrix is its own LAPACK call (which releases the GIL), so the halves give the numbers of
    the whole stack.
    """
    if len(A) < min_split or (os.cpu_count() or 1) < 2:
        return np.linalg.svd(A, compute_uv=False)
    from concurrent.futures import ThreadPoolExecutor

    half = len(A) // 2
    with ThreadPoolExecutor(2) as pool:
        parts = list(pool.map(lambda a: np.linalg.svd(a, compute_uv=False), (A[:half], A[half:])))
    return np.concatenate(parts)


def _operators(E: np.ndarray, w: np.ndarray, max_condition: float):
    """P, cond, ok for a batch: E (n, K, 3), w (n, K) (0 = camera not used)."""
    n, k, _ = E.shape
    used = w > 0
    count = used.sum(axis=1)
    P = np.zeros((n, 3, k))
    cond = np.full(n, np.inf)
    cand = count >= 3
    if cand.any():
        s = _singular_values(_masked_rows(E, used, np.flatnonzero(cand)))
        with np.errstate(divide="ignore", invalid="ignore"):
            cond[cand] = np.where(s[:, 2] > 0, s[:, 0] / s[:, 2], np.inf)
    ok = cand & (cond <= max_condition)
    if ok.any():
        Ew, normal = _weighted_normal(E, w, np.flatnonzero(ok))
        P[ok] = np.einsum("nij,nkj->nik", np.linalg.inv(normal), Ew)
    return P, cond, ok


@njit(cache=True, nogil=True, parallel=True)
def _masked_rows(E, used, idx):  # pragma: no cover - numba
    # E[idx] * used[idx][..., None] in one pass (a camera not used: its row times 0.0, signs kept)
    n, k = len(idx), E.shape[1]
    out = np.empty((n, k, 3))
    for v in prange(n):
        x = idx[v]
        for q in range(k):
            f = 1.0 if used[x, q] else 0.0
            for i in range(3):
                out[v, q, i] = E[x, q, i] * f
    return out


@njit(cache=True, nogil=True, parallel=True)
def _weighted_normal(E, w, idx):  # pragma: no cover - numba
    # Ew = E[idx] * w[idx][..., None] and the normal matrices np.einsum("nki,nkj->nij", Ew, E[idx])
    # in one pass: per vertex, the products added camera by camera from zero, the order of einsum's
    # loop (the same numbers: tests/matching/test_fast_checks.py)
    n, k = len(idx), E.shape[1]
    Ew = np.empty((n, k, 3))
    out = np.empty((n, 3, 3))
    for v in prange(n):
        x = idx[v]
        for q in range(k):
            for i in range(3):
                Ew[v, q, i] = E[x, q, i] * w[x, q]
        for i in range(3):
            for j in range(3):
                acc = 0.0
                for q in range(k):
                    acc += Ew[v, q, i] * E[x, q, j]
                out[v, i, j] = acc
    return Ew, out


def prepare_solver(
    E: np.ndarray, matched: np.ndarray, weights: np.ndarray | None = None, *, max_condition: float = 50.0
) -> Solver:
    """Precompute the Eq. (2) operators of every vertex.

    Parameters
    ----------
    E : (K, N, 3) ndarray
        Sensitivity vectors (:func:`espi3d.sensitivity.sensitivity_vectors`).
    matched : (K, N) bool ndarray
        Cameras in each vertex's tuple.
    weights : (K, N) ndarray, optional
        Relative inverse noise variances (1 when not given).
    max_condition : float, optional
        Tuples with a worse-conditioned sensitivity matrix are not solved.
    """
    En = np.ascontiguousarray(np.transpose(E, (1, 0, 2)), dtype=np.float64)
    m = np.ascontiguousarray(np.asarray(matched, dtype=bool).T)
    w = np.ones(m.shape) if weights is None else np.ascontiguousarray(np.asarray(weights, dtype=np.float64).T)
    w = np.where(m & np.isfinite(w), w, 0.0)
    m &= w > 0
    P, cond, ok = _operators(En, w, max_condition)
    return Solver(En, w, m, P, cond, ok, float(max_condition))


def solve_states(
    solver: Solver,
    d_nm: np.ndarray,
    sigma_nm: np.ndarray,
    *,
    white_factor: np.ndarray | None = None,
    return_residuals: bool = False,
    cache: "OperatorCache | None" = None,
    out: "SolveBuffers | None" = None,
):
    """Solve Eq. (2) for a block of states.

    Parameters
    ----------
    solver : Solver
        From :func:`prepare_solver`.
    d_nm : (B, K, N) ndarray
        Path-length changes ``delta_phi * lambda / (2 pi phase_sign)`` (nm); NaN where a camera has
        no valid phase in a state.
    sigma_nm : (B, K, N) ndarray
        Their standard uncertainties (nm).
    white_factor : (K, N) ndarray, optional
        Extra factor on ``sigma_nm`` (e.g. from bilinear interpolation of white noise).
    cache : OperatorCache, optional
        Keeps the operators of vertices that lost a camera, for the next blocks of states (the
        same pixels are usually masked in every state); the results are the same without it.
    out : SolveBuffers, optional
        Arrays to write the results into (reused over blocks of states: fresh arrays of this size
        cost more in page faults than the solve itself); the returned arrays are views of them.

    Returns
    -------
    u_nm : (B, N, 3) ndarray
        Displacement; NaN where fewer than 3 valid cameras or the tuple is degenerate.
    sigma_u_nm : (B, N, 3) ndarray
        Propagated standard uncertainty per component.
    chi2 : (B, N) ndarray
        Normalised squared residual ``sum_k r_k^2 / sigma_k^2`` (NaN where dof = 0).
    dof : (B, N) int ndarray
        Cameras used minus 3 (-1 where not solved).
    residuals : (B, N, K) ndarray
        Only with ``return_residuals``: normalised residuals ``r_k / sigma_k`` (0 for unused cameras).
    """
    d = np.ascontiguousarray(d_nm, dtype=np.float64)  # (B, K, N)
    sg = np.asarray(sigma_nm, dtype=np.float64)
    if white_factor is not None:
        sg = sg * np.asarray(white_factor)[None]
    sg = np.ascontiguousarray(np.broadcast_to(sg, d.shape))
    nb, k, n = d.shape
    if out is None:
        out = SolveBuffers(nb, k, n)
    u, sd, rn, chi2, dof, changed = out.views(nb)
    _apply_operators(solver.P, solver.E, solver.matched, solver.solvable, d, sg, u, sd, rn, chi2, dof, changed)
    # vertices that lost a camera in a state (a masked pixel): their own operator for that state
    for s in np.flatnonzero(changed.any(axis=1)):
        idx = np.flatnonzero(changed[s])
        ds = d[s][:, idx].T  # (n_idx, K)
        ss = sg[s][:, idx].T
        valid = solver.matched[idx] & np.isfinite(ds)
        w = np.where(valid, solver.weights[idx], 0.0)
        if cache is None:
            P, _, ok = _operators(solver.E[idx], w, solver.max_condition)
        else:
            P, ok = cache.operators(solver, idx, valid, w)
        dz = np.where(valid, ds, 0.0)
        us = np.einsum("nik,nk->ni", P, dz)
        vs = np.einsum("nik,nk->ni", P**2, np.where(valid, ss, 0.0) ** 2)
        pred = np.einsum("nki,ni->nk", solver.E[idx], us)
        with np.errstate(invalid="ignore", divide="ignore"):
            r = np.where(valid, (dz - pred) / np.where(valid, ss, 1.0), 0.0)
        m = valid.sum(axis=1)
        us[~ok] = np.nan
        vs[~ok] = np.nan
        r[~ok] = 0.0
        u[s, idx] = us
        sd[s, idx] = np.sqrt(vs)
        rn[s, idx] = r
        dof[s, idx] = np.where(ok, m - 3, -1)
        chi2[s, idx] = np.where(ok & (m > 3), np.sum(r**2, axis=1), np.nan)
    if return_residuals:
        return u, sd, chi2, dof, rn
    return u, sd, chi2, dof


class SolveBuffers:
    """Output arrays of :func:`solve_states` for blocks of up to ``n_states`` states, reused block by block."""

    def __init__(self, n_states: int, n_cameras: int, n_vertices: int):
        self.u = np.empty((n_states, n_vertices, 3))
        self.sd = np.empty((n_states, n_vertices, 3))
        self.rn = np.empty((n_states, n_vertices, n_cameras))
        self.chi2 = np.empty((n_states, n_vertices))
        self.dof = np.empty((n_states, n_vertices), dtype=np.int64)
        self.changed = np.empty((n_states, n_vertices), dtype=np.bool_)

    def views(self, nb: int):
        """(u, sd, rn, chi2, dof, changed) for a block of ``nb`` states (contiguous leading slices)."""
        if nb > len(self.u):
            raise ValueError(f"block of {nb} states, buffers for {len(self.u)}")
        return self.u[:nb], self.sd[:nb], self.rn[:nb], self.chi2[:nb], self.dof[:nb], self.changed[:nb]


class OperatorCache:
    """Eq. (2) operators of vertices that lost cameras in some state, by vertex and cameras left.

    A vertex's operator depends only on its sensitivity vectors and on which of its cameras have a
    valid phase; the pixels masked by the phase stage are mostly the same in every state, so the
    operators are computed once per vertex and set of cameras rather than once per state. Each
    operator is computed by :func:`_operators` on its own rows, which gives the same numbers in any
    batch (per-vertex LAPACK calls and per-vertex sums).
    """

    def __init__(self, n_vertices: int, n_cameras: int):
        self.code = np.full(n_vertices, -1, dtype=np.int32)
        self.ok = np.zeros(n_vertices, dtype=bool)
        self.P: np.ndarray | None = None
        self._bits = (1 << np.arange(n_cameras)).astype(np.int32)

    def operators(self, solver: Solver, idx: np.ndarray, valid: np.ndarray, w: np.ndarray):
        """(P (n, 3, K), ok (n,)) of the vertices ``idx`` with the cameras ``valid`` (n, K) and weights ``w``."""
        if self.P is None:
            self.P = np.zeros((len(self.code), 3, len(self._bits)))
        code = valid.astype(np.int32) @ self._bits
        miss = self.code[idx] != code
        if miss.any():
            new = idx[miss]
            P, _, ok = _operators(solver.E[new], w[miss], solver.max_condition)
            self.P[new] = P
            self.ok[new] = ok
            self.code[new] = code[miss]
        return self.P[idx], self.ok[idx]


@njit(cache=True, nogil=True, error_model="numpy", parallel=True)
def _apply_operators(P, E, matched, solvable, d, sg, u, sd, rn, chi2, dof, changed):  # pragma: no cover - numba
    # One pass per vertex and state: u = P d, var = P^2 sigma^2, residual r = d - E u. Vertices are
    # independent (no sums across them), so the parallel loop gives the serial loop's numbers.
    # Every rn and changed of the block is written here (0 and False where not solved).
    nb, nk, nn = d.shape
    for b in range(nb):
        for n in prange(nn):
            changed[b, n] = False
            for k in range(nk):
                rn[b, n, k] = 0.0
            if not solvable[n]:
                for i in range(3):
                    u[b, n, i] = np.nan
                    sd[b, n, i] = np.nan
                chi2[b, n] = np.nan
                dof[b, n] = -1
                continue
            m = 0
            lost = False
            for k in range(nk):
                if matched[n, k]:
                    m += 1
                    if not np.isfinite(d[b, k, n]):
                        lost = True
            if lost:
                changed[b, n] = True
                continue
            for i in range(3):
                acc = 0.0
                va = 0.0
                for k in range(nk):
                    if matched[n, k]:
                        p = P[n, i, k]
                        acc += p * d[b, k, n]
                        va += p * p * sg[b, k, n] * sg[b, k, n]
                u[b, n, i] = acc
                sd[b, n, i] = np.sqrt(va)
            c2 = 0.0
            for k in range(nk):
                if matched[n, k]:
                    pred = E[n, k, 0] * u[b, n, 0] + E[n, k, 1] * u[b, n, 1] + E[n, k, 2] * u[b, n, 2]
                    r = (d[b, k, n] - pred) / sg[b, k, n]
                    rn[b, n, k] = r
                    c2 += r * r
            dof[b, n] = m - 3
            chi2[b, n] = c2 if m > 3 else np.nan


def residual_ratio(chi2: np.ndarray, dof: np.ndarray, quantile: float = 0.9) -> float:
    """Robust scale of the normalised residuals of over-determined tuples (about 1 when consistent).

    Each ``chi2`` with ``dof`` degrees of freedom is mapped to the standard-normal ``|z|`` of the
    same tail probability; the result is the ``quantile`` of ``|z|`` divided by its value for a
    standard normal (1.645 for 0.9). A systematic inconsistency (a swapped camera) shows where the
    displacement is large, often on a minority of the surface, which a median would miss; a few
    per cent of outliers (unwrapping errors) do not move the 0.9 quantile. NaN when no tuple has
    ``dof > 0``.
    """
    return _residual_ratios(chi2, dof, (quantile,))[0]


def _residual_ratios(chi2: np.ndarray, dof: np.ndarray, quantiles: tuple[float, ...]) -> list[float]:
    """:func:`residual_ratio` at several quantiles, from one selection and one partition of the chi2."""
    from scipy import special

    sel = (dof > 0) & np.isfinite(chi2)
    if not sel.any():
        return [float("nan")] * len(quantiles)
    x, k = chi2[sel], dof[sel]
    zs = _z_order_statistics(x, k, quantiles) if k.min() == k.max() else None
    if zs is None:
        z = _abs_z(x, k)
        zs = [z] * len(quantiles)
    return [float(np.quantile(z, q) / -special.ndtri((1.0 - q) / 2.0)) for z, q in zip(zs, quantiles)]


def _abs_z(chi2: np.ndarray, dof: np.ndarray) -> np.ndarray:
    """Standard-normal |z| of the same tail probability as each ``chi2`` (>= 0) with ``dof`` (> 0).

    ``scipy.special`` directly: the values of ``scipy.stats.chi2.sf`` and ``norm.isf`` for these
    arguments, without importing ``scipy.stats`` (a second of the stage's start).
    """
    from scipy import special

    p = special.chdtrc(dof, chi2)
    return -special.ndtri(np.clip(p, 1e-300, 1.0) / 2.0)


_ORDER_WINDOW = 256


def _z_order_statistics(chi2: np.ndarray, dof: np.ndarray, quantiles: tuple[float, ...]) -> list[np.ndarray] | None:
    """Per quantile, an array with the same sorted values as ``_abs_z(chi2, dof)`` around it, or None.

    With one ``dof`` for all, |z| is a non-decreasing function of chi2, so its order statistics
    are those of chi2 mapped through it: only a window of them around the quantile's position is
    mapped (the chi2 tail function is the stage's largest cost when applied to every vertex and
    state), the rest is filled with the window's end values. ``np.quantile`` reads the two order
    statistics at the quantile's position, which are then exactly those of the full mapping; the
    window's margin covers any rounding-level non-monotonicity of the tail functions. One
    partition at every window's ends puts each window's order statistics (as a set) between them.
    """
    n = len(chi2)
    if n <= 4 * _ORDER_WINDOW:
        return None
    windows = []
    for quantile in quantiles:
        pos = int(math.floor(quantile * (n - 1)))
        windows.append((max(pos - _ORDER_WINDOW, 0), min(pos + 1 + _ORDER_WINDOW, n - 1)))
    part = np.partition(chi2, sorted({i for w in windows for i in w}))
    out = []
    for a, b in windows:
        zw = np.sort(_abs_z(part[a:b + 1], dof[: b + 1 - a]))
        z = np.empty(n)
        z[:a] = zw[0]
        z[a:b + 1] = zw
        z[b + 1:] = zw[-1]
        out.append(z)
    return out


def _local_inflation(cell_of: np.ndarray, n_cells: int, chi2: np.ndarray, dof: np.ndarray,
                     min_count: int = 10) -> np.ndarray:
    """(N,) factor >= 1 on sigma: sqrt of the mean chi2 per dof of the over-determined vertices in each cell.

    Errors that the noise model misses locally (phase filtering across a sharp feature such as the
    optic nerve head rim or the limbus, grazing views) make the cameras disagree there; sigma is
    raised where they do, never lowered (a cell with few 4-tuples says little).
    """
    return _inflation_kernel(np.ascontiguousarray(cell_of, dtype=np.int64), int(n_cells), np.ascontiguousarray(chi2),
                             np.ascontiguousarray(dof), int(min_count))


@njit(cache=True, nogil=True)
def _inflation_kernel(cell_of, n_cells, chi2, dof, min_count):  # pragma: no cover - numba
    # The NumPy formula's numbers in two passes: np.bincount adds its weights in vertex order, so
    # does this loop; then sqrt(max(mean, 1)) per cell (tests/matching/test_fast_checks.py)
    num = np.zeros(n_cells)
    cnt = np.zeros(n_cells, dtype=np.int64)
    for i in range(len(chi2)):
        if dof[i] > 0 and np.isfinite(chi2[i]):
            num[cell_of[i]] += chi2[i] / dof[i]
            cnt[cell_of[i]] += 1
    fac = np.empty(n_cells)
    for c in range(n_cells):
        loc = num[c] / max(cnt[c], 1) if cnt[c] >= min_count else 1.0
        fac[c] = np.sqrt(max(loc, 1.0))
    out = np.empty(len(cell_of))
    for i in range(len(cell_of)):
        out[i] = fac[cell_of[i]]
    return out


def _unique_rows(ijk: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(ijk, axis=0, return_inverse=True)`` of (N, 3) integer cells, through one int64 key.

    The key orders the rows lexicographically as ``np.unique`` does, so the cells and their numbers
    are the same; a sort of one int64 per point is several times faster than one of rows.
    """
    lo = ijk.min(axis=0) if len(ijk) else np.zeros(3, dtype=np.int64)
    span = (ijk.max(axis=0) - lo + 1) if len(ijk) else np.ones(3, dtype=np.int64)
    if len(ijk) == 0 or float(span[0]) * float(span[1]) * float(span[2]) >= 2.0**62:
        keys, inv = np.unique(ijk, axis=0, return_inverse=True)
        return keys, inv.ravel()
    rel = ijk - lo
    key = (rel[:, 0] * span[1] + rel[:, 1]) * span[2] + rel[:, 2]
    ukey, inv = np.unique(key, return_inverse=True)
    keys = np.stack([ukey // (span[1] * span[2]), (ukey // span[2]) % span[1], ukey % span[2]], axis=1) + lo
    return keys, inv.ravel()


def cell_grid(points_mm: np.ndarray, cell_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Cubic cells of ``cell_mm``: the cell of every point (N,) and the face-adjacent cell pairs (P, 2)."""
    keys, cell_of = _unique_rows(np.floor(points_mm / cell_mm).astype(np.int64))
    lookup = {tuple(k): i for i, k in enumerate(keys.tolist())}
    pairs = []
    for i, k in enumerate(keys.tolist()):
        for step in ((1, 0, 0), (0, 1, 0), (0, 0, 1)):
            j = lookup.get((k[0] + step[0], k[1] + step[1], k[2] + step[2]))
            if j is not None:
                pairs.append((i, j))
    return cell_of, np.array(pairs, dtype=np.int64).reshape(-1, 2)


def residual_coherence(points_mm: np.ndarray, residuals: np.ndarray, dof: np.ndarray, *,
                       cell_mm: float = 2.0, min_per_cell: int = 5,
                       grid: tuple[np.ndarray, np.ndarray] | None = None, signed: np.ndarray | None = None) -> float:
    """Spatial coherence of the 4-tuple residuals: ~0 for noise, ~1 for a systematic error (reported, not a flag).

    The phase noise left after filtering is correlated over a filter window (a fraction of a
    millimetre); a swapped camera, a wrong pose or a wrong sensitivity vector leaves residuals
    that vary smoothly over the surface. The signed residual of each over-determined vertex
    (its normalised residual vector projected on the dominant residual direction) is averaged
    in cubic cells of ``cell_mm``; the result is the correlation of the means of face-adjacent
    cells. It does not depend on the noise level, and for that reason it is no fault test: a
    coherent residual of a few nm (a reconstructed mesh's errors) gives a correlation as high as a
    fault's. The flag is :func:`espi3d.consistency.systematic_residual_test`, which measures the
    coherent residual's amplitude against the noise.

    Parameters
    ----------
    points_mm : (N, 3) ndarray
    residuals : (N, K) ndarray
        Normalised residual vectors (``solve_states(..., return_residuals=True)``).
    dof : (N,) int ndarray
    cell_mm : float, optional
        Cell size; several noise correlation lengths.
    min_per_cell : int, optional
    grid : tuple, optional
        ``cell_grid(points_mm, cell_mm)``, to reuse over states.
    signed : (N,) ndarray, optional
        The signed residual already computed (:func:`espi3d.consistency.signed_residual_nm`;
        NaN where not redundant); the correlation does not depend on its unit.

    Returns
    -------
    float
        Correlation in [-1, 1]; NaN with fewer than 20 pairs of cells.
    """
    if signed is not None:
        sel = np.isfinite(signed)
        z = signed[sel]
    else:
        sel = _redundant_rows(np.ascontiguousarray(residuals), np.ascontiguousarray(dof))
    if sel.sum() < 40:
        return float("nan")
    if signed is None:
        r = residuals[sel]
        rh = r / np.linalg.norm(r, axis=1, keepdims=True)
        _, v = np.linalg.eigh(rh.T @ rh)
        z = r @ v[:, -1]
    cell_of, pairs = grid if grid is not None else cell_grid(points_mm, cell_mm)
    n_cells = int(cell_of.max()) + 1
    c = cell_of[sel]
    counts = np.bincount(c, minlength=n_cells)
    means = np.bincount(c, weights=z, minlength=n_cells) / np.maximum(counts, 1)
    good = (counts[pairs[:, 0]] >= min_per_cell) & (counts[pairs[:, 1]] >= min_per_cell)
    a = means[pairs[good, 0]]
    b = means[pairs[good, 1]]
    if len(a) < 20 or np.std(a) == 0 or np.std(b) == 0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


@njit(cache=True, nogil=True, parallel=True)
def _redundant_rows(residuals, dof):  # pragma: no cover - numba
    # dof > 0, every residual finite, not all zero: the rows residual_coherence uses (the test of
    # np.isfinite(r).all(1) & (np.abs(r).sum(1) > 0) in one pass)
    n, k = residuals.shape
    sel = np.zeros(n, dtype=np.bool_)
    for i in prange(n):
        if dof[i] <= 0:
            continue
        finite = True
        nonzero = False
        for j in range(k):
            x = residuals[i, j]
            if not np.isfinite(x):
                finite = False
            elif x != 0.0:
                nonzero = True
        sel[i] = finite and nonzero
    return sel


# --- stage ------------------------------------------------------------------------------------


#: Deflate encoder of the (S, N) datasets (:func:`espi3d.h5chunks.available_codec`): ISA-L where
#: installed (a sixth of zlib's CPU time for 1 % more bytes), else zlib; None: HDF5's own filters on
#: the writing thread (the way before direct chunk writing). The values read back are the same.
_CODEC: str | None = "auto"


def _chunks(n_states: int, n_points: int, chunk_bytes: int) -> tuple[int, int]:
    # Reading one state costs n_points * cs values, one point's history n_states * cn: balance
    # them (cs / cn = S / N) at the chunk size asked for.
    per = max(chunk_bytes // 12, 1)
    cs = int(round(math.sqrt(per * n_states / max(n_points, 1))))
    cs = min(max(cs, 1), n_states)
    cn = min(max(per // cs, 1), n_points)
    return cs, cn


def displacement_inputs(exp, results_dir: Path, *, cameras_json=None, mesh_ply=None, phase_dir=None) -> list[Path]:
    """experiment.toml, the matching (``results/matching.h5``) and every camera's phase file."""
    _, _, phase = shape_files(results_dir, cameras_json, mesh_ply, phase_dir)
    return ([exp.root / "experiment.toml", Path(results_dir) / "matching.h5"]
            + [phase / f"{c}.h5" for c in exp.camera_names])


def displacement_outputs(exp, results_dir: Path, **_files) -> list[Path]:
    """``results/displacement.h5``."""
    return [Path(results_dir) / "displacement.h5"]


def _is_done(out_path: Path, config: DisplacementConfig) -> bool:
    import h5py

    try:
        with h5py.File(out_path, "r") as f:
            same = json.loads(f.attrs.get("config_json", "null")) == asdict(config)
            return int(f.attrs.get("complete", 0)) == 1 and same
    except (OSError, ValueError):
        return False


def ensure_matching(exp, out_dir: Path, cameras_json=None, mesh_ply=None, phase_dir=None, progress=None) -> Path:
    """``results/matching.h5`` made from these cameras, mesh and phase files; matched now if not.

    A matching made by hand (``espi3d match`` with other options) from the same files is kept.
    """
    cams, mesh, phase = shape_files(out_dir, cameras_json, mesh_ply, phase_dir)
    path = Path(out_dir) / "matching.h5"
    if not matching_is_for(path, matching_sources(exp, out_dir, cams, mesh, phase)):
        log.info("matching the mesh to the cameras first (%s)", path)
        run_matching(exp, out_dir, MatchingConfig(), overwrite=True, progress=progress,
                     cameras_json=cams, mesh_ply=mesh, phase_dir=phase)
    return path


def phase_attribute_flags(exp, heads, cameras: list[Camera]) -> list[str]:
    """Consistency flags from the phase files' attributes against experiment.toml."""
    flags = []
    exp_step = getattr(exp, "phase_step_rad", None)
    for (path, f), cam in zip(heads, cameras):
        wl = f.attrs.get("wavelength_nm")
        if wl is not None and abs(float(wl) - exp.wavelength_nm) > 1e-6 * exp.wavelength_nm:
            flags.append(f"wavelength: phase file of {cam.name} says {float(wl)} nm, experiment.toml {exp.wavelength_nm} nm")
        ps = f.attrs.get("phase_sign")
        if ps is not None and int(ps) != int(exp.phase_sign):
            flags.append(f"phase_sign: phase file of {cam.name} says {int(ps)}, experiment.toml {exp.phase_sign}")
        step = f.attrs.get("phase_step_rad")
        if step is not None and exp_step is not None and abs(float(step) - float(exp_step)) > 1e-9:
            flags.append(f"phase_step_rad: phase file of {cam.name} was retrieved with {float(step):.6g} rad, "
                         f"experiment.toml says {float(exp_step):.6g}")
        cam_from = f.attrs.get("camera")
        if cam_from is not None and str(cam_from) != cam.name:
            flags.append(f"camera: phase file {path.name} was computed for camera {cam_from!r}")
    return flags


def noise_model(noise: np.ndarray, match: Matching, config: DisplacementConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per camera and state phase noise, its per-camera median, and the per-vertex noise scale.

    Parameters
    ----------
    noise : (K, S) ndarray
        The phase stage's ``noise_rad``; missing or zero values (state 0 excepted) are replaced by
        the camera's median.

    Returns
    -------
    noise : (K, S) ndarray, rad
    ref_noise : (K,) ndarray, rad
    scale : (K, N) ndarray
        1, or ``median(modulation) / modulation`` clipped to [0.25, 10] (``noise_model="modulation"``).
    """
    noise = np.array(noise, dtype=np.float64)
    ref_noise = np.array([
        np.median(nk[1:][np.isfinite(nk[1:]) & (nk[1:] > 0)]) if np.any(np.isfinite(nk[1:]) & (nk[1:] > 0)) else 1.0
        for nk in noise
    ])
    bad_noise = ~(np.isfinite(noise[:, 1:]) & (noise[:, 1:] > 0))
    if bad_noise.any():
        log.warning("noise_rad missing or zero for %d camera-states; using each camera's median", bad_noise.sum())
        noise[:, 1:] = np.where(bad_noise, ref_noise[:, None], noise[:, 1:])
    noise[:, 0] = np.where(np.isfinite(noise[:, 0]), noise[:, 0], 0.0)
    k, n = match.matched.shape
    scale = np.ones((k, n))
    if config.noise_model == "modulation":
        for j in range(k):
            mj = match.modulation[j]
            med = np.nanmedian(mj[match.matched[j]]) if match.matched[j].any() else 1.0
            with np.errstate(invalid="ignore", divide="ignore"):
                scale[j] = np.clip(med / mj, 0.25, 10.0)
        scale = np.where(np.isfinite(scale), scale, 1.0)
    return noise, ref_noise, scale


def _check_solvable(solver: Solver, tuple_size: np.ndarray, config: DisplacementConfig, where) -> None:
    tuple3 = tuple_size >= 3
    degenerate = tuple3 & ~solver.solvable
    if tuple3.any() and degenerate[tuple3].all():
        raise StageError(f"sensitivity matrix degenerate (condition > {config.max_condition}) at every matched "
                         "vertex: check illumination and calibrated sensitivity vectors", where)
    if degenerate.any():
        log.warning("%.1f%% of the matched vertices have a degenerate sensitivity matrix (condition > %g); "
                    "left without displacement", 100 * degenerate.mean() / max(tuple3.mean(), 1e-12),
                    config.max_condition)


def sample_phases(heads, match: Matching, s0: int, s1: int, to_nm: float, jump_rad: float) -> np.ndarray:
    """(s1 - s0, K, N) phase changes of the states s0..s1 at the matched vertices, in nm along each camera."""
    return sample_read_maps(read_phase_maps(heads, s0, s1), match, to_nm, jump_rad)


def read_phase_maps(heads, s0: int, s1: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per camera, the phase maps (s1 - s0, H, W) float32 and masks (uint8) of states s0..s1 (float32 or int16 files)."""
    from .phase.mapstore import read_maps

    return [read_maps(f, s0, s1) for _, f in heads]


def sample_read_maps(maps, match: Matching, to_nm: float, jump_rad: float, out: np.ndarray | None = None) -> np.ndarray:
    """(B, K, N) path-length changes (nm) from :func:`read_phase_maps`'s maps: NaN where not matched or invalid.

    ``out``: a (>= B, K, N) float64 array to fill (its first B states are returned).
    """
    k, n = match.matched.shape
    nb = len(maps[0][0])
    d = np.empty((nb, k, n)) if out is None else out[:nb]
    for j, (ph, mk) in enumerate(maps):
        for b in range(len(ph)):
            sample_map_scaled(ph[b], match.plans[j], mk[b], match.matched[j], to_nm, d[b, j], jump_rad=jump_rad)
    return d


@dataclass
class StateChecks:
    """Per-state figures of the consistency checks and the noise calibration, each (S,).

    ``systematic_*`` and ``ratio_*`` are those of :mod:`espi3d.consistency`'s two residual tests
    (NaN for state 0 and states without enough 4-tuples); ``geometry`` holds the vertex pairs that
    measure the noise correlation, made at the first state and reused.
    """

    ratios: np.ndarray
    coherence: np.ndarray
    noise_scale: np.ndarray
    rejected: np.ndarray
    systematic_nm: np.ndarray | None = None
    systematic_limit_nm: np.ndarray | None = None
    systematic_p: np.ndarray | None = None
    tolerance_nm: np.ndarray | None = None
    ratio_limit: np.ndarray | None = None
    ratio_p: np.ndarray | None = None
    noise_nm: np.ndarray | None = None
    n_correlated: np.ndarray | None = None
    geometry: object = None

    def __post_init__(self):
        n = len(self.ratios)
        for name in ("systematic_nm", "systematic_limit_nm", "systematic_p", "tolerance_nm", "ratio_limit",
                     "ratio_p", "noise_nm", "n_correlated"):
            if getattr(self, name) is None:
                setattr(self, name, np.full(n, np.nan))

    @classmethod
    def empty(cls, n_states: int) -> "StateChecks":
        return cls(np.full(n_states, np.nan), np.full(n_states, np.nan), np.ones(n_states),
                   np.zeros(n_states, dtype=np.int64))

    @property
    def alpha(self) -> float:
        """Per-test false-alarm probability set by :func:`calibrate_state` (NaN before)."""
        return getattr(self, "_alpha", float("nan"))


def _state_ratios(chi2: np.ndarray, dof: np.ndarray) -> tuple[float, float]:
    """The 0.9 and 0.5 quantile :func:`residual_ratio` of a state (the first is tested, the second
    calibrates the noise), from one partition of its chi2."""
    r90, r50 = _residual_ratios(chi2, dof, (0.9, 0.5))
    return r90, r50


def calibrate_state(s: int, u, su, chi2, dof, rn, verts, coh_grid, cell_of, n_cells, config: DisplacementConfig,
                    checks: StateChecks, *, sigma_d_nm: np.ndarray | None = None,
                    ratios: tuple[float, float] | None = None) -> None:
    """Residual checks of one state; noise calibration and outlier rejection, in place on u, su, chi2.

    ``sigma_d_nm`` (K,): the phase stage's per-camera noise of this state in nm (``rn * sigma_d_nm``
    is the residual in nm); without it the residual tests of :mod:`espi3d.consistency` are skipped.
    ``ratios``: :func:`_state_ratios` of this state's chi2 and dof when already computed.
    """
    from . import consistency as cons

    checks.ratios[s], ratio_median = _state_ratios(chi2, dof) if ratios is None else ratios
    sel = _redundant_rows(np.ascontiguousarray(rn), np.ascontiguousarray(dof))
    z = None
    if sigma_d_nm is not None and sel.sum() >= 40:
        sd = np.asarray(sigma_d_nm, dtype=np.float64)
        z = cons.signed_residual_nm(rn, sel, column_scale=np.where(np.isfinite(sd) & (sd > 0), sd, 0.0))
    checks.coherence[s] = residual_coherence(verts, rn, dof, grid=coh_grid, signed=z)
    if z is not None and s > 0:
        _residual_tests(s, u, z, sel, sigma_d_nm, verts, coh_grid, config, checks)
    n_red = int(np.sum((dof > 0) & np.isfinite(chi2)))
    if config.noise_source == "auto" and n_red >= config.min_redundant:
        # the redundancy of the 4-tuples measures the phase noise actually present
        c = ratio_median
        if np.isfinite(c) and c > 0:
            checks.noise_scale[s] = c
            su *= c
            chi2 /= c * c
        if cell_of is not None:
            su *= _local_inflation(cell_of, n_cells, chi2, dof)[:, None]
    if config.max_chi2_per_dof > 0:
        # one camera's phase is off by far more than the noise (a phase error at a sharp feature, a
        # vertex off the true surface seen at a grazing angle): with one redundant equation the
        # culprit cannot be told apart, so the vertex is left without a displacement in this state
        checks.rejected[s] = _reject(u, su, chi2, dof, float(config.max_chi2_per_dof))


@njit(cache=True, nogil=True)
def _reject(u, su, chi2, dof, limit):  # pragma: no cover - numba
    # u, su = NaN where dof > 0 and chi2 / max(dof, 1) > limit (NaN chi2: kept); the count
    n_bad = 0
    for i in range(len(dof)):
        if dof[i] > 0 and chi2[i] / max(dof[i], 1) > limit:
            u[i, :] = np.nan
            su[i, :] = np.nan
            n_bad += 1
    return n_bad


@njit(cache=True, nogil=True)
def _measured(u, first):  # pragma: no cover - numba
    # np.isfinite(u[first:]).all(axis=2).any(axis=0) for u (B, N, 3)
    nb, n, c = u.shape
    out = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        for b in range(first, nb):
            ok = True
            for j in range(c):
                if not np.isfinite(u[b, i, j]):
                    ok = False
                    break
            if ok:
                out[i] = True
                break
    return out


def _residual_tests(s, u, z, sel, sigma_d_nm, verts, coh_grid, config: DisplacementConfig, checks: StateChecks) -> None:
    """The systematic-residual and ratio tests of :mod:`espi3d.consistency` for state ``s``, into ``checks``."""
    from . import consistency as cons

    if checks.geometry is None:
        cell_of = coh_grid[0] if coh_grid is not None else cell_grid(verts, config.coherence_cell_mm)[0]
        checks.geometry = cons.check_geometry(verts, cell_of, radius_mm=config.coherence_cell_mm / 2)
    # state 0 is the reference (no test); the tests that flag share the run's false-alarm probability
    alpha = cons.alpha_per_test(config.false_alarm_per_run, _n_flagging_tests(config) * max(len(checks.ratios) - 1, 1))
    checks._alpha = alpha
    with np.errstate(invalid="ignore"):
        mean_u = float(np.nanmean(cons.row_norms(u))) if np.isfinite(u).any() else float("nan")
    tol = cons.tolerance_nm(mean_u, pct=config.systematic_tolerance_pct, floor_nm=config.systematic_tolerance_nm)
    t = cons.systematic_residual_test(z, checks.geometry, tolerance_nm=tol, alpha=alpha)
    checks.systematic_nm[s], checks.systematic_limit_nm[s], checks.systematic_p[s] = t.systematic_nm, t.limit_nm, t.p_value
    checks.tolerance_nm[s], checks.noise_nm[s], checks.n_correlated[s] = tol, t.noise_nm, t.n_correlated
    sd = np.asarray(sigma_d_nm, dtype=np.float64)
    sd_mean = float(np.mean(sd[np.isfinite(sd) & (sd > 0)])) if np.any(np.isfinite(sd) & (sd > 0)) else float("nan")
    if np.isfinite(checks.ratios[s]) and np.isfinite(t.n_correlated) and np.isfinite(sd_mean):
        r = cons.residual_ratio_test(checks.ratios[s], int(sel.sum()), t.n_correlated,
                                     tolerance_over_noise=tol / sd_mean, alpha=alpha)
        checks.ratio_limit[s], checks.ratio_p[s] = r.limit, r.p_value


def _n_flagging_tests(config: DisplacementConfig) -> int:
    """Residual tests that raise flags per state: the ratio test only where sigma rests on noise_rad.

    With ``noise_source="auto"`` the stage measures the noise on the 4-tuples and scales sigma by it
    (``noise_scale``: 0.49-1.29 x ``noise_rad`` on the four default rigs), so a ratio off 1 says
    the phase stage misjudged its noise, not that the results are wrong; the ratio and its limit
    are reported, and faults are flagged by the coherent-residual test.
    """
    return 2 if config.noise_source == "phase" else 1


def _list(a) -> list:
    return [None if not np.isfinite(x) else float(x) for x in np.asarray(a, dtype=np.float64)]


def consistency_flags(checks: StateChecks, mean_un: np.ndarray, iop_mmhg: np.ndarray,
                      config: DisplacementConfig) -> tuple[list[str], dict]:
    """Flags of the residual and sign checks over all states, and the consistency summary.

    A residual test flags a state whose p-value is below the run's false-alarm probability over
    the number of tests (:mod:`espi3d.consistency`; the ratio test flags only with
    ``noise_source="phase"``, see :func:`_n_flagging_tests`); the summary has each state's
    statistic, limit and p-value.
    """
    flags = []
    n_s = len(checks.ratios)
    ratios, coherence = checks.ratios, checks.coherence
    alpha = checks.alpha
    ratio_flags = _n_flagging_tests(config) == 2
    with np.errstate(invalid="ignore"):
        bad = np.flatnonzero(checks.ratio_p < alpha) if ratio_flags else np.zeros(0, dtype=np.int64)
        incoherent = np.flatnonzero(checks.systematic_p < alpha)
    if len(bad):
        w = bad[np.argmax(ratios[bad] - checks.ratio_limit[bad])]
        flags.append(f"residuals: {len(bad)} of {n_s} states have 4-tuple residuals above the phase noise (state {w}: "
                     f"{ratios[w]:.2f}x noise_rad, limit {checks.ratio_limit[w]:.2f} at false-alarm probability "
                     f"{config.false_alarm_per_run:g} per run, p = {checks.ratio_p[w]:.2g}); swapped cameras, wrong "
                     "illumination direction, wrong camera poses or underestimated noise")
    if len(incoherent):
        w = incoherent[np.argmax(checks.systematic_nm[incoherent] - checks.systematic_limit_nm[incoherent])]
        flags.append(f"residuals: {len(incoherent)} of {n_s} states have spatially coherent 4-tuple residuals (state "
                     f"{w}: {checks.systematic_nm[w]:.1f} nm RMS between {config.coherence_cell_mm:g} mm cells, limit "
                     f"{checks.systematic_limit_nm[w]:.1f} nm for a tolerance of {checks.tolerance_nm[w]:.1f} nm at "
                     f"false-alarm probability {config.false_alarm_per_run:g} per run, p = {checks.systematic_p[w]:.2g}): "
                     "a systematic inconsistency between the cameras (swapped cameras, wrong poses or sensitivity "
                     "vectors), not noise")
    inflation = _check_inflation_means(mean_un, np.asarray(iop_mmhg)) if config.expect_inflation else None
    if inflation is not None and inflation[0] < 0 and inflation[1] < -0.5:
        flags.append("sign: the mean normal displacement falls as the pressure rises (slope "
                     f"{inflation[0]:.3g} nm/mmHg): phase_sign or the sign of phase_step_rad looks inverted")
    finite = np.isfinite(ratios).any()

    def nanmax(a):
        return float(np.nanmax(a)) if np.isfinite(a).any() else None

    summary = {
        "residual_ratio_max": float(np.nanmax(ratios)) if finite else None,
        "residual_ratio_median": float(np.nanmedian(ratios)) if finite else None,
        "residual_coherence_max": float(np.nanmax(coherence)) if np.isfinite(coherence).any() else None,
        "noise_scale": [float(x) for x in checks.noise_scale],
        "normal_slope_nm_per_mmhg": None if inflation is None else inflation[0],
        "normal_pressure_corr": None if inflation is None else inflation[1],
        "false_alarm_per_run": float(config.false_alarm_per_run),
        "alpha_per_test": None if not np.isfinite(alpha) else float(alpha),
        "residual_ratio_flags": ratio_flags,
        "residual_ratio": _list(ratios),
        "residual_ratio_limit": _list(checks.ratio_limit),
        "residual_ratio_p": _list(checks.ratio_p),
        "residual_ratio_p_min": None if not np.isfinite(checks.ratio_p).any() else float(np.nanmin(checks.ratio_p)),
        "systematic_nm": _list(checks.systematic_nm),
        "systematic_limit_nm": _list(checks.systematic_limit_nm),
        "systematic_tolerance_nm": _list(checks.tolerance_nm),
        "systematic_p": _list(checks.systematic_p),
        "systematic_nm_max": nanmax(checks.systematic_nm),
        "systematic_p_min": None if not np.isfinite(checks.systematic_p).any() else float(np.nanmin(checks.systematic_p)),
        "residual_noise_nm": _list(checks.noise_nm),
        "noise_correlated_vertices": _list(checks.n_correlated),
    }
    return flags, summary


def _create_outputs(out, mm: MeshMatching, solver: Solver, exp, config: DisplacementConfig, shell) -> dict:
    """The per-vertex datasets and the empty (S, N) datasets of displacement.h5."""
    m = mm.matching
    n_s, n_pts = exp.n_states, len(mm.vertices)
    from .results import GZIP_LEVEL, create_compact, round_for_storage

    cs, cn = _chunks(n_s, n_pts, config.chunk_bytes)

    from .h5chunks import ChunkWriter

    def put(name, data):  # per-vertex arrays: lossless shuffle + deflate, in h5py's own chunks
        data = np.asarray(data)
        if _CODEC is None:
            out.create_dataset(name, data=data, shuffle=True, compression="gzip", compression_opts=GZIP_LEVEL)
            return
        ds = out.create_dataset(name, data.shape, data.dtype, shuffle=True, compression="gzip",
                                compression_opts=GZIP_LEVEL)
        encoders.write(ds, 0, data)

    with ChunkWriter(threads=2, codec=_CODEC or "zlib") as encoders:
        put("points_mm", mm.vertices)
        put("normals", mm.normals.astype(np.float32))
        put("faces", np.asarray(mm.faces, dtype=np.int32))
        put("tuple_size", m.tuple_size)
        put("matched", m.matched.astype(np.uint8))
        put("pixels_xy", np.where(m.visible[..., None], m.xy, np.nan).astype(np.float32))
        put("condition", np.where(np.isfinite(solver.cond), solver.cond, np.nan).astype(np.float32))
        put("vertex_area_mm2", mm.areas)
        put("shell", np.asarray(shell, np.uint8))
    out["time_s"] = np.asarray(exp.time_s, dtype=np.float64)
    out["iop_mmhg"] = np.asarray(exp.iop_mmhg, dtype=np.float64)
    # Compressed chunks of one state (reading a state decompresses nothing of the others; a
    # vertex's history is S chunks of chunk_bytes); cs is the states solved and written at once.
    cn_state = min(cs * cn, n_pts)
    return {
        "cs": cs,
        "round": round_for_storage,
        "u": create_compact(out, "u_nm", (n_s, n_pts, 3), (1, cn_state, 3)),
        "sigma": create_compact(out, "sigma_nm", (n_s, n_pts, 3), (1, cn_state, 3)),
        "chi2": create_compact(out, "residual_chi2", (n_s, n_pts), (1, min(cn_state * 3, n_pts))),
        "dof": out.create_dataset("residual_dof", (n_s, n_pts), np.int8, chunks=(1, min(cn_state * 3, n_pts)),
                                  shuffle=True, compression="gzip", compression_opts=GZIP_LEVEL),
    }


def _solve_all_states(heads, mm: MeshMatching, solver: Solver, sig_phase, white, ds: dict, exp,
                      config: DisplacementConfig, report,
                      timings: dict | None = None) -> tuple[StateChecks, np.ndarray, np.ndarray]:
    """Sample, solve, calibrate and write every state, by chunks.

    Returns the checks, the mean u_n (S,) and ``measured`` (N,) bool: the vertices with a
    displacement in at least one deformed state (all those with a tuple when there is none).

    ``timings``, when given, gets the seconds spent in ``read`` (phase maps), ``sample``, ``solve``,
    ``ratios`` (the residual quantiles), ``checks`` and ``write`` (on the second thread) and
    ``wait`` (waiting for it).
    """
    clock = _Clock(timings)
    verts, normals, match = mm.vertices, mm.normals, mm.matching
    noise, scale = sig_phase
    to_nm = exp.wavelength_nm / (2 * np.pi * exp.phase_sign)
    n_s, cs = exp.n_states, ds["cs"]
    coh_grid = cell_grid(verts, config.coherence_cell_mm)
    cell_of, n_cells = None, 0
    if config.noise_source == "auto" and config.local_noise_cell_mm > 0:
        cell_of = (coh_grid[0] if config.local_noise_cell_mm == config.coherence_cell_mm
                   else cell_grid(verts, config.local_noise_cell_mm)[0])
        n_cells = int(cell_of.max()) + 1
    checks = StateChecks.empty(n_s)
    cache = OperatorCache(*match.matched.shape[::-1])
    mean_un = []
    measured = np.zeros(len(verts), bool)

    def finish(s0, s1, u, su, chi2, dof, rn, ratios):
        """Checks of a solved block (in place on u, su, chi2), then its writing; (measured, mean u_n, seconds)."""
        t0 = time.perf_counter()
        for b in range(s1 - s0):
            calibrate_state(s0 + b, u[b], su[b], chi2[b], dof[b], rn[b], verts, coh_grid, cell_of, n_cells,
                            config, checks, sigma_d_nm=np.abs(to_nm) * noise[:, s0 + b], ratios=ratios[b])
        meas = _measured(u, 1 if s0 == 0 else 0)  # state 0 is the reference
        mun = (np.nanmean(np.einsum("sni,ni->sn", u, normals), axis=1)
               if np.isfinite(u).any() else np.full(s1 - s0, np.nan))
        t1 = time.perf_counter()
        _write_block(ds, chunks, s0, u, su, chi2, dof)
        return meas, mun, t1 - t0, time.perf_counter() - t1

    def collect(result):
        nonlocal measured
        meas, mun, t_checks, t_write = result
        measured |= meas
        mean_un.append(mun)
        clock.add("checks", t_checks)
        clock.add("write", t_write)

    # A block of states is checked and written on a second thread while the next one is sampled and
    # solved; its chunks are rounded, shuffled and deflated on two more (:mod:`espi3d.h5chunks`: the
    # encoders release the GIL) and stored as they are. A state's checks depend on no other state
    # (the check geometry is made at the first and reused), so every number is the one thread's.
    # Two sets of solver outputs: one being checked and written, one being computed.
    from concurrent.futures import ThreadPoolExecutor

    from .h5chunks import ChunkWriter

    starts = list(range(0, n_s, cs))
    pending = None
    n_k, n_v = match.matched.shape
    bufs = [SolveBuffers(min(cs, n_s), n_k, n_v) for _ in range(2 if len(starts) > 1 else 1)]
    d_buf = np.empty((min(cs, n_s), n_k, n_v))
    sig_buf = np.empty((min(cs, n_s), n_k, n_v))
    with ThreadPoolExecutor(1, thread_name_prefix="displacement-finish") as second, \
            ChunkWriter(threads=2, codec=_CODEC or "zlib") as encoders:
        chunks = encoders if _CODEC else None
        clock.start()
        maps = read_phase_maps(heads, 0, min(cs, n_s))
        clock.lap("read")
        for i, s0 in enumerate(starts):
            s1 = min(s0 + cs, n_s)
            d = sample_read_maps(maps, match, to_nm, config.jump_rad, out=d_buf)
            del maps
            clock.lap("sample")
            sig = np.multiply(np.abs(to_nm) * noise[:, s0:s1].T[:, :, None], scale[None], out=sig_buf[:s1 - s0])
            block = solve_states(solver, d, sig, white_factor=white, return_residuals=True, cache=cache,
                                 out=bufs[i % len(bufs)])
            del d, sig
            clock.lap("solve")
            # the residual quantiles here: the second thread has the rest of the checks
            ratios = [_state_ratios(block[2][b], block[3][b]) for b in range(s1 - s0)]
            clock.lap("ratios")
            if pending is not None:
                collect(pending.result())
                clock.lap("wait")
            if _concurrent_numba():
                pending = second.submit(finish, s0, s1, *block, ratios)
            else:
                collect(finish(s0, s1, *block, ratios))
                clock.lap("wait")
            del block
            if i + 1 < len(starts):
                maps = read_phase_maps(heads, s1, min(s1 + cs, n_s))
                clock.lap("read")
            report(0.05 + 0.9 * s1 / n_s, f"displacement: state {s1}/{n_s}")
        if pending is not None:
            collect(pending.result())
            clock.lap("wait")
    if n_s < 2:
        measured = np.asarray(match.tuple_size) >= 3
    return checks, np.concatenate(mean_un), measured


def _concurrent_numba() -> bool:
    """Whether two threads may run Numba's parallel kernels at once (not with its workqueue layer)."""
    import numba

    try:
        return numba.threading_layer() != "workqueue"
    except ValueError:  # no parallel kernel has run yet
        return False


def _write_block(ds: dict, chunks, s0: int, u, su, chi2, dof) -> None:
    """States ``s0 .. s0 + len(u)`` of u_nm, sigma_nm, residual_chi2, residual_dof, rounded for storage.

    ``chunks``: an :class:`espi3d.h5chunks.ChunkWriter` (chunks compressed on its threads), or
    None for HDF5's own filters on this thread; the stored values are the same.
    """
    rnd = ds["round"]
    parts = ((ds["u"], u, lambda a: rnd(a, "u_nm")), (ds["sigma"], su, lambda a: rnd(a, "sigma_nm")),
             (ds["chi2"], chi2, lambda a: rnd(a, "residual_chi2")), (ds["dof"], dof, lambda a: a.astype(np.int8)))
    for d, values, convert in parts:
        if chunks is None:
            d[s0:s0 + len(values)] = convert(values)
        else:
            chunks.write(d, s0, values, convert)


class _Clock:
    """Adds the seconds between laps to ``timings[name]`` (nothing when ``timings`` is None)."""

    def __init__(self, timings: dict | None):
        self.timings = timings
        self.t = time.perf_counter()

    def start(self) -> None:
        self.t = time.perf_counter()

    def add(self, name: str, seconds: float) -> None:
        if self.timings is not None:
            self.timings[name] = self.timings.get(name, 0.0) + seconds

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        if self.timings is not None:
            self.timings[name] = self.timings.get(name, 0.0) + now - self.t
        self.t = now


def _log_checks(checks: StateChecks, config: DisplacementConfig) -> None:
    if checks.rejected.any():
        log.info("%d vertex-states left without displacement: their 4-tuple disagrees by chi2/dof > %g "
                 "(at most %d vertices in one state)", checks.rejected.sum(), config.max_chi2_per_dof,
                 checks.rejected.max())
    if config.noise_source == "auto" and np.any(checks.noise_scale[1:] != 1.0):
        log.info("4-tuple residuals put the phase noise at %.2f-%.2f x the phase stage's noise_rad",
                 np.min(checks.noise_scale[1:]), np.max(checks.noise_scale[1:]))
    margin = checks.systematic_nm - checks.systematic_limit_nm
    if np.isfinite(margin).any():
        w = int(np.nanargmax(margin))
        log.info("coherent 4-tuple residual: at most %.2f nm RMS against a limit of %.2f nm (state %d; tolerance "
                 "%.2f nm, false-alarm probability %g per run)", checks.systematic_nm[w], checks.systematic_limit_nm[w],
                 w, checks.tolerance_nm[w], config.false_alarm_per_run)


def _write_attrs(out, exp, names, mm: MeshMatching, flags, consistency, config, sources, shell_cov, measured) -> None:
    out.attrs["wavelength_nm"] = float(exp.wavelength_nm)
    out.attrs["phase_sign"] = int(exp.phase_sign)
    out.attrs["camera_names"] = json.dumps(names)
    out.attrs["units_json"] = json.dumps({"points_mm": "mm", "u_nm": "nm", "sigma_nm": "nm", "time_s": "s",
                                          "iop_mmhg": "mmHg", "frame": "world (Z up)"})
    from .matching import coverage

    ts = np.where(measured, mm.matching.tuple_size, 0)
    out.attrs["coverage_json"] = json.dumps({"area": coverage(ts, mm.areas), "vertex": coverage(ts), "shell": shell_cov,
                                             "with_tuple": {"area": mm.coverage, "vertex": mm.coverage_vertex}})
    out.attrs["consistency_json"] = json.dumps(consistency)
    out.attrs["consistency_ok"] = int(not flags)
    out.attrs["config_json"] = json.dumps(asdict(config))
    out.attrs["sources_json"] = json.dumps(sources)
    out.attrs["version"] = __version__
    out.attrs["complete"] = 1


def _solver(exp, mm: MeshMatching, heads, config: DisplacementConfig):
    """Sensitivity vectors, noise model and the per-vertex least-squares operators of Eq. (2)."""
    cameras = mm.cameras
    E = sensitivity_vectors(mm.vertices, np.array([c.center_mm for c in cameras]), exp.illumination_at(mm.vertices),
                            [spec.sensitivity for spec in exp.cameras])
    raw = np.stack([np.asarray(f["noise_rad"][...], dtype=np.float64) for _, f in heads])  # (K, S)
    if raw.shape[1] != exp.n_states:
        raise StageError(f"noise_rad has {raw.shape[1]} states, expected {exp.n_states}", heads[0][0])
    noise, ref_noise, scale = noise_model(raw, mm.matching, config)
    solver = prepare_solver(E, mm.matching.matched, 1.0 / (ref_noise[:, None] * scale) ** 2,
                            max_condition=config.max_condition)
    _check_solvable(solver, mm.matching.tuple_size, config, getattr(exp, "root", None))
    white = (np.stack([np.sqrt(np.sum(p.weight**2, axis=1)) for p in mm.matching.plans])
             if config.interp_noise == "white" else None)
    return noise, scale, solver, white


@recorded("displacement", inputs=displacement_inputs, outputs=displacement_outputs)
def run_displacement(
    exp,
    out_dir: Path,
    config: DisplacementConfig = DisplacementConfig(),
    *,
    cameras_json: Path | None = None,
    mesh_ply: Path | None = None,
    phase_dir: Path | None = None,
    overwrite: bool = False,
    progress: Callable[[float, str], None] | None = None,
) -> Path:
    """Displacement (Eq. 2) of every mesh vertex and state from the matching (Eq. 5) and the phases.

    Parameters
    ----------
    exp : Experiment
        The experiment (wavelength, phase sign, illumination, cameras, pressure table).
    out_dir : Path
        The results folder; reads ``matching.h5`` (matched first when it is missing or was made
        from other files) and writes ``out_dir / "displacement.h5"``.
    config : DisplacementConfig, optional
    cameras_json, mesh_ply : Path, optional
        Cameras and mesh of the matching (default the shape stage's; ``truth/`` files to check the
        chain).
    phase_dir : Path, optional
        Phase files ``<camera>.h5`` (default ``out_dir / "phase"``).
    overwrite : bool, optional
        Recompute when a complete output made with these options exists.
    progress : callable, optional
        ``progress(fraction, message)``.

    Returns
    -------
    Path
        The written ``displacement.h5`` (docs/results-format.md).
    """
    import h5py

    out_dir = Path(out_dir)
    out_path = out_dir / "displacement.h5"
    report = progress or (lambda frac, msg: None)
    mpath = ensure_matching(exp, out_dir, cameras_json, mesh_ply, phase_dir)
    _, mesh_path, phase_dir = shape_files(out_dir, cameras_json, mesh_ply, phase_dir)
    if out_path.exists() and not overwrite and _is_done(out_path, config):
        log.info("%s exists with these options; skipping (overwrite=True recomputes)", out_path)
        return out_path
    t_start = time.perf_counter()
    mm = read_matching(mpath)
    timings = {"read_matching": time.perf_counter() - t_start}
    from .shape.segment import shell_coverage

    shell = _shell(exp, out_dir, mm, mesh_path)
    cameras, names = mm.cameras, mm.matching.camera_names
    if names != list(exp.camera_names):
        raise StageError(f"matching.h5 is for cameras {names}, the experiment has {list(exp.camera_names)}", mpath)
    heads = open_phase_files(exp, phase_dir, cameras)
    try:
        flags = phase_attribute_flags(exp, heads, cameras)
        t0 = time.perf_counter()
        noise, scale, solver, white = _solver(exp, mm, heads, config)
        timings["operators"] = time.perf_counter() - t0
        n_pts = len(mm.vertices)
        require_space(out_dir, exp.n_states * n_pts * 29 + n_pts * (60 + 12 * len(cameras)), "displacement.h5")
        with atomic_path(out_path, suffix=".h5") as tmp:
            with h5py.File(tmp, "w") as out:
                ds = _create_outputs(out, mm, solver, exp, config, shell)
                checks, mean_un, measured = _solve_all_states(heads, mm, solver, (noise, scale), white, ds, exp,
                                                              config, report, timings)
                if config.sigma_model == "physical" and exp.n_states > 1:
                    t0 = time.perf_counter()
                    measured, mean_un, dropped = apply_sigma_model(heads, mm, solver, ds, exp, config, mesh_path,
                                                                   shell, noise * checks.noise_scale[None, :])
                    out["dropped_uncertain"] = dropped.astype(np.int32)
                    timings["sigma_model"] = time.perf_counter() - t0
                # covered: a tuple and a displacement in some state (a tuple whose phase is invalid in
                # every state is not a measurement); the figures with a tuple alone are kept beside
                measured_ts = np.where(measured, mm.matching.tuple_size, 0)
                shell_cov = {**shell_coverage(measured_ts, mm.areas, shell),
                             "with_tuple": shell_coverage(mm.matching.tuple_size, mm.areas, shell)}
                out["residual_ratio"] = checks.ratios.astype(np.float32)
                out["residual_coherence"] = checks.coherence.astype(np.float32)
                out["noise_scale"] = checks.noise_scale.astype(np.float32)
                out["rejected_inconsistent"] = checks.rejected.astype(np.int32)
                _log_checks(checks, config)
                more, summary = consistency_flags(checks, mean_un, exp.iop_mmhg, config)
                flags += more
                for msg in flags:
                    log.warning("consistency check failed: %s", msg)
                if flags and config.strict:
                    raise StageError("consistency check failed: " + "; ".join(flags), out_path)
                _write_attrs(out, exp, names, mm, flags, {"ok": not flags, "flags": flags, **summary}, config,
                             {"matching": str(mpath), "phase_dir": str(phase_dir)}, shell_cov, measured)
                # seconds per part (benchmarks/bench_run.py); the file's closing is not in them
                out.attrs["timings_json"] = json.dumps({**timings, "total": time.perf_counter() - t_start})
    finally:
        for _, f in heads:
            f.close()
    report(1.0, "displacement done")
    log.info("displacement: %d vertices, %.1f%% of the shell measured (%.1f%% 4-tuples; %.1f%% with a tuple; shell "
             "%.0f mm2 = %.1f%% of the mesh)", len(mm.vertices), shell_cov["coverage_pct"], shell_cov["coverage_4_pct"],
             shell_cov["with_tuple"]["coverage_pct"], shell_cov["shell_area_mm2"], shell_cov["shell_area_pct"])
    return out_path


def apply_sigma_model(heads, mm: MeshMatching, solver: Solver, ds: dict, exp, config: DisplacementConfig, mesh_path,
                      shell: np.ndarray, noise_rad: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Add the filter-bias and mesh-error terms to the written sigma_nm and apply the drop rule, state by state.

    Reads back each deformed state's ``u_nm`` and ``sigma_nm`` from ``ds`` (:func:`_create_outputs`),
    adds ``sum_k P_ik^2 (t_filter,k^2 + t_mesh,k^2)`` (:func:`espi3d.uncertainty.state_terms`; the
    mesh term needs the shape stage's dense cloud ``points.ply`` beside ``mesh_path``, none for a
    mesh without one, e.g. a truth mesh) and drops the vertices above ``drop_sigma_ratio`` x the
    state's median sigma (:func:`espi3d.uncertainty.drop_mask`). State 0 (the reference) is kept.
    ``noise_rad`` (K, S): the phase noise the stage used (calibrated), whose share in the filter-bias
    estimate is removed.

    Returns ``measured`` (N,) bool, the mean u_n (S,) over what is kept, and the number of vertices
    dropped per state (S,).
    """
    from . import uncertainty as unc

    m, verts, normals = mm.matching, mm.vertices, mm.normals
    n_s, n = exp.n_states, len(verts)
    to_nm = exp.wavelength_nm / (2 * np.pi * exp.phase_sign)
    cloud_path = Path(mesh_path).parent / "points.ply" if mesh_path is not None else None
    if config.mesh_error_factor > 0 and cloud_path is not None and cloud_path.is_file():
        from .io import read_ply

        cloud = np.asarray(read_ply(cloud_path)["vertices"], dtype=np.float64)
        sigma_h = config.mesh_error_factor * unc.cloud_scatter_mm(verts, normals, cloud, config.mesh_error_radius_mm)
    else:
        sigma_h = np.zeros(n)
    shift = unc.normal_pixel_shift(mm.cameras, verts, normals)
    windows = [unc.filter_window_px(f) for _, f in heads]
    measured = np.zeros(n, bool)
    mean_un = np.full(n_s, np.nan)
    dropped = np.zeros(n_s, dtype=np.int64)
    for s in range(n_s):
        u = ds["u"][s].astype(np.float64)
        if s > 0:
            su = ds["sigma"][s].astype(np.float64)
            maps = [(p[0], k[0] > 0) for p, k in read_phase_maps(heads, s, s + 1)]
            noise_nm = None if noise_rad is None else np.abs(to_nm) * np.asarray(noise_rad)[:, s]
            filt, mesh = unc.state_terms(maps, m.plans, solver.matched.T, windows, shift, sigma_h, to_nm,
                                         noise_nm=noise_nm, filter_factor=config.filter_bias_factor)
            extra = unc.model_variance(solver.P, filt) + unc.model_variance(solver.P, mesh)
            su = np.sqrt(su**2 + extra)
            drop = unc.drop_mask(su, config.drop_sigma_ratio, within=shell, model_var=extra,
                                 bias_ratio=config.drop_bias_ratio)
            u[drop] = np.nan
            su[drop] = np.nan
            dropped[s] = int(drop.sum())
            ds["u"][s] = ds["round"](u, "u_nm")
            ds["sigma"][s] = ds["round"](su, "sigma_nm")
            measured |= np.isfinite(u).all(axis=1)
        if np.isfinite(u).any():
            mean_un[s] = np.nanmean(np.einsum("ni,ni->n", u, normals))
    if dropped.any():
        log.info("%d vertex-states left without displacement: sigma above %g x the state's median (at most %d "
                 "vertices in one state)", dropped.sum(), config.drop_sigma_ratio, dropped.max())
    return measured, mean_un, dropped


def _shell(exp, out_dir: Path, mm: MeshMatching, mesh_path) -> np.ndarray:
    """(N,) bool: the specimen's vertices (:func:`espi3d.shape.segment.shell_mask`): the shape
    stage's label, as ``[shell]`` of experiment.toml states or corrects it; all of a mesh without
    labels (a truth mesh) unless ``[shell]`` restricts it."""
    from .shape.segment import shell_mask

    if mesh_path is None or not Path(mesh_path).is_file():
        return np.ones(len(mm.vertices), bool)
    return shell_mask(exp, out_dir, mm.vertices, mesh_ply=mesh_path)


def _check_inflation_means(mean_un: np.ndarray, iop: np.ndarray) -> tuple[float, float] | None:
    dp = np.asarray(iop, dtype=np.float64) - float(iop[0])
    ok = np.isfinite(mean_un)
    if ok.sum() < 3 or np.ptp(dp[ok]) < 0.1 or np.std(mean_un[ok]) == 0:
        return None
    slope = float(np.sum(dp[ok] * mean_un[ok]) / max(np.sum(dp[ok] ** 2), 1e-12))
    corr = float(np.corrcoef(dp[ok], mean_un[ok])[0, 1])
    return slope, corr
