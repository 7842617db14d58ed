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

Consistency: a 4-tuple has one more equation than unknowns; its residual ``r = d - E u``
normalised by the noise gives ``chi2 = sum_k r_k^2 / sigma_d,k^2`` with ``m - 3`` degrees of
freedom (``W`` is proportional to the inverse noise covariance). A swapped camera, a
sensitivity vector with the wrong illumination sign or a wrongly projected camera make the
equations contradict each other and push the robust RMS of the normalised residual far above 1.
A *global* sign or scale error (``phase_sign``, ``phase_step_rad`` sign, ``wavelength_nm``) scales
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
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from numba import njit

from . import __version__
from .camera import Camera, load_cameras
from .errors import StageError
from .io import atomic_path, read_ply
from .records import recorded
from .matching import coverage, match_vertices, sample_map
from .sensitivity import sensitivity_vectors
from .visibility import MAX_VIEW_ANGLE_DEG, orient_normals, smooth_normals, vertex_areas, vertex_normals

__all__ = [
    "DisplacementConfig",
    "Solver",
    "prepare_solver",
    "solve_states",
    "residual_ratio",
    "residual_coherence",
    "cell_grid",
    "run_displacement",
]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DisplacementConfig:
    """Options of the matching and displacement stage (defaults fit the paper's rig)."""

    tuple_min_modulation: float = 0.05  # a camera's phase enters a tuple only where the reference modulation B/A >= this (the phase stage's min_modulation masks pixels; this selects cameras per vertex)
    max_view_angle_deg: float = MAX_VIEW_ANGLE_DEG  # grazing limit: largest angle between normal and view ray (choice measured in docs/measurements.md)
    normal_smoothing: int = 10  # 1-ring averaging passes on the vertex normals before the grazing test (rough meshes)
    depth_tol_px: float = 2.0  # visibility depth tolerance, in pixel footprints (x (1 + tan view angle))
    border_px: float = 1.0  # vertices closer than this to the image border are not matched
    jump_rad: float = math.pi  # neighbouring pixels differing by more are never interpolated across
    max_condition: float = 50.0  # tuples whose sensitivity matrix has a larger condition number are rejected
    max_chi2_per_dof: float = 25.0  # a 4-tuple whose cameras disagree more (chi2/dof vs the calibrated noise; 5 sigma for 1 dof) gets no displacement in that state
    noise_model: str = "uniform"  # "uniform": noise_rad per camera and state; "modulation": also x median(m)/m
    interp_noise: str = "correlated"  # "correlated" (filtered phase: bilinear keeps the noise) or "white"
    noise_source: str = "auto"  # "auto": per-state noise scale measured by the 4-tuple residuals (else noise_rad); "phase": noise_rad only
    min_redundant: int = 200  # "auto" calibrates a state's noise only with at least this many 4-tuples
    local_noise_cell_mm: float = 2.0  # "auto" also inflates sigma in cells of this size whose 4-tuples disagree more (0: off)
    coherence_cell_mm: float = 2.0  # cell size of the residual coherence test (several noise correlation lengths)
    coherence_max: float = 0.65  # flag states whose 4-tuple residuals are spatially coherent beyond this (systematic); default sclera, 7 px phase window: correct cameras <= 0.52 (the filter's curvature bias differs between the cameras), two cameras swapped 0.87
    residual_ratio_max: float = 3.0  # flag states whose robust RMS normalised 4-tuple residual exceeds this
    expect_inflation: bool = True  # flag a normal displacement that falls as the pressure rises (sign error)
    strict: bool = False  # raise instead of warning when a consistency check fails
    min_coverage_pct: float = 50.0  # warn when less of the surface than this has a tuple
    chunk_bytes: int = 1 << 19  # target HDF5 chunk size of u_nm / sigma_nm (balances per-state and per-point reads)

    def __post_init__(self):
        if self.noise_model not in ("uniform", "modulation"):
            raise ValueError(f"noise_model must be 'uniform' or 'modulation', got {self.noise_model!r}")
        if self.interp_noise not in ("correlated", "white"):
            raise ValueError(f"interp_noise must be 'correlated' or 'white', got {self.interp_noise!r}")
        if self.noise_source not in ("auto", "phase"):
            raise ValueError(f"noise_source must be 'auto' or 'phase', got {self.noise_source!r}")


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


