"""Visibility: which mesh vertices a camera really sees (the paper's hidden point removal, Sec. 2.1).

A vertex is visible in camera ``k`` when

1. it projects inside the image (Eq. 3, with distortion);
2. no part of the mesh lies in front of it: the mesh's triangles are rasterised into a depth
   buffer at the camera's resolution (perspective-correct, in the distorted pixel frame, so
   the buffer is exactly what the camera's pixels see) and the vertex depth is compared with
   the buffer at its pixel, with a tolerance of a few pixel footprints that grows with the
   surface slope; and
3. the angle between its outward normal and the ray to the camera centre is below a grazing
   limit (speckle at grazing view carries no usable phase, and a depth test alone cannot
   tell the two sides of a silhouette apart within a pixel).

Normals alone are not enough: on a shell with a bump (the optic nerve head stump) points
that face the camera can still be hidden behind the bump.
"""

from __future__ import annotations

import logging

import numpy as np
from numba import njit

from .camera import Camera

__all__ = ["MAX_VIEW_ANGLE_DEG", "vertex_normals", "smooth_normals", "vertex_areas", "depth_buffer",
           "visible_vertices", "orient_normals"]

log = logging.getLogger(__name__)

MAX_VIEW_ANGLE_DEG = 82.0
"""Grazing limit (deg between the normal and the view ray), the one default of every function and
stage that takes it; the choice is measured in docs/measurements.md."""


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals of a triangle mesh.

    Parameters
    ----------
    vertices : (N, 3) ndarray
        Positions, mm.
    faces : (M, 3) int ndarray
        Triangles; the normal follows the right-hand rule of the vertex order.

    Returns
    -------
    (N, 3) ndarray
        Unit normals (zero for vertices in no triangle).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # length = 2 * area
    n = np.zeros_like(v)
    for j in range(3):
        np.add.at(n, f[:, j], fn)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)


def smooth_normals(normals: np.ndarray, faces: np.ndarray, iterations: int = 10) -> np.ndarray:
    """Average unit normals over the mesh's 1-ring neighbourhood, ``iterations`` times.

    A reconstructed (Poisson) mesh is rough at the scale of its vertex spacing; its raw normals
    scatter by tens of degrees and would fail the grazing test at random. Smoothing over a few
    rings restores the orientation of the surface the cameras see.

    Parameters
    ----------
    normals : (N, 3) ndarray
    faces : (M, 3) int ndarray
    iterations : int, optional
        0 returns the normals unchanged.
    """
    from scipy import sparse

    n = np.asarray(normals, dtype=np.float64)
    if iterations <= 0 or len(faces) == 0:
        return n.copy()
    f = np.asarray(faces, dtype=np.int64)
    rows = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    cols = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    adj = sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(n), len(n)))
    adj.data[:] = 1.0  # an edge shared by two faces counts once
    out = n.copy()
    for _ in range(iterations):
        out = adj @ out + out
        norm = np.linalg.norm(out, axis=1, keepdims=True)
        out = np.divide(out, norm, out=np.zeros_like(out), where=norm > 0)
    return out


def vertex_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(N,) surface area attributed to each vertex (a third of each adjacent triangle), mm^2."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    a = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    out = np.zeros(len(v))
    for j in range(3):
        np.add.at(out, f[:, j], a / 3.0)
    return out


