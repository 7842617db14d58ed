"""True surface strain of the virtual rig's displacement field on its true surface.

The rig's displacement is ``u(P, p) = A g(p) U(P) + g(p) u_rb`` (:mod:`espi3d.rig.loading`) with
``U`` a smooth field of 3D space, so the true surface displacement gradient at a point is that of
``U`` along the true surface's tangent plane, times ``A g(p)``: it is computed once per point by
central differences of ``U`` (step ``1e-4`` mm: truncation ~1e-8 and rounding ~1e-12 of the
gradient) and scaled per state. Points are first moved onto the true surface (the nearest of
the specimen's analytic primitives: spheres, cylinders, disks), whose normal gives the tangent
plane. The rigid translation ``u_rb`` has no gradient. Strains follow
:func:`espi3d.strain.core.strain_from_gradient` (Green-Lagrange, exact in the gradient).
"""

from __future__ import annotations

import numpy as np

from ..strain.core import (
    NM_PER_MM,
    strain_from_components,
    strain_from_gradient,
    tangent_basis,
    tensor_from_basis,
    tensor_to_basis,
)
from .loading import _as_config, amplitude_nm, load_factor, schedule, unit_field
from .specimens import build_specimen

__all__ = ["true_strain", "true_surface", "true_gradient"]


