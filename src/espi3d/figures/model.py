"""Figures of the 3D model: the textured mesh, its distance to a true surface, and coverage (Fig. 7)."""

from __future__ import annotations

import numpy as np

from ._common import (
    COLUMN_IN, PAGE_IN, SIGNED_CMAP, draw_surface, new_figure, projected_map, signed_norm, style,
)

__all__ = ["shape_view", "distance_to_truth", "shape_error", "vertices_on_phase", "coverage_model",
           "coverage_percentages"]

TUPLE_COLOURS = {0: (0.78, 0.78, 0.78), 3: (0.90, 0.62, 0.0), 4: (0.0, 0.45, 0.70)}
"""Colours of no tuple, 3-tuple and 4-tuple vertices (Okabe-Ito orange and blue, colour-blind safe)."""


def shape_view(points_mm, faces, normals, grey=None, *, view=(35.0, -60.0), ax=None, title="3D model"):
    """The mesh with its grey texture seen from ``view`` = (elevation, azimuth) in degrees.

    Parameters
    ----------
    points_mm, faces, normals : (N, 3), (M, 3), (N, 3) ndarray
        The (display) mesh, mm.
    grey : (N,) ndarray, optional
        Per-vertex grey 0..1 (the texture of ``shape/mesh.ply``); uniform light grey without it.
    """
    with style():
        fig = ax.figure if ax is not None else new_figure(COLUMN_IN, COLUMN_IN * 0.85)
        ax = ax or fig.add_subplot()
        g = np.full(len(points_mm), 0.75) if grey is None else np.asarray(grey, float)
        draw_surface(ax, points_mm, faces, normals, face_rgb=np.repeat(g[faces].mean(1)[:, None], 3, 1), view=view)
        ax.set_title(f"{title} (elev {view[0]:.0f}, azim {view[1]:.0f} deg)")
    return fig


def distance_to_truth(points_mm, truth_points_mm, truth_normals) -> np.ndarray:
    """Signed distance of each point to a densely sampled true surface, mm.

    Point-to-plane distance to the tangent plane of the nearest truth sample (positive outward),
    which for a truth sampled at 0.1 mm differs from the exact surface distance by < 1 um on the
    paper's shells (curvature radius >= 10 mm: 0.05^2 / (2 * 10) mm).
    """
    from scipy.spatial import cKDTree

    tp = np.asarray(truth_points_mm, float)
    _, j = cKDTree(tp).query(np.asarray(points_mm, float))
    return np.einsum("ij,ij->i", np.asarray(points_mm, float) - tp[j], np.asarray(truth_normals, float)[j])


def shape_error(points_mm, faces, normals, distance_mm, *, weights=None, fig=None):
    """Table 1 as a picture: the distance to the true surface as a map and a histogram.

    The title gives the area-weighted mean ``e_mu`` and standard deviation ``e_sigma`` of the
    distance, in um. ``distance_mm`` (N,) from :func:`distance_to_truth`.
    """
    d_um = 1e3 * np.asarray(distance_mm, float)
    w = np.ones(len(d_um)) if weights is None else np.asarray(weights, float)
    ok = np.isfinite(d_um)
    mu = float(np.average(d_um[ok], weights=w[ok]))
    sd = float(np.sqrt(np.average((d_um[ok] - mu) ** 2, weights=w[ok])))
    with style():
        fig = fig or new_figure(PAGE_IN, 0.42 * PAGE_IN)
        a1, a2 = fig.subplots(1, 2, width_ratios=(1.2, 1))
        norm = signed_norm(d_um)
        art = projected_map(a1, points_mm, faces, normals, d_um, cmap=SIGNED_CMAP, norm=norm)
        fig.colorbar(art, ax=a1, label="distance to truth (um)")
        a1.set_title("reconstruction - true surface")
        a2.hist(d_um[ok], bins=60, weights=w[ok] / w[ok].sum() * 100, color="0.3")
        a2.set_xlabel("distance to truth (um)")
        a2.set_ylabel("share of the surface (%)")
        a2.set_title(f"e_mu = {mu:.1f} um, e_sigma = {sd:.1f} um")
        fig.e_mu_um, fig.e_sigma_um = mu, sd
    return fig


