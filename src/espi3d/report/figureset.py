"""The static figures of a results folder (part 1 of the report), each with its caption."""

from __future__ import annotations

from dataclasses import dataclass

from pathlib import Path

import numpy as np

from .. import figures as F
from .data import grey01, phase_quality

__all__ = ["make_figures", "camera_arrays", "truth_distance", "FIGURE_NAMES"]

FIGURE_NAMES = ("shape", "shape_error", "fig7a_vertices_on_phase", "fig7b_coverage", "fig8_maps", "fig8_model",
                "fig8_image", "fig9_curves", "fig9_regions", "strain_maps", "strain_glyphs", "strain_regions",
                "quality_cameras", "quality_vertices", "consistency")
"""The static figures, in the report's order (those without their data are left out)."""


def camera_arrays(results, camera: str, state: int) -> dict:
    """One camera's phase map of ``state``, its reference mean intensity, and the vertices' pixels.

    Returns ``phase_rad`` (H, W), ``image`` (H, W), ``pixels_xy`` (N, 2), ``seen`` (N,) bool;
    the images are None when ``phase/<camera>.h5`` is missing.
    """
    import h5py

    k = results.camera_names.index(camera)
    with h5py.File(results.paths["displacement"], "r") as f:
        px = f["pixels_xy"][k] if "pixels_xy" in f else np.full((results.n_vertices, 2), np.nan, np.float32)
        seen = f["matched"][k].astype(bool) if "matched" in f else np.isfinite(px).all(1)
    out = {"pixels_xy": px, "seen": seen, "phase_rad": None, "image": None}
    ph = Path(results.results_dir) / "phase" / f"{camera}.h5"
    if ph.is_file():
        with h5py.File(ph, "r") as f:
            from ..phase.mapstore import read_maps

            out["phase_rad"] = read_maps(f, state, state + 1)[0][0]  # float32 or int16 maps
            out["image"] = f["mean_intensity"][:] if "mean_intensity" in f else f["modulation"][:]
    return out


def truth_distance(results, truth_dir) -> np.ndarray | None:
    """Signed distance (mm) of every vertex to ``truth/shape.ply``, or None without it."""
    p = Path(truth_dir) / "shape.ply" if truth_dir else None
    if p is None or not p.is_file():
        return None
    from ..io import read_ply

    t = read_ply(p)
    if t.get("normals") is None:
        return None
    return F.distance_to_truth(results.points_mm, t["vertices"], t["normals"])


def make_figures(results, data, *, state: int, camera: str | None = None, view=(35.0, -60.0),
                 truth_dir=None, only=None) -> dict:
    """Every static figure: ``{name: (Figure, caption)}``.

    Parameters
    ----------
    results : espi3d.results.Results
    data : espi3d.report.payload.ReportData
        The display mesh and the curves (from :func:`espi3d.report.payload.collect`).
    state : int
        The state of the per-state figures (Fig. 7a, 8, strain).
    camera : str, optional
        The camera of Fig. 7a and of the field over an image (default the first).
    truth_dir : Path, optional
        A simulated experiment's ``truth/``: adds the shape error figure.
    only : iterable of str, optional
        Draw only these of :data:`FIGURE_NAMES`.
    """
    from ..errors import StageError

    if only is not None:
        only = set(only)
        if only - set(FIGURE_NAMES):
            raise StageError(f"no figure {sorted(only - set(FIGURE_NAMES))[0]!r} (figures: {', '.join(FIGURE_NAMES)})",
                             results.paths["displacement"])
    camera = camera or results.camera_names[0]
    if camera not in results.camera_names:
        raise StageError(f"no camera {camera!r} (cameras: {', '.join(results.camera_names)})", results.paths["displacement"])
    g = grey01(results)
    ctx = _Context(results, data, data.mesh, None if g is None else data.mesh.sample(g), results.state(state), state,
                   camera, view, only)
    out: dict = {}
    for part in (_shape_figures, _displacement_figures, _strain_figures, _quality_figures):
        part(ctx, out, truth_dir)
    return out


@dataclass
class _Context:
    """What every figure of the set draws from: the results, the display mesh and the chosen state."""

    results: object
    data: object
    m: object
    gd: object
    st: object
    state: int
    camera: str
    view: tuple
    only: set | None
    cam: dict | None = None
    """The camera's phase map, image and the vertices' pixels (set by the shape figures)."""

    def want(self, *names) -> bool:
        return self.only is None or bool(self.only & set(names))