def true_surface(specimen, points_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest point of the specimen's true surface and its outward normal.

    Parameters
    ----------
    specimen : espi3d.rig.specimens.Specimen
    points_mm : (N, 3) ndarray

    Returns
    -------
    surface_mm : (N, 3) ndarray
        The point moved onto the nearest specimen primitive.
    normals : (N, 3) ndarray
        Its outward unit normal.
    distance_mm : (N,) ndarray
        Distance from the point to that primitive.
    """
    P = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    best = np.full(len(P), np.inf)
    surf = P.copy()
    nrm = np.tile([0.0, 0.0, 1.0], (len(P), 1))
    for prim in specimen.specimen_primitives:
        p = prim.params
        if prim.kind == "sphere":
            cx, cy, cz, R, zmin, zmax = p
            rv = P - [cx, cy, cz]
            rho = np.maximum(np.linalg.norm(rv, axis=1), 1e-12)
            n = rv / rho[:, None]
            s = np.array([cx, cy, cz]) + R * n
            d = np.abs(rho - R) + np.maximum(zmin - s[:, 2], 0) + np.maximum(s[:, 2] - zmax, 0)
        elif prim.kind == "cylinder":
            ax, ay, r, z0, z1 = p
            h = P[:, :2] - [ax, ay]
            rh = np.maximum(np.linalg.norm(h, axis=1), 1e-12)
            n = np.concatenate([h / rh[:, None], np.zeros((len(P), 1))], axis=1)
            s = np.concatenate([np.array([ax, ay]) + r * h / rh[:, None], P[:, 2:]], axis=1)
            d = np.abs(rh - r) + np.maximum(z0 - P[:, 2], 0) + np.maximum(P[:, 2] - z1, 0)
        elif prim.kind == "disk":
            ax, ay, z, r_in, r_out = p
            rh = np.linalg.norm(P[:, :2] - [ax, ay], axis=1)
            n = np.tile([0.0, 0.0, 1.0], (len(P), 1))
            s = np.concatenate([P[:, :2], np.full((len(P), 1), z)], axis=1)
            d = np.abs(P[:, 2] - z) + np.maximum(r_in - rh, 0) + np.maximum(rh - r_out, 0)
        elif prim.kind == "cone":
            top, ax, r, k, L = np.asarray(p[:3]), np.asarray(p[3:6]), p[6], p[7], p[8]
            w = P - top
            sd = np.clip(-(w @ ax), 0.0, L)
            perp = w - (w @ ax)[:, None] * ax
            rh = np.maximum(np.linalg.norm(perp, axis=1), 1e-12)
            radial = perp / rh[:, None]
            n = (radial + k * ax) / np.sqrt(1.0 + k * k)
            s = top - sd[:, None] * ax + (r + k * sd)[:, None] * radial
            # the tangent plane holds the cone's generator through s: P's foot on it is on the cone
            off = np.sum((P - s) * n, axis=1)
            s = P - off[:, None] * n
            d = np.abs(off)
            # a foot beyond the cone's ends: the nearest point is on its end circle
            s_foot = -((s - top) @ ax)
            for lo, end in ((s_foot < 0.0, 0.0), (s_foot > L, L)):
                s[lo] = top - end * ax + (r + k * end) * radial[lo]
                d[lo] = np.linalg.norm(P[lo] - s[lo], axis=1)
        elif prim.kind == "tdisk":
            top, ax, r = np.asarray(p[:3]), np.asarray(p[3:6]), p[6]
            h = np.sum((P - top) * ax, axis=1)
            inplane = P - h[:, None] * ax - top
            rh = np.linalg.norm(inplane, axis=1)
            n = np.tile(ax, (len(P), 1))
            s = top + inplane * np.minimum(1.0, r / np.maximum(rh, 1e-12))[:, None]
            d = np.abs(h) + np.maximum(rh - r, 0)
        else:  # pragma: no cover - specimens are made of the kinds above
            continue
        take = d < best
        best[take], surf[take], nrm[take] = d[take], s[take], n[take]
    return surf, nrm, best


def true_gradient(rig, points_mm: np.ndarray, *, step_mm: float = 1e-4):
    """Surface gradient of the rig's unit field ``A U`` at the nearest true-surface points.

    Returns
    -------
    G_unit : (N, 3, 2) ndarray
        Dimensionless displacement gradient at load factor ``g = 1`` in ``basis``.
    basis : (N, 2, 3) ndarray
        Tangent basis of the true surface (:func:`espi3d.strain.core.tangent_basis`).
    surface_mm, normals : (N, 3) ndarray
        The true-surface points and their normals.
    """
    cfg = _as_config(rig)
    spec = build_specimen(cfg)
    surf, nrm, _ = true_surface(spec, points_mm)
    basis = tangent_basis(nrm)
    A = amplitude_nm(cfg)
    cols = []
    for k in range(2):
        t = basis[:, k] * step_mm
        cols.append((unit_field(spec, surf + t) - unit_field(spec, surf - t)) / (2 * step_mm))
    G = np.stack(cols, axis=-1) * (A / NM_PER_MM)
    return G, basis, surf, nrm


def true_strain(rig, points_mm: np.ndarray, state=None, *, iop_mmhg=None, basis: np.ndarray | None = None,
                step_mm: float = 1e-4) -> dict:
    """True surface strain of the simulated specimen at any points and states.

    Parameters
    ----------
    rig : RigConfig, dict, str or Path
        As for :func:`espi3d.rig.true_displacement`.
    points_mm : (N, 3) ndarray
        Points on (or within a fraction of a millimetre of) the specimen surface, mm.
    state : int or (S,) int array
        State index (0 = reference: zero strain).
    iop_mmhg : float or array, optional
        Evaluate at these pressures instead of at states.
    basis : (N, 2, 3) ndarray, optional
        Express ``E`` in this tangent basis (e.g. the measured one of ``strain.h5``): the true
        3D tangent tensor is projected on it. Default: the true surface's own basis.
    step_mm : float, optional
        Central-difference step.

    Returns
    -------
    dict
        ``E`` (S, N, 3) or (N, 3) (E11, E22, E12 in ``basis``), ``principal`` (..., 2),
        ``direction_max`` (..., 3), ``area_change``, ``max_shear``, ``equivalent`` (...),
        and ``basis`` (N, 2, 3), ``normals`` (N, 3) of the true surface, ``surface_mm`` (N, 3).
    """
    cfg = _as_config(rig)
    if iop_mmhg is None and state is None:
        raise ValueError("give state or iop_mmhg")
    p = schedule(cfg)[1][np.asarray(state)] if iop_mmhg is None else iop_mmhg
    g = np.asarray(load_factor(cfg, p), dtype=np.float64)
    scalar = g.ndim == 0
    g = np.atleast_1d(g)
    Gu, bt, surf, nrm = true_gradient(cfg, points_mm, step_mm=step_mm)
    res = strain_from_gradient(g[:, None, None, None] * Gu[None], bt[None])
    if basis is not None:
        b = np.asarray(basis, dtype=np.float64)
        E = tensor_to_basis(tensor_from_basis(res["E"], bt[None]), b[None])
        res = strain_from_components(E, b[None])
    out = {k: res[k] for k in ("E", "principal", "direction_max", "area_change", "max_shear", "equivalent")}
    if scalar:
        out = {k: v[0] for k, v in out.items()}
    out.update(basis=bt if basis is None else np.asarray(basis, dtype=np.float64), normals=nrm, surface_mm=surf)
    return out