def _operators(E: np.ndarray, w: np.ndarray, max_condition: float):
    """P, cond, ok for a batch: E (n, K, 3), w (n, K) (0 = camera not used)."""
    n, k, _ = E.shape
    used = w > 0
    count = used.sum(axis=1)
    P = np.zeros((n, 3, k))
    cond = np.full(n, np.inf)
    cand = count >= 3
    if cand.any():
        s = np.linalg.svd(E[cand] * used[cand][..., None], compute_uv=False)
        with np.errstate(divide="ignore", invalid="ignore"):
            cond[cand] = np.where(s[:, 2] > 0, s[:, 0] / s[:, 2], np.inf)
    ok = cand & (cond <= max_condition)
    if ok.any():
        Ew = E[ok] * w[ok][..., None]
        normal = np.einsum("nki,nkj->nij", Ew, E[ok])
        P[ok] = np.einsum("nij,nkj->nik", np.linalg.inv(normal), Ew)
    return P, cond, ok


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
    u = np.empty((nb, n, 3))
    sd = np.empty((nb, n, 3))
    rn = np.zeros((nb, n, k))
    chi2 = np.empty((nb, n))
    dof = np.empty((nb, n), dtype=np.int64)
    changed = np.zeros((nb, n), dtype=np.bool_)
    _apply_operators(solver.P, solver.E, solver.matched, solver.solvable, d, sg, u, sd, rn, chi2, dof, changed)
    # vertices that lost a camera in a state (a masked pixel): their own operator for that state
    for s in np.flatnonzero(changed.any(axis=1)):
        idx = np.flatnonzero(changed[s])
        ds = d[s][:, idx].T  # (n_idx, K)
        ss = sg[s][:, idx].T
        valid = solver.matched[idx] & np.isfinite(ds)
        w = np.where(valid, solver.weights[idx], 0.0)
        P, _, ok = _operators(solver.E[idx], w, solver.max_condition)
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


@njit(cache=True, nogil=True, error_model="numpy")
def _apply_operators(P, E, matched, solvable, d, sg, u, sd, rn, chi2, dof, changed):  # pragma: no cover - numba
    # One pass per vertex and state: u = P d, var = P^2 sigma^2, residual r = d - E u.
    nb, nk, nn = d.shape
    for b in range(nb):
        for n in range(nn):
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
    from scipy import stats

    sel = (dof > 0) & np.isfinite(chi2)
    if not sel.any():
        return float("nan")
    p = stats.chi2.sf(chi2[sel], dof[sel])
    z = stats.norm.isf(np.clip(p, 1e-300, 1.0) / 2.0)
    return float(np.quantile(z, quantile) / stats.norm.isf((1.0 - quantile) / 2.0))


def _local_inflation(cell_of: np.ndarray, n_cells: int, chi2: np.ndarray, dof: np.ndarray,
                     min_count: int = 10) -> np.ndarray:
    """(N,) factor >= 1 on sigma: sqrt of the mean chi2 per dof of the over-determined vertices in each cell.

    Errors that the noise model misses locally (phase filtering across a sharp feature such as the
    optic nerve head rim or the limbus, grazing views) make the cameras disagree there; sigma is
    raised where they do, never lowered (a cell with few 4-tuples says little).
    """
    sel = (dof > 0) & np.isfinite(chi2)
    num = np.bincount(cell_of[sel], weights=chi2[sel] / dof[sel], minlength=n_cells)
    cnt = np.bincount(cell_of[sel], minlength=n_cells)
    loc = np.where(cnt >= min_count, num / np.maximum(cnt, 1), 1.0)
    return np.sqrt(np.maximum(loc, 1.0))[cell_of]


