"""A tiny synthetic results folder (displacement.h5, strain.h5, cameras.json, mesh.ply) with a known field.

The shell is a spherical cap (radius 12 mm) sampled on a grid; state s displaces every vertex by
``s * (a n + b t)`` nm, with ``n`` the outward normal and ``t`` a tangent, so every derived quantity
(normal component, in-plane magnitude, area-weighted means) has a closed form. A band of vertices has
no tuple (NaN), and vertex 0 loses its tuple in the last state only, as a real phase mask would.
Used by tests/results and tests/export (a unique module name, imported by their conftest.py).
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from espi3d.camera import Camera, look_at, save_cameras
from espi3d.io import write_ply
from espi3d.visibility import vertex_areas

RADIUS_MM = 12.0
NORMAL_NM_PER_STATE = 40.0
TANGENT_NM_PER_STATE = 15.0


def cap_mesh(n_side: int = 9, half_width_mm: float = 6.0):
    """(N, 3) vertices, (M, 3) faces and (N, 3) unit normals of a spherical cap on an n_side grid."""
    g = np.linspace(-half_width_mm, half_width_mm, n_side)
    x, y = np.meshgrid(g, g, indexing="xy")
    z = np.sqrt(RADIUS_MM**2 - x**2 - y**2)
    pts = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    faces = []
    for r in range(n_side - 1):
        for c in range(n_side - 1):
            a, b, d, e = r * n_side + c, r * n_side + c + 1, (r + 1) * n_side + c, (r + 1) * n_side + c + 1
            faces += [(a, b, e), (a, e, d)]
    normals = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    return pts, np.asarray(faces, np.int32), normals.astype(np.float32)


def tangent(normals: np.ndarray) -> np.ndarray:
    """(N, 3) unit tangent: the x axis projected onto each tangent plane."""
    ex = np.array([1.0, 0.0, 0.0])
    t = ex - (normals @ ex)[:, None] * normals
    return t / np.linalg.norm(t, axis=1, keepdims=True)


def true_u_nm(normals: np.ndarray, state: int) -> np.ndarray:
    return state * (NORMAL_NM_PER_STATE * normals + TANGENT_NM_PER_STATE * tangent(normals))


def uncovered(n: int) -> np.ndarray:
    """(N,) bool: vertices without a tuple in every state (every fifth one)."""
    return np.arange(n) % 5 == 4


def make_results(folder: Path, *, n_states: int = 4, n_side: int = 9, strain: bool = True, seed: int = 0,
                 derived_strain: bool = True) -> Path:
    """Write a complete synthetic results folder into ``folder`` and return it.

    ``derived_strain=False`` leaves ``direction_max``, ``area_change``, ``equivalent`` and
    ``max_shear`` out of ``strain.h5``, as the strain stage does (the results API derives them
    from ``E``); True writes them, as an older strain stage did.
    """
    rng = np.random.default_rng(seed)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    pts, faces, normals = cap_mesh(n_side)
    n = len(pts)
    s_idx = np.arange(n_states)
    u = np.stack([true_u_nm(normals.astype(np.float64), s) for s in s_idx]).astype(np.float32)
    sigma = np.broadcast_to(np.float32([2.0, 3.0, 6.0]), (n_states, n, 3)).copy()
    gone = uncovered(n)
    u[:, gone] = np.nan
    sigma[:, gone] = np.nan
    u[-1, 0] = np.nan
    tuple_size = np.where(gone, 0, np.where(np.arange(n) % 2 == 0, 4, 3)).astype(np.uint8)
    time_s = 2.0 * s_idx.astype(np.float64)
    iop = 10.0 + 5.0 * s_idx.astype(np.float64)
    with h5py.File(folder / "displacement.h5", "w") as f:
        f["points_mm"] = pts
        f["faces"] = faces
        f["normals"] = normals
        f.create_dataset("u_nm", data=u, chunks=(1, min(n, 64), 3))
        f.create_dataset("sigma_nm", data=sigma, chunks=(1, min(n, 64), 3))
        f["tuple_size"] = tuple_size
        f["matched"] = np.zeros((4, n), np.uint8)
        f["pixels_xy"] = np.zeros((4, n, 2), np.float32)
        f["condition"] = np.where(gone, np.nan, 1.5 + rng.random(n)).astype(np.float32)
        f["residual_chi2"] = np.zeros((n_states, n), np.float32)
        f["vertex_area_mm2"] = vertex_areas(pts, faces)
        f["time_s"] = time_s
        f["iop_mmhg"] = iop
        f.attrs["camera_names"] = json.dumps(["cam1", "cam2", "cam3", "cam4"])
        f.attrs["wavelength_nm"] = 532.0
        f.attrs["units_json"] = json.dumps({"points_mm": "mm", "u_nm": "nm"})
        f.attrs["version"] = "test"
        f.attrs["complete"] = 1
    if strain:
        t = tangent(normals.astype(np.float64))
        e2 = np.cross(normals, t)
        e_vals = (1e-4 * s_idx[:, None, None] * np.float32([1.0, 0.5, 0.1])) * np.ones((1, n, 1))
        principal = 1e-4 * s_idx[:, None, None] * np.float32([1.2, 0.4]) * np.ones((1, n, 1))
        fields = {
            "basis": np.stack([t, e2], axis=1).astype(np.float32),
            "E": e_vals,
            "E_sigma": np.full((n_states, n, 3), 1e-5),
            "principal": principal,
            "principal_sigma": np.full((n_states, n, 2), 2e-5),
            "direction_max": np.broadcast_to(t, (n_states, n, 3)),
            "area_change": principal.sum(axis=2),
            "equivalent": np.abs(principal).max(axis=2),
            "max_shear": (principal[..., 0] - principal[..., 1]) / 2,
        }
        with h5py.File(folder / "strain.h5", "w") as f:
            for k, v in fields.items():
                if not derived_strain and k in ("direction_max", "area_change", "equivalent", "max_shear"):
                    continue
                v = np.asarray(v, np.float32).copy()
                if v.ndim >= 2 and v.shape[0] == n_states and k != "basis":
                    v[:, gone] = np.nan
                    # Chunked by state and compressed, as the strain stage writes it (readers
                    # that reference the file, such as the XDMF export, must cope).
                    f.create_dataset(k, data=v, chunks=(1, min(n, 32)) + v.shape[2:], compression="gzip", shuffle=True)
                else:
                    f[k] = v
            f["n_gauge"] = np.full(n, 7, np.int32)
            f["time_s"] = time_s
            f["iop_mmhg"] = iop
            f.attrs["gauge_mm"] = 1.5
            f.attrs["complete"] = 1
    cams = []
    for k, az in enumerate((0.0, 90.0, 180.0, 270.0)):
        c = 200.0 * np.array([np.cos(np.radians(az)) * 0.5, np.sin(np.radians(az)) * 0.5, 0.87])
        R, tvec = look_at(c, [0.0, 0.0, RADIUS_MM])
        cams.append(Camera(f"cam{k + 1}", "PINHOLE", 640, 480, (2000.0, 2000.0, 320.0, 240.0), R, tvec))
    save_cameras(folder / "cameras.json", cams)
    write_ply(folder / "shape" / "mesh.ply", pts, faces, normals=normals, grey=(np.arange(n) % 256).astype(np.uint8))
    return folder
