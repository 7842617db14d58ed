"""Loading of the virtual inflation test: the IOP ramp and the displacement field.

The displacement (nm, world frame) of a surface point ``P`` at pressure ``p`` is

    u(P, p) = A * g(p) * U(P) + g(p) * u_rb

with ``g`` the load response of a stiffening tissue, ``g(p) = (1 - exp(-(p - p0)/pc)) /
(1 - exp(-(pmax - p0)/pc))`` (0 at the baseline, 1 at the peak, concave), ``U`` the unit field of a
pressurised shell clamped at its base (mostly normal, with a meridional component and local
high-gradient features: a bulging optic nerve head with a sharp rim for the sclera, a limbal
ring with a peak at a muscle insertion for the cornea), ``A`` scales the largest ``|u|`` on the
specimen at the peak to ``peak_displacement_nm``, and ``u_rb`` an optional rigid-body
translation. ``U`` is a smooth field of 3D space, so it can be evaluated at any point near the
surface (e.g. a reconstructed one).
"""

from __future__ import annotations

import json
import math
from functools import lru_cache
from pathlib import Path

import numpy as np

from .config import RigConfig, _full_rate_ticks
from .specimens import _GEOMETRY_FIELDS, Specimen, build_specimen, geometry_key, sample_surface

__all__ = ["schedule", "load_factor", "unit_field", "displacement", "true_displacement", "amplitude_nm"]

_RIGID_DIRECTION = np.array([0.48, -0.36, 0.80]) / np.linalg.norm([0.48, -0.36, 0.80])


def schedule(cfg: RigConfig) -> tuple[np.ndarray, np.ndarray]:
    """State times on the camera clock and chamber pressures.

    States start on phase-step cycles of the camera (``phase_steps / frame_rate_hz`` apart); the
    default samples the ramp with ``cfg.states`` states, ``full_rate`` takes every cycle.

    Returns
    -------
    time_s : (S,) ndarray
    iop_mmhg : (S,) ndarray
    """
    ticks = _full_rate_ticks(cfg)
    ramp_s = (cfg.iop_end_mmhg - cfg.iop_start_mmhg) / cfg.iop_rate_mmhg_s
    if not cfg.full_rate:
        last = len(ticks) - 1
        if cfg.unload:  # sample both halves so that the peak is a state
            peak = int(np.argmin(np.abs(ticks - ramp_s)))
            n_up = (cfg.states + 1) // 2
            up_idx = np.linspace(0, peak, n_up)
            down_idx = np.linspace(peak, last, cfg.states - n_up + 1)[1:]
            idx = np.rint(np.concatenate([up_idx, down_idx])).astype(int)
        else:
            idx = np.rint(np.linspace(0, last, cfg.states)).astype(int)
        ticks = ticks[idx]
    t = np.asarray(ticks, dtype=np.float64)
    up = cfg.iop_start_mmhg + cfg.iop_rate_mmhg_s * np.minimum(t, ramp_s)
    if cfg.unload:
        up = np.where(t > ramp_s, cfg.iop_end_mmhg - cfg.iop_rate_mmhg_s * (t - ramp_s), up)
    return t, up


def load_factor(cfg: RigConfig, iop_mmhg) -> np.ndarray:
    """Load response ``g(p)``: 0 at the baseline, 1 at the peak IOP, stiffening (concave)."""
    p = np.asarray(iop_mmhg, dtype=np.float64) - cfg.iop_start_mmhg
    span = cfg.iop_end_mmhg - cfg.iop_start_mmhg
    pc = cfg.stiffening_mmhg
    return (1.0 - np.exp(-p / pc)) / (1.0 - math.exp(-span / pc))


def unit_field(specimen: Specimen, points_mm: np.ndarray) -> np.ndarray:
    """Unnormalised displacement pattern ``U`` (N, 3) of the pressurised shell at points."""
    P = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    c = np.asarray(specimen.shell_center_mm)
    rv = P - c
    rho = np.linalg.norm(rv, axis=1)
    n = rv / np.maximum(rho, 1e-12)[:, None]
    theta = np.arccos(np.clip(n[:, 2], -1.0, 1.0))
    phi = np.arctan2(n[:, 1], n[:, 0])
    e_theta = np.stack([np.cos(theta) * np.cos(phi), np.cos(theta) * np.sin(phi), -np.sin(theta)], axis=1)
    xi = np.clip(theta / specimen.base_angle_rad, 0.0, 1.0)
    # Clamped edge: w and its slope vanish at the base; a mild asymmetry about the axis.
    w = np.cos(0.5 * math.pi * xi) ** 2 * (1.0 + 0.2 * np.sin(math.pi * xi) * np.cos(phi - 0.5))
    v = 0.25 * np.sin(math.pi * xi)
    R = specimen.shell_radius_mm
    U = v[:, None] * e_theta
    onh = specimen.features.get("onh")
    if onh is not None:
        ox, oy = onh["center_xy_mm"]
        r0 = onh["radius_mm"]
        d = np.hypot(P[:, 0] - ox, P[:, 1] - oy)
        # The nerve head bulges out and its rim (peripapillary sclera) carries a sharp ring.
        w = w + 0.45 * np.exp(-((d / (1.1 * r0)) ** 2)) + 0.25 * np.exp(-(((d - r0) / 0.35) ** 2))
        # ... and stretches the tissue radially from its centre. The direction is taken from the
        # nerve head's centre, not the shell's meridians: e_theta turns once around the apex,
        # which lies on the nerve head, and a term along it that does not vanish there would
        # make the field discontinuous at the apex (an unbounded strain).
        h = np.stack([P[:, 0] - ox, P[:, 1] - oy, np.zeros(len(P))], axis=1)
        h -= np.sum(h * n, axis=1)[:, None] * n
        U += (0.15 / r0) * np.exp(-((d / (1.3 * r0)) ** 2))[:, None] * h
    limbus = specimen.features.get("limbus")
    if limbus is not None:
        th_l = math.atan2(limbus["radius_mm"], limbus["z_mm"] - c[2])
        w = w + 0.6 * np.where(theta < th_l, np.cos(0.5 * math.pi * theta / th_l) ** 2, 0.0)
        dphi = np.angle(np.exp(1j * (phi - math.radians(limbus["muscle_azimuth_deg"]))))
        ring = np.exp(-((((theta - th_l) * R) / 0.3) ** 2)) * (1.0 + 1.5 * np.exp(-((dphi / 0.4) ** 2)))
        w = w + 0.35 * ring
    return w[:, None] * n + U


