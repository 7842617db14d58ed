"""The specimen region: which vertices and faces of the reconstructed mesh are the painted shell.

The shape stage's mesh holds the shell and, around its base, whatever the cameras saw of the mount
(the clamp ring, the chamber or cup) down to the target plate. Every map, mean and coverage is
over the shell only, so the mesh is cut where the data shows the paint ends:

1. The plate is the plane of the markers (world frame, ``[gcp.markers_mm]``): vertices lower than
   ``plate_margin_fraction`` of the mesh's height above it are the plate.
2. Each vertex gets an *outward* coordinate ``t = r + (h_top - h)``: its distance ``r`` from the
   axis normal to the plate through the mesh's centroid, plus its depth below the top. Along any
   meridian of a shell on a mount (dome, clamp ring, chamber wall; a step pyramid; a ball in its
   cup) ``t`` grows from the top outward and downward, so the shell is where ``t`` is small.
3. Profile: the area-weighted standard deviation of the grey levels in thin bands of ``t``
   (``bin_fraction`` of the range, all azimuths together). The paint is a bright, high-contrast
   speckle; the mount is darker and plainer, so the grey levels' spread falls where the paint ends.
   The cut ``t_c`` is the first band, past the inner ``inner_fraction`` of the range, whose spread
   is below ``contrast_drop`` (0.7) times the median spread of the inner half *and stays* below for a
   run of ``run_fraction`` of the range. No such band: the whole mesh above the plate is painted
   (a specimen without a visible mount).
4. Per azimuth sector (``sectors``), the cut is refined within ``window_fraction`` of the range
   around ``t_c``: the vertices' distances from the mount's grey level (its median, in units of
   its spread, measured just outside ``t_c``) are split in two by a least-squares step along
   ``t``; the step is where the paint ends in that sector. The sectors' cuts are median-filtered
   over three neighbours and interpolated in azimuth.

All lengths are fractions of the mesh's own extent and the contrast threshold is relative to the
shell's own grey statistics, so no rule depends on the rig's size or frame size. The displacement
is not used. A user's statement in ``experiment.toml`` (``[shell]``, :func:`user_region`)
restricts the detected region or replaces it (:func:`apply_user_region`); :func:`shell_mask` is
the one reader every stage uses.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import StageError

__all__ = ["SegmentOptions", "ShellRegion", "UserRegion", "plate_plane", "detect_shell", "face_mask",
           "user_region", "parse_user_region", "apply_user_region", "shell_mask", "shell_coverage", "REGION_JSON"]

REGION_JSON = "region.json"
"""Name of the region's summary beside ``mesh.ply`` in ``results/shape/``."""


@dataclass(frozen=True)
class SegmentOptions:
    """Options of the shell/mount cut (fractions of the mesh's extent; see the module doc)."""

    plate_margin_fraction: float = 0.03
    """Vertices lower than this fraction of the mesh's height above the marker plane are plate."""
    bin_fraction: float = 0.005
    """Width of the profile's bands, fraction of the outward coordinate's range."""
    inner_fraction: float = 0.3
    """The cut is sought past this fraction of the range (the top of a shell is never its mount)."""
    contrast_drop: float = 0.7
    """A band whose grey spread is below this times the shell's (inner half's median) is unpainted."""
    run_fraction: float = 0.02
    """The spread must stay low over this fraction of the range (a dark blob of paint is shorter)."""
    window_fraction: float = 0.03
    """Half width of the per-sector refinement window around the profile's cut, fraction of the range."""
    sectors: int = 24
    """Azimuth sectors of the refinement."""
    score_clip: float = 5.0
    """Distance from the mount's grey level (in its spreads) at which a vertex's score saturates."""


