"""Accuracy of a reconstruction against a simulated experiment's ground truth (``espi3d evaluate``).

The truth displacement at each reconstructed vertex comes from the rig's own field
(:func:`espi3d.rig.true_displacement`, a smooth field of 3D space) when ``truth/rig.json`` is
there, otherwise from ``truth/displacement.h5`` by a local linear fit on the 8 nearest truth
points in their tangent plane (exact for a linear field; the truth spacing is <= 0.1 mm). The
surface normal of each vertex is that of the nearest truth point.

Definitions (all over the covered vertices, i.e. those with a displacement, and over the
deformed states 1..S-1 — the reference state 0 is zero by construction and left out). Means,
RMS values and shares are surface integrals: each vertex weighs by its area
(``vertex_area_mm2``; equal weights when the file has none), so the figures do not depend on
where a mesh happens to be denser (a truth mesh sampled finer at the pole made a vertex mean of
|u| 37 % above the surface mean):

* ``coverage_pct`` / ``coverage_4_pct`` / ``coverage_3_pct``: *area-weighted* share of the
  reconstructed specimen surface (the mesh's vertices within ``max_dist_mm`` of the truth
  surface *and* not beyond its edge, see below, *and*, where the rig wrote its material labels
  (``truth/scene.ply``), labelled specimen; vertex areas, a third of each adjacent triangle) whose vertices have a tuple of
  >= 3 / >= 4 / exactly 3 cameras and a displacement in at least one state (a tuple whose phase is
  invalid in every state is no measurement) (``*_vertex_pct``: the same as vertex shares;
  ``coverage_all_pct``: over the whole mesh, plate included; ``off_truth_area_pct``: the mesh
  area farther than ``max_dist_mm`` from the specimen);
* "beyond the edge": a mesh may continue past the specimen's rim onto the clamp or the plate,
  whose surface touches the rim; such vertices are within ``max_dist_mm`` of the truth's rim
  points but not over the truth surface. The truth's rim points are those whose 12 nearest
  neighbours leave an angular gap > 150 deg in their tangent plane; a vertex whose nearest
  truth point is a rim point is past the edge when it lies more than ``edge_tol`` truth
  spacings outward of it in the tangent plane, or farther than one spacing from it (a flange
  leaving the rim at an angle is off partly along the normal). ``n_vertices_beyond_edge`` / ``beyond_edge_area_pct`` report them;
* ``rms_normal_nm``: RMS of the error along the surface normal (out-of-plane);
* ``rms_inplane_nm``: RMS length of the error's in-plane (tangential) part, both in-plane
  components together (``rms_inplane_component_nm`` = that / sqrt 2, per component);
* ``rms_abs_nm``: RMS of the error of the magnitude, ``|u| - |u_true|``;
  ``rms_vector_nm``: RMS length of the error vector;
* ``worst_state_rel_err_pct``: the largest, over states, of the state's ``rms_abs_nm`` in per
  cent of its mean ``|u_true|``; ``states`` lists per-state figures and whether each meets
  ``max(2 % of mean |u_true|, 3 nm)``;
* ``sigma_coverage_pct``: share of error components (x, y, z) within the reported 1 sigma
  (68.3 % for an honest Gaussian sigma); ``sigma2_coverage_pct`` the same for 2 sigma (95.4 %).
* ``hard_regions`` (espi3d's own rig only): for the rim (lowest mm of the shell, grazing views),
  the stump and the rest (:func:`espi3d.rig.true_regions`), each region's ``area_mm2`` (of the
  vertices on the specimen), ``coverage_pct``, ``rms_vector_nm``, ``sigma_coverage_pct`` and
  ``sigma2_coverage_pct``, so that a figure that holds on most of the shell cannot hide a region
  where it does not.

Strain (:func:`evaluate_strain`, under ``"strain"`` when ``results/strain.h5`` exists), over the
vertices of the specimen's surface (as above) that have a strain, area-weighted, against the
rig's true strain (:func:`espi3d.rig.true_strain`, the field's surface gradient on the true
surface, projected on each vertex's stored basis):

* ``rms_max_err_ue`` / ``rms_min_err_ue``: RMS error of the max / min principal Green-Lagrange
  strain, microstrain; ``rms_true_max_ue``: RMS of the true max principal strain;
  ``max_err_pct_of_rms_true``: the first in per cent of the last;
* ``rms_direction_err_deg``: RMS angle between the measured and true max principal directions
  where the *true* principal strains differ by more than the measured sigma of their difference
  (``sqrt(sigma1^2 + sigma2^2)``; elsewhere the direction is not defined by the data);
  ``*_3sigma``: the same where they differ by more than 3 sigma, with ``direction_p95_3sigma_deg``
  and ``direction_within_10deg_3sigma_pct``;
* ``principal_sigma_coverage_pct`` / ``principal_sigma2_coverage_pct``: share of principal-strain
  errors within the stored 1 / 2 sigma;
* ``last_state`` repeats the figures of the last state with ``pass``: max-principal error at
  most 10 % of the RMS true max principal strain and RMS direction error (3 sigma) at most 10 deg;
  ``last_state_away_from_creases``: the same without the vertices within ``crease_band_mm`` (the
  gauge radius) of a crease of the true surface (:func:`crease_band`: the optic-nerve stump's
  base and rim, the limbus), where the true strain jumps and the displacement is measured at
  grazing views next to an occluding wall.
"""