@njit(cache=True, nogil=True)
def _rasterise(xy, depth, faces, height, width, zbuf):  # pragma: no cover - numba
    # Perspective-correct depth: 1/z is affine in image coordinates, z is not.
    for t in range(faces.shape[0]):
        i0 = faces[t, 0]
        i1 = faces[t, 1]
        i2 = faces[t, 2]
        z0 = depth[i0]
        z1 = depth[i1]
        z2 = depth[i2]
        if not (z0 > 0.0 and z1 > 0.0 and z2 > 0.0):
            continue
        x0 = xy[i0, 0]
        y0 = xy[i0, 1]
        x1 = xy[i1, 0]
        y1 = xy[i1, 1]
        x2 = xy[i2, 0]
        y2 = xy[i2, 1]
        if not (np.isfinite(x0) and np.isfinite(x1) and np.isfinite(x2)
                and np.isfinite(y0) and np.isfinite(y1) and np.isfinite(y2)):
            continue
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if area == 0.0:
            continue
        xmin = min(x0, min(x1, x2))
        xmax = max(x0, max(x1, x2))
        ymin = min(y0, min(y1, y2))
        ymax = max(y0, max(y1, y2))
        # pixel [r, c] has its centre at (c + 0.5, r + 0.5)
        c0 = max(int(np.ceil(xmin - 0.5)), 0)
        c1 = min(int(np.floor(xmax - 0.5)), width - 1)
        r0 = max(int(np.ceil(ymin - 0.5)), 0)
        r1 = min(int(np.floor(ymax - 0.5)), height - 1)
        if c0 > c1 or r0 > r1:
            continue
        iz0 = 1.0 / z0
        iz1 = 1.0 / z1
        iz2 = 1.0 / z2
        inv_area = 1.0 / area
        for r in range(r0, r1 + 1):
            py = r + 0.5
            for c in range(c0, c1 + 1):
                px = c + 0.5
                w0 = ((x1 - px) * (y2 - py) - (x2 - px) * (y1 - py)) * inv_area
                w1 = ((x2 - px) * (y0 - py) - (x0 - px) * (y2 - py)) * inv_area
                w2 = 1.0 - w0 - w1
                if w0 < -1e-9 or w1 < -1e-9 or w2 < -1e-9:
                    continue
                z = 1.0 / (w0 * iz0 + w1 * iz1 + w2 * iz2)
                if z < zbuf[r, c]:
                    zbuf[r, c] = z