@lru_cache(maxsize=16)
def _amplitude(geometry: tuple, peak_nm: float) -> float:
    spec = build_specimen(_GeometryView(geometry))
    pts, _ = sample_surface(spec, 0.1)
    return peak_nm / float(np.max(np.linalg.norm(unit_field(spec, pts), axis=1)))


class _GeometryView:
    """The specimen name and geometry fields of a :func:`geometry_key`, as build_specimen reads a config."""

    def __init__(self, key: tuple):
        self.specimen = key[0]
        for name, value in zip(_GEOMETRY_FIELDS, key[1:]):
            setattr(self, name, value)


def amplitude_nm(cfg: RigConfig) -> float:
    """``A``: scale of the unit field so that the largest ``|u|`` at the peak is the configured one."""
    return _amplitude(geometry_key(cfg), float(cfg.peak_displacement_nm))


def displacement(cfg: RigConfig, points_mm: np.ndarray, iop_mmhg, *, specimen: Specimen | None = None,
                 unit: np.ndarray | None = None) -> np.ndarray:
    """True displacement (nm) at points for one or more pressures.

    Parameters
    ----------
    cfg : RigConfig
    points_mm : (N, 3) ndarray
        Points on (or near) the specimen surface at the reference state, world frame.
    iop_mmhg : float or (S,) array
    specimen, unit : optional
        Pre-built specimen and ``unit_field`` at the points (to avoid recomputing them).

    Returns
    -------
    (N, 3) ndarray for a scalar pressure, (S, N, 3) for an array.
    """
    spec = specimen or build_specimen(cfg)
    U = unit_field(spec, points_mm) if unit is None else unit
    g = load_factor(cfg, iop_mmhg)
    A = amplitude_nm(cfg)
    rb = cfg.rigid_body_nm * _RIGID_DIRECTION
    out = np.multiply.outer(g, A * U + rb)
    return out


def _as_config(rig) -> RigConfig:
    if isinstance(rig, RigConfig):
        return rig
    if isinstance(rig, (str, Path)):
        p = Path(rig)
        if p.is_dir():
            p = p / "truth" / "rig.json" if (p / "truth").is_dir() else p / "rig.json"
        rig = json.loads(p.read_text())
    if isinstance(rig, dict):
        return RigConfig.from_dict(rig.get("config", rig))
    raise TypeError(f"rig must be a RigConfig, a rig.json path or dict, or an experiment folder; got {type(rig)}")


def true_field(rig, points_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rig's true field in separable form: ``u(state s) = load[s] * base`` (nm).

    Returns
    -------
    load : (S,) ndarray
        The load factor of every state (0 at the reference for the default rig).
    base : (N, 3) ndarray
        The displacement field at the points for a load factor of 1, nm, world frame.

    Evaluating one state at a time from these costs no more memory than one state, and equals
    :func:`true_displacement` bit for bit.
    """
    cfg = _as_config(rig)
    spec = build_specimen(cfg)
    base = amplitude_nm(cfg) * unit_field(spec, points_mm) + cfg.rigid_body_nm * _RIGID_DIRECTION
    return load_factor(cfg, schedule(cfg)[1]), base


def true_displacement(rig, points_mm: np.ndarray, state=None, *, iop_mmhg=None) -> np.ndarray:
    """True displacement (nm, world frame) of the simulated specimen at any points and states.

    Parameters
    ----------
    rig : RigConfig, dict, str or Path
        The rig: a config, the parsed ``truth/rig.json``, its path, or the experiment folder.
    points_mm : (N, 3) ndarray
        Points on the specimen surface (reference state, world frame, mm).
    state : int or (S,) int array
        State index (0 = reference, displacement 0 for the default rig).
    iop_mmhg : float or array, optional
        Evaluate at these pressures instead of at states.

    Returns
    -------
    (N, 3) ndarray for a scalar state, (S, N, 3) for an array of states.
    """
    cfg = _as_config(rig)
    if iop_mmhg is None:
        if state is None:
            raise ValueError("give state or iop_mmhg")
        _, iop = schedule(cfg)
        iop_mmhg = iop[np.asarray(state)]
    return displacement(cfg, points_mm, iop_mmhg)
