"""Surface: screened Poisson reconstruction (COLMAP's, via pycolmap), trimmed, coloured.

``pycolmap.poisson_meshing`` with its default ``trim`` (10) returned an empty mesh on our
clouds; a trim of about 7 at depth 10 (depth - 3 in general) keeps the surface where the
points are. The depth follows the cloud's point spacing unless given. The mesh is then trimmed
again geometrically (vertices farther than ``trim_distance_factor`` times the cloud's spacing
from every point are dropped, with their triangles), so Poisson's extrapolation over holes and
beyond the cloud's rim does not pass for measured surface. Grey levels go to the vertices from
their nearest cloud points; optional midpoint subdivision gives a denser vertex set (the paper
doubled its samples).
"""

from __future__ import annotations

import logging
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)
import numpy as np
import pycolmap
from scipy.spatial import cKDTree

from ..errors import StageError
from ..io import read_ply, write_ply
from ..visibility import vertex_normals

log = logging.getLogger(__name__)

__all__ = ["MeshOptions", "poisson_mesh", "subdivide", "trim_mesh"]


@dataclass(frozen=True)
class MeshOptions:
    """Options of the surface step."""

    depth: int | None = None
    """Octree depth of the Poisson solver (None: cells about the cloud's point spacing)."""
    max_depth: int = 10
    """Upper bound of the automatic depth (11 took > 5 min on 3.7 M points, one core)."""
    max_points: int = 800_000
    """The Poisson input is thinned to this many points (the cloud keeps all)."""
    trim: float | None = None
    """Poisson density trim (None: depth - 3, i.e. 7 at depth 10; COLMAP's default 10 gave an empty mesh)."""
    point_weight: float = 1.0
    """Screening weight of the points."""
    trim_distance_factor: float = 3.0
    """Drop vertices farther than this times the cloud spacing from any point."""
    subdivisions: int = 0
    """Midpoint subdivisions after trimming (each about quadruples the vertices)."""
    num_threads: int = 1
    """Threads of the Poisson solver (all cores: 17x slower on a shared 2-core machine, measured)."""


def trim_mesh(vertices: np.ndarray, faces: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keep the vertices flagged ``keep`` and the triangles made only of them.

    Returns the new vertices, faces and the index of each kept vertex in the old array.
    """
    fk = faces[np.all(keep[faces], axis=1)]
    used = np.zeros(len(vertices), bool)
    used[fk.ravel()] = True
    remap = np.cumsum(used) - 1
    return vertices[used], remap[fk], np.nonzero(used)[0]


def subdivide(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One midpoint subdivision: each triangle into four (shared edge midpoints)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e.sort(axis=1)
    uniq, inv = np.unique(e, axis=0, return_inverse=True)
    inv = inv.ravel()
    mids = 0.5 * (vertices[uniq[:, 0]] + vertices[uniq[:, 1]])
    n0 = len(vertices)
    m = len(faces)
    a, b, c = faces[:, 0], faces[:, 1], faces[:, 2]
    ab, bc, ca = n0 + inv[:m], n0 + inv[m : 2 * m], n0 + inv[2 * m :]
    new = np.concatenate([np.stack([a, ab, ca], 1), np.stack([ab, b, bc], 1), np.stack([ca, bc, c], 1), np.stack([ab, bc, ca], 1)])
    return np.concatenate([vertices, mids]), new


def poisson_mesh(
    points: np.ndarray,
    normals: np.ndarray,
    grey: np.ndarray,
    options: MeshOptions = MeshOptions(),
    *,
    work_dir: Path | None = None,
) -> dict[str, np.ndarray]:
    """Screened Poisson mesh of an oriented cloud.

    Parameters
    ----------
    points : (N, 3) ndarray, mm
    normals : (N, 3) ndarray, unit, pointing out of the object
    grey : (N,) uint8 ndarray
    options : MeshOptions
    work_dir : Path, optional
        Folder for the temporary PLY files (a temporary folder by default).

    Returns
    -------
    dict
        ``vertices`` (V, 3), ``faces`` (F, 3), ``normals`` (V, 3), ``grey`` (V,) uint8.

    Raises
    ------
    StageError
        An empty mesh.
    """
    if len(points) < 100:
        raise StageError(f"too few dense points ({len(points)}) to build a surface")
    tree = cKDTree(points)
    spacing = float(np.median(tree.query(points[:: max(1, len(points) // 20000)], k=2)[0][:, 1]))
    if len(points) > options.max_points:
        sel = np.random.default_rng(0).choice(len(points), options.max_points, replace=False)
        pin, nin, gin = points[sel], normals[sel], grey[sel]
    else:
        pin, nin, gin = points, normals, grey
    depth = options.depth
    if depth is None:
        extent = float(np.max(points.max(0) - points.min(0)))
        thin = spacing * np.sqrt(len(points) / len(pin))  # spacing of the thinned input
        depth = int(np.clip(np.ceil(np.log2(extent / max(thin, 1e-9))), 6, options.max_depth))
    with tempfile.TemporaryDirectory(dir=work_dir) as tmp:
        tmp = Path(tmp)
        write_ply(tmp / "in.ply", pin, normals=nin, grey=gin)
        opts = pycolmap.PoissonMeshingOptions()
        opts.depth = depth
        opts.trim = float(depth - 3) if options.trim is None else options.trim
        opts.point_weight = options.point_weight
        opts.color = True
        opts.num_threads = options.num_threads
        pycolmap.poisson_meshing(tmp / "in.ply", tmp / "mesh.ply", opts)
        if not (tmp / "mesh.ply").exists():
            raise StageError("Poisson meshing wrote no mesh (try a lower trim)")
        m = read_ply(tmp / "mesh.ply")
    v = m["vertices"]
    f = m.get("faces", np.zeros((0, 3), np.int64))
    del m  # the untrimmed mesh's colours and normals
    if len(f) == 0:
        raise StageError(f"Poisson meshing gave an empty mesh (depth {depth}, trim {opts.trim}; try a lower trim)")
    d, idx = tree.query(v, workers=-1)
    keep = d <= options.trim_distance_factor * max(spacing, 1e-9) + 1e-12
    v, f, _ = trim_mesh(v, f, keep)
    del d, idx, keep
    for _ in range(options.subdivisions):
        v, f = subdivide(v, f)
    if len(f) == 0:
        raise StageError("the trimmed mesh is empty: the dense cloud is too sparse for the Poisson depth")
    _, idx = tree.query(v, workers=-1)
    n = vertex_normals(v, f)
    # Poisson's faces follow the input normals; keep the vertex normals on the cloud's side.
    flip = np.sum(n * normals[idx], axis=1) < 0
    if flip.mean() > 0.5:
        f = f[:, [0, 2, 1]]
        n = -n
    return {"vertices": v, "faces": f, "normals": n, "grey": grey[idx].astype(np.uint8), "depth": depth}