@dataclass
class ShellRegion:
    """The shell part of a mesh.

    Attributes
    ----------
    vertex : (N,) bool ndarray
        The vertex is on the painted shell.
    face : (M,) bool ndarray
        The face is on the shell (at least two of its vertices are; :func:`face_mask`).
    info : dict
        How the cut was made (JSON-ready): ``rule``, ``cut_t_mm``, ``sector_cut_t_mm``,
        ``plate_height_mm``, ``shell_area_mm2``, ``mesh_area_mm2``, ``shell_area_pct``, ...
    """

    vertex: np.ndarray
    face: np.ndarray
    info: dict = field(default_factory=dict)


@dataclass(frozen=True)
class UserRegion:
    """The user's statement of the shell (``[shell]`` of ``experiment.toml``); None: not stated."""

    detect: bool = True
    """Start from the detected shell (True) or from everything above the plate (False)."""
    max_radius_mm: float | None = None
    """The shell lies within this distance of the table axis."""
    min_height_mm: float | None = None
    """The shell lies at least this high above the marker plane (the plate)."""
    polygon_camera: str | None = None
    """Camera whose measuring image ``polygon_px`` is drawn on."""
    polygon_px: tuple[tuple[float, float], ...] | None = None
    """Polygon (x = column, y = row, px): the shell is what faces that camera and projects inside."""

    @property
    def restricts(self) -> bool:
        return any(v is not None for v in (self.max_radius_mm, self.min_height_mm, self.polygon_px))


