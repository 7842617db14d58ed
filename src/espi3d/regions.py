"""Named regions of the measured surface as vertex masks: apex / optic-nerve head, limbus,
geodesic distance bands, and polygons drawn on a camera image or given in world coordinates.

Pure functions of the mesh arrays (mm, world frame); each returns a boolean mask (N,) (or a
dict of them) to pass to ``Results.mean_curve(mask)``. The shell's axis is its area-weighted
mean outward normal unless given; the apex is the vertex farthest along it (the corneal apex,
or the posterior pole of a scleral cap where the optic-nerve head sits).
"""

from __future__ import annotations

import numpy as np

__all__ = ["shell_axis", "plane_basis", "apex_index", "apex", "limbus", "geodesic_distance", "geodesic_bands",
           "largest_component", "polygon_world", "polygon_image", "standard_regions"]


def shell_axis(normals, weights=None) -> np.ndarray:
    """Unit area-weighted mean of the vertex normals, (3,)."""
    a = np.average(np.asarray(normals, float), axis=0, weights=weights)
    n = np.linalg.norm(a)
    if n < 1e-9:
        raise ValueError("the normals cancel out: give the shell's axis explicitly")
    return a / n


def plane_basis(axis) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane normal to ``axis``; world x, y for axis = z."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    ref = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = ref - (ref @ axis) * axis
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(axis, e1)


def apex_index(points_mm, normals, *, axis=None, within=None) -> int:
    """Index of the vertex farthest along ``axis`` (among ``within`` when given)."""
    axis = shell_axis(normals) if axis is None else np.asarray(axis, float) / np.linalg.norm(axis)
    h = np.asarray(points_mm, float) @ axis
    if within is not None:
        h = np.where(np.asarray(within, bool), h, -np.inf)
    return int(np.argmax(h))


def _radial(points_mm, axis, origin):
    d = np.asarray(points_mm, float) - origin
    return np.linalg.norm(d - np.outer(d @ axis, axis), axis=1)


def apex(points_mm, normals, *, radius_mm: float = 2.0, axis=None, within=None) -> np.ndarray:
    """Vertices within ``radius_mm`` of the shell's axis through the apex (the ONH or corneal apex)."""
    if radius_mm <= 0:
        raise ValueError(f"radius_mm must be > 0, got {radius_mm}")
    axis = shell_axis(normals) if axis is None else np.asarray(axis, float) / np.linalg.norm(axis)
    i = apex_index(points_mm, normals, axis=axis, within=within)
    return (_radial(points_mm, axis, np.asarray(points_mm, float)[i]) <= radius_mm) & (
        np.asarray(normals, float) @ axis > 0)


def limbus(points_mm, normals, *, width_mm: float = 1.5, axis=None, within=None) -> np.ndarray:
    """The outer ring of the shell: vertices within ``width_mm`` (radially) of its rim.

    The rim is the largest distance from the axis among ``within`` (e.g. the covered vertices,
    ``tuple_size >= 3``, so that a clamp or a plate in the mesh does not count as shell).
    """
    if width_mm <= 0:
        raise ValueError(f"width_mm must be > 0, got {width_mm}")
    axis = shell_axis(normals) if axis is None else np.asarray(axis, float) / np.linalg.norm(axis)
    i = apex_index(points_mm, normals, axis=axis, within=within)
    r = _radial(points_mm, axis, np.asarray(points_mm, float)[i])
    inside = np.ones(len(r), bool) if within is None else np.asarray(within, bool)
    r_max = r[inside].max()
    return inside & (r >= r_max - width_mm) & (r <= r_max)


def largest_component(faces, n_vertices: int) -> np.ndarray:
    """Vertices of the largest edge-connected piece of the mesh (a Poisson mesh has stray islands)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = np.asarray(faces)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]])
    g = coo_matrix((np.ones(len(e), np.int8), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices))
    _, label = connected_components(g, directed=False)
    return label == np.argmax(np.bincount(label))


def geodesic_distance(points_mm, faces, source: int) -> np.ndarray:
    """Distance along the surface from vertex ``source``, mm (Dijkstra on the mesh edges; inf if unreachable).

    Edge paths overestimate the true geodesic by a few per cent on an irregular triangulation
    (at most ~8 % on a regular grid); enough to define distance bands.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    p = np.asarray(points_mm, float)
    f = np.asarray(faces)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    w = np.linalg.norm(p[e[:, 0]] - p[e[:, 1]], axis=1)
    g = coo_matrix((w, (e[:, 0], e[:, 1])), shape=(len(p), len(p))).tocsr()
    return dijkstra(g, directed=False, indices=int(source))


