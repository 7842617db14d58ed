"""Truth phase change per pixel of a simulated experiment, from the documented truth/ files only.

``truth/displacement.h5`` samples the surface densely (points, normals, u per state) and
``truth/cameras.json`` holds each camera's measuring pose. Each camera sees the front-facing
samples that win a depth test at their pixel; the phase change of Eq. (2)
``phase_sign * 2 pi / lambda * (o_k - i) . u`` at the samples is interpolated linearly
(Delaunay on the projected samples) to the pixel centres. Pixels whose triangle has an edge
longer than ``max_edge_px`` in the image or ``max_edge_ratio`` times the median in 3D
(silhouettes, occlusion boundaries, holes) get NaN.
"""

from __future__ import annotations

import h5py
import numpy as np
from scipy.spatial import Delaunay

from espi3d.camera import load_cameras


def truth_phase(exp, camera: str, *, max_edge_px: float = 3.0, depth_tol_mm: float = 0.5,
                max_edge_ratio: float = 2.5) -> np.ndarray:
    """(S, H, W) float64 truth phase change of ``camera`` (NaN where the pixel sees no sample)."""
    cam = load_cameras(exp.truth_dir / "cameras.json")[camera]
    with h5py.File(exp.truth_dir / "displacement.h5", "r") as f:
        pts = f["points_mm"][:]
        nrm = f["normals"][:]
        u = f["u_nm"][:].astype(np.float64)  # (S, P, 3)
    o = cam.center_mm[None] - pts
    o /= np.linalg.norm(o, axis=1, keepdims=True)
    front = np.sum(nrm * o, axis=1) > 0.05
    xy, depth = cam.project(pts)
    inside = front & np.isfinite(xy).all(axis=1) & cam.in_image(xy)
    idx = np.flatnonzero(inside)
    # Depth test on cells of about two sample spacings (a pixel of a full-size camera is
    # smaller than the sample spacing, so a per-pixel z-buffer would not see occluders).
    p_sorted = np.sort(np.linalg.norm(np.diff(pts[idx][:2000], axis=0), axis=1))
    spacing_mm = float(np.median(p_sorted)) if p_sorted.size else 0.1
    d = cam.intrinsics
    cell = max(1, int(round(2 * spacing_mm * d["fx"] / float(np.median(depth[idx])))))
    col = np.floor(xy[idx, 0] / cell).astype(int)
    row = np.floor(xy[idx, 1] / cell).astype(int)
    zbuf = np.full((cam.height // cell + 2, cam.width // cell + 2), np.inf)
    np.minimum.at(zbuf, (row, col), depth[idx])
    vis = idx[depth[idx] <= zbuf[row, col] + depth_tol_mm]
    illum = exp.illumination_at(pts[vis])
    e = o[vis] - illum
    k = exp.phase_sign * 2 * np.pi / exp.wavelength_nm
    ph = k * np.einsum("pk,spk->sp", e, u[:, vis])  # (S, V)
    tri = Delaunay(xy[vis])
    simp = tri.simplices
    pv = xy[vis]
    edge = np.max(np.stack([np.linalg.norm(pv[simp[:, a]] - pv[simp[:, b]], axis=1) for a, b in ((0, 1), (1, 2), (2, 0))]), axis=0)
    # Triangles that join two surface layers (or skip over a hole) are long in 3D.
    p3 = pts[vis]
    edge3 = np.max(np.stack([np.linalg.norm(p3[simp[:, a]] - p3[simp[:, b]], axis=1) for a, b in ((0, 1), (1, 2), (2, 0))]), axis=0)
    good_tri = (edge <= max_edge_px) & (edge3 <= max_edge_ratio * np.median(edge3))
    yy, xx = np.mgrid[:cam.height, :cam.width]
    q = np.stack([xx.ravel() + 0.5, yy.ravel() + 0.5], axis=1)  # pixel centres, COLMAP convention
    s = tri.find_simplex(q)
    ok = (s >= 0)
    ok[ok] = good_tri[s[ok]]
    out = np.full((ph.shape[0], q.shape[0]), np.nan)
    T = tri.transform[s[ok]]
    bary = np.einsum("nij,nj->ni", T[:, :2], q[ok] - T[:, 2])
    w = np.concatenate([bary, 1 - bary.sum(axis=1, keepdims=True)], axis=1)  # (M, 3)
    verts = simp[s[ok]]
    out[:, ok] = np.einsum("nk,snk->sn", w, ph[:, verts])
    return out.reshape(ph.shape[0], cam.height, cam.width)
