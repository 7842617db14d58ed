"""Worked example: from ``espi3d demo``'s folder to numbers, a curve, a region and exports.

Make the experiment and run it (a few minutes with ``--small``), then run this script on it::

    espi3d demo demo --small
    python docs/example.py demo

It uses only the public API (docs/api.md): :func:`espi3d.results.load_results` to read the
results lazily and :func:`espi3d.export.run_export` to write the ParaView and CSV files. The
test ``tests/results/test_docs_example.py`` runs it.
"""

from __future__ import annotations

import sys

import numpy as np

from espi3d.export import ExportConfig, read_manifest, run_export
from espi3d.results import load_results


def main(experiment: str) -> dict:
    """Print and return a summary of an experiment's results, and export them for ParaView and spreadsheets."""
    with load_results(experiment) as r:
        print(r)
        print(f"{r.n_vertices} vertices, {r.n_states} states, cameras {', '.join(r.camera_names)}")

        # 1. One state, read on its own (the file holds all of them; only this one is read).
        last = r.state(-1)
        covered = last.covered
        print(
            f"state {last.index} at {last.iop_mmhg:.1f} mmHg: {covered.mean():.0%} of the vertices covered, "
            f"median |u| {np.median(last.abs_nm[covered]):.0f} nm, "
            f"median normal {np.median(last.normal_nm[covered]):.0f} nm, "
            f"median in-plane {np.median(last.inplane_nm[covered]):.0f} nm"
        )

        # 2. The curve of the paper's Fig. 9: area-weighted mean displacement of every state.
        curve = r.mean_curve()
        loading = curve["loading"]
        # Slope of the mean normal displacement against the pressure while it rises (nm/mmHg).
        slope = np.polyfit(curve["iop_mmhg"][loading], curve["mean_normal_nm"][loading], 1)[0]
        print(f"mean normal displacement grows by {slope:.2f} nm/mmHg while the pressure rises")

        # 3. A region: the vertices within 3 mm of the apex (the highest point of the shell).
        apex = r.points_mm[np.argmax(r.points_mm @ r.normals.mean(axis=0))]
        region = np.linalg.norm(r.points_mm - apex, axis=1) < 3.0
        apex_curve = r.mean_curve(region)
        print(f"apex region: {apex_curve['covered_area_mm2'][-1]:.1f} mm^2, mean normal "
              f"{apex_curve['mean_normal_nm'][-1]:.0f} nm at the last state")

        # 4. Labelled arrays: one vertex's history (reads one column of the file, lazily).
        ds = r.to_xarray()
        k = int(np.flatnonzero(covered)[0])
        history = ds["u_nm"].isel(vertex=k).sel(component="z")
        print(f"vertex {k}: w from {float(history[0]):.0f} to {float(history[-1]):.0f} {ds['u_nm'].attrs['units']}")

        # 5. Strain, where the strain stage has run.
        if r.has_strain:
            e_max = last.strain["principal"][:, 0]
            print(f"median max principal strain at the last state: {np.nanmedian(e_max):.2e}")

    # 6. Files for other programs: results/exports/ (docs/exports.md). espi3d demo has already
    #    written them with these (default) options, so this finds them current and keeps them;
    #    ExportConfig(formats=("paraview", "csv"), states="all") would choose others.
    out = run_export(experiment, config=ExportConfig())
    manifest = read_manifest(out)
    print(f"open in ParaView: {manifest['main']['paraview']}")
    print(f"per-state means:  {manifest['main']['means_csv']}")
    return {"curve": curve, "apex_curve": apex_curve, "slope_nm_per_mmhg": slope, "manifest": manifest}


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "demo")
