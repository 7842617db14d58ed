"""``espi3d reconstruct IMAGES_FOLDER --out DIR``: cameras, dense cloud and mesh of any image set."""

from __future__ import annotations

import json
from pathlib import Path

from ..options import add_arguments, from_args
from .reconstruct import ReconstructConfig


def _run(args) -> int:
    from ..progress import Progress
    from .reconstruct import run_reconstruct

    config = from_args(ReconstructConfig, args)
    if (config.scale_images is None) != (config.scale_distance_mm is None):
        from ..errors import Espi3dError

        raise Espi3dError("--scale-images and --scale-distance-mm go together")
    if args.markers is not None and config.scale_images is not None:
        from ..errors import Espi3dError

        raise Espi3dError("--markers and --scale-images exclude each other (markers give the scale)")
    out = args.out or Path(args.images).with_name(Path(args.images).name + "_reconstruction")
    with Progress(quiet=args.quiet) as prog:
        path = run_reconstruct(args.images, out, config, markers=args.markers, overwrite=args.overwrite,
                               progress=prog.stage("reconstruct"))
    summary = json.loads((path / "summary.json").read_text())
    gcp = summary.get("gcp") or {}
    brief = {"out": str(path), "registered_images": summary["registered_images"], "images": summary["images"],
             "unregistered": summary["unregistered"], "frame": summary["frame"], "scale_factor": summary["scale_factor"],
             "dense_points": summary.get("dense", {}).get("n_points"), "attempts": summary["sfm"]["attempts"],
             "gcp_rms_residual_mm": gcp.get("rms_residual_mm"), "gcp_reprojection_px": gcp.get("reprojection_px"),
             "missing_markers": gcp.get("missing_markers")}
    if args.json:
        print(json.dumps(brief, indent=1))
    elif not args.quiet:
        dense = f", {brief['dense_points']} dense points" if brief["dense_points"] is not None else ""
        line = f"{path}: {brief['registered_images']} of {brief['images']} images registered{dense}; frame: {brief['frame']}"
        if gcp:
            res = f"GCP residual {gcp['rms_residual_mm']:.4f} mm RMS, " if gcp["rms_residual_mm"] is not None else ""
            line += (f"; {res}reprojection {gcp['reprojection_px']:.3f} px RMS, scale {gcp['scale']:.6g} mm per SfM "
                     f"unit ({len(gcp['located_views'])} markers located)")
        print(line)
    return 0


def register(subparsers, common) -> None:
    p = subparsers.add_parser(
        "reconstruct", parents=[common],
        help="reconstruct cameras, a dense cloud and a mesh from any folder of photographs",
        description="Structure from motion (order-free matching, recovery from split models), CPU dense stereo and a "
        "Poisson mesh of a plain image folder (sub-folders: one camera each); no experiment.toml or markers needed. "
        "The result is in COLMAP's frame unless a known distance between two camera centres (--scale-images, "
        "--scale-distance-mm) or the markers' world coordinates (--markers) are given: markers (a disk with a "
        "black cross, as on the rig's plate) are then found in the images, triangulated from the SfM cameras, and "
        "the model is moved by the fitted similarity (Eq. 4) into their frame, in mm; summary.json reports the "
        "residuals.",
    )
    p.add_argument("images", type=Path, help="folder of images")
    p.add_argument("--markers", type=Path, metavar="FILE",
                   help="TOML file of the markers' world coordinates, a [markers_mm] table of id = [x, y, z] in mm "
                   "(an experiment.toml's [gcp.markers_mm] also works): 3 or more put the model in their frame; "
                   "exactly 2 only scale it by their distance")
    p.add_argument("--out", type=Path, help="results folder of the reconstruction (default: IMAGES_reconstruction beside the images)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output folder")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")
    add_arguments(p, ReconstructConfig)
    p.set_defaults(func=_run)
