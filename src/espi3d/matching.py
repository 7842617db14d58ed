"""Matching function M of Eq. (5): each mesh vertex -> its pixel and phase in every camera.

For every vertex and camera the vertex is projected with Eq. (3) (:meth:`Camera.project`,
distortion included), kept if the camera really sees it (:mod:`espi3d.visibility`) with good
modulation, and its phase is sampled sub-pixel. Vertices matched in 3 or 4 cameras form the
3- and 4-tuples that Eq. (2) turns into a displacement.

Sampling never averages across a phase jump or a masked pixel: the four pixels around the
projected point are interpolated bilinearly only when all four are valid and differ by no more
than ``jump_rad`` from each other; with one of the four invalid, the plane through the other
three is used (same continuity test); otherwise the phase of the pixel that contains the point
is used when it is valid, and the vertex is rejected in that camera (for that state) when not.
The geometry (indices, weights) is computed once; a state costs one gather per camera.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
from numba import njit, prange

from . import __version__
from .camera import Camera, load_cameras
from .errors import StageError
from .experiment import toml_before_region
from .faults import require_space
from .io import atomic_path, read_ply
from .records import recorded
from .visibility import (MAX_VIEW_ANGLE_DEG, orient_normals, smooth_normals, vertex_areas, vertex_normals,
                         visible_vertices)

log = logging.getLogger(__name__)

__all__ = ["SamplingPlan", "sampling_plan", "sample_map", "sample_map_scaled", "Matching", "match_vertices", "coverage",
           "MatchingConfig", "MeshMatching", "match_mesh", "run_matching", "read_matching"]


@dataclass(frozen=True)
class SamplingPlan:
    """Precomputed bilinear sampling of one image at N points.

    Attributes
    ----------
    index : (N, 4) int64 ndarray
        Flat pixel indices of the 4 neighbours (row-major), clipped into the image.
    weight : (N, 4) float64 ndarray
        Bilinear weights (sum 1).
    in_bounds : (N, 4) bool ndarray
        The neighbour lies inside the image.
    nearest : (N,) int64 ndarray
        Flat index of the pixel that contains the point.
    inside : (N,) bool ndarray
        The point projects inside the image.
    shape : tuple of int
        ``(H, W)`` of the image.
    """

    index: np.ndarray
    weight: np.ndarray
    in_bounds: np.ndarray
    nearest: np.ndarray
    inside: np.ndarray
    shape: tuple[int, int]


def sampling_plan(xy: np.ndarray, shape: tuple[int, int]) -> SamplingPlan:
    """Bilinear sampling plan of an ``(H, W)`` image at pixel coordinates ``xy``.

    Parameters
    ----------
    xy : (N, 2) ndarray
        COLMAP pixel coordinates ``(x, y)``; the centre of pixel ``[r, c]`` is ``(c + .5, r + .5)``.
    shape : (int, int)
        ``(H, W)``.
    """
    h, w = int(shape[0]), int(shape[1])
    xy = np.asarray(xy, dtype=np.float64)
    finite = np.isfinite(xy).all(axis=1)
    x = np.where(finite, xy[:, 0], -10.0)
    y = np.where(finite, xy[:, 1], -10.0)
    inside = finite & (x >= 0) & (y >= 0) & (x < w) & (y < h)
    fr = y - 0.5
    fc = x - 0.5
    # the float -> int casts stay NumPy's (their result for out-of-range values is NumPy's)
    r0 = np.floor(fr).astype(np.int64)
    c0 = np.floor(fc).astype(np.int64)
    nr = np.floor(y).astype(np.int64)
    nc = np.floor(x).astype(np.int64)
    n = len(x)
    index = np.empty((n, 4), dtype=np.int64)
    weight = np.empty((n, 4))
    in_bounds = np.empty((n, 4), dtype=bool)
    nearest = np.empty(n, dtype=np.int64)
    _plan_kernel(fr, fc, r0, c0, nr, nc, inside, h, w, index, weight, in_bounds, nearest)
    return SamplingPlan(index, weight, in_bounds, nearest, inside, (h, w))


@njit(cache=True, nogil=True, parallel=True)
def _plan_kernel(fr, fc, r0, c0, nr, nc, inside, h, w, index, weight, in_bounds, nearest):  # pragma: no cover
    # corners (r0, c0), (r0, c0+1), (r0+1, c0), (r0+1, c0+1); bilinear weights of the corners
    for i in prange(len(fr)):
        tr = fr[i] - np.float64(r0[i])
        tc = fc[i] - np.float64(c0[i])
        weight[i, 0] = (1 - tr) * (1 - tc)
        weight[i, 1] = (1 - tr) * tc
        weight[i, 2] = tr * (1 - tc)
        weight[i, 3] = tr * tc
        for j in range(4):
            r = r0[i] + j // 2
            c = c0[i] + j % 2
            in_bounds[i, j] = r >= 0 and r < h and c >= 0 and c < w and inside[i]
            index[i, j] = min(max(r, 0), h - 1) * w + min(max(c, 0), w - 1)
        nearest[i] = min(max(nr[i], 0), h - 1) * w + min(max(nc[i], 0), w - 1)


def _flat_inputs(values: np.ndarray, plan: SamplingPlan, valid: np.ndarray | None):
    """(flat map, flat uint8 mask, has mask) for the sampling kernels; checks the map's shape."""
    if values.shape != plan.shape:
        raise ValueError(f"map of shape {values.shape} sampled with a plan for {plan.shape}")
    flat = np.ascontiguousarray(values).reshape(-1)
    if valid is None:
        return flat, np.ones(1, dtype=np.uint8), False
    valid = np.asarray(valid)
    if valid.dtype == bool:
        return flat, np.ascontiguousarray(valid).reshape(-1).view(np.uint8), True
    if valid.dtype == np.uint8:
        # any non-zero byte is valid, as the kernels test it
        return flat, np.ascontiguousarray(valid).reshape(-1), True
    return flat, (np.ascontiguousarray(valid).reshape(-1) != 0).view(np.uint8), True