from __future__ import annotations

import contextlib
import json
import logging
from pathlib import Path

import numpy as np

from .errors import StageError

__all__ = ["evaluate", "evaluate_strain", "interpolate_truth"]

log = logging.getLogger(__name__)


def _interpolation_weights(truth_points, truth_normals, points, k: int = 8):
    """Neighbours ``idx`` (N, k) and weights ``wts`` (N, k) of the local linear fit at ``points``:
    the fitted value is ``sum_k wts * u[idx]``; also the nearest truth normal and distance."""
    from scipy.spatial import cKDTree

    tree = cKDTree(truth_points)
    dist, idx = tree.query(points, k=k)
    n = truth_normals[idx[:, 0]]
    # tangent basis per point
    a = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    t1 = np.cross(n, a)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    off = truth_points[idx] - points[:, None, :]  # (N, k, 3)
    A = np.stack([np.ones(idx.shape), np.einsum("nkj,nj->nk", off, t1), np.einsum("nkj,nj->nk", off, t2)], axis=2)
    w = 1.0 / (dist + 1e-3)  # closer samples count more; mm
    AtW = A.transpose(0, 2, 1) * w[:, None, :]
    M = AtW @ A + 1e-9 * np.eye(3)
    coef0 = np.linalg.solve(M, np.eye(3)[None].repeat(len(points), 0))[:, 0, :]  # row of M^-1 for the constant
    wts = np.einsum("nj,njk->nk", coef0, AtW)  # (N, k): the fit's value at the point is sum wts * u
    return idx, wts, n, dist[:, 0]


