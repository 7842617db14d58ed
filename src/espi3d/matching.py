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

from dataclasses import dataclass

import numpy as np
from numba import njit

from .camera import Camera
from .visibility import MAX_VIEW_ANGLE_DEG, visible_vertices

__all__ = ["SamplingPlan", "sampling_plan", "sample_map", "Matching", "match_vertices", "coverage"]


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
    r0 = np.floor(fr).astype(np.int64)
    c0 = np.floor(fc).astype(np.int64)
    tr = fr - r0
    tc = fc - c0
    rows = np.stack([r0, r0, r0 + 1, r0 + 1], axis=1)
    cols = np.stack([c0, c0 + 1, c0, c0 + 1], axis=1)
    weight = np.stack([(1 - tr) * (1 - tc), (1 - tr) * tc, tr * (1 - tc), tr * tc], axis=1)
    in_bounds = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w) & inside[:, None]
    index = np.clip(rows, 0, h - 1) * w + np.clip(cols, 0, w - 1)
    nr = np.clip(np.floor(y).astype(np.int64), 0, h - 1)
    nc = np.clip(np.floor(x).astype(np.int64), 0, w - 1)
    return SamplingPlan(index, weight, in_bounds, nr * w + nc, inside, (h, w))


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
    if values.shape != plan.shape:
        raise ValueError(f"map of shape {values.shape} sampled with a plan for {plan.shape}")
    flat = np.ascontiguousarray(values).reshape(-1)
    if valid is None:
        vflat = np.ones(1, dtype=np.uint8)
        has_valid = False
    else:
        vflat = np.ascontiguousarray(valid).reshape(-1).view(np.uint8) if np.asarray(valid).dtype == bool \
            else (np.ascontiguousarray(valid).reshape(-1) != 0).view(np.uint8)
        has_valid = True
    out = np.empty(len(plan.nearest))
    _sample(flat, vflat, has_valid, plan.index, plan.weight, plan.in_bounds, plan.nearest, plan.inside,
            np.inf if jump_rad is None else float(jump_rad), out)
    return out


@njit(cache=True, nogil=True)
def _sample(flat, valid, has_valid, index, weight, in_bounds, nearest, inside, jump, out):  # pragma: no cover
    # corners 0:(r0, c0) 1:(r0, c0+1) 2:(r0+1, c0) 3:(r0+1, c0+1)
    v = np.empty(4)
    ok = np.empty(4, dtype=np.bool_)
    for i in range(out.shape[0]):
        if not inside[i]:
            out[i] = np.nan
            continue
        cnt = 0
        lo = np.inf
        hi = -np.inf
        miss = -1
        for j in range(4):
            x = np.float64(flat[index[i, j]])
            good = in_bounds[i, j] and np.isfinite(x)
            if has_valid and good:
                good = valid[index[i, j]] != 0
            ok[j] = good
            v[j] = x
            if good:
                cnt += 1
                lo = min(lo, x)
                hi = max(hi, x)
            else:
                miss = j
        if cnt == 4 and hi - lo <= jump:
            out[i] = weight[i, 0] * v[0] + weight[i, 1] * v[1] + weight[i, 2] * v[2] + weight[i, 3] * v[3]
            continue
        if cnt == 3 and hi - lo <= jump:
            # plane through the three valid corners: exact for a linear phase
            opp = 3 - miss
            ro = opp // 2
            co = opp % 2
            vo = v[opp]
            v_col = v[ro * 2 + (1 - co)]
            v_row = v[(1 - ro) * 2 + co]
            tc = weight[i, 1] + weight[i, 3]
            tr = weight[i, 2] + weight[i, 3]
            out[i] = vo + (tc - co) / (1 - 2 * co) * (v_col - vo) + (tr - ro) / (1 - 2 * ro) * (v_row - vo)
            continue
        x = np.float64(flat[nearest[i]])
        good = np.isfinite(x)
        if has_valid and good:
            good = valid[nearest[i]] != 0
        out[i] = x if good else np.nan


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
    max_view_angle_deg, depth_tol_px, border_px
        Passed to :func:`espi3d.visibility.visible_vertices`.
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