def cell_grid(points_mm: np.ndarray, cell_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """Cubic cells of ``cell_mm``: the cell of every point (N,) and the face-adjacent cell pairs (P, 2)."""
    keys, cell_of = np.unique(np.floor(points_mm / cell_mm).astype(np.int64), axis=0, return_inverse=True)
    cell_of = cell_of.ravel()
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
                       grid: tuple[np.ndarray, np.ndarray] | None = None) -> float:
    """Spatial coherence of the 4-tuple residuals: ~0 for noise, ~1 for a systematic error.

    The phase noise left after filtering is correlated over a filter window (a fraction of a
    millimetre); a swapped camera, a wrong pose or a wrong sensitivity vector leaves residuals
    that vary smoothly over the surface. The signed residual of each over-determined vertex
    (its normalised residual vector projected on the dominant residual direction) is averaged
    in cubic cells of ``cell_mm``; the result is the correlation of the means of face-adjacent
    cells. It does not depend on the noise level, so it works when the phase stage's noise
    estimate is off.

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

    Returns
    -------
    float
        Correlation in [-1, 1]; NaN with fewer than 20 pairs of cells.
    """
    sel = (dof > 0) & np.isfinite(residuals).all(axis=1) & (np.abs(residuals).sum(axis=1) > 0)
    if sel.sum() < 40:
        return float("nan")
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


# --- stage ------------------------------------------------------------------------------------