def plate_plane(markers_mm, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """(point (3,), unit normal (3,)) of the plate: the plane of the markers, normal toward ``up``.

    Three or more markers give a least-squares plane; fewer give the plane through their mean
    normal to ``up`` (the table axis).
    """
    pts = np.asarray(list(markers_mm.values()) if isinstance(markers_mm, dict) else markers_mm, float).reshape(-1, 3)
    up = np.asarray(up, float) / np.linalg.norm(up)
    centre = pts.mean(axis=0)
    normal = up
    if len(pts) >= 3:
        _, s, vt = np.linalg.svd(pts - centre)
        # collinear markers define no plane
        if s[1] > 1e-6 * max(s[0], 1e-12):
            normal = vt[2]
    normal = normal / np.linalg.norm(normal)
    if normal @ up < 0:
        normal = -normal
    return centre, normal


def _vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    from ..visibility import vertex_areas

    return vertex_areas(vertices, faces)


def face_mask(vertex_mask: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(M,) bool: faces with at least two of their three vertices in ``vertex_mask``."""
    return np.asarray(vertex_mask, bool)[np.asarray(faces)].sum(axis=1) >= 2


def _frame(vertices, weights, plate_point, plate_normal):
    """Height above the plate, distance from the axis through the centroid, azimuth (per vertex)."""
    n = np.asarray(plate_normal, float) / np.linalg.norm(plate_normal)
    d = np.asarray(vertices, float) - np.asarray(plate_point, float)
    h = d @ n
    a = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = a - (a @ n) * n
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    x, y = d @ e1, d @ e2
    w = np.asarray(weights, float)
    if w.sum() > 0:
        x = x - np.average(x, weights=w)
        y = y - np.average(y, weights=w)
    return h, np.hypot(x, y), np.arctan2(y, x)


def _step(t: np.ndarray, score: np.ndarray, w: np.ndarray) -> float | None:
    """Position along ``t`` of the least-squares step from a high to a low mean of ``score``."""
    o = np.argsort(t)
    x, ww, ts = score[o], w[o], t[o]
    cw, cx = np.cumsum(ww), np.cumsum(ww * x)
    W, X = cw[-1], cx[-1]
    left, right = cw[:-1], W - cw[:-1]
    ok = (left > 0) & (right > 0)
    if not ok.any():
        return None
    m1 = cx[:-1] / np.where(ok, left, 1.0)
    m2 = (X - cx[:-1]) / np.where(ok, right, 1.0)
    gain = np.where(ok & (m1 > m2), left * right / W * (m1 - m2) ** 2, 0.0)
    k = int(np.argmax(gain))
    if gain[k] <= 0:
        return None
    return float(0.5 * (ts[k] + ts[k + 1]))


def detect_shell(vertices, faces, grey, plate_point_mm, plate_normal, options: SegmentOptions = SegmentOptions(),
                 *, areas=None) -> ShellRegion:
    """Label the painted shell of a mesh from its grey levels and geometry (module doc).

    Parameters
    ----------
    vertices : (N, 3) ndarray
        Mesh vertices, mm, world frame.
    faces : (M, 3) int ndarray
        Triangles.
    grey : (N,) ndarray
        Grey level per vertex (``mesh.ply``'s, any scale: only ratios are used).
    plate_point_mm, plate_normal : (3,) ndarray
        The plate (marker) plane, normal toward the specimen (:func:`plate_plane`).
    options : SegmentOptions
    areas : (N,) ndarray, optional
        Vertex areas, mm^2 (computed from the faces when not given).

    Returns
    -------
    ShellRegion
    """
    o = options
    V = np.asarray(vertices, float)
    F = np.asarray(faces, np.int64)
    G = np.asarray(grey, float).reshape(-1)
    if len(G) != len(V):
        raise ValueError(f"grey has {len(G)} values for {len(V)} vertices")
    va = _vertex_areas(V, F) if areas is None else np.asarray(areas, float)
    h, r, az = _frame(V, va, plate_point_mm, plate_normal)
    info: dict = {"rule": "grey-level spread profile along the outward coordinate, refined per sector",
                  "options": asdict(o)}
    if len(V) == 0 or not np.any(h > 0):
        return _finish(np.zeros(len(V), bool), F, va, {**info, "cut": "nothing above the plate"})
    h_top = float(np.percentile(h[h > 0], 99.9))
    above = h > o.plate_margin_fraction * h_top
    info["plate_height_mm"] = float(o.plate_margin_fraction * h_top)
    # the axis through the centroid of what stands on the plate
    h, r, az = _frame(V, va * above, plate_point_mm, plate_normal)
    t = r + (h_top - h)
    T = float(np.percentile(t[above], 99.9))
    wbin = o.bin_fraction * T
    nb = int(np.ceil(max(t[above].max(), T) / wbin)) + 1
    b = np.clip((t / wbin).astype(np.int64), 0, nb - 1)
    wa = va * above
    S0 = np.bincount(b, wa, nb)
    S1 = np.bincount(b, wa * G, nb)
    S2 = np.bincount(b, wa * G * G, nb)
    filled = S0 > 0.05 * np.median(S0[S0 > 0])
    mu = S1 / np.maximum(S0, 1e-300)
    spread = np.where(filled, np.sqrt(np.maximum(S2 / np.maximum(S0, 1e-300) - mu * mu, 0.0)), np.nan)
    tb = (np.arange(nb) + 0.5) * wbin
    inner = filled & (tb < 0.5 * T)
    shell_spread = float(np.median(spread[inner])) if inner.any() else float(np.nanmedian(spread))
    tau = o.contrast_drop * shell_spread
    run = max(2, int(round(o.run_fraction * T / wbin)))
    t_cut = math.inf
    for j in np.nonzero(filled & (tb > o.inner_fraction * T))[0]:
        seg = spread[j : j + run]
        seg = seg[np.isfinite(seg)]
        if spread[j] < tau and np.all(seg < tau):
            t_cut = float(j * wbin)
            break
    info.update(outward_range_mm=T, bin_mm=wbin, shell_grey_spread=shell_spread, threshold_grey_spread=tau)
    if not math.isfinite(t_cut):
        info.update(cut="none: the grey spread never falls (no visible mount)", cut_t_mm=None)
        return _finish(above, F, va, info)
    outer = above & (t >= t_cut) & (t < t_cut + run * wbin)
    m_out = float(np.median(G[outer]))
    s_out = float(1.4826 * np.median(np.abs(G[outer] - m_out)))
    score = np.minimum(np.abs(G - m_out) / max(s_out, 1e-6 * max(shell_spread, 1e-12)), o.score_clip)
    half = o.window_fraction * T
    sec = np.floor((az + np.pi) / (2 * np.pi) * o.sectors).astype(np.int64) % o.sectors
    cuts = np.full(o.sectors, t_cut)
    win = above & (np.abs(t - t_cut) < half)
    for k in range(o.sectors):
        m = np.nonzero(win & (sec == k))[0]
        if len(m) < 20:
            continue
        s = _step(t[m], score[m], va[m])
        if s is not None:
            cuts[k] = s
    cuts = np.median(np.stack([np.roll(cuts, 1), cuts, np.roll(cuts, -1)]), axis=0)
    centres = (np.arange(o.sectors) + 0.5) / o.sectors * 2 * np.pi - np.pi
    t_at = np.interp(az, np.concatenate([centres - 2 * np.pi, centres, centres + 2 * np.pi]), np.tile(cuts, 3))
    info.update(cut="grey spread falls", cut_t_mm=t_cut, mount_grey_median=m_out, mount_grey_spread=s_out,
                sector_cut_t_mm=[float(c) for c in cuts])
    return _finish(above & (t < t_at), F, va, info)


def _finish(vertex: np.ndarray, faces: np.ndarray, va: np.ndarray, info: dict) -> ShellRegion:
    fm = face_mask(vertex, faces)
    total = float(va.sum())
    shell = float(va[vertex].sum())
    info.update(n_vertices=int(len(vertex)), n_shell_vertices=int(vertex.sum()), n_shell_faces=int(fm.sum()),
                mesh_area_mm2=total, shell_area_mm2=shell, shell_area_pct=100.0 * shell / total if total > 0 else 0.0)
    return ShellRegion(vertex=vertex, face=fm, info=info)


# --- the user's statement --------------------------------------------------------------------------
def parse_user_region(table: dict) -> UserRegion:
    """A :class:`UserRegion` from a ``[shell]`` table (validated by the experiment loader)."""
    rmax, hmin, poly = table.get("max_radius_mm"), table.get("min_height_mm"), table.get("polygon_px")
    return UserRegion(detect=bool(table.get("detect", True)),
                      max_radius_mm=None if rmax is None else float(rmax),
                      min_height_mm=None if hmin is None else float(hmin),
                      polygon_camera=table.get("polygon_camera"),
                      polygon_px=None if poly is None else tuple((float(x), float(y)) for x, y in poly))


def user_region(exp) -> UserRegion | None:
    """The user's ``[shell]`` statement of an experiment (None when the table is absent)."""
    table = (getattr(exp, "toml", None) or {}).get("shell")  # a bare experiment-like object has none
    if table is None:
        return None
    return parse_user_region(table)


def apply_user_region(vertices, detected, user: UserRegion | None, plate_point_mm, plate_normal, *,
                      axis_point_mm=(0.0, 0.0, 0.0), axis=None, normals=None, cameras=None) -> np.ndarray:
    """(N,) bool: the shell after the user's statement.

    Parameters
    ----------
    vertices : (N, 3) ndarray
        mm, world frame.
    detected : (N,) bool ndarray
        The detected shell (:func:`detect_shell`).
    user : UserRegion or None
        None or no key given: ``detected`` unchanged.
    plate_point_mm, plate_normal : (3,) ndarray
        The marker plane (``min_height_mm`` is measured from it, along its normal).
    axis_point_mm, axis : (3,) ndarray
        The table axis (``max_radius_mm`` is measured from it); default: through the world origin
        along the plate normal.
    normals : (N, 3) ndarray, optional
        Vertex normals (a polygon keeps only the vertices facing its camera; without normals every
        vertex projecting inside counts).
    cameras : dict of name -> espi3d.camera.Camera, optional
        The measuring cameras (needed for ``polygon_px``).
    """
    V = np.asarray(vertices, float)
    det = np.asarray(detected, bool)
    if user is None:
        return det.copy()
    n = np.asarray(plate_normal, float) / np.linalg.norm(plate_normal)
    h = (V - np.asarray(plate_point_mm, float)) @ n
    mask = det.copy() if user.detect else h > 0
    if user.min_height_mm is not None:
        mask &= h >= user.min_height_mm
    if user.max_radius_mm is not None:
        ax = n if axis is None else np.asarray(axis, float) / np.linalg.norm(axis)
        d = V - np.asarray(axis_point_mm, float)
        mask &= np.linalg.norm(d - np.outer(d @ ax, ax), axis=1) <= user.max_radius_mm
    if user.polygon_px is not None:
        if cameras is None or user.polygon_camera not in cameras:
            raise StageError(f"shell.polygon_camera {user.polygon_camera!r} has no measuring camera "
                             "(results/cameras.json)", None)
        from ..regions import polygon_image

        cam = cameras[user.polygon_camera]
        xy, z = cam.project(V)
        seen = z > 0
        if normals is not None:
            seen &= np.einsum("ij,ij->i", np.asarray(normals, float), cam.center_mm - V) > 0
        mask &= polygon_image(xy, seen, user.polygon_px)
    return mask


def shell_mask(exp, results_dir=None, vertices=None, *, mesh_ply=None, mesh=None) -> np.ndarray:
    """(N,) bool: the shell vertices of the shape stage's mesh, with the user's statement applied.

    The one reader of the specimen region for every stage: ``mesh.ply``'s vertex property
    ``shell`` (written by the shape stage), restricted or replaced as ``[shell]`` of
    ``experiment.toml`` says. A mesh without the property (older results, or a truth mesh passed
    to ``match``) is all shell unless the user restricts it.

    Parameters
    ----------
    exp : Experiment
    results_dir : Path, optional
        Default ``exp.results_dir``.
    vertices : (N, 3) ndarray, optional
        The vertices the mask is for (default: the mesh's). Vertices of another mesh (a different
        count) get the user's statement over an all-shell start.
    mesh_ply : Path, optional
        Default ``results_dir/shape/mesh.ply``.
    mesh : dict, optional
        That file as :func:`espi3d.io.read_ply` returns it, when the caller has read it already.
    """
    from ..io import read_ply

    results_dir = Path(exp.results_dir if results_dir is None else results_dir)
    mesh_ply = Path(mesh_ply) if mesh_ply else results_dir / "shape" / "mesh.ply"
    mesh = read_ply(mesh_ply) if mesh is None else mesh
    V = mesh["vertices"] if vertices is None else np.asarray(vertices, float)
    if "shell" in mesh and len(mesh["shell"]) == len(V):
        det = np.asarray(mesh["shell"]) > 0
    else:
        det = np.ones(len(V), bool)
    user = user_region(exp)
    if user is None or not user.restricts and user.detect:
        return det
    point, normal = plate_plane(exp.gcp_mm, exp.table_axis) if exp.gcp_mm else (np.zeros(3), exp.table_axis)
    cameras = None
    if user.polygon_px is not None:
        from ..camera import load_cameras

        cameras = load_cameras(results_dir / "cameras.json")
    normals = mesh.get("normals") if vertices is None else None
    return apply_user_region(V, det, user, point, normal, axis=exp.table_axis, normals=normals, cameras=cameras)


def shell_coverage(tuple_size, vertex_area_mm2, shell) -> dict:
    """Coverage figures (:func:`espi3d.matching.coverage`) over the shell vertices only.

    Returns the figures of ``coverage`` plus ``shell_area_mm2`` and ``shell_area_pct`` (of the mesh).
    """
    from ..matching import coverage

    s = np.asarray(shell, bool)
    a = np.asarray(vertex_area_mm2, float)
    out = coverage(np.asarray(tuple_size)[s], a[s])
    tot = float(a.sum())
    out.update(shell_area_mm2=float(a[s].sum()), shell_area_pct=100.0 * float(a[s].sum()) / tot if tot > 0 else 0.0)
    return out


def write_region_json(path: Path, region: ShellRegion) -> Path:
    """``results/shape/region.json``: the cut's summary (``ShellRegion.info``)."""
    from ..io import atomic_write_text

    atomic_write_text(path, json.dumps(region.info, indent=1))
    return Path(path)