def sample_map(
    values: np.ndarray,
    plan: SamplingPlan,
    valid: np.ndarray | None = None,
    *,
    jump_rad: float | None = np.pi,
) -> np.ndarray:
    """Sample an image at the plan's points without interpolating across jumps or masked pixels.

    Parameters
    ----------
    values : (H, W) ndarray
        The map (e.g. unwrapped phase, rad). Non-finite pixels count as invalid.
    plan : SamplingPlan
        From :func:`sampling_plan` for this image size.
    valid : (H, W) bool ndarray, optional
        Pixel mask (True = valid).
    jump_rad : float or None, optional
        Largest spread of the 4 neighbours that is still interpolated; None never checks.

    Returns
    -------
    (N,) float64 ndarray
        Bilinear value where the 4 neighbours are valid and continuous, the plane through 3 of
        them where one is invalid, else the value of the pixel containing the point if valid,
        else NaN.
    """
    flat, vflat, has_valid = _flat_inputs(values, plan, valid)
    out = np.empty(len(plan.nearest))
    _sample(flat, vflat, has_valid, plan.index, plan.weight, plan.in_bounds, plan.nearest, plan.inside,
            np.inf if jump_rad is None else float(jump_rad), out)
    return out


@njit(cache=True, nogil=True, inline="always")
def _sample_point(flat, valid, has_valid, index, weight, in_bounds, nearest, inside, jump, i):  # pragma: no cover
    # corners 0:(r0, c0) 1:(r0, c0+1) 2:(r0+1, c0) 3:(r0+1, c0+1)
    if not inside[i]:
        return np.nan
    v0 = v1 = v2 = v3 = 0.0
    cnt = 0
    lo = np.inf
    hi = -np.inf
    miss = -1
    for j in range(4):
        x = np.float64(flat[index[i, j]])
        good = in_bounds[i, j] and np.isfinite(x)
        if has_valid and good:
            good = valid[index[i, j]] != 0
        if j == 0:
            v0 = x
        elif j == 1:
            v1 = x
        elif j == 2:
            v2 = x
        else:
            v3 = x
        if good:
            cnt += 1
            lo = min(lo, x)
            hi = max(hi, x)
        else:
            miss = j
    if cnt == 4 and hi - lo <= jump:
        return weight[i, 0] * v0 + weight[i, 1] * v1 + weight[i, 2] * v2 + weight[i, 3] * v3
    if cnt == 3 and hi - lo <= jump:
        # plane through the three valid corners: exact for a linear phase
        opp = 3 - miss
        ro = opp // 2
        co = opp % 2
        vs = (v0, v1, v2, v3)
        vo = vs[opp]
        v_col = vs[ro * 2 + (1 - co)]
        v_row = vs[(1 - ro) * 2 + co]
        tc = weight[i, 1] + weight[i, 3]
        tr = weight[i, 2] + weight[i, 3]
        return vo + (tc - co) / (1 - 2 * co) * (v_col - vo) + (tr - ro) / (1 - 2 * ro) * (v_row - vo)
    x = np.float64(flat[nearest[i]])
    good = np.isfinite(x)
    if has_valid and good:
        good = valid[nearest[i]] != 0
    return x if good else np.nan


