"""Drawing helpers shared by the figure families: style, colour maps, views of a surface, saving.

Surfaces are drawn by orthographic projection with matplotlib (front-facing triangles only,
painted far to near), so the figures need no OpenGL. Positions are in mm (world frame).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..regions import plane_basis, shell_axis

__all__ = [
    "COLUMN_IN", "PAGE_IN", "style", "new_figure", "signed_norm", "magnitude_norm", "view_basis",
    "decimate", "simplify", "DisplayMesh", "draw_surface", "projected_map", "map_axis", "shell_axis", "save_figure",
    "SIGNED_CMAP", "MAGNITUDE_CMAP",
]

COLUMN_IN = 3.5
"""Journal single-column width, inches."""
PAGE_IN = 7.2
"""Journal double-column width, inches."""
MAGNITUDE_CMAP = "viridis"
"""Perceptually uniform map for magnitudes (|u|, sigma)."""
SIGNED_CMAP = "RdBu_r"
"""Diverging map for signed components, always centred on 0."""

_RC = {
    "font.size": 8, "axes.titlesize": 8, "axes.labelsize": 8, "xtick.labelsize": 7,
    "ytick.labelsize": 7, "legend.fontsize": 7, "figure.titlesize": 9, "savefig.dpi": 300,
    "figure.dpi": 100, "axes.linewidth": 0.6, "lines.linewidth": 1.0, "image.cmap": MAGNITUDE_CMAP,
}


@contextlib.contextmanager
def style():
    """Fonts legible at journal column width (8 pt at 3.5 in)."""
    import matplotlib

    with matplotlib.rc_context(_RC):
        yield


def new_figure(width_in: float = COLUMN_IN, height_in: float | None = None, **kw):
    """A matplotlib Figure not registered with pyplot (no global figure state)."""
    from matplotlib.figure import Figure

    return Figure(figsize=(width_in, height_in or 0.8 * width_in), layout="constrained", **kw)


def _finite_abs_max(values, percentile: float) -> float:
    v = np.abs(np.asarray(values, float))
    v = v[np.isfinite(v)]
    m = float(np.percentile(v, percentile)) if v.size else 1.0
    return m if m > 0 else 1.0


def signed_norm(values, percentile: float = 99.5):
    """Colour limits symmetric about 0 (the robust largest |value|)."""
    from matplotlib.colors import Normalize

    m = _finite_abs_max(values, percentile)
    return Normalize(-m, m)


def magnitude_norm(values, percentile: float = 99.5):
    """Colour limits from 0 to the robust largest value."""
    from matplotlib.colors import Normalize

    return Normalize(0.0, _finite_abs_max(values, percentile))


def view_basis(elev_deg: float, azim_deg: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Screen right, screen up and towards-the-viewer unit vectors of an orthographic view.

    ``elev_deg`` is the viewer's elevation above the x-y plane, ``azim_deg`` its azimuth from +x
    (matplotlib's convention); ``elev_deg = 90`` looks down the z axis with x to the right.
    """
    e, a = np.radians(elev_deg), np.radians(azim_deg)
    to_viewer = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    right = np.array([-np.sin(a), np.cos(a), 0.0])
    up = np.cross(to_viewer, right)
    if elev_deg == 90:  # keep x to the right, y up when looking straight down
        right, up = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    return right, up, to_viewer


@dataclass(frozen=True)
class DisplayMesh:
    """A simplified copy of the surface for drawing; ``index`` samples vertex data onto it.

    ``points_mm`` (n, 3), ``faces`` (m, 3), ``normals`` (n, 3) and ``index`` (n,): for each display
    vertex the nearest vertex of the full mesh, so ``values[index]`` is a measured value, never an
    interpolation.
    """

    points_mm: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    index: np.ndarray

    def sample(self, values):
        """Per-vertex data of the full mesh, (N, ...) -> (n, ...)."""
        return np.asarray(values)[self.index]


IN_PROCESS_FACES = 500_000
"""Meshes with more faces are simplified in a child process (:func:`simplify`)."""

