"""Fig. 9: surface means against time and against IOP, loading and unloading, whole surface and regions."""

from __future__ import annotations

import matplotlib
import numpy as np

from ._common import COLUMN_IN, PAGE_IN, new_figure, style

__all__ = ["mean_curves", "region_curves", "AGAINST"]

AGAINST = {"time_s": "time (s)", "iop_mmhg": "IOP (mmHg)"}
"""Abscissae of the curves and their axis labels."""

_QUANTITY = {"mean_abs_nm": ("std_abs_nm", "mean |u|"), "mean_normal_nm": ("std_normal_nm", "mean u normal")}


def _branches(curve) -> list[tuple[str, np.ndarray]]:
    """State indices of the loading and the unloading branch (a state where IOP turns is in both)."""
    loading = np.asarray(curve.get("loading", np.ones(len(curve["iop_mmhg"]), bool)), bool)
    up = np.flatnonzero(loading)
    down = np.flatnonzero(~loading)
    out = [("loading", up)]
    if down.size:
        out.append(("unloading", np.r_[up[-1], down] if up.size else down))
    return out


def _plot_curve(ax, x, curve, key, *, colour, label, spread=True, sigma=True):
    std_key = _QUANTITY.get(key, (None,))[0]
    for branch, idx in _branches(curve):
        ls, mk = ("-", "o") if branch == "loading" else ("--", "s")
        y = np.asarray(curve[key], float)[idx]
        line, = ax.plot(x[idx], y, ls=ls, marker=mk, ms=2.5, color=colour,
                        label=f"{label}, {branch}" if len(_branches(curve)) > 1 else label)
        line.set_gid(f"{key}:{branch}")
        if spread and std_key in curve:
            s = np.asarray(curve[std_key], float)[idx]
            ax.fill_between(x[idx], y - s, y + s, color=colour, alpha=0.15, lw=0)
        if sigma and "mean_sigma_nm" in curve:
            ax.errorbar(x[idx], y, yerr=np.asarray(curve["mean_sigma_nm"], float)[idx], fmt="none",
                        ecolor=colour, elinewidth=0.6, capsize=1.5)


def mean_curves(curve, *, quantities=("mean_abs_nm", "mean_normal_nm"), fig=None, title="whole surface"):
    """Mean |u| and mean normal displacement against time and against IOP.

    Parameters
    ----------
    curve : dict
        As returned by ``Results.mean_curve()``: ``time_s``, ``iop_mmhg``, ``mean_abs_nm``,
        ``std_abs_nm``, ``mean_normal_nm``, ``std_normal_nm``, ``mean_sigma_nm`` (S,) and
        ``loading`` (S,) bool.

    Notes
    -----
    Lines are the area-weighted surface means (solid: loading, dashed: unloading); the band is
    their spread over the surface (one standard deviation) and the error bars the mean
    propagated standard uncertainty sigma. Each line's gid is ``"<quantity>:<branch>"``.
    """
    colours = ("tab:blue", "tab:orange", "tab:green", "tab:red")
    with style():
        fig = fig or new_figure(PAGE_IN, 0.4 * PAGE_IN)
        axes = fig.subplots(1, 2, sharey=True)
        for ax, (xk, xl) in zip(axes, AGAINST.items()):
            x = np.asarray(curve[xk], float)
            for q, c in zip(quantities, colours):
                _plot_curve(ax, x, curve, q, colour=c, label=_QUANTITY.get(q, (None, q))[1])
            ax.set_xlabel(xl)
            ax.grid(alpha=0.3, lw=0.5)
        axes[0].set_ylabel("displacement (nm)")
        axes[0].legend(frameon=False)
        fig.suptitle(title)
    return fig


def region_curves(curves: dict, *, quantity="mean_normal_nm", against="iop_mmhg", unit="nm",
                  ylabel=None, ax=None, title=None):
    """One quantity of several regions' curves against IOP (or time), loading and unloading.

    ``curves`` maps a region's name to its curve dict (``Results.mean_curve(mask)`` or a strain
    curve); each line's gid is ``"<region>:<branch>"``.
    """
    if against not in AGAINST:
        raise ValueError(f"against must be one of {tuple(AGAINST)}, got {against!r}")
    with style():
        fig = ax.figure if ax is not None else new_figure(COLUMN_IN, 0.8 * COLUMN_IN)
        ax = ax or fig.add_subplot()
        cmap = matplotlib.colormaps["tab10"]
        for i, (name, curve) in enumerate(curves.items()):
            x = np.asarray(curve[against], float)
            for branch, idx in _branches(curve):
                line, = ax.plot(x[idx], np.asarray(curve[quantity], float)[idx], ls="-" if branch == "loading" else "--",
                                marker="o" if branch == "loading" else "s", ms=2.5, color=cmap(i % 10),
                                label=name if branch == "loading" else None)
                line.set_gid(f"{name}:{branch}")
        ax.set_xlabel(AGAINST[against])
        ax.set_ylabel(ylabel or f"{quantity.replace('_nm', '').replace('_', ' ')} ({unit})")
        ax.grid(alpha=0.3, lw=0.5)
        ax.legend(frameon=False)
        if title:
            ax.set_title(title)
    return fig
