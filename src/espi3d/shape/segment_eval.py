"""Scores of the shell region against a simulated experiment's material labels (``truth/scene.ply``).

Each reconstructed vertex takes the label of the nearest vertex of the truth's scene mesh (every
surface of the rig, spacing ``truth_spacing_mm``, vertex property ``specimen`` = 1 on the painted
specimen, 0 on the mount and plate). Without a scene mesh (another simulator's truth) a vertex is
specimen when it lies within ``max_dist_mm`` of ``truth/shape.ply``'s vertices.

* ``precision_pct``: area of the region that is specimen, per cent of the region's area;
* ``recall_pct``: area of the specimen (on the mesh) inside the region, per cent of the specimen's;
* ``coverage_specimen_pct`` / ``coverage_region_pct``: area share with a >= 3-camera tuple over the
  true specimen / over the region, when the tuple sizes are given (``displacement.h5``).

All shares are by area (vertex areas, a third of each adjacent triangle).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import StageError

__all__ = ["true_specimen", "region_scores", "evaluate_region"]


def true_specimen(truth_dir, vertices, *, max_dist_mm: float = 0.5) -> tuple[np.ndarray, str]:
    """(N,) bool: the vertex lies on the specimen per the truth's labels, and the source used."""
    from scipy.spatial import cKDTree

    from ..io import read_ply

    truth_dir = Path(truth_dir)
    V = np.asarray(vertices, float)
    scene = truth_dir / "scene.ply"
    if scene.is_file():
        s = read_ply(scene)
        if "specimen" not in s:
            raise StageError("no vertex property 'specimen' (the material labels)", scene)
        _, idx = cKDTree(s["vertices"]).query(V)
        return np.asarray(s["specimen"])[idx] > 0, "truth/scene.ply (nearest scene vertex's label)"
    shape = truth_dir / "shape.ply"
    if not shape.is_file():
        raise StageError("no truth/scene.ply or truth/shape.ply: the region needs labelled truth", truth_dir)
    d, _ = cKDTree(read_ply(shape)["vertices"]).query(V)
    return d <= max_dist_mm, f"truth/shape.ply (within {max_dist_mm} mm)"


def region_scores(region, truth, areas) -> dict:
    """Precision and recall (per cent, by area) of a vertex region against the true specimen vertices."""
    p = np.asarray(region, bool)
    t = np.asarray(truth, bool)
    a = np.asarray(areas, float)
    both = float(a[p & t].sum())
    ap, at = float(a[p].sum()), float(a[t].sum())
    return {
        "precision_pct": 100.0 * both / ap if ap > 0 else float("nan"),
        "recall_pct": 100.0 * both / at if at > 0 else float("nan"),
        "region_area_mm2": ap,
        "specimen_area_mm2": at,
        "mesh_area_mm2": float(a.sum()),
    }


def evaluate_region(exp, results_dir=None, *, tuple_size=None, mesh=None, specimen=None) -> dict:
    """The shell region's precision/recall (and coverage, given tuple sizes) on the shape stage's mesh.

    Parameters
    ----------
    exp : Experiment
        A simulated experiment (``truth/``).
    results_dir : Path, optional
        Default ``exp.results_dir``.
    tuple_size : (N,) int ndarray, optional
        Cameras per vertex (``displacement.h5``'s ``tuple_size``, same vertices as ``mesh.ply``).
    mesh : dict, optional
        ``results/shape/mesh.ply`` as :func:`espi3d.io.read_ply` returns it, when already read.
    specimen : tuple of ((N,) bool ndarray, str), optional
        :func:`true_specimen` of the mesh's vertices, when already computed (it reads the truth
        scene and queries a tree over every vertex).

    Returns
    -------
    dict
        :func:`region_scores` plus ``labels`` (the truth used) and, with ``tuple_size``,
        ``coverage_specimen_pct`` and ``coverage_region_pct``.
    """
    from ..io import read_ply
    from ..visibility import vertex_areas
    from .segment import shell_mask

    if exp.truth_dir is None:
        raise StageError("no truth/: the region's precision and recall need a simulated experiment", exp.root)
    results_dir = Path(exp.results_dir if results_dir is None else results_dir)
    if mesh is None:
        mesh = read_ply(results_dir / "shape" / "mesh.ply")
    V, F = mesh["vertices"], mesh["faces"]
    areas = vertex_areas(V, F)
    region = shell_mask(exp, results_dir, mesh=mesh)
    truth, source = true_specimen(exp.truth_dir, V) if specimen is None else specimen
    if len(truth) != len(V):
        raise StageError(f"the specimen labels have {len(truth)} vertices, the mesh {len(V)}", results_dir / "shape" / "mesh.ply")
    out = region_scores(region, truth, areas)
    out["labels"] = source
    if tuple_size is not None:
        ts = np.asarray(tuple_size)
        if len(ts) != len(V):
            raise StageError(f"tuple_size has {len(ts)} vertices, the mesh {len(V)}", results_dir / "shape" / "mesh.ply")
        full = ts >= 3
        out["coverage_specimen_pct"] = 100.0 * float(areas[truth & full].sum()) / max(float(areas[truth].sum()), 1e-300)
        out["coverage_region_pct"] = 100.0 * float(areas[region & full].sum()) / max(float(areas[region].sum()), 1e-300)
    return out
