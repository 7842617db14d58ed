"""Fig. 8: one state's displacement as 2D maps, on the textured 3D model, and over a camera image."""

from __future__ import annotations

import numpy as np

from ._common import (
    COLUMN_IN, MAGNITUDE_CMAP, PAGE_IN, SIGNED_CMAP, draw_surface, field_face_rgb, magnitude_norm,
    new_figure, projected_map, signed_norm, style,
)

__all__ = ["COMPONENTS", "component_values", "displacement_maps", "field_on_model", "field_on_image", "field_style"]

COMPONENTS = ("abs", "normal", "inplane", "x", "y", "z")
"""The displacement fields drawn by Fig. 8: |u|, along the normal, in-plane length, world x, y, z."""

_LABELS = {"abs": "|u| (nm)", "normal": "u normal (nm)", "inplane": "|u in-plane| (nm)",
           "x": "u x (nm)", "y": "u y (nm)", "z": "u z (nm)"}
_SIGNED = {"normal", "x", "y", "z"}


def component_values(u_nm, normals, component: str) -> np.ndarray:
    """One displacement field per vertex, nm: ``abs``, ``normal``, ``inplane``, ``x``, ``y`` or ``z``."""
    u = np.asarray(u_nm, float)
    n = np.asarray(normals, float)
    if component == "abs":
        return np.linalg.norm(u, axis=1)
    un = np.einsum("ij,ij->i", u, n)
    if component == "normal":
        return un
    if component == "inplane":
        return np.linalg.norm(u - un[:, None] * n, axis=1)
    if component in ("x", "y", "z"):
        return u[:, "xyz".index(component)]
    raise ValueError(f"component must be one of {COMPONENTS}, got {component!r}")


def field_style(name: str, values, *, signed: bool | None = None, label: str | None = None):
    """(cmap, norm, label) of a field: diverging about 0 when signed, viridis from 0 otherwise."""
    signed = (name in _SIGNED) if signed is None else signed
    norm = signed_norm(values) if signed else magnitude_norm(values)
    return (SIGNED_CMAP if signed else MAGNITUDE_CMAP), norm, (label or _LABELS.get(name, name))


def _state_title(state, time_s, iop_mmhg) -> str:
    return f"state {state}: t = {time_s:.1f} s, IOP = {iop_mmhg:.1f} mmHg"


def displacement_maps(points_mm, faces, normals, u_nm, *, state=0, time_s=0.0, iop_mmhg=0.0,
                      components=COMPONENTS, fig=None):
    """|u| and each component of one state as 2D maps of the shell projected along its axis.

    Parameters
    ----------
    points_mm, faces, normals : (N, 3), (M, 3), (N, 3) ndarray
        The (display) mesh, mm, and outward unit normals.
    u_nm : (N, 3) ndarray
        Displacement in the world frame, nm; NaN where the vertex has no tuple.
    state, time_s, iop_mmhg
        For the title (the pressure of the state, mmHg).
    """
    with style():
        ncol = 3
        nrow = int(np.ceil(len(components) / ncol))
        fig = fig or new_figure(PAGE_IN, 0.36 * PAGE_IN * nrow)
        axes = np.atleast_1d(fig.subplots(nrow, ncol, sharex=True, sharey=True)).ravel()
        for ax, c in zip(axes, components):
            v = component_values(u_nm, normals, c)
            cmap, norm, label = field_style(c, v)
            art = projected_map(ax, points_mm, faces, normals, v, cmap=cmap, norm=norm)
            fig.colorbar(art, ax=ax, label=label, shrink=0.9)
            ax.set_title(label.replace(" (nm)", ""))
        for ax in axes[len(components):]:
            ax.set_visible(False)
        fig.suptitle(_state_title(state, time_s, iop_mmhg))
    return fig


def field_on_model(points_mm, faces, normals, values, *, name="abs", grey=None, view=(35.0, -60.0),
                   state=None, time_s=None, iop_mmhg=None, signed=None, label=None, ax=None):
    """A per-vertex field on the textured 3D model (grey texture where there is no value)."""
    cmap, norm, label = field_style(name, values, signed=signed, label=label)
    with style():
        fig = ax.figure if ax is not None else new_figure(COLUMN_IN, COLUMN_IN * 0.85)
        ax = ax or fig.add_subplot()
        draw_surface(ax, points_mm, faces, normals, view=view,
                     face_rgb=field_face_rgb(faces, values, cmap=cmap, norm=norm, grey=grey))
        from matplotlib.cm import ScalarMappable

        fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=ax, label=label, shrink=0.8)
        if state is not None:
            ax.set_title(_state_title(state, time_s, iop_mmhg))
    return fig


def field_on_image(image, pixels_xy, values, *, name="abs", camera="", state=None, time_s=None,
                   iop_mmhg=None, signed=None, label=None, ax=None):
    """A per-vertex field drawn over a camera's reference image at the vertices' pixels (Eq. 5).

    ``image`` (H, W): e.g. the reference state's mean intensity (``phase/<cam>.h5``);
    ``pixels_xy`` (N, 2) the vertices' pixels (x = column, y = row) in that camera, NaN where
    unseen; ``values`` (N,), NaN where there is no value.
    """
    v = np.asarray(values, float)
    ok = np.isfinite(v) & np.isfinite(pixels_xy).all(1)
    cmap, norm, label = field_style(name, v, signed=signed, label=label)
    with style():
        fig = ax.figure if ax is not None else new_figure(COLUMN_IN, COLUMN_IN * 0.85)
        ax = ax or fig.add_subplot()
        ax.imshow(image, cmap="gray", interpolation="nearest")
        sc = ax.scatter(pixels_xy[ok, 0], pixels_xy[ok, 1], c=v[ok], s=1.0, cmap=cmap, norm=norm,
                        linewidths=0, alpha=0.8, rasterized=True)
        fig.colorbar(sc, ax=ax, label=label, shrink=0.8)
        ax.set_xlabel("column (px)")
        ax.set_ylabel("row (px)")
        ax.set_xlim(-0.5, image.shape[1] - 0.5)
        ax.set_ylim(image.shape[0] - 0.5, -0.5)
        t = f"{camera} reference image"
        if state is not None:
            t += "\n" + _state_title(state, time_s, iop_mmhg)
        ax.set_title(t)
    return fig
