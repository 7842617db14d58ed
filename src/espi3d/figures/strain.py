"""Strain figures (from ``strain.h5``): principal strain and area change maps, principal directions."""

from __future__ import annotations

import numpy as np

from ._common import COLUMN_IN, PAGE_IN, SIGNED_CMAP, draw_surface, new_figure, projected_map, signed_norm, style, view_basis

__all__ = ["MICRO", "strain_maps", "principal_glyphs"]

MICRO = 1e6
"""Strains are drawn in microstrain (1e-6, dimensionless Green-Lagrange strain x 1e6)."""


def strain_maps(points_mm, faces, normals, principal, area_change, *, state=0, time_s=0.0, iop_mmhg=0.0,
                percentile: float = 98.0, fig=None):
    """Max and min principal Green-Lagrange strain and area change (J - 1) of one state as 2D maps.

    ``principal`` (N, 2) max, min; ``area_change`` (N,); dimensionless, NaN where no gauge fit.
    All three share one colour scale centred on 0, in microstrain, up to the ``percentile`` of
    |strain| (strain peaks at geometric steps such as the optic-nerve head would wash out the
    rest of the shell).
    """
    fields = {"max principal": principal[:, 0], "min principal": principal[:, 1], "area change J-1": area_change}
    vals = {k: MICRO * np.asarray(v, float) for k, v in fields.items()}
    norm = signed_norm(np.concatenate(list(vals.values())), percentile)
    with style():
        fig = fig or new_figure(PAGE_IN, 0.36 * PAGE_IN)
        axes = fig.subplots(1, 3, sharex=True, sharey=True)
        for ax, (k, v) in zip(axes, vals.items()):
            art = projected_map(ax, points_mm, faces, normals, v, cmap=SIGNED_CMAP, norm=norm)
            ax.set_title(k)
        fig.colorbar(art, ax=list(axes), label="strain (microstrain)", shrink=0.9)
        fig.suptitle(f"state {state}: t = {time_s:.1f} s, IOP = {iop_mmhg:.1f} mmHg")
    return fig


def principal_glyphs(points_mm, faces, normals, direction_max, principal, *, grey=None, view=(90.0, -90.0),
                     max_glyphs: int = 600, ax=None, title=None):
    """Principal directions as glyphs on the 3D model: a bar along each principal direction.

    Bars along ``direction_max`` (N, 3) and along normal x it, their lengths proportional to
    |E1| and |E2| (``principal`` (N, 2)), red for tension and blue for compression, at an evenly
    spaced subset of ``max_glyphs`` vertices drawn over the textured model in ``view``.
    """
    from matplotlib.collections import LineCollection

    p = np.asarray(points_mm, float)
    n = np.asarray(normals, float)
    d1 = np.asarray(direction_max, float)
    e = np.asarray(principal, float)
    right, up, to_viewer = view_basis(*view)
    ok = np.flatnonzero(np.isfinite(e).all(1) & np.isfinite(d1).all(1) & (n @ to_viewer > 0.2))
    ok = ok[:: max(1, len(ok) // max_glyphs)]
    extent = np.ptp(p @ right)
    scale = 0.5 * extent / np.sqrt(max(len(ok), 1)) / max(np.nanmax(np.abs(e[ok])) if ok.size else 1.0, 1e-30)
    d2 = np.cross(n, d1)
    segs, cols = [], []
    for d, k in ((d1, 0), (d2, 1)):
        half = d[ok] * (scale * np.abs(e[ok, k]))[:, None]
        a, b = p[ok] - half, p[ok] + half
        segs.append(np.stack([np.stack([a @ right, a @ up], 1), np.stack([b @ right, b @ up], 1)], 1))
        cols.append(np.where(e[ok, k] >= 0, 0, 1))
    segs = np.concatenate(segs)
    cols = np.concatenate(cols)
    g = np.full(len(p), 0.8) if grey is None else np.asarray(grey, float)
    with style():
        fig = ax.figure if ax is not None else new_figure(COLUMN_IN, COLUMN_IN * 0.9)
        ax = ax or fig.add_subplot()
        draw_surface(ax, p, faces, n, face_rgb=np.repeat(g[faces].mean(1)[:, None], 3, 1), view=view)
        lc = LineCollection(segs, colors=np.array([(0.75, 0.1, 0.1), (0.1, 0.25, 0.8)])[cols], linewidths=0.8)
        ax.add_collection(lc)
        ax.set_title(title or "principal directions (red tension, blue compression)")
        fig.glyph_count = len(ok)
    return fig
