"""Regions of the virtual rig's specimen where accuracy is hardest: the grazing rim and the stump.

Issue 18 asks for accuracy, coverage and sigma figures in these regions separately:

* ``rim``: the specimen surface within ``rim_band_mm`` (default 1 mm) in height of its lowest
  visible circle (where the clamp or cup meets it), the part seen at the most grazing angles;
* ``stump``: the optic-nerve stump and its base, i.e. the points within ``stump_band_mm``
  (default 0.3 mm) of the stump's radius about its axis (side, top and the crease at its base);
* ``rest``: everything else.

The masks are computed from the rig's geometry (``truth/rig.json`` or a :class:`RigConfig`),
so they serve any set of points near the true surface (a reconstructed mesh, the truth sample).
"""

from __future__ import annotations

import numpy as np

__all__ = ["true_regions", "REGIONS"]

REGIONS = ("rim", "stump", "rest")


def true_regions(rig, points_mm: np.ndarray, *, rim_band_mm: float = 1.0, stump_band_mm: float = 0.3) -> dict:
    """Masks of the rim, stump and rest regions at points near the specimen surface.

    Parameters
    ----------
    rig : RigConfig, dict, str or Path
        As for :func:`espi3d.rig.true_displacement` (the experiment folder works).
    points_mm : (N, 3) ndarray
        Points on (or near) the specimen surface, world frame, mm.
    rim_band_mm : float
        Height band above the specimen's lowest visible circle counted as the rim.
    stump_band_mm : float
        Margin beyond the stump's radius about its axis counted as the stump.

    Returns
    -------
    dict
        ``rim``, ``stump``, ``rest``: (N,) bool (disjoint: the stump wins over the rim), and
        ``rim_z_mm``: the height of the lowest visible circle.
    """
    from .loading import _as_config
    from .specimens import build_specimen

    cfg = _as_config(rig)
    spec = build_specimen(cfg)
    P = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    z_low = min(_lowest_z(p) for p in spec.specimen_primitives)
    rim = P[:, 2] <= z_low + rim_band_mm
    stump = np.zeros(len(P), dtype=bool)
    onh = spec.features.get("onh")
    if onh is not None:
        ox, oy = onh["center_xy_mm"]
        axis = np.asarray(onh.get("axis", (0.0, 0.0, 1.0)))
        foot = np.array([ox, oy, onh["top_z_mm"]]) if "top_mm" not in onh else np.asarray(onh["top_mm"])
        w = P - foot
        d_axis = np.linalg.norm(w - (w @ axis)[:, None] * axis, axis=1)
        stump = d_axis <= onh["radius_mm"] + stump_band_mm
    rim &= ~stump
    return {"rim": rim, "stump": stump, "rest": ~(rim | stump), "rim_z_mm": float(z_low)}


def _lowest_z(prim) -> float:
    """Lowest height of a specimen primitive's surface, mm."""
    p = prim.params
    if prim.kind == "sphere":
        return max(p[4], p[2] - p[3])
    if prim.kind == "cylinder":
        return p[3]
    if prim.kind == "disk":
        return p[2]
    if prim.kind in ("cone", "tdisk"):  # on the stump, above the shell: never the lowest
        return np.inf
    raise ValueError(f"no height for primitive kind {prim.kind!r}")