@njit(cache=True, nogil=True, parallel=True)
def _sample(flat, valid, has_valid, index, weight, in_bounds, nearest, inside, jump, out):  # pragma: no cover
    # points are independent: the parallel loop gives the serial loop's numbers
    for i in prange(out.shape[0]):
        out[i] = _sample_point(flat, valid, has_valid, index, weight, in_bounds, nearest, inside, jump, i)


@njit(cache=True, nogil=True, parallel=True)
def _sample_scaled(flat, valid, has_valid, index, weight, in_bounds, nearest, inside, jump, use, scale,
                   out):  # pragma: no cover
    # out[i] = sample * scale where use[i], else NaN (one camera's path-length changes of a state)
    for i in prange(out.shape[0]):
        if use[i]:
            out[i] = _sample_point(flat, valid, has_valid, index, weight, in_bounds, nearest, inside, jump, i) * scale
        else:
            out[i] = np.nan


def sample_map_scaled(values: np.ndarray, plan: SamplingPlan, valid: np.ndarray | None, use: np.ndarray,
                      scale: float, out: np.ndarray, *, jump_rad: float | None = np.pi) -> np.ndarray:
    """``np.where(use, sample_map(values, plan, valid, jump_rad=jump_rad) * scale, nan)`` written into ``out``.

    One pass over the points, no temporaries (the displacement stage's per-state sampling).

    Parameters
    ----------
    values, plan, valid, jump_rad
        As in :func:`sample_map`.
    use : (N,) bool ndarray
        Points to sample (the others get NaN).
    scale : float
        Factor on the sampled values (e.g. rad -> nm).
    out : (N,) float64 ndarray
        Filled in place and returned.
    """
    flat, vflat, has_valid = _flat_inputs(values, plan, valid)
    _sample_scaled(flat, vflat, has_valid, plan.index, plan.weight, plan.in_bounds, plan.nearest, plan.inside,
                   np.inf if jump_rad is None else float(jump_rad), np.ascontiguousarray(use, dtype=np.bool_),
                   float(scale), out)
    return out