def geodesic_bands(points_mm, faces, source: int, edges_mm) -> dict[str, np.ndarray]:
    """Bands of geodesic distance from ``source``: ``{"a-b mm": mask}`` for consecutive ``edges_mm``."""
    edges = np.asarray(edges_mm, float)
    if edges.ndim != 1 or len(edges) < 2 or np.any(np.diff(edges) <= 0):
        raise ValueError(f"edges_mm must be increasing with at least two values, got {edges_mm!r}")
    d = geodesic_distance(points_mm, faces, source)
    return {f"{a:g}-{b:g} mm": (d >= a) & (d < b) for a, b in zip(edges[:-1], edges[1:])}


def polygon_world(points_mm, polygon_mm, *, axis=(0.0, 0.0, 1.0), normals=None) -> np.ndarray:
    """Vertices whose projection along ``axis`` falls inside a polygon given in world coordinates.

    ``polygon_mm`` (P, 2) or (P, 3): with 3 columns it is projected along ``axis`` too; with 2 it
    is taken in the plane normal to ``axis`` (world x, y for the default z axis). With
    ``normals``, only vertices facing along ``axis`` count (the near side of the shell).
    """
    from matplotlib.path import Path as MplPath

    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    e1, e2 = plane_basis(axis)
    poly = np.asarray(polygon_mm, float)
    if poly.ndim != 2 or poly.shape[0] < 3 or poly.shape[1] not in (2, 3):
        raise ValueError(f"polygon_mm must be (P, 2) or (P, 3) with P >= 3, got shape {poly.shape}")
    if poly.shape[1] == 3:
        poly = np.stack([poly @ e1, poly @ e2], 1)
    p = np.asarray(points_mm, float)
    inside = MplPath(poly).contains_points(np.stack([p @ e1, p @ e2], 1))
    if normals is not None:
        inside &= np.asarray(normals, float) @ axis > 0
    return inside


def polygon_image(pixels_xy, seen, polygon_xy) -> np.ndarray:
    """Vertices seen by a camera whose pixel (matching function M, Eq. 5) lies in a polygon on its image.

    ``pixels_xy`` (N, 2) the vertices' pixels in that camera (x = column, y = row),
    ``seen`` (N,) bool the camera's visibility, ``polygon_xy`` (P, 2) in the same pixel frame.
    """
    from matplotlib.path import Path as MplPath

    poly = np.asarray(polygon_xy, float)
    if poly.ndim != 2 or poly.shape[0] < 3 or poly.shape[1] != 2:
        raise ValueError(f"polygon_xy must be (P, 2) with P >= 3, got shape {poly.shape}")
    px = np.asarray(pixels_xy, float)
    ok = np.asarray(seen, bool) & np.isfinite(px).all(1)
    out = np.zeros(len(px), bool)
    out[ok] = MplPath(poly).contains_points(px[ok])
    return out


def standard_regions(points_mm, faces, normals, covered, *, apex_radius_mm: float = 2.0,
                     limbus_width_mm: float = 1.5, band_edges_mm=(0.0, 3.0, 6.0, 9.0, 12.0),
                     band_origin_mm=None) -> dict[str, np.ndarray]:
    """The report's regions: apex, limbus and geodesic bands, over the covered vertices.

    The bands are measured from the covered vertex nearest ``band_origin_mm`` (3,), default
    the apex. Only the mesh's largest connected piece counts, so that a stray island cannot be
    the apex.
    """
    covered = np.asarray(covered, bool) & largest_component(faces, len(points_mm))
    axis = shell_axis(normals)
    out = {"apex / ONH": apex(points_mm, normals, radius_mm=apex_radius_mm, axis=axis, within=covered) & covered,
           "limbus": limbus(points_mm, normals, width_mm=limbus_width_mm, axis=axis, within=covered)}
    if band_origin_mm is None:
        src = apex_index(points_mm, normals, axis=axis, within=covered)
    else:
        d = np.linalg.norm(np.asarray(points_mm, float) - np.asarray(band_origin_mm, float), axis=1)
        src = int(np.argmin(np.where(covered, d, np.inf)))
    for k, m in geodesic_bands(points_mm, faces, src, band_edges_mm).items():
        out[f"band {k}"] = m & covered
    return {k: m for k, m in out.items() if m.any()}