def vertices_on_phase(phase_rad, pixels_xy, seen, *, camera="", state=None, max_points: int = 4000, ax=None):
    """Fig. 7a: the mesh vertices projected on a camera's phase map (matching function M, Eq. 5).

    Parameters
    ----------
    phase_rad : (H, W) ndarray
        The camera's unwrapped phase change of one state, rad (NaN where invalid).
    pixels_xy : (N, 2) ndarray
        Each vertex's pixel (x = column, y = row) in this camera.
    seen : (N,) bool ndarray
        Vertices the camera sees with good modulation.
    max_points : int
        Vertices drawn, an evenly spaced subset (a dot per vertex hides the map).
    """
    idx = np.flatnonzero(np.asarray(seen, bool) & np.isfinite(pixels_xy).all(1))
    idx = idx[:: max(1, len(idx) // max_points)]
    with style():
        fig = ax.figure if ax is not None else new_figure(COLUMN_IN, COLUMN_IN * 0.85)
        ax = ax or fig.add_subplot()
        import matplotlib

        # invalid pixels (NaN) in light grey, so that the frame and the specimen's outline read
        cmap = matplotlib.colormaps["cividis"].with_extremes(bad="0.85")
        im = ax.imshow(phase_rad, cmap=cmap, interpolation="nearest")
        fig.colorbar(im, ax=ax, label="phase change (rad)", shrink=0.8)
        ax.scatter(pixels_xy[idx, 0], pixels_xy[idx, 1], s=0.3, c="tab:red", linewidths=0, label="vertices")
        ax.set_xlabel("column (px)")
        ax.set_ylabel("row (px)")
        ax.set_title(f"{camera} vertices on the phase map" + (f", state {state}" if state is not None else ""))
        ax.set_xlim(-0.5, phase_rad.shape[1] - 0.5)
        ax.set_ylim(phase_rad.shape[0] - 0.5, -0.5)
    return fig


def coverage_percentages(tuple_size, weights) -> dict:
    """Area-weighted shares (%) of the surface with a 3- or 4-tuple (``coverage``, ``tuple_3``, ``tuple_4``)."""
    t = np.asarray(tuple_size)
    w = np.asarray(weights, float)
    tot = w.sum()
    return {"coverage": 100 * w[t >= 3].sum() / tot, "tuple_3": 100 * w[t == 3].sum() / tot,
            "tuple_4": 100 * w[t >= 4].sum() / tot}


def coverage_model(points_mm, faces, normals, tuple_size, *, weights=None, percentages=None,
                   view=(35.0, -60.0), ax=None):
    """Fig. 7b: 3- and 4-tuple coverage on the 3D model, with the area shares in the legend.

    ``percentages`` (from :func:`coverage_percentages` on the full mesh) is computed from the
    drawn vertices when not given; pass it when drawing a decimated mesh.
    """
    from matplotlib.patches import Patch

    t = np.asarray(tuple_size)
    pct = percentages or coverage_percentages(t, np.ones(len(t)) if weights is None else weights)
    cls = np.where(t >= 4, 4, np.where(t == 3, 3, 0))
    face_cls = np.round(np.median(cls[faces], axis=1)).astype(int)
    face_cls = np.where(face_cls >= 4, 4, np.where(face_cls >= 3, 3, 0))
    rgb = np.array([TUPLE_COLOURS[c] for c in (0, 3, 4)])[np.searchsorted([0, 3, 4], face_cls)]
    with style():
        fig = ax.figure if ax is not None else new_figure(COLUMN_IN, COLUMN_IN * 0.9)
        ax = ax or fig.add_subplot()
        draw_surface(ax, points_mm, faces, normals, face_rgb=rgb, view=view)
        labels = [f"4 cameras: {pct['tuple_4']:.1f} %", f"3 cameras: {pct['tuple_3']:.1f} %",
                  f"no tuple: {100 - pct['coverage']:.1f} %"]
        ax.legend(handles=[Patch(color=TUPLE_COLOURS[c], label=lab) for c, lab in zip((4, 3, 0), labels)],
                  loc="lower left", frameon=False)
        ax.set_title(f"coverage {pct['coverage']:.1f} % of the surface")
        fig.coverage_pct = pct
    return fig