@dataclass(frozen=True)
class Matching:
    """The matching function M (Eq. 5) evaluated on a mesh, for K cameras and N vertices.

    Attributes
    ----------
    camera_names : list of str
    xy : (K, N, 2) ndarray
        Pixel coordinates of every vertex in every camera (COLMAP convention).
    visible : (K, N) bool ndarray
        Seen by the camera (depth test + grazing limit, inside the image).
    cos_view : (K, N) ndarray
        Cosine of the angle between normal and view ray.
    modulation : (K, N) ndarray
        Fringe modulation at the vertex (NaN where not seen).
    matched : (K, N) bool ndarray
        Seen with modulation above the threshold: the phase of this camera enters the tuple.
    plans : list of SamplingPlan
        Per camera, the sampling plan of the vertices' pixels.
    """

    camera_names: list[str]
    xy: np.ndarray
    visible: np.ndarray
    cos_view: np.ndarray
    modulation: np.ndarray
    matched: np.ndarray
    plans: list[SamplingPlan]

    @property
    def tuple_size(self) -> np.ndarray:
        """(N,) uint8: number of cameras whose phase enters the vertex's tuple."""
        return self.matched.sum(axis=0).astype(np.uint8)


def match_vertices(
    cameras: list[Camera],
    vertices: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray,
    modulation_maps: list[np.ndarray] | None = None,
    *,
    min_modulation: float = 0.05,
    max_view_angle_deg: float = MAX_VIEW_ANGLE_DEG,
    depth_tol_px: float = 2.0,
    border_px: float = 1.0,
    occlusion_margin_px: float = 0.0,
    progress: Callable[[float, str], None] | None = None,
) -> Matching:
    """Evaluate the matching function M (Eq. 5) on a mesh.

    Parameters
    ----------
    cameras : list of Camera
        The measuring cameras, in the experiment's order.
    vertices, faces, normals
        The mesh (mm, world frame) and its outward unit vertex normals.
    modulation_maps : list of (H, W) ndarray, optional
        Per camera, the fringe modulation (0..1) of the reference state; None treats it as 1.
    min_modulation : float, optional
        A camera's phase enters a vertex's tuple only where the modulation is at least this.
    max_view_angle_deg, depth_tol_px, border_px, occlusion_margin_px
        Passed to :func:`espi3d.visibility.visible_vertices`.
    progress : callable, optional
        ``progress(fraction, message)`` after each camera.
    """
    k = len(cameras)
    n = len(vertices)
    xy = np.empty((k, n, 2))
    vis = np.zeros((k, n), dtype=bool)
    cosv = np.empty((k, n))
    mod = np.full((k, n), np.nan)
    plans = []
    for j, cam in enumerate(cameras):
        vis[j], xy[j], cosv[j] = visible_vertices(
            cam, vertices, faces, normals,
            max_view_angle_deg=max_view_angle_deg, depth_tol_px=depth_tol_px, border_px=border_px,
            occlusion_margin_px=occlusion_margin_px,
        )
        plan = sampling_plan(xy[j], (cam.height, cam.width))
        plans.append(plan)
        if modulation_maps is None:
            mod[j] = np.where(vis[j], 1.0, np.nan)
        else:
            m = np.asarray(modulation_maps[j])
            if m.shape != (cam.height, cam.width):
                raise ValueError(
                    f"modulation map of camera {cam.name} is {m.shape}, camera is {(cam.height, cam.width)}"
                )
            mod[j] = np.where(vis[j], sample_map(m, plan, jump_rad=None), np.nan)
        if progress is not None:
            progress((j + 1) / k, f"camera {cam.name} matched")
    with np.errstate(invalid="ignore"):
        matched = vis & (mod >= min_modulation)
    return Matching([c.name for c in cameras], xy, vis, cosv, mod, matched, plans)


def coverage(tuple_size: np.ndarray, areas: np.ndarray | None = None) -> dict[str, float]:
    """Coverage figures of the paper (Sec. 3.2), in per cent of the surface.

    Parameters
    ----------
    tuple_size : (N,) int ndarray
        Cameras per vertex tuple.
    areas : (N,) ndarray, optional
        Surface area of each vertex (:func:`espi3d.visibility.vertex_areas`); None counts
        vertices (vertex share instead of area share).

    Returns
    -------
    dict
        ``coverage_pct`` (3- or more-tuples), ``coverage_4_pct`` (4 or more), ``coverage_3_pct``
        (exactly 3), ``weighting`` ("area" or "vertex").
    """
    t = np.asarray(tuple_size)
    w = np.ones(len(t)) if areas is None else np.asarray(areas, dtype=np.float64)
    tot = w.sum()
    if tot <= 0:
        return {"coverage_pct": 0.0, "coverage_4_pct": 0.0, "coverage_3_pct": 0.0,
                "weighting": "vertex" if areas is None else "area"}
    return {
        "coverage_pct": float(100 * w[t >= 3].sum() / tot),
        "coverage_4_pct": float(100 * w[t >= 4].sum() / tot),
        "coverage_3_pct": float(100 * w[t == 3].sum() / tot),
        "weighting": "vertex" if areas is None else "area",
    }


