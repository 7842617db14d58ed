"""Quality figures: per camera and state (valid pixels, speckle correlation, refreshes, noise), per
vertex (sigma, tuple size) and the displacement stage's consistency flags."""

from __future__ import annotations

import matplotlib
import numpy as np

from ._common import MAGNITUDE_CMAP, PAGE_IN, magnitude_norm, new_figure, projected_map, style

__all__ = ["camera_quality", "vertex_quality", "consistency_summary"]


def camera_quality(quality: dict, states=None, *, fig=None):
    """Per camera and state: valid-pixel fraction, correlation with the reference, phase noise.

    ``quality`` as from :func:`espi3d.report.data.phase_quality` (``{camera: {"valid_fraction",
    "correlation", "noise_rad", "refresh_states"}}``); reference refreshes are drawn as
    vertical lines. ``states`` (S,) is the abscissa (default 0..S-1).
    """
    panels = (("valid_fraction", "valid pixels (share of reference)", 1.0),
              ("correlation", "speckle correlation", 1.0), ("noise_rad", "phase noise (mrad)", 1e3))
    cmap = matplotlib.colormaps["tab10"]
    with style():
        fig = fig or new_figure(PAGE_IN, 0.33 * PAGE_IN)
        axes = fig.subplots(1, 3)
        for i, (cam, q) in enumerate(quality.items()):
            x = np.arange(len(q["correlation"])) if states is None else np.asarray(states)
            for ax, (key, label, scale) in zip(axes, panels):
                line, = ax.plot(x, scale * np.asarray(q[key], float), "-o", ms=2, color=cmap(i % 10), label=cam)
                line.set_gid(f"{cam}:{key}")
                for r in q.get("refresh_states", []):
                    ax.axvline(x[int(r)], color=cmap(i % 10), lw=0.6, ls=":")
        for ax, (_, label, _s) in zip(axes, panels):
            ax.set_xlabel("state")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3, lw=0.5)
        axes[0].legend(frameon=False)
        n_ref = sum(len(q.get("refresh_states", [])) for q in quality.values())
        fig.suptitle(f"per camera and state (dotted: reference refreshes, {n_ref} in all)")
    return fig


def vertex_quality(points_mm, faces, normals, sigma_nm, tuple_size, *, state=None, fig=None):
    """Per vertex: the propagated uncertainty |sigma| (nm) of one state and the tuple size (cameras)."""
    s = np.linalg.norm(np.asarray(sigma_nm, float), axis=1) if np.ndim(sigma_nm) == 2 else np.asarray(sigma_nm, float)
    t = np.asarray(tuple_size, float)
    with style():
        fig = fig or new_figure(PAGE_IN, 0.36 * PAGE_IN)
        a1, a2, a3 = fig.subplots(1, 3, width_ratios=(1, 1, 0.8))
        art = projected_map(a1, points_mm, faces, normals, s, cmap=MAGNITUDE_CMAP, norm=magnitude_norm(s))
        fig.colorbar(art, ax=a1, label="|sigma| (nm)", shrink=0.9)
        a1.set_title("uncertainty" + (f", state {state}" if state is not None else ""))
        tcmap = matplotlib.colors.ListedColormap(["0.8", "0.6", "0.45", (0.9, 0.62, 0.0), (0.0, 0.45, 0.7)])
        art = projected_map(a2, points_mm, faces, normals, t, cmap=tcmap,
                            norm=matplotlib.colors.BoundaryNorm(np.arange(-0.5, 5.5), 5))
        cb = fig.colorbar(art, ax=a2, label="tuple size (cameras)", shrink=0.9, ticks=range(5))
        cb.ax.tick_params(length=0)
        a2.set_title("tuple size")
        ok = np.isfinite(s)
        a3.hist(s[ok], bins=50, color="0.3")
        a3.set_xlabel("|sigma| (nm)")
        a3.set_ylabel("vertices")
        a3.set_title(f"median {np.median(s[ok]):.2f} nm" if ok.any() else "no values")
    return fig


def consistency_summary(consistency: dict, *, ax=None):
    """The consistency check of the displacement stage: noise scale per state and the flags raised.

    ``consistency`` is ``displacement.h5``'s ``consistency_json`` (``ok``, ``flags``,
    ``noise_scale`` (S,), ``residual_ratio_max``, ...).
    """
    with style():
        fig = ax.figure if ax is not None else new_figure(PAGE_IN * 0.6, 0.3 * PAGE_IN)
        ax = ax or fig.add_subplot()
        ns = np.asarray(consistency.get("noise_scale", []), float)
        ax.bar(np.arange(len(ns)), ns, color="0.4")
        ax.axhline(1.0, color="k", lw=0.6, ls="--")
        ax.set_xlabel("state")
        ax.set_ylabel("4-tuple residual / phase noise")
        flags = consistency.get("flags", [])
        ok = consistency.get("ok", not flags)
        ax.set_title(("consistent" if ok else "INCONSISTENT") + (": " + "; ".join(map(str, flags)) if flags else ", no flags"))
    return fig