_CHILD = """
import sys
import numpy as np
import fast_simplification
d = sys.argv[1]
p, f = fast_simplification.simplify(np.load(d + "/p.npy"), np.load(d + "/f.npy"), target_count=int(sys.argv[2]))
np.save(d + "/p_out.npy", p)
np.save(d + "/f_out.npy", f)
"""


def simplify(points: np.ndarray, faces: np.ndarray, target_faces: int, *,
             in_process_faces: int = IN_PROCESS_FACES) -> tuple[np.ndarray, np.ndarray]:
    """``fast_simplification.simplify``: (K, 3) float32 points and (L, 3) faces of about ``target_faces``.

    fast-simplification keeps its working arrays (about 300 bytes a face) in C++ globals that
    are cleared but never freed, so a 2.5 M-face shell would hold some 0.75 GB in this process
    until it exits. A mesh larger than ``in_process_faces`` is therefore simplified by a child
    Python process (the same call on the same arrays, so the same result), which gives that
    memory back; should the child fail (no temporary space, no interpreter), it is done here.
    """
    import fast_simplification

    points = np.ascontiguousarray(points, np.float32)
    faces = np.ascontiguousarray(faces, np.int64)
    if len(faces) > in_process_faces:
        import logging
        import subprocess
        import sys
        import tempfile

        try:
            with tempfile.TemporaryDirectory(prefix="espi3d-decimate-") as d:
                np.save(f"{d}/p.npy", points)
                np.save(f"{d}/f.npy", faces)
                subprocess.run([sys.executable, "-c", _CHILD, d, str(int(target_faces))], check=True,
                               capture_output=True, timeout=3600)
                return np.load(f"{d}/p_out.npy"), np.load(f"{d}/f_out.npy")
        except (OSError, subprocess.SubprocessError) as exc:
            logging.getLogger(__name__).info("display mesh simplified in this process (%s)", exc)
    return fast_simplification.simplify(points, faces, target_count=int(target_faces))


def decimate(points_mm, faces, normals, n_vertices: int = 30000, *,
             in_process_faces: int = IN_PROCESS_FACES) -> DisplayMesh:
    """Simplify a mesh to about ``n_vertices`` for display (quadric decimation, fast-simplification).

    Only for drawing: exported data are never decimated. ``in_process_faces``: see :func:`simplify`.
    """
    from scipy.spatial import cKDTree

    points_mm = np.asarray(points_mm, float)
    faces = np.asarray(faces)
    if len(points_mm) <= n_vertices:
        return DisplayMesh(points_mm, faces, np.asarray(normals, float), np.arange(len(points_mm)))
    # A closed-ish triangle mesh has about twice as many faces as vertices.
    p, f = simplify(points_mm, faces, int(2 * n_vertices), in_process_faces=in_process_faces)
    p = p.astype(np.float64)
    used = np.unique(f)
    remap = np.full(len(p), -1)
    remap[used] = np.arange(len(used))
    p, f = p[used], remap[f]
    idx = cKDTree(points_mm).query(p)[1]
    return DisplayMesh(p, f.astype(np.int32), np.asarray(normals, float)[idx], idx)


def _face_normals(points, faces, vertex_normals):
    fn = np.cross(points[faces[:, 1]] - points[faces[:, 0]], points[faces[:, 2]] - points[faces[:, 0]])
    # orient by the vertex normals: the winding of a Poisson mesh is not guaranteed outward
    flip = np.einsum("ij,ij->i", fn, vertex_normals[faces].sum(1)) < 0
    fn[flip] *= -1
    return fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)