# --- stage ------------------------------------------------------------------------------------


@dataclass(frozen=True)
class MatchingConfig:
    """Options of the matching stage (Eq. 5): which camera sees which vertex, where, how well."""

    tuple_min_modulation: float = 0.05
    """A camera's phase enters a vertex's tuple only where the reference modulation B/A is at least
    this (the phase stage's ``min_modulation`` masks pixels; this selects cameras per vertex)."""
    max_view_angle_deg: float = MAX_VIEW_ANGLE_DEG
    """Grazing limit: largest angle between the vertex normal and the ray to the camera, deg."""
    normal_smoothing: int = 10
    """1-ring averaging passes on the vertex normals before the grazing test (rough meshes)."""
    depth_tol_px: float = 2.0
    """Visibility depth tolerance, in pixel footprints (x (1 + tan view angle))."""
    border_px: float = 1.0
    """Vertices closer than this to the image border are not matched."""
    occlusion_margin_px: float = 3.0
    """Vertices within this many pixels of an occluding contour are not matched in that camera
    (about half the phase filter's window, over which the filter mixes the occluder's phase in)."""
    min_coverage_pct: float = 50.0
    """Warn when less of the surface than this has a tuple of 3 or more cameras."""


@dataclass(frozen=True)
class MeshMatching:
    """The matching function on a mesh, with what the displacement stage needs of the mesh.

    Attributes
    ----------
    vertices : (N, 3) ndarray
        mm, world frame.
    faces : (M, 3) int ndarray
    normals : (N, 3) ndarray
        Smoothed outward unit normals (towards the cameras).
    areas : (N,) ndarray
        Vertex areas, mm^2 (a third of each adjacent triangle).
    matching : Matching
    cameras : list of Camera
    coverage, coverage_vertex : dict
        :func:`coverage` by area and by vertex count.
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    areas: np.ndarray
    matching: Matching
    cameras: list[Camera]
    coverage: dict
    coverage_vertex: dict


def match_mesh(cameras: list[Camera], vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None,
               modulation_maps: list[np.ndarray] | None, config: MatchingConfig = MatchingConfig(),
               progress: Callable[[float, str], None] | None = None) -> MeshMatching:
    """Orient and smooth the normals, then evaluate the matching function (Eq. 5) on the mesh.

    ``normals`` are the mesh's own (None: area-weighted from the faces).
    """
    if normals is None or not np.all(np.isfinite(normals)):
        normals = vertex_normals(vertices, faces)
    else:
        normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    normals = orient_normals(smooth_normals(normals, faces, config.normal_smoothing), vertices, cameras)
    match = match_vertices(cameras, vertices, faces, normals, modulation_maps,
                           min_modulation=config.tuple_min_modulation, max_view_angle_deg=config.max_view_angle_deg,
                           depth_tol_px=config.depth_tol_px, border_px=config.border_px,
                           occlusion_margin_px=config.occlusion_margin_px, progress=progress)
    areas = vertex_areas(vertices, faces)
    return MeshMatching(vertices, faces, normals, areas, match, list(cameras),
                        coverage(match.tuple_size, areas), coverage(match.tuple_size))


def shape_files(results_dir: Path, cameras_json=None, mesh_ply=None, phase_dir=None) -> tuple[Path, Path, Path]:
    """The cameras, mesh and phase folder a stage reads (defaults: those of ``results_dir``)."""
    results_dir = Path(results_dir)
    return (Path(cameras_json) if cameras_json else results_dir / "cameras.json",
            Path(mesh_ply) if mesh_ply else results_dir / "shape" / "mesh.ply",
            Path(phase_dir) if phase_dir else results_dir / "phase")


def shape_source(exp, shape_from: str = "results") -> dict[str, Path]:
    """The cameras and mesh to match against: the shape stage's (``{}``: the defaults) or ``truth/``'s."""
    if shape_from not in ("results", "truth"):
        raise ValueError(f"shape_from must be 'results' or 'truth', got {shape_from!r}")
    if shape_from == "results":
        return {}
    if exp.truth_dir is None:
        raise StageError("--shape-from truth needs a simulated experiment with truth/", exp.root)
    return {"cameras_json": Path(exp.truth_dir) / "cameras.json", "mesh_ply": Path(exp.truth_dir) / "shape.ply"}


def matching_inputs(exp, results_dir: Path, *, cameras_json=None, mesh_ply=None, phase_dir=None) -> list[Path]:
    """experiment.toml (less [shell]), the cameras, the mesh and the phase files (their modulation maps)."""
    cams, mesh, phase = shape_files(results_dir, cameras_json, mesh_ply, phase_dir)
    return [toml_before_region(exp), cams, mesh] + [phase / f"{c}.h5" for c in exp.camera_names]


def matching_outputs(exp, results_dir: Path, **_files) -> list[Path]:
    """``results/matching.h5``."""
    return [Path(results_dir) / "matching.h5"]


def load_measuring_cameras(exp, cameras_json: Path) -> list[Camera]:
    """The experiment's cameras, in its order, from ``cameras_json`` (sizes checked)."""
    names = list(exp.camera_names)
    if len(names) < 3:
        raise StageError(f"the experiment has {len(names)} camera(s); Eq. (2) needs at least 3 for 3D displacement",
                         getattr(exp, "root", None))
    all_cams = load_cameras(cameras_json)
    missing = [n for n in names if n not in all_cams]
    if missing:
        raise StageError(f"no camera {', '.join(missing)} in cameras.json (has {sorted(all_cams)})", cameras_json)
    cameras = [all_cams[n] for n in names]
    for cam, spec in zip(cameras, exp.cameras):
        if (cam.width, cam.height) != (spec.width_px, spec.height_px):
            raise StageError(f"camera {cam.name} is {cam.width}x{cam.height} px in cameras.json but "
                             f"{spec.width_px}x{spec.height_px} in experiment.toml", cameras_json)
    return cameras