def _chunks(n_states: int, n_points: int, chunk_bytes: int) -> tuple[int, int]:
    # Reading one state costs n_points * cs values, one point's history n_states * cn: balance
    # them (cs / cn = S / N) at the chunk size asked for.
    per = max(chunk_bytes // 12, 1)
    cs = int(round(math.sqrt(per * n_states / max(n_points, 1))))
    cs = min(max(cs, 1), n_states)
    cn = min(max(per // cs, 1), n_points)
    return cs, cn


def _load_phase_headers(exp, phase_dir: Path, cameras: list[Camera]):
    import h5py

    heads = []
    for cam in cameras:
        path = phase_dir / f"{cam.name}.h5"
        if not path.is_file():
            raise StageError(f"phase file of camera {cam.name} not found (run the phase stage first)", path)
        try:
            f = h5py.File(path, "r")
        except OSError as exc:
            raise StageError(f"not a readable HDF5 phase file: {exc}", path) from None
        for key in ("phase_rad", "modulation", "noise_rad"):
            if key not in f:
                f.close()
                raise StageError(f"phase file has no dataset {key!r}", path)
        if int(f.attrs.get("complete", 0)) != 1:
            f.close()
            raise StageError("phase file is incomplete (attribute complete != 1); rerun the phase stage", path)
        s, h, w = f["phase_rad"].shape
        if (h, w) != (cam.height, cam.width):
            f.close()
            raise StageError(
                f"phase maps are {h}x{w} (HxW) but camera {cam.name} is {cam.height}x{cam.width} in cameras.json",
                path,
            )
        if s != exp.n_states:
            f.close()
            raise StageError(f"phase file has {s} states, the experiment has {exp.n_states}", path)
        heads.append((path, f))
    return heads


def _shape_files(results_dir: Path, cameras_json, mesh_ply, phase_dir) -> tuple[Path, Path, Path]:
    results_dir = Path(results_dir)
    return (Path(cameras_json) if cameras_json else results_dir / "cameras.json",
            Path(mesh_ply) if mesh_ply else results_dir / "shape" / "mesh.ply",
            Path(phase_dir) if phase_dir else results_dir / "phase")


def displacement_inputs(exp, results_dir: Path, *, cameras_json=None, mesh_ply=None, phase_dir=None) -> list[Path]:
    """experiment.toml, the cameras, the mesh and every camera's phase file."""
    cams, mesh, phase = _shape_files(results_dir, cameras_json, mesh_ply, phase_dir)
    return [exp.root / "experiment.toml", cams, mesh] + [phase / f"{c}.h5" for c in exp.camera_names]


def displacement_outputs(exp, results_dir: Path, **_files) -> list[Path]:
    """``results/displacement.h5``."""
    return [Path(results_dir) / "displacement.h5"]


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
    """Matching (Eq. 5) and displacement (Eq. 2) of every mesh vertex and state.

    Parameters
    ----------
    exp : Experiment
        The experiment (wavelength, phase sign, illumination, cameras, pressure table).
    out_dir : Path
        The results folder; writes ``out_dir / "displacement.h5"``.
    config : DisplacementConfig, optional
    cameras_json : Path, optional
        Cameras (default ``out_dir / "cameras.json"``; ``truth/cameras.json`` to check the chain).
    mesh_ply : Path, optional
        Surface mesh (default ``out_dir / "shape" / "mesh.ply"``).
    phase_dir : Path, optional
        Phase files ``<camera>.h5`` (default ``out_dir / "phase"``).
    overwrite : bool, optional
        Recompute when a complete output exists.
    progress : callable, optional
        ``progress(fraction, message)``.

    Returns
    -------
    Path
        The written ``displacement.h5``. Datasets: ``points_mm`` (N, 3) f8, ``normals`` (N, 3),
        ``faces`` (M, 3), ``u_nm`` (S, N, 3) f4 (NaN where no tuple), ``sigma_nm`` (S, N, 3) f4,
        ``tuple_size`` (N,) u1, ``matched`` (K, N) u1, ``pixels_xy`` (K, N, 2) f4, ``condition``
        (N,) f4, ``residual_chi2`` (S, N) f4, ``residual_dof`` (S, N) i1, ``residual_ratio`` (S,)
        (vs ``noise_rad``), ``residual_coherence`` (S,), ``noise_scale`` (S,), ``rejected_inconsistent`` (S,)
        (vertices whose 4-tuple disagreed beyond ``max_chi2_per_dof``: NaN in that state),
        ``vertex_area_mm2`` (N,), ``time_s`` (S,), ``iop_mmhg`` (S,); attributes ``wavelength_nm``,
        ``phase_sign``, ``camera_names``, ``units_json``, ``coverage_json``, ``consistency_json``,
        ``consistency_ok``, ``config_json``, ``version``, ``complete``.
    """
    import h5py

    out_dir = Path(out_dir)
    out_path = out_dir / "displacement.h5"
    if out_path.exists() and not overwrite:
        try:
            with h5py.File(out_path, "r") as f:
                same = json.loads(f.attrs.get("config_json", "null")) == asdict(config)
                if int(f.attrs.get("complete", 0)) == 1 and same:
                    log.info("%s exists with these options; skipping (overwrite=True recomputes)", out_path)
                    return out_path
        except (OSError, ValueError):
            pass
    report = progress or (lambda frac, msg: None)
    cameras_json, mesh_ply, phase_dir = _shape_files(out_dir, cameras_json, mesh_ply, phase_dir)

    names = list(exp.camera_names)
    if len(names) < 3:
        raise StageError(
            f"the experiment has {len(names)} camera(s); Eq. (2) needs at least 3 for 3D displacement",
            getattr(exp, "root", None),
        )
    all_cams = load_cameras(cameras_json)
    missing = [n for n in names if n not in all_cams]
    if missing:
        raise StageError(f"no camera {', '.join(missing)} in cameras.json (has {sorted(all_cams)})", cameras_json)
    cameras = [all_cams[n] for n in names]
    for cam, spec in zip(cameras, exp.cameras):
        if (cam.width, cam.height) != (spec.width_px, spec.height_px):
            raise StageError(
                f"camera {cam.name} is {cam.width}x{cam.height} px in cameras.json but "
                f"{spec.width_px}x{spec.height_px} in experiment.toml",
                cameras_json,
            )

    mesh = read_ply(mesh_ply)
    verts = mesh["vertices"]
    faces = mesh.get("faces")
    if faces is None or len(faces) == 0:
        raise StageError("mesh has no faces; visibility needs a triangle mesh", mesh_ply)
    if "normals" in mesh and np.all(np.isfinite(mesh["normals"])):
        normals = mesh["normals"] / np.maximum(np.linalg.norm(mesh["normals"], axis=1, keepdims=True), 1e-12)
    else:
        normals = vertex_normals(verts, faces)
    normals = orient_normals(smooth_normals(normals, faces, config.normal_smoothing), verts, cameras)
    n_pts = len(verts)

    heads = _load_phase_headers(exp, phase_dir, cameras)
    flags: list[str] = []
    try:
        for (path, f), cam in zip(heads, cameras):
            wl = f.attrs.get("wavelength_nm")
            if wl is not None and abs(float(wl) - exp.wavelength_nm) > 1e-6 * exp.wavelength_nm:
                flags.append(
                    f"wavelength: phase file of {cam.name} says {float(wl)} nm, experiment.toml {exp.wavelength_nm} nm"
                )
            ps = f.attrs.get("phase_sign")
            if ps is not None and int(ps) != int(exp.phase_sign):
                flags.append(f"phase_sign: phase file of {cam.name} says {int(ps)}, experiment.toml {exp.phase_sign}")
            step = f.attrs.get("phase_step_rad")
            exp_step = getattr(exp, "phase_step_rad", None)
            if step is not None and exp_step is not None and abs(float(step) - float(exp_step)) > 1e-9:
                flags.append(
                    f"phase_step_rad: phase file of {cam.name} was retrieved with {float(step):.6g} rad, "
                    f"experiment.toml says {float(exp_step):.6g}"
                )
            cam_from = f.attrs.get("camera")
            if cam_from is not None and str(cam_from) != cam.name:
                flags.append(f"camera: phase file {path.name} was computed for camera {cam_from!r}")
        report(0.02, "visibility and matching")
        modulation = [np.asarray(f["modulation"][...], dtype=np.float32) for _, f in heads]
        match = match_vertices(
            cameras, verts, faces, normals, modulation,
            min_modulation=config.tuple_min_modulation, max_view_angle_deg=config.max_view_angle_deg,
            depth_tol_px=config.depth_tol_px, border_px=config.border_px,
        )
        for j, cam in enumerate(cameras):
            seen = match.visible[j].mean()
            if not match.visible[j].any():
                raise StageError(
                    f"camera {cam.name} sees none of the {n_pts} mesh vertices (wrong pose, camera order or "
                    "mesh frame?)",
                    cameras_json,
                )
            log.info("camera %s sees %.1f%% of the vertices (%.1f%% with good modulation)",
                     cam.name, 100 * seen, 100 * match.matched[j].mean())
        areas = vertex_areas(verts, faces)
        cov = coverage(match.tuple_size, areas)
        cov_vertex = coverage(match.tuple_size)
        if cov["coverage_pct"] < config.min_coverage_pct:
            log.warning("only %.1f%% of the surface is seen by 3 or more cameras", cov["coverage_pct"])

        calibrated = [spec.sensitivity for spec in exp.cameras]
        illum = exp.illumination_at(verts)
        E = sensitivity_vectors(verts, np.array([c.center_mm for c in cameras]), illum, calibrated)

        noise = np.stack([np.asarray(f["noise_rad"][...], dtype=np.float64) for _, f in heads])  # (K, S)
        if noise.shape[1] != exp.n_states:
            raise StageError(f"noise_rad has {noise.shape[1]} states, expected {exp.n_states}", heads[0][0])
        ref_noise = np.array([
            np.median(nk[1:][np.isfinite(nk[1:]) & (nk[1:] > 0)]) if np.any(np.isfinite(nk[1:]) & (nk[1:] > 0)) else 1.0
            for nk in noise
        ])
        bad_noise = ~(np.isfinite(noise[:, 1:]) & (noise[:, 1:] > 0))
        if bad_noise.any():
            log.warning("noise_rad missing or zero for %d camera-states; using each camera's median", bad_noise.sum())
            noise[:, 1:] = np.where(bad_noise, ref_noise[:, None], noise[:, 1:])
        noise[:, 0] = np.where(np.isfinite(noise[:, 0]), noise[:, 0], 0.0)
        if config.noise_model == "modulation":
            scale = np.ones((len(cameras), n_pts))
            for j in range(len(cameras)):
                mj = match.modulation[j]
                med = np.nanmedian(mj[match.matched[j]]) if match.matched[j].any() else 1.0
                with np.errstate(invalid="ignore", divide="ignore"):
                    scale[j] = np.clip(med / mj, 0.25, 10.0)
            scale = np.where(np.isfinite(scale), scale, 1.0)
        else:
            scale = np.ones((len(cameras), n_pts))
        weights = 1.0 / (ref_noise[:, None] * scale) ** 2
        solver = prepare_solver(E, match.matched, weights, max_condition=config.max_condition)
        tuple3 = match.tuple_size >= 3
        degenerate = tuple3 & ~solver.solvable
        if tuple3.any() and degenerate[tuple3].all():
            raise StageError(
                f"sensitivity matrix degenerate (condition > {config.max_condition}) at every matched vertex: "
                "check illumination and calibrated sensitivity vectors",
                getattr(exp, "root", None),
            )
        if degenerate.any():
            log.warning("%.1f%% of the matched vertices have a degenerate sensitivity matrix (condition > %g); "
                        "left without displacement", 100 * degenerate.mean() / max(tuple3.mean(), 1e-12),
                        config.max_condition)
        if config.interp_noise == "white":
            white = np.stack([np.sqrt(np.sum(p.weight**2, axis=1)) for p in match.plans])
        else:
            white = None

        to_nm = exp.wavelength_nm / (2 * np.pi * exp.phase_sign)
        n_s = exp.n_states
        cs, cn = _chunks(n_s, n_pts, config.chunk_bytes)
        with atomic_path(out_path, suffix=".h5") as tmp:
            with h5py.File(tmp, "w") as out:
                out["points_mm"] = verts
                out["normals"] = normals.astype(np.float32)
                out["faces"] = np.asarray(faces, dtype=np.int32)
                out["tuple_size"] = match.tuple_size
                out["matched"] = match.matched.astype(np.uint8)
                out["pixels_xy"] = np.where(match.visible[..., None], match.xy, np.nan).astype(np.float32)
                out["condition"] = np.where(np.isfinite(solver.cond), solver.cond, np.nan).astype(np.float32)
                out["vertex_area_mm2"] = areas
                out["time_s"] = np.asarray(exp.time_s, dtype=np.float64)
                out["iop_mmhg"] = np.asarray(exp.iop_mmhg, dtype=np.float64)
                du = out.create_dataset("u_nm", (n_s, n_pts, 3), np.float32, chunks=(cs, cn, 3), fillvalue=np.nan)
                dsg = out.create_dataset("sigma_nm", (n_s, n_pts, 3), np.float32, chunks=(cs, cn, 3),
                                         fillvalue=np.nan)
                dchi = out.create_dataset("residual_chi2", (n_s, n_pts), np.float32, chunks=(cs, min(cn * 3, n_pts)),
                                          fillvalue=np.nan)
                ddof = out.create_dataset("residual_dof", (n_s, n_pts), np.int8, chunks=(cs, min(cn * 3, n_pts)))
                coh_grid = cell_grid(verts, config.coherence_cell_mm)
                cell_of, n_cells = None, 0
                if config.noise_source == "auto" and config.local_noise_cell_mm > 0:
                    cell_of = (coh_grid[0] if config.local_noise_cell_mm == config.coherence_cell_mm
                               else cell_grid(verts, config.local_noise_cell_mm)[0])
                    n_cells = int(cell_of.max()) + 1
                ratios = np.full(n_s, np.nan)
                coherence = np.full(n_s, np.nan)
                noise_scale = np.ones(n_s)
                rejected = np.zeros(n_s, dtype=np.int64)
                mean_un = []
                for s0 in range(0, n_s, cs):
                    s1 = min(s0 + cs, n_s)
                    d = np.empty((s1 - s0, len(cameras), n_pts))
                    for j, (_, f) in enumerate(heads):
                        ph = f["phase_rad"][s0:s1]
                        mk = f["mask"][s0:s1] if "mask" in f else None
                        for b in range(s1 - s0):
                            vals = sample_map(ph[b], match.plans[j], None if mk is None else mk[b] > 0,
                                              jump_rad=config.jump_rad)
                            d[b, j] = np.where(match.matched[j], vals * to_nm, np.nan)
                    sig = np.abs(to_nm) * noise[:, s0:s1].T[:, :, None] * scale[None]
                    u, su, chi2, dof, rn = solve_states(solver, d, sig, white_factor=white, return_residuals=True)
                    for b in range(s1 - s0):
                        s = s0 + b
                        ratios[s] = residual_ratio(chi2[b], dof[b])
                        coherence[s] = residual_coherence(verts, rn[b], dof[b], grid=coh_grid)
                        n_red = int(np.sum((dof[b] > 0) & np.isfinite(chi2[b])))
                        if config.noise_source == "auto" and n_red >= config.min_redundant:
                            # the redundancy of the 4-tuples measures the phase noise actually present
                            c = residual_ratio(chi2[b], dof[b], quantile=0.5)
                            if np.isfinite(c) and c > 0:
                                noise_scale[s] = c
                                su[b] *= c
                                chi2[b] /= c * c
                            if cell_of is not None:
                                su[b] *= _local_inflation(cell_of, n_cells, chi2[b], dof[b])[:, None]
                        if config.max_chi2_per_dof > 0:
                            # one camera's phase is off by far more than the noise (a phase error at a
                            # sharp feature, a vertex off the true surface seen at a grazing angle): with
                            # one redundant equation the culprit cannot be told apart, so the vertex is
                            # left without a displacement in this state rather than given a wrong one
                            with np.errstate(invalid="ignore", divide="ignore"):
                                bad = (dof[b] > 0) & (chi2[b] / np.maximum(dof[b], 1) > config.max_chi2_per_dof)
                            u[b, bad] = np.nan
                            su[b, bad] = np.nan
                            rejected[s] = int(bad.sum())
                    du[s0:s1] = u.astype(np.float32)
                    dsg[s0:s1] = su.astype(np.float32)
                    dchi[s0:s1] = chi2.astype(np.float32)
                    ddof[s0:s1] = dof.astype(np.int8)
                    mean_un.append(np.nanmean(np.einsum("sni,ni->sn", u, normals), axis=1)
                                   if np.isfinite(u).any() else np.full(s1 - s0, np.nan))
                    report(0.05 + 0.9 * s1 / n_s, f"displacement: state {s1}/{n_s}")
                out["residual_ratio"] = ratios.astype(np.float32)
                out["residual_coherence"] = coherence.astype(np.float32)
                out["noise_scale"] = noise_scale.astype(np.float32)
                out["rejected_inconsistent"] = rejected.astype(np.int32)
                if rejected.any():
                    log.info("%d vertex-states left without displacement: their 4-tuple disagrees by chi2/dof > %g "
                             "(at most %d vertices in one state)", rejected.sum(), config.max_chi2_per_dof,
                             rejected.max())
                if config.noise_source == "auto" and np.any(noise_scale[1:] != 1.0):
                    log.info("4-tuple residuals put the phase noise at %.2f-%.2f x the phase stage's noise_rad",
                             np.min(noise_scale[1:]), np.max(noise_scale[1:]))

                bad = np.flatnonzero(ratios > config.residual_ratio_max)
                if len(bad):
                    flags.append(
                        f"residuals: {len(bad)} of {n_s} states have 4-tuple residuals {np.nanmax(ratios):.1f}x "
                        f"the phase noise (limit {config.residual_ratio_max}); swapped cameras, wrong illumination "
                        "direction, wrong camera poses or underestimated noise"
                    )
                incoherent = np.flatnonzero(coherence > config.coherence_max)
                if len(incoherent):
                    flags.append(
                        f"residuals: {len(incoherent)} of {n_s} states have spatially coherent 4-tuple residuals "
                        f"(correlation {np.nanmax(coherence):.2f} between {config.coherence_cell_mm:g} mm cells, "
                        f"limit {config.coherence_max}): a systematic inconsistency between the cameras (swapped "
                        "cameras, wrong poses or sensitivity vectors), not noise"
                    )
                mean_un = np.concatenate(mean_un)
                inflation = None
                if config.expect_inflation:
                    inflation = _check_inflation_means(mean_un, np.asarray(exp.iop_mmhg))
                    if inflation is not None and inflation[0] < 0 and inflation[1] < -0.5:
                        flags.append(
                            "sign: the mean normal displacement falls as the pressure rises (slope "
                            f"{inflation[0]:.3g} nm/mmHg): phase_sign or the sign of phase_step_rad looks inverted"
                        )
                consistency = {
                    "ok": not flags,
                    "flags": flags,
                    "residual_ratio_max": float(np.nanmax(ratios)) if np.isfinite(ratios).any() else None,
                    "residual_ratio_median": float(np.nanmedian(ratios)) if np.isfinite(ratios).any() else None,
                    "residual_coherence_max": float(np.nanmax(coherence)) if np.isfinite(coherence).any() else None,
                    "noise_scale": [float(x) for x in noise_scale],
                    "normal_slope_nm_per_mmhg": None if inflation is None else inflation[0],
                    "normal_pressure_corr": None if inflation is None else inflation[1],
                }
                for msg in flags:
                    log.warning("consistency check failed: %s", msg)
                if flags and config.strict:
                    raise StageError("consistency check failed: " + "; ".join(flags), out_path)
                out.attrs["wavelength_nm"] = float(exp.wavelength_nm)
                out.attrs["phase_sign"] = int(exp.phase_sign)
                out.attrs["camera_names"] = json.dumps(names)
                out.attrs["units_json"] = json.dumps(
                    {"points_mm": "mm", "u_nm": "nm", "sigma_nm": "nm", "time_s": "s", "iop_mmhg": "mmHg",
                     "frame": "world (Z up)"}
                )
                out.attrs["coverage_json"] = json.dumps({"area": cov, "vertex": cov_vertex})
                out.attrs["consistency_json"] = json.dumps(consistency)
                out.attrs["consistency_ok"] = int(not flags)
                out.attrs["config_json"] = json.dumps(asdict(config))
                out.attrs["sources_json"] = json.dumps(
                    {"cameras_json": str(cameras_json), "mesh_ply": str(mesh_ply), "phase_dir": str(phase_dir)}
                )
                out.attrs["version"] = __version__
                out.attrs["complete"] = 1
    finally:
        for _, f in heads:
            f.close()
    report(1.0, "displacement done")
    log.info("displacement: %d vertices, %.1f%% of the surface with a tuple (%.1f%% 4-tuples)",
             n_pts, cov["coverage_pct"], cov["coverage_4_pct"])
    return out_path


def _check_inflation_means(mean_un: np.ndarray, iop: np.ndarray) -> tuple[float, float] | None:
    dp = np.asarray(iop, dtype=np.float64) - float(iop[0])
    ok = np.isfinite(mean_un)
    if ok.sum() < 3 or np.ptp(dp[ok]) < 0.1 or np.std(mean_un[ok]) == 0:
        return None
    slope = float(np.sum(dp[ok] * mean_un[ok]) / max(np.sum(dp[ok] ** 2), 1e-12))
    corr = float(np.corrcoef(dp[ok], mean_un[ok])[0, 1])
    return slope, corr