def depth_buffer(camera: Camera, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Rasterise a triangle mesh into the camera's depth buffer.

    Parameters
    ----------
    camera : Camera
        The measuring camera.
    vertices : (N, 3) ndarray
        Mesh vertices, world frame, mm.
    faces : (M, 3) int ndarray
        Triangles.

    Returns
    -------
    (H, W) float64 ndarray
        Camera-frame depth ``z`` (mm) of the nearest surface at each pixel centre; ``inf`` where
        the mesh does not cover the pixel.

    Notes
    -----
    Triangles are filled with straight edges in the *distorted* pixel frame; a triangle a few
    pixels across bends by far less than a pixel under the lens distortion, so this is exact to
    well below the depth tolerance for the meshes espi3d works on.
    """
    xy, z = camera.project(np.asarray(vertices, dtype=np.float64))
    return _depth_buffer(camera, xy, z, faces)


def _depth_buffer(camera: Camera, xy: np.ndarray, z: np.ndarray, faces: np.ndarray) -> np.ndarray:
    zbuf = np.full((camera.height, camera.width), np.inf)
    _rasterise(
        np.ascontiguousarray(xy), np.ascontiguousarray(z),
        np.ascontiguousarray(faces, dtype=np.int64), camera.height, camera.width, zbuf,
    )
    return zbuf


def orient_normals(normals: np.ndarray, vertices: np.ndarray, cameras: list[Camera]) -> np.ndarray:
    """Flip ``normals`` if most of them face away from all cameras.

    A shell is seen from outside, so its outward normals face the cameras; a mesh written with
    the other winding (or inward normals) would otherwise be judged back-facing everywhere.
    """
    n = np.asarray(normals, dtype=np.float64)
    votes = 0.0
    for cam in cameras:
        ray = cam.center_mm - vertices
        votes += np.sum(np.sign(np.einsum("ij,ij->i", n, ray)))
    if votes < 0:
        log.warning("mesh normals point away from the cameras: flipping them (inward normals or reversed winding)")
        return -n
    return n


def visible_vertices(
    camera: Camera,
    vertices: np.ndarray,
    faces: np.ndarray,
    normals: np.ndarray,
    *,
    max_view_angle_deg: float = MAX_VIEW_ANGLE_DEG,
    depth_tol_px: float = 2.0,
    border_px: float = 1.0,
    occlusion_margin_px: float = 0.0,
    zbuf: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vertices of a mesh that ``camera`` really sees.

    Parameters
    ----------
    camera : Camera
        The measuring camera.
    vertices : (N, 3) ndarray
        Mesh vertices, world frame, mm.
    faces : (M, 3) int ndarray
        Triangles.
    normals : (N, 3) ndarray
        Outward unit vertex normals.
    max_view_angle_deg : float, optional
        Grazing limit: largest angle between the normal and the ray to the camera centre.
    depth_tol_px : float, optional
        Depth tolerance in pixel footprints (``z / f`` mm each), multiplied by
        ``1 + tan(view angle)`` because the depth across one pixel grows with the slope.
    border_px : float, optional
        Vertices closer than this to the image border are not counted as seen (the phase
        cannot be interpolated there).
    occlusion_margin_px : float, optional
        Vertices within this many pixels of an occluding contour (a nearer part of the mesh,
        e.g. the optic-nerve stump seen edge-on) are not counted as seen: there the filtered
        phase mixes the occluder's speckle with the hidden surface's, and a mesh that rounds the
        occluder's edge lets points just behind it through the depth test. The test is the
        depth test against the nearest depth within the margin, its tolerance widened by the
        margin (a smooth slope stays visible). 0: the vertex's own pixel only.
    zbuf : (H, W) ndarray, optional
        A depth buffer from :func:`depth_buffer` (computed when not given).

    Returns
    -------
    visible : (N,) bool ndarray
        Seen by the camera.
    xy : (N, 2) ndarray
        Pixel coordinates of every vertex (COLMAP convention).
    cos_view : (N,) ndarray
        Cosine of the angle between normal and view ray.
    """
    if max_view_angle_deg <= 0 or max_view_angle_deg > 90:
        raise ValueError(f"max_view_angle_deg must be in (0, 90], got {max_view_angle_deg}")
    v = np.asarray(vertices, dtype=np.float64)
    xy, z = camera.project(v)
    if zbuf is None:
        zbuf = _depth_buffer(camera, xy, z, faces)
    ray = camera.center_mm - v
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    cos_view = np.einsum("ij,ij->i", np.asarray(normals, dtype=np.float64), ray)
    inside = camera.in_image(xy, margin_px=border_px) & (z > 0)
    col = np.zeros(len(v), dtype=np.int64)
    row = np.zeros(len(v), dtype=np.int64)
    col[inside] = np.clip(np.floor(xy[inside, 0]).astype(np.int64), 0, camera.width - 1)
    row[inside] = np.clip(np.floor(xy[inside, 1]).astype(np.int64), 0, camera.height - 1)
    zb = np.where(inside, zbuf[row, col], np.inf)
    f = camera.intrinsics
    footprint_mm = np.abs(z) / (0.5 * (f["fx"] + f["fy"]))
    cos_lim = np.cos(np.deg2rad(max_view_angle_deg))
    cos_c = np.clip(cos_view, max(cos_lim, 0.05), 1.0)
    tan_view = np.sqrt(1.0 - cos_c**2) / cos_c
    tol = depth_tol_px * footprint_mm * (1.0 + tan_view)
    # zb = inf: the vertex's own pixel centre is not covered (a vertex on the mesh border) -> nothing in front
    unoccluded = z <= zb + tol
    m = int(np.ceil(occlusion_margin_px))
    if m > 0:
        from scipy.ndimage import minimum_filter

        znear = minimum_filter(zbuf, size=2 * m + 1, mode="nearest")
        zn = np.where(inside, znear[row, col], np.inf)
        unoccluded &= z <= zn + (depth_tol_px + m) * footprint_mm * (1.0 + tan_view)
    visible = inside & unoccluded & (cos_view >= cos_lim)
    return visible, xy, cos_view