def open_phase_files(exp, phase_dir: Path, cameras: list[Camera]) -> list[tuple[Path, object]]:
    """Open every camera's phase file (``h5py.File``), checked against the cameras and the experiment.

    The caller closes the files. Raises :class:`StageError` naming the file on any mismatch.
    """
    import h5py

    heads = []
    try:
        for cam in cameras:
            heads.append(_open_phase_file(exp, Path(phase_dir) / f"{cam.name}.h5", cam, h5py))
    except BaseException:
        for _, f in heads:
            f.close()
        raise
    return heads


def _open_phase_file(exp, path: Path, cam: Camera, h5py):
    if not path.is_file():
        raise StageError(f"phase file of camera {cam.name} not found (run the phase stage first)", path)
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise StageError(f"not a readable HDF5 phase file: {exc}", path) from None
    from .phase.mapstore import map_shape

    problem = None
    for key in ("phase_rad", "modulation", "noise_rad"):
        if key not in f and not (key == "phase_rad" and "phase_q" in f):  # float32 or int16 maps
            problem = f"phase file has no dataset {key!r}"
            break
    else:
        s, h, w = map_shape(f)
        if int(f.attrs.get("complete", 0)) != 1:
            problem = "phase file is incomplete (attribute complete != 1); rerun the phase stage"
        elif (h, w) != (cam.height, cam.width):
            problem = (f"phase maps are {h}x{w} (HxW) but camera {cam.name} is {cam.height}x{cam.width} in "
                       "cameras.json")
        elif s != exp.n_states:
            problem = f"phase file has {s} states, the experiment has {exp.n_states}"
    if problem:
        f.close()
        raise StageError(problem, path)
    return path, f