def draw_surface(ax, points_mm, faces, normals, *, face_rgb, view=(90.0, -90.0), shade: bool = True):
    """Paint triangles with per-face colours on ``ax`` in an orthographic view; returns the collection.

    Parameters
    ----------
    ax : matplotlib Axes
        A 2D axes; its units become screen mm (equal aspect).
    points_mm, faces, normals : (n, 3), (m, 3), (n, 3) ndarray
    face_rgb : (m, 3) ndarray
        Colours in 0..1.
    view : (elev_deg, azim_deg)
    shade : bool
        Lambert shading towards the viewer (the model's relief).
    """
    from matplotlib.collections import PolyCollection

    right, up, to_viewer = view_basis(*view)
    p = np.asarray(points_mm, float)
    fn = _face_normals(p, faces, np.asarray(normals, float))
    facing = fn @ to_viewer
    keep = np.flatnonzero(facing > 0)
    depth = (p[faces[keep]] @ to_viewer).mean(1)
    keep = keep[np.argsort(depth)]
    xy = np.stack([p @ right, p @ up], 1)[faces[keep]]
    rgb = np.asarray(face_rgb, float)[keep]
    if shade:
        rgb = rgb * (0.55 + 0.45 * facing[keep])[:, None]
    coll = PolyCollection(xy, facecolors=np.clip(rgb, 0, 1), edgecolors="none", antialiased=False)
    ax.add_collection(coll)
    ax.set_xlim(xy[..., 0].min(), xy[..., 0].max())
    ax.set_ylim(xy[..., 1].min(), xy[..., 1].max())
    ax.set_aspect("equal")
    ax.set_xlabel("screen x (mm)")
    ax.set_ylabel("screen y (mm)")
    return coll


def field_face_rgb(faces, values, *, cmap, norm, grey=None):
    """Per-face colours: the field's colour where all three vertices have a value, else the grey texture."""
    import matplotlib

    values = np.asarray(values, float)
    fv = values[faces].mean(1)
    cm = matplotlib.colormaps[cmap] if isinstance(cmap, str) else cmap
    rgb = cm(norm(np.where(np.isfinite(fv), fv, 0.0)))[:, :3]
    g = np.full(len(faces), 0.75) if grey is None else np.asarray(grey, float)[faces].mean(1)
    nan = ~np.isfinite(fv)
    rgb[nan] = g[nan, None]
    return rgb


def _snap(axis, max_angle_deg: float = 20.0):
    """The nearest world axis when within ``max_angle_deg`` (map axes then read world x, y)."""
    k = int(np.argmax(np.abs(axis)))
    if abs(axis[k]) >= np.cos(np.radians(max_angle_deg)):
        out = np.zeros(3)
        out[k] = np.sign(axis[k])
        return out
    return axis


def map_axis(normals) -> np.ndarray:
    """The direction the 2D maps look along: the shell's mean normal, snapped to a world axis within 20 deg."""
    return _snap(shell_axis(normals))


def projected_map(ax, points_mm, faces, normals, values, *, cmap, norm, axis=None):
    """The field as a smooth 2D map of the shell projected along its axis; returns the artist.

    The axis defaults to the mean normal, snapped to the nearest world axis within 20 deg.
    Triangles facing away from the axis (the far side) and those with a vertex without a value
    are left out. Map axes are mm in the plane normal to ``axis`` (world x, y for a z axis).
    """
    p = np.asarray(points_mm, float)
    axis = map_axis(normals) if axis is None else np.asarray(axis, float)
    e1, e2 = plane_basis(axis)
    fn = _face_normals(p, faces, np.asarray(normals, float))
    values = np.asarray(values, float)
    ok = (fn @ axis > 0) & np.isfinite(values[faces]).all(1)
    x, y = p @ e1, p @ e2
    art = ax.tripcolor(x, y, faces[ok], np.where(np.isfinite(values), values, 0.0), shading="gouraud",
                       cmap=cmap, norm=norm, rasterized=True)
    ax.set_aspect("equal")
    ax.set_xlabel("x (mm)" if np.allclose(e1, [1, 0, 0]) else "x' (mm)")
    ax.set_ylabel("y (mm)" if np.allclose(e2, [0, 1, 0]) else "y' (mm)")
    return art


def save_figure(fig, stem, formats=("png",), *, dpi: int = 300) -> list[Path]:
    """Write ``fig`` as ``stem.<fmt>`` for each format (png, svg, pdf), atomically; returns the paths."""
    from ..io import atomic_path

    out = []
    for fmt in formats:
        if fmt not in ("png", "svg", "pdf"):
            raise ValueError(f"format must be png, svg or pdf, got {fmt!r}")
        path = Path(f"{stem}.{fmt}")
        with atomic_path(path, suffix=f".{fmt}") as tmp:
            fig.savefig(tmp, format=fmt, dpi=dpi)
        out.append(path)
    return out