def interpolate_truth(
    truth_points: np.ndarray, truth_normals: np.ndarray, truth_u: np.ndarray, points: np.ndarray,
    *, k: int = 8, max_dist_mm: float = 0.5,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Truth displacement at arbitrary surface points by a local linear fit in the tangent plane.

    Parameters
    ----------
    truth_points : (T, 3) ndarray
        Dense truth surface samples, mm.
    truth_normals : (T, 3) ndarray
        Their unit normals.
    truth_u : (S, T, 3) ndarray
        Their displacement per state, nm.
    points : (N, 3) ndarray
        Where to evaluate, mm.
    k : int, optional
        Neighbours used in the fit.
    max_dist_mm : float, optional
        Points farther than this from every truth point get NaN.

    Returns
    -------
    u : (S, N, 3) ndarray
        Interpolated truth displacement, nm.
    normals : (N, 3) ndarray
        Normal of the nearest truth point.
    dist_mm : (N,) ndarray
        Distance to the nearest truth point.
    """
    idx, wts, n, dist = _interpolation_weights(truth_points, truth_normals, points, k)
    u = np.stack([np.einsum("nk,nkc->nc", wts, ts[idx]) for ts in truth_u])
    u[:, dist > max_dist_mm] = np.nan
    return u, n, dist


def _rim_points(tree, truth_points: np.ndarray, truth_normals: np.ndarray, k: int = 12):
    """Rim of a sampled surface: (T,) bool and (T, 3) outward unit directions in the tangent plane.

    A truth point is on the rim when its ``k`` nearest neighbours, seen in its tangent plane,
    leave an angular gap wider than 150 deg (inside a sampled surface they surround it).
    """
    _, idx = tree.query(truth_points, k=k + 1)
    n = truth_normals
    off = truth_points[idx[:, 1:]] - truth_points[:, None, :]
    off -= np.einsum("tkj,tj->tk", off, n)[..., None] * n[:, None, :]
    a = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    t1 = np.cross(n, a)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    ang = np.sort(np.arctan2(np.einsum("tkj,tj->tk", off, t2), np.einsum("tkj,tj->tk", off, t1)), axis=1)
    gaps = np.diff(np.concatenate([ang, ang[:, :1] + 2 * np.pi], axis=1), axis=1)
    rim = gaps.max(axis=1) > np.deg2rad(150.0)
    out = -off.mean(axis=1)
    out /= np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)
    return rim, out


def _over_surface(truth_points: np.ndarray, truth_normals: np.ndarray, points: np.ndarray,
                  edge_tol: float = 0.5) -> np.ndarray:
    """(N,) bool: the point lies over the sampled truth surface, not past its edge (see module doc)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(truth_points)
    spacing = float(np.median(tree.query(truth_points[:: max(len(truth_points) // 20000, 1)], k=2)[0][:, 1]))
    rim, outward = _rim_points(tree, truth_points, truth_normals)
    dist, nearest = tree.query(points)
    past = np.einsum("ij,ij->i", points - truth_points[nearest], outward[nearest])
    # a surface leaving the rim at an angle (a clamp flange) is off partly along the normal, which
    # the outward offset does not see: next to the rim the vertex must also be within a spacing
    return ~(rim[nearest] & ((past > edge_tol * spacing) | (dist > spacing)))


@contextlib.contextmanager
def _open_h5(path: Path, datasets: tuple[str, ...], *, complete: bool = False):
    """An HDF5 input, open for reading; a truncated, damaged or incomplete file is a one-line StageError."""
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise StageError(f"unreadable or truncated HDF5 file ({' '.join(str(exc).split())})", path) from None
    try:
        missing = [d for d in datasets if not isinstance(f.get(d), h5py.Dataset)]
        if missing:
            raise StageError(f"incomplete or damaged: no readable dataset {', '.join(missing)}", path)
        if complete and f.attrs.get("complete") != 1:
            raise StageError("incomplete (not marked complete: the stage writing it did not finish; rerun it)", path)
        yield f
    except (OSError, RuntimeError, KeyError) as exc:  # h5py's errors on damaged metadata or data
        raise StageError(f"damaged HDF5 file ({' '.join(str(exc).split())})", path) from None
    finally:
        f.close()


def own_rig_json(truth_dir) -> Path | None:
    """``truth/rig.json`` when espi3d's rig wrote it, else None (absent, or another simulator's).

    Another simulator may leave a file of that name (docs/experiment-format.md makes it
    optional): it is ours when it says ``"simulator": "espi3d.rig"``, or, written before that
    key, when it holds a ``config`` table and no ``simulator``. A file that is not JSON cannot
    say whose it is and stays an error (:func:`_check_rig_json`).
    """
    import json

    p = Path(truth_dir) / "rig.json" if truth_dir is not None else None
    if p is None or not p.is_file():
        return None
    try:
        data = json.loads(p.read_text())
    except (ValueError, UnicodeDecodeError):
        return p
    if not isinstance(data, dict):
        return None
    sim = data.get("simulator")
    return p if sim == "espi3d.rig" or (sim is None and "config" in data) else None


def _check_rig_json(rig_json: Path) -> None:
    """A rig.json that is there must be usable: falling back to the sampled truth would change the figures."""
    from .rig.loading import _as_config

    try:
        _as_config(rig_json)
    except Exception as exc:  # JSON syntax, encoding, missing or ill-typed keys
        raise StageError(
            f"cannot rebuild the rig from it ({' '.join(str(exc).split())}); damaged or from another "
            "espi3d: remove it to evaluate against truth/displacement.h5 alone", rig_json
        ) from None


class _Truth:
    """The truth displacement at the reconstructed vertices, one state at a time (bounded memory).

    The rig's field is separable (a load factor per state times a field of the points), so it is
    evaluated once; a sampled truth (``truth/displacement.h5``) is interpolated state by state with
    weights computed once.
    """

    def __init__(self, exp, points: np.ndarray, n_states: int, edge_tol: float, max_dist_mm: float = 0.5):
        tdir = exp.truth_dir
        if tdir is None or not (Path(tdir) / "displacement.h5").is_file():
            raise StageError("no truth/displacement.h5: evaluate needs a simulated experiment", exp.root)
        self.path = Path(tdir) / "displacement.h5"
        with _open_h5(self.path, ("points_mm", "normals", "u_nm")) as f:
            tp = f["points_mm"][...]
            tn = f["normals"][...]
            if f["u_nm"].shape[0] != n_states:
                raise StageError(f"truth has {f['u_nm'].shape[0]} states, the results {n_states}", self.path)
        rig_json = own_rig_json(tdir)
        self.over = _over_surface(tp, tn, points, edge_tol)
        if rig_json is not None:
            from scipy.spatial import cKDTree

            from .rig.loading import true_field

            _check_rig_json(rig_json)
            self.dist, nearest = cKDTree(tp).query(points)
            self.normals = tn[nearest]
            self.load, self.base = true_field(rig_json, points)
            self.method = "espi3d.rig.true_displacement"
        else:
            self.idx, self.wts, self.normals, self.dist = _interpolation_weights(tp, tn, points)
            self.far = self.dist > max_dist_mm
            self.load = None
            self.method = "local linear fit on truth/displacement.h5"

    def state(self, s: int) -> np.ndarray:
        """(N, 3) float64 true displacement at state ``s``, nm."""
        if self.load is not None:
            return self.load[s] * self.base
        with _open_h5(self.path, ("u_nm",)) as f:
            ts = f["u_nm"][s].astype(np.float64)
        u = np.einsum("nk,nkc->nc", self.wts, ts[self.idx])
        u[self.far] = np.nan
        return u


def _rms(x, w=None) -> float:
    """RMS of the finite values of ``x``, weighted by ``w`` (same shape) when given."""
    x = np.asarray(x, dtype=np.float64)
    w = np.ones_like(x) if w is None else np.broadcast_to(np.asarray(w, dtype=np.float64), x.shape)
    f = np.isfinite(x)
    x, w = x[f], w[f]
    return float(np.sqrt(np.sum(w * x**2) / np.sum(w))) if x.size and np.sum(w) > 0 else float("nan")


class _Pooled:
    """Weighted sums over all deformed states, for the pooled RMS and shares (one state at a time)."""

    def __init__(self):
        self.sq: dict[str, float] = {}
        self.w: dict[str, float] = {}

    def add(self, key: str, x: np.ndarray, w: np.ndarray) -> None:
        x = np.asarray(x, np.float64)
        f = np.isfinite(x)
        self.sq[key] = self.sq.get(key, 0.0) + float(np.sum(w[f] * x[f] ** 2))
        self.w[key] = self.w.get(key, 0.0) + float(np.sum(w[f]))

    def rms(self, key: str) -> float:
        w = self.w.get(key, 0.0)
        return float(np.sqrt(self.sq[key] / w)) if w > 0 else float("nan")

    def share(self, key: str) -> float:
        """Weighted mean of an indicator added as ``x`` (x**2 == x for 0/1), in per cent."""
        w = self.w.get(key, 0.0)
        return float(100 * self.sq[key] / w) if w > 0 else float("nan")


def _median_of_positive(values, n_states: int, n_comp: int = 3) -> list[float]:
    """Exact median per component of ``values(s, c)`` (1-D, finite, >= 0) over all states.

    Two passes with memory bounded by one state: a histogram of the float32 bit patterns' top 16
    bits (monotonic for non-negative floats) finds the bins of the middle ranks, and the second
    pass keeps and sorts only the values in them.
    """
    hist = np.zeros((n_comp, 1 << 16), np.int64)
    for s in range(n_states):
        for c in range(n_comp):
            hist[c] += np.bincount(np.asarray(values(s, c), np.float32).view(np.uint32) >> 16, minlength=1 << 16)
    cum = np.cumsum(hist, axis=1)
    n = cum[:, -1]
    ranks = [((int(k) - 1) // 2, int(k) // 2) for k in n]
    bins = [[int(np.searchsorted(cum[c], r, side="right")) for r in ranks[c]] for c in range(n_comp)]
    picked: list[list[np.ndarray]] = [[] for _ in range(n_comp)]
    for s in range(n_states):
        for c in range(n_comp):
            if n[c]:
                x = np.asarray(values(s, c), np.float32)
                picked[c].append(x[np.isin(x.view(np.uint32) >> 16, bins[c])])
    out = []
    for c in range(n_comp):
        if not n[c]:
            out.append(float("nan"))
            continue
        sel = np.sort(np.concatenate(picked[c]))
        below = int(cum[c][bins[c][0] - 1]) if bins[c][0] > 0 else 0
        a, b = (float(sel[r - below]) for r in ranks[c])
        out.append((a + b) / 2)
    return out


def _region(exp, results_dir: Path, tsize, specimen=None) -> dict | None:
    """The specimen region's precision/recall by area against the rig's material labels
    (:func:`espi3d.shape.segment_eval.evaluate_region`), and the coverage over the true specimen
    and over the region; None where the results are not on the shape stage's mesh. Without the
    labels (``truth/scene.ply``: another simulator) the specimen is what lies on ``truth/shape.ply``.
    ``specimen`` is :func:`~espi3d.shape.segment_eval.true_specimen` of the results' vertices when
    already computed; the results' vertices are the mesh's when their counts agree."""
    mesh_ply = results_dir / "shape" / "mesh.ply"
    truth = Path(exp.truth_dir) if exp.truth_dir is not None else None
    if truth is None or not mesh_ply.is_file() or not any((truth / n).is_file() for n in ("scene.ply", "shape.ply")):
        return None
    from .io import read_ply
    from .shape.segment_eval import evaluate_region

    mesh = read_ply(mesh_ply)  # read once, for the check and the scores
    if len(mesh["vertices"]) != len(tsize):  # matched against another mesh (--shape-from truth)
        return None
    return evaluate_region(exp, results_dir, tuple_size=tsize, mesh=mesh, specimen=specimen)


def evaluate(exp, results_dir: Path | None = None, *, max_dist_mm: float = 0.5, edge_tol: float = 0.5,
             progress=None) -> dict:
    """Compare ``results/displacement.h5`` with the truth of a simulated experiment.

    The states are read one at a time, so the memory is a few per-vertex arrays whatever the
    length of the test.

    Parameters
    ----------
    exp : Experiment
        A simulated experiment (with ``truth/``).
    results_dir : Path, optional
        Folder holding ``displacement.h5`` (default ``exp.results_dir``).
    max_dist_mm : float, optional
        Vertices farther than this from the truth surface are left out of the error figures
        (their count is reported).
    edge_tol : float, optional
        Vertices whose 8 nearest truth points are centred more than this many truth spacings
        away in the tangent plane are past the specimen's edge (clamp, plate) and left out too.
    progress : callable, optional
        ``progress(fraction, message)`` after each state.

    Returns
    -------
    dict
        The figures defined in the module docstring (JSON-serialisable).
    """
    report = progress or (lambda frac, msg: None)
    results_dir = Path(results_dir) if results_dir else Path(exp.results_dir)
    path = results_dir / "displacement.h5"
    if not path.is_file():
        raise StageError("no displacement.h5 (run espi3d displacement first)", path)
    with _open_h5(path, ("points_mm", "u_nm", "sigma_nm", "tuple_size"), complete=True) as f:
        pts = f["points_mm"][...]
        n_s, n_p, _ = f["u_nm"].shape
        tsize = f["tuple_size"][...]
        areas = f["vertex_area_mm2"][...] if "vertex_area_mm2" in f else None
        consistency = json.loads(f.attrs.get("consistency_json", "{}"))
        truth = _Truth(exp, pts, n_s, edge_tol, max_dist_mm)
        near = (truth.dist <= max_dist_mm) & truth.over
        beyond = (truth.dist <= max_dist_mm) & ~truth.over
        specimen = None
        if exp.truth_dir is not None and (Path(exp.truth_dir) / "scene.ply").is_file():
            # the rig's material labels: the clamp where it meets the rim lies on the truth surface's
            # edge, within max_dist_mm, but is no specimen
            from .shape.segment_eval import true_specimen

            specimen = true_specimen(exp.truth_dir, pts)
            near &= specimen[0]
        # every figure is a surface integral: vertices weigh by their area, so that a mesh denser in
        # one region (Poisson's octree, a truth mesh sampled finer at the pole) does not tilt the means
        area_weighted = areas is not None and bool(np.all(np.isfinite(areas))) and areas.sum() > 0
        wv = np.asarray(areas, np.float64) if area_weighted else np.ones(n_p)
        pooled = _Pooled()
        regions = _hard_regions(exp, pts, near) if truth.load is not None else {}
        states = [{"state": 0, "reference": True}]
        measured = np.zeros(n_p, bool) if n_s > 1 else tsize >= 3
        for s in range(1, n_s):
            u = f["u_nm"][s].astype(np.float64)
            measured |= np.isfinite(u).all(axis=1)
            sg = f["sigma_nm"][s].astype(np.float64)
            ut = truth.state(s)
            states.append(_state_figures(s, u, sg, ut, truth.normals, near, wv, pooled))
            for name, mask in regions.items():
                _region_sums(name, u, sg, ut, mask, wv, pooled)
            report(0.6 * s / n_s, f"evaluate: state {s + 1}/{n_s}")
        # covered: a tuple and a displacement in some state, as the displacement stage counts it
        tsize = np.where(measured, tsize, 0)

        cache: dict = {}

        def sigma_values(s, c):
            if cache.get("s") != s:  # the components of a state are asked for one after the other
                ok = np.isfinite(f["u_nm"][s + 1]).all(axis=1) & near & np.isfinite(truth.state(s + 1)).all(axis=1)
                cache.update(s=s, ok=ok, sg=f["sigma_nm"][s + 1])
            sg = cache["sg"][:, c]
            return sg[cache["ok"] & np.isfinite(sg)]

        median_sigma = _median_of_positive(sigma_values, n_s - 1)
        report(0.8, "evaluate: strain" if (results_dir / "strain.h5").is_file() else "evaluate: done")

    res = _summary(path, truth, states, pooled, median_sigma, tsize, areas, near, beyond, area_weighted, n_s,
                   consistency)
    if regions:
        res["hard_regions"] = _region_figures(regions, pooled, tsize, wv)
    region = _region(exp, results_dir, tsize, specimen)
    if region is not None:
        res["region"] = region
    if (results_dir / "strain.h5").is_file():
        try:
            res["strain"] = evaluate_strain(exp, results_dir, max_dist_mm=max_dist_mm, edge_tol=edge_tol)
        except StageError as exc:  # no truth/rig.json (an older simulation): the displacement figures stand
            res["strain"] = {"error": str(exc)}
    return res


def _summary(path, truth, states, pooled, median_sigma, tsize, areas, near, beyond, area_weighted, n_s,
             consistency) -> dict:
    """The figures of :func:`evaluate` from its per-state figures and pooled sums."""
    n_p = len(tsize)
    from .matching import coverage

    # the reconstructed surface of the specimen: a mesh from the shape stage may also hold parts of
    # the target plate or the clamp, which are no part of the specimen's surface
    cov = coverage(tsize[near], None if areas is None else areas[near])
    covv = coverage(tsize[near])
    cov_all = coverage(tsize, areas)
    off_area = float(100 * areas[~near].sum() / areas.sum()) if areas is not None and areas.sum() > 0 else None
    deformed = [st for st in states if not st.get("reference")]
    res = {
        "results": str(path),
        "truth_method": truth.method,
        "states": states,
        "n_states": int(n_s),
        "n_vertices": int(n_p),
        "n_vertices_off_truth": int((~near).sum()),
        "n_vertices_beyond_edge": int(beyond.sum()),
        "beyond_edge_area_pct": (float(100 * areas[beyond].sum() / areas.sum())
                                 if areas is not None and areas.sum() > 0 else None),
        "coverage_weighting": "area",
        "error_weighting": "area" if area_weighted else "vertex",
        "coverage_pct": cov["coverage_pct"],
        "coverage_4_pct": cov["coverage_4_pct"],
        "coverage_3_pct": cov["coverage_3_pct"],
        "coverage_vertex_pct": covv["coverage_pct"],
        "coverage_4_vertex_pct": covv["coverage_4_pct"],
        "coverage_3_vertex_pct": covv["coverage_3_pct"],
        "coverage_all_pct": cov_all["coverage_pct"],
        "off_truth_area_pct": off_area,
        "rms_normal_nm": pooled.rms("normal"),
        "rms_inplane_nm": pooled.rms("inplane"),
        "rms_inplane_component_nm": pooled.rms("inplane") / np.sqrt(2.0),
        "rms_abs_nm": pooled.rms("abs"),
        "rms_vector_nm": pooled.rms("vector"),
        "rms_xyz_nm": [pooled.rms(f"xyz{c}") for c in range(3)],
        "worst_state_rel_err_pct": float(max([st["rel_err_pct"] for st in deformed
                                              if np.isfinite(st["rel_err_pct"])], default=0.0)),
        "all_states_within_limit": bool(all(st["pass"] for st in deformed)),
        "sigma_coverage_pct": pooled.share("within1"),
        "sigma2_coverage_pct": pooled.share("within2"),
        "median_sigma_nm": median_sigma,
        "consistency_ok": bool(consistency.get("ok", True)),
        "consistency_flags": consistency.get("flags", []),
    }
    return res


def _hard_regions(exp, points: np.ndarray, near: np.ndarray) -> dict:
    """The rig's rim, stump and rest masks (:func:`espi3d.rig.true_regions`) over the vertices ``near``."""
    from .rig import true_regions

    reg = true_regions(own_rig_json(exp.truth_dir), points)
    return {k: reg[k] & near for k in ("rim", "stump", "rest") if (reg[k] & near).any()}


def _region_sums(name: str, u, sg, ut, mask, wv, pooled: _Pooled) -> None:
    """One state's share of a region's pooled error and sigma sums (keys ``<name>:...``)."""
    err = u - ut
    m = np.isfinite(err).all(axis=1) & mask
    pooled.add(f"{name}:vector", np.linalg.norm(err[m], axis=1), wv[m])
    okc = m[:, None] & np.isfinite(sg)
    wc = np.broadcast_to(wv[:, None], sg.shape)[okc]
    pooled.add(f"{name}:within1", (np.abs(err) <= sg)[okc].astype(np.float64), wc)
    pooled.add(f"{name}:within2", (np.abs(err) <= 2 * sg)[okc].astype(np.float64), wc)


def _region_figures(regions: dict, pooled: _Pooled, tsize, wv) -> dict:
    """Per region: its area, the share measured, the RMS vector error and the 1- and 2-sigma shares."""
    out = {}
    for name, mask in regions.items():
        area = float(wv[mask].sum())
        out[name] = {
            "area_mm2": area,
            "coverage_pct": float(100 * wv[mask & (tsize >= 3)].sum() / area) if area > 0 else float("nan"),
            "rms_vector_nm": pooled.rms(f"{name}:vector") if f"{name}:vector" in pooled.w else float("nan"),
            "sigma_coverage_pct": pooled.share(f"{name}:within1") if f"{name}:within1" in pooled.w else float("nan"),
            "sigma2_coverage_pct": pooled.share(f"{name}:within2") if f"{name}:within2" in pooled.w else float("nan"),
        }
    return out


def _state_figures(s: int, u, sg, ut, nrm, near, wv, pooled: _Pooled) -> dict:
    """One deformed state's figures (and its share of the pooled sums): errors of u against the truth."""
    err = u - ut
    m = np.isfinite(err).all(axis=1) & near
    en = np.einsum("ni,ni->n", err, nrm)
    etn = np.linalg.norm(err - en[:, None] * nrm, axis=1)
    mag = np.linalg.norm(u, axis=1) - np.linalg.norm(ut, axis=1)
    vec = np.linalg.norm(err, axis=1)
    w = wv[m]
    for key, x in (("normal", en), ("inplane", etn), ("abs", mag), ("vector", vec),
                   *((f"xyz{c}", err[:, c]) for c in range(3))):
        pooled.add(key, x[m], w)
    okc = m[:, None] & np.isfinite(sg)
    wc = np.broadcast_to(wv[:, None], sg.shape)[okc]
    pooled.add("within1", (np.abs(err) <= sg)[okc].astype(np.float64), wc)
    pooled.add("within2", (np.abs(err) <= 2 * sg)[okc].astype(np.float64), wc)
    mean_true = (float(np.average(np.linalg.norm(ut[m], axis=1), weights=w))
                 if m.any() and w.sum() > 0 else float("nan"))
    rabs = _rms(mag[m], w)
    rel = 100 * rabs / mean_true if mean_true > 0 else float("nan")
    limit = max(0.02 * mean_true, 3.0) if np.isfinite(mean_true) else float("nan")
    return {
        "state": s,
        "covered_vertices": int(m.sum()),
        "mean_abs_true_nm": mean_true,
        "rms_abs_nm": rabs,
        "rms_vector_nm": _rms(vec[m], w),
        "rms_normal_nm": _rms(en[m], w),
        "rms_inplane_nm": _rms(etn[m], w),
        "rel_err_pct": rel,
        "limit_nm": limit,
        "pass": bool(rabs <= limit),
    }


def crease_band(truth_points: np.ndarray, truth_normals: np.ndarray, points: np.ndarray, band_mm: float,
                max_angle_deg: float = 10.0) -> np.ndarray:
    """(N,) bool: the point is within ``band_mm`` of a crease of the sampled truth surface.

    A truth point is on a crease when a truth point within ``band_mm`` has a normal more than
    ``max_angle_deg`` away from its own (the optic-nerve stump's base and rim, the limbus):
    there the true strain jumps and a gauge of that radius straddles two surfaces.
    """
    from scipy.spatial import cKDTree

    tree = cKDTree(truth_points)
    nb = tree.query_ball_point(truth_points, band_mm)
    cos_max = np.cos(np.radians(max_angle_deg))
    crease = np.array([np.min(truth_normals[ix] @ truth_normals[i]) < cos_max for i, ix in enumerate(nb)])
    if not crease.any():
        return np.zeros(len(points), dtype=bool)
    return cKDTree(truth_points[crease]).query(points, distance_upper_bound=band_mm)[0] <= band_mm


def evaluate_strain(exp, results_dir: Path | None = None, *, max_dist_mm: float = 0.5, edge_tol: float = 0.5,
                    max_err_pct: float = 10.0, max_direction_deg: float = 10.0) -> dict:
    """Compare ``results/strain.h5`` with the true strain of a simulated experiment.

    Reads the strain state by state (``u_nm`` is never read); the truth's surface gradient is
    computed once and scaled per state.

    Parameters
    ----------
    exp : Experiment
        A simulated experiment with ``truth/rig.json``.
    results_dir : Path, optional
        Folder with ``strain.h5`` and ``displacement.h5`` (default ``exp.results_dir``).
    max_dist_mm, edge_tol : float, optional
        As for :func:`evaluate`: vertices off or past the edge of the truth surface are left out.
    max_err_pct, max_direction_deg : float, optional
        The last state's pass limits (module docstring).

    Returns
    -------
    dict
        The strain figures of the module docstring, per state (``states``), over all deformed
        states, and for the last state (JSON-serialisable).
    """
    import h5py
    from scipy.spatial import cKDTree

    from .rig.loading import _as_config, load_factor, schedule
    from .rig.strain_truth import true_gradient
    from .strain.core import strain_from_components, strain_from_gradient, tensor_from_basis, tensor_to_basis

    results_dir = Path(results_dir) if results_dir else Path(exp.results_dir)
    spath = results_dir / "strain.h5"
    dpath = results_dir / "displacement.h5"
    if not spath.is_file():
        raise StageError("no strain.h5 (run espi3d strain first)", spath)
    tdir = exp.truth_dir
    rig_json = own_rig_json(tdir)
    if rig_json is None or not (Path(tdir) / "displacement.h5").is_file():
        raise StageError("no truth/rig.json of espi3d's rig: strain accuracy needs the rig's field", exp.root)
    with h5py.File(dpath, "r") as f:
        pts = f["points_mm"][...]
        areas = f["vertex_area_mm2"][...] if "vertex_area_mm2" in f else np.ones(len(pts))
    with h5py.File(Path(tdir) / "displacement.h5", "r") as f:
        tp, tn = f["points_mm"][...], f["normals"][...]
    near = (cKDTree(tp).query(pts)[0] <= max_dist_mm) & _over_surface(tp, tn, pts, edge_tol)
    cfg = _as_config(rig_json)
    Gu, bt, _, _ = true_gradient(cfg, pts)
    wv = np.where(np.isfinite(areas) & (areas > 0), areas, 0.0)

    # running weighted sums over the deformed states (the pooled arrays would be S x N)
    acc = dict.fromkeys(("emax", "emin", "tmax", "w", "ang1", "w1", "ang3", "w3", "cov", "cov2"), 0.0)
    states, away = [], {}
    with h5py.File(spath, "r") as f:
        basis = f["basis"][...].astype(np.float64)
        n_s = f["principal"].shape[0]
        gauge = float(f.attrs.get("gauge_mm", float("nan")))
        band = max(gauge, 0.25) if np.isfinite(gauge) else 0.5
        creased = crease_band(tp, tn, pts, band)
        _, iop = schedule(cfg)
        if len(iop) != n_s:
            raise StageError(f"truth has {len(iop)} states, strain.h5 {n_s}", spath)
        g = load_factor(cfg, iop)
        for s in range(1, n_s):
            t = strain_from_components(tensor_to_basis(tensor_from_basis(strain_from_gradient(g[s] * Gu, bt)["E"], bt),
                                                       basis), basis)
            arrays = _strain_errors(f, s, t, near, wv)
            row, m1, m3 = _strain_figures(s, *arrays, t, wv)
            if s == n_s - 1:
                away = _strain_figures(s, arrays[0] & ~creased, *arrays[1:], t, wv)[0]
            states.append(row)
            _accumulate(acc, arrays[0], m1, m3, arrays[1], arrays[5], arrays[6], t, wv, arrays[2])

    overall = _strain_overall(acc)
    last = dict(states[-1]) if states else {}
    for row in (last, away):
        if row:
            row["pass"] = bool(row["max_err_pct_of_rms_true"] <= max_err_pct
                               and not row["rms_direction_err_3sigma_deg"] > max_direction_deg)
    return {
        "strain": str(spath),
        "gauge_mm": gauge,
        "truth_method": "espi3d.rig.true_strain (surface gradient of the rig's field)",
        "weighting": "area",
        "states": states,
        "overall": overall,
        "last_state": last,
        "crease_band_mm": band,
        "crease_area_pct": float(100 * wv[near & creased].sum() / wv[near].sum()) if wv[near].sum() > 0 else None,
        "last_state_away_from_creases": away,
    }


def _angle_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.abs(np.sum(a * b, axis=1)), 0.0, 1.0)))


def _strain_errors(f, s: int, t: dict, near, wv):
    """One state's measured-minus-true principal strains and what the figures select them by."""
    pm = f["principal"][s].astype(np.float64)
    ps = f["principal_sigma"][s].astype(np.float64)
    if "direction_max" in f:  # a strain.h5 of an older stage
        dm = f["direction_max"][s].astype(np.float64)
    else:
        from .results import derive_strain

        dm = derive_strain(f["E"][s], f["basis"][...])["direction_max"].astype(np.float64)
    m = near & np.isfinite(pm).all(axis=1) & (wv > 0)
    err = pm - t["principal"]
    dsig = np.hypot(ps[:, 0], ps[:, 1])
    diff_t = t["principal"][:, 0] - t["principal"][:, 1]
    ang = _angle_deg(dm, t["direction_max"])
    within = (np.abs(err) <= ps).astype(np.float64)
    return m, err, ps, dsig, diff_t, ang, within


def _strain_figures(s, m, err, ps, dsig, diff_t, ang, within, t, wv):
    """The figures of one state over the vertices ``m``; also the 1- and 3-sigma direction masks."""
    def rms(x, mm):
        return _rms(x[mm], wv[mm]) if mm.any() else float("nan")

    m1 = m & (diff_t > dsig)
    m3 = m & (diff_t > 3 * dsig)
    a3 = ang[m3]
    row = {
        "state": s,
        "vertices": int(m.sum()),
        "rms_max_err_ue": 1e6 * rms(err[:, 0], m),
        "rms_min_err_ue": 1e6 * rms(err[:, 1], m),
        "rms_true_max_ue": 1e6 * rms(t["principal"][:, 0], m),
        "rms_true_min_ue": 1e6 * rms(t["principal"][:, 1], m),
        "median_principal_sigma_ue": [1e6 * float(np.median(ps[m, k])) if m.any() else float("nan")
                                      for k in range(2)],
        "rms_direction_err_deg": rms(ang, m1),
        "direction_area_pct": float(100 * wv[m1].sum() / wv[m].sum()) if m.any() else float("nan"),
        "rms_direction_err_3sigma_deg": rms(ang, m3),
        "direction_p95_3sigma_deg": float(np.percentile(a3, 95)) if a3.size else float("nan"),
        "direction_within_10deg_3sigma_pct": (float(100 * np.average(a3 <= 10.0, weights=wv[m3]))
                                             if a3.size else float("nan")),
        "direction_area_3sigma_pct": float(100 * wv[m3].sum() / wv[m].sum()) if m.any() else float("nan"),
        "principal_sigma_coverage_pct": (float(100 * np.average(within[m].mean(axis=1), weights=wv[m]))
                                         if m.any() else float("nan")),
        "principal_sigma2_coverage_pct": (float(100 * np.average((np.abs(err[m]) <= 2 * ps[m]).mean(axis=1),
                                                                 weights=wv[m])) if m.any() else float("nan")),
    }
    row["max_err_pct_of_rms_true"] = (100 * row["rms_max_err_ue"] / row["rms_true_max_ue"]
                                      if row["rms_true_max_ue"] > 0 else float("nan"))
    return row, m1, m3


def _accumulate(acc: dict, m, m1, m3, err, ang, within, t, wv, ps) -> None:
    """Running weighted sums over the deformed states (the pooled arrays would be S x N)."""
    acc["w"] += wv[m].sum()
    acc["emax"] += np.sum(wv[m] * err[m, 0] ** 2)
    acc["emin"] += np.sum(wv[m] * err[m, 1] ** 2)
    acc["tmax"] += np.sum(wv[m] * t["principal"][m, 0] ** 2)
    acc["cov"] += np.sum(wv[m] * within[m].mean(axis=1))
    acc["cov2"] += np.sum(wv[m] * (np.abs(err[m]) <= 2 * ps[m]).mean(axis=1))
    acc["w1"] += wv[m1].sum()
    acc["ang1"] += np.sum(wv[m1] * ang[m1] ** 2)
    acc["w3"] += wv[m3].sum()
    acc["ang3"] += np.sum(wv[m3] * ang[m3] ** 2)


def _strain_overall(acc: dict) -> dict:
    """The pooled figures over all deformed states."""
    def pooled(key, wkey, scale=1.0):
        return float(scale * np.sqrt(acc[key] / acc[wkey])) if acc[wkey] > 0 else float("nan")

    overall = {
        "rms_max_err_ue": pooled("emax", "w", 1e6),
        "rms_min_err_ue": pooled("emin", "w", 1e6),
        "rms_true_max_ue": pooled("tmax", "w", 1e6),
        "rms_direction_err_deg": pooled("ang1", "w1"),
        "rms_direction_err_3sigma_deg": pooled("ang3", "w3"),
        "principal_sigma_coverage_pct": float(100 * acc["cov"] / acc["w"]) if acc["w"] > 0 else float("nan"),
        "principal_sigma2_coverage_pct": float(100 * acc["cov2"] / acc["w"]) if acc["w"] > 0 else float("nan"),
    }
    overall["max_err_pct_of_rms_true"] = (100 * overall["rms_max_err_ue"] / overall["rms_true_max_ue"]
                                          if overall["rms_true_max_ue"] > 0 else float("nan"))
    return overall