def _shape_figures(c: _Context, out: dict, truth_dir) -> None:
    """The textured model, its distance to the truth, Fig. 7a and 7b."""
    m, results = c.m, c.results
    if c.want("shape"):
        out["shape"] = (F.shape_view(m.points_mm, m.faces, m.normals, c.gd, view=c.view),
                        "The reconstructed 3D model with its grey texture.")
    dist = truth_distance(results, truth_dir) if c.want("shape_error") else None
    if dist is not None:
        fig = F.shape_error(m.points_mm, m.faces, m.normals, m.sample(dist), weights=m.sample(results.vertex_area_mm2))
        out["shape_error"] = (fig, "Distance of the reconstruction to the true surface (Table 1 as a picture).")
    c.cam = (camera_arrays(results, c.camera, c.state) if c.want("fig7a_vertices_on_phase", "fig8_image")
             else {"phase_rad": None, "image": None})
    if c.cam["phase_rad"] is not None and c.want("fig7a_vertices_on_phase"):
        out["fig7a_vertices_on_phase"] = (
            F.vertices_on_phase(c.cam["phase_rad"], c.cam["pixels_xy"], c.cam["seen"], camera=c.camera, state=c.state),
            f"Fig. 7a: the mesh vertices projected on {c.camera}'s phase map (matching function, Eq. 5).")
    pct = F.coverage_percentages(results.tuple_size, results.vertex_area_mm2)
    if c.want("fig7b_coverage"):
        out["fig7b_coverage"] = (F.coverage_model(m.points_mm, m.faces, m.normals, m.sample(results.tuple_size),
                                                  percentages=pct, view=c.view),
                                 "Fig. 7b: 3- and 4-tuple coverage on the 3D model (shares of the surface area).")


def _displacement_figures(c: _Context, out: dict, truth_dir) -> None:
    """Fig. 8 (maps, on the model, over an image) and Fig. 9 (curves, by region)."""
    m, st, state = c.m, c.st, c.state
    t, p = st.time_s, st.iop_mmhg
    if c.want("fig8_maps"):
        out["fig8_maps"] = (F.displacement_maps(m.points_mm, m.faces, m.normals, m.sample(st.u_nm), state=state,
                                                time_s=t, iop_mmhg=p),
                            "Fig. 8: |u| and each component, the shell projected along its axis.")
    if c.want("fig8_model"):
        out["fig8_model"] = (F.field_on_model(m.points_mm, m.faces, m.normals, m.sample(st.abs_nm), grey=c.gd,
                                              view=c.view, state=state, time_s=t, iop_mmhg=p),
                             "Fig. 8: |u| on the textured 3D model.")
    if c.cam["image"] is not None and c.want("fig8_image"):
        out["fig8_image"] = (F.field_on_image(c.cam["image"], m.sample(c.cam["pixels_xy"]), m.sample(st.normal_nm),
                                              name="normal", camera=c.camera, state=state, time_s=t, iop_mmhg=p),
                             f"Fig. 8: the normal displacement over {c.camera}'s reference image.")
    if c.want("fig9_curves"):
        out["fig9_curves"] = (F.mean_curves(c.data.curves["whole surface"]),
                              "Fig. 9: area-weighted mean |u| and normal displacement; band: spread over the surface "
                              "(1 SD), bars: mean sigma; solid loading, dashed unloading.")
    regions = {k: v for k, v in c.data.curves.items() if k != "whole surface"}
    if regions and c.want("fig9_regions"):
        out["fig9_regions"] = (F.region_curves(regions, title="regions"),
                               "Fig. 9 by region: mean normal displacement against IOP.")


def _strain_figures(c: _Context, out: dict, truth_dir) -> None:
    """Principal strain maps and directions, strain by region (when the strain stage ran)."""
    m, st = c.m, c.st
    if st.strain is None:
        return
    s = st.strain
    if c.want("strain_maps"):
        out["strain_maps"] = (F.strain_maps(m.points_mm, m.faces, m.normals, m.sample(s["principal"]),
                                            m.sample(s["area_change"]), state=c.state, time_s=st.time_s,
                                            iop_mmhg=st.iop_mmhg),
                              "Max and min principal Green-Lagrange strain and area change.")
    if c.want("strain_glyphs"):
        out["strain_glyphs"] = (F.principal_glyphs(m.points_mm, m.faces, m.normals, m.sample(s["direction_max"]),
                                                   m.sample(s["principal"]), grey=c.gd),
                                "Principal strain directions on the 3D model.")
    sc = {k: {kk: (1e6 * vv if kk.startswith("mean_") else vv) for kk, vv in cu.items()}
          for k, cu in c.data.strain_curves.items()}
    if c.want("strain_regions"):
        out["strain_regions"] = (F.region_curves(sc, quantity="mean_max_principal", unit="microstrain",
                                                 ylabel="mean max principal strain (microstrain)", title="strain by region"),
                                 "Mean max principal strain by region against IOP.")


def _quality_figures(c: _Context, out: dict, truth_dir) -> None:
    """Per camera and state, per vertex, and the consistency checks."""
    q = phase_quality(c.results.results_dir) if c.want("quality_cameras") else None
    if q:
        out["quality_cameras"] = (F.camera_quality(q), "Per camera and state: valid pixels, speckle correlation, noise.")
    if c.want("quality_vertices"):
        out["quality_vertices"] = (F.vertex_quality(c.m.points_mm, c.m.faces, c.m.normals, c.m.sample(c.st.sigma_nm),
                                                    c.m.sample(c.results.tuple_size), state=c.state),
                                   "Per vertex: propagated uncertainty and tuple size.")
    cons = c.results.attrs.get("consistency_json")
    if isinstance(cons, dict) and c.want("consistency"):
        out["consistency"] = (F.consistency_summary(cons), "Consistency check of the 4-tuple residuals.")