def read_mesh(mesh_ply: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(vertices, faces, normals or None) of a triangle mesh PLY."""
    mesh = read_ply(mesh_ply)
    faces = mesh.get("faces")
    if faces is None or len(faces) == 0:
        raise StageError("mesh has no faces; visibility needs a triangle mesh", mesh_ply)
    return mesh["vertices"], faces, mesh.get("normals")


@recorded("matching", inputs=matching_inputs, outputs=matching_outputs)
def run_matching(exp, out_dir: Path, config: MatchingConfig = MatchingConfig(), *, overwrite: bool = False,
                 progress: Callable[[float, str], None] | None = None, cameras_json=None, mesh_ply=None,
                 phase_dir=None) -> Path:
    """Matching function (Eq. 5) of every mesh vertex in every camera -> ``results/matching.h5``.

    Parameters
    ----------
    exp : Experiment
    out_dir : Path
        The results folder.
    config : MatchingConfig, optional
    overwrite : bool, optional
        Recompute when a complete output made with these options and files exists.
    progress : callable, optional
        ``progress(fraction, message)``.
    cameras_json, mesh_ply, phase_dir : Path, optional
        Default: those of the results folder (``truth/`` files to check the chain on the rig).

    Returns
    -------
    Path
        ``matching.h5``: ``points_mm`` (N, 3) f8, ``faces`` (M, 3) i4, ``normals`` (N, 3) f8 (smoothed,
        outward), ``vertex_area_mm2`` (N,), ``visible``/``matched`` (K, N) u1, ``pixels_xy`` (K, N, 2) f8,
        ``cos_view`` (K, N) f4, ``modulation`` (K, N) f8, ``tuple_size`` (N,) u1; attributes
        ``camera_names``, ``cameras_json`` (each camera's schema), ``coverage_json``, ``sources_json``,
        ``config_json``, ``complete``.
    """
    out_dir = Path(out_dir)
    out_path = out_dir / "matching.h5"
    cameras_json, mesh_ply, phase_dir = shape_files(out_dir, cameras_json, mesh_ply, phase_dir)
    sources = matching_sources(exp, out_dir, cameras_json, mesh_ply, phase_dir)
    if not overwrite and matching_is_for(out_path, sources, asdict(config)):
        log.info("%s is current; kept", out_path)
        return out_path
    report = progress or (lambda frac, msg: None)
    cameras = load_measuring_cameras(exp, cameras_json)
    verts, faces, normals = read_mesh(mesh_ply)
    heads = open_phase_files(exp, phase_dir, cameras)
    try:
        modulation = [np.asarray(f["modulation"][...], dtype=np.float32) for _, f in heads]
    finally:
        for _, f in heads:
            f.close()
    report(0.05, "visibility and matching")
    mm = match_mesh(cameras, verts, faces, normals, modulation, config,
                    progress=lambda f, m: report(0.05 + 0.9 * f, m))
    for j, cam in enumerate(cameras):
        if not mm.matching.visible[j].any():
            raise StageError(f"camera {cam.name} sees none of the {len(verts)} mesh vertices (wrong pose, camera "
                             "order or mesh frame?)", cameras_json)
        log.info("camera %s sees %.1f%% of the vertices (%.1f%% with good modulation)",
                 cam.name, 100 * mm.matching.visible[j].mean(), 100 * mm.matching.matched[j].mean())
    if mm.coverage["coverage_pct"] < config.min_coverage_pct:
        log.warning("only %.1f%% of the surface is seen by 3 or more cameras", mm.coverage["coverage_pct"])
    require_space(out_dir, len(verts) * (56 + len(cameras) * 38), "matching.h5")
    write_matching(out_path, mm, sources, asdict(config))
    report(1.0, "matching done")
    return out_path


def matching_sources(exp, results_dir: Path, cameras_json: Path, mesh_ply: Path, phase_dir: Path) -> dict:
    """Identities of the files a matching was made from (to tell whether it is theirs)."""
    from .records import identities

    roots = {"results": Path(results_dir), "experiment": Path(exp.root)}
    files = [cameras_json, mesh_ply] + [Path(phase_dir) / f"{c}.h5" for c in exp.camera_names]
    return {"files": identities([p for p in files if p.exists()], roots),
            "names": {"cameras_json": str(cameras_json), "mesh_ply": str(mesh_ply), "phase_dir": str(phase_dir)}}


def matching_is_for(path: Path, sources: dict, config: dict | None = None) -> bool:
    """True when ``path`` is a complete matching made from ``sources`` (and with ``config``, if given)."""
    import h5py

    if not Path(path).is_file():
        return False
    try:
        with h5py.File(path, "r") as f:
            if int(f.attrs.get("complete", 0)) != 1:
                return False
            same = json.loads(f.attrs.get("sources_json", "{}")).get("files") == sources["files"]
            if config is not None:
                same = same and json.loads(f.attrs.get("config_json", "null")) == config
            return bool(same)
    except (OSError, ValueError):
        return False


def write_matching(out_path: Path, mm: MeshMatching, sources: dict, config: dict) -> Path:
    """Write a :class:`MeshMatching` to ``matching.h5`` atomically."""
    import h5py

    m = mm.matching
    with atomic_path(out_path, suffix=".h5") as tmp:
        with h5py.File(tmp, "w") as out:
            out["points_mm"] = mm.vertices
            out["faces"] = np.asarray(mm.faces, dtype=np.int32)
            out["normals"] = mm.normals
            out["vertex_area_mm2"] = mm.areas
            out["visible"] = m.visible.astype(np.uint8)
            out["matched"] = m.matched.astype(np.uint8)
            out["pixels_xy"] = m.xy
            out["cos_view"] = m.cos_view.astype(np.float32)
            out["modulation"] = m.modulation
            out["tuple_size"] = m.tuple_size
            out.attrs["camera_names"] = json.dumps(m.camera_names)
            out.attrs["cameras_json"] = json.dumps({c.name: c.to_dict() for c in mm.cameras})
            out.attrs["coverage_json"] = json.dumps({"area": mm.coverage, "vertex": mm.coverage_vertex})
            out.attrs["sources_json"] = json.dumps(sources)
            out.attrs["config_json"] = json.dumps(config)
            out.attrs["units_json"] = json.dumps({"points_mm": "mm", "vertex_area_mm2": "mm^2", "pixels_xy": "px"})
            out.attrs["version"] = __version__
            out.attrs["complete"] = 1
    return out_path


def read_matching(path: Path) -> MeshMatching:
    """A :class:`MeshMatching` from ``matching.h5`` (sampling plans rebuilt from the pixels)."""
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise StageError(f"not a readable matching file: {exc}", path) from None
    with f:
        if int(f.attrs.get("complete", 0)) != 1:
            raise StageError("matching file is incomplete; rerun espi3d match", path)
        names = json.loads(f.attrs["camera_names"])
        cams_d = json.loads(f.attrs["cameras_json"])
        cameras = [Camera.from_dict(n, cams_d[n]) for n in names]
        xy = f["pixels_xy"][...]
        plans = [sampling_plan(xy[j], (c.height, c.width)) for j, c in enumerate(cameras)]
        match = Matching(names, xy, f["visible"][...] > 0, f["cos_view"][...].astype(np.float64),
                         f["modulation"][...], f["matched"][...] > 0, plans)
        cov = json.loads(f.attrs["coverage_json"])
        return MeshMatching(f["points_mm"][...], f["faces"][...].astype(np.int64), f["normals"][...],
                            f["vertex_area_mm2"][...], match, cameras, cov["area"], cov["vertex"])
