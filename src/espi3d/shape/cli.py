"""``espi3d shape EXPERIMENT`` and ``espi3d validate-shape``."""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
import tempfile
from pathlib import Path

log = logging.getLogger(__name__)


def register(subparsers) -> None:
    p = subparsers.add_parser("shape", help="multi-view 3D reconstruction: cameras, dense cloud and mesh (results/shape)")
    p.add_argument("experiment", type=Path, help="experiment folder")
    p.add_argument("--out", type=Path, default=None, help="results folder (default: EXPERIMENT/results)")
    p.add_argument("--overwrite", action="store_true", help="replace existing shape results")
    _add_options(p)
    p.set_defaults(func=run_cli)

    v = subparsers.add_parser(
        "validate-shape", help="simulate a rig specimen, reconstruct it and print the Table 1 figures"
    )
    v.add_argument("--specimen", choices=("ball", "pyramid", "sclera"), default="ball")
    v.add_argument("--small", action="store_true", help="the small fast rig (320x256, 8 positions)")
    v.add_argument("--experiment", type=Path, default=None, help="use this simulated experiment instead of simulating")
    v.add_argument("--json", action="store_true", help="print the figures as JSON")
    _add_options(v)
    v.set_defaults(func=validate_cli)


def _add_options(p) -> None:
    p.add_argument("--camera-model", default=None, help="COLMAP camera model (default SIMPLE_RADIAL)")
    p.add_argument("--max-image-size", type=int, default=None, help="longest image side for SIFT (px)")
    p.add_argument("--matching", choices=("ring", "exhaustive"), default=None, help="pair selection")
    p.add_argument("--dense-pairs", type=int, default=None, help="stereo pairs used at most")
    p.add_argument(
        "--marker-nearest-first-camera",
        default=None,
        help="for a symmetric marker layout: id of the marker nearest to the first camera",
    )


def _config(args):
    from . import ShapeConfig

    cfg = ShapeConfig()
    sfm = cfg.sfm
    if args.camera_model:
        sfm = dataclasses.replace(sfm, camera_model=args.camera_model)
    if args.max_image_size:
        sfm = dataclasses.replace(sfm, max_image_size=args.max_image_size)
    if args.matching:
        sfm = dataclasses.replace(sfm, matching=args.matching)
    dense = cfg.dense
    if args.dense_pairs:
        dense = dataclasses.replace(dense, max_pairs=args.dense_pairs)
    return dataclasses.replace(cfg, sfm=sfm, dense=dense, marker_nearest_first_camera=args.marker_nearest_first_camera)


def _progress():
    try:
        from rich.progress import Progress

        prog = Progress(transient=True)
        task = prog.add_task("shape", total=1.0)

        def cb(f, m):
            prog.update(task, completed=f, description=m[:60])

        return prog, cb
    except Exception:  # pragma: no cover - rich is a dependency
        return None, None


def run_cli(args) -> int:
    from ..experiment import load_experiment
    from . import run_shape

    exp = load_experiment(args.experiment)
    out = args.out or exp.results_dir
    prog, cb = _progress() if sys.stderr.isatty() else (None, None)
    if prog:
        with prog:
            path = run_shape(exp, out, _config(args), overwrite=args.overwrite, progress=cb)
    else:
        path = run_shape(exp, out, _config(args), overwrite=args.overwrite)
    s = json.loads((path / "summary.json").read_text())
    print(
        f"shape: {s['registered_images']}/{s['total_images']} images, {s['dense']['n_points']} points, "
        f"mesh {s['mesh']['n_vertices']} vertices; GCP reprojection {s['gcp']['reprojection_px']:.3f} px, "
        f"residual {s['gcp']['rms_residual_mm'] * 1e3:.1f} um; {s['seconds']['total']:.0f} s -> {path}"
    )
    return 0


def validate(specimen: str = "ball", *, small: bool = False, experiment: Path | None = None, config=None, work: Path | None = None) -> dict:
    """Simulate (unless ``experiment``), reconstruct and compare with the truth."""
    from ..experiment import load_experiment
    from . import ShapeConfig, run_shape
    from .validate import validate_experiment

    if experiment is None:
        from ..rig import RigConfig, simulate

        work = Path(work or tempfile.mkdtemp(prefix="espi3d-validate-"))
        experiment = work / f"{specimen}{'-small' if small else ''}"
        # The shape stage needs the multi-view images; two ESPI states keep the simulation short.
        simulate(experiment, RigConfig.preset(specimen, small=small, states=2), force=True)
    exp = load_experiment(experiment)
    cfg = config or ShapeConfig()
    results = Path(tempfile.mkdtemp(prefix="results-", dir=work)) if work else exp.results_dir
    run_shape(exp, results, cfg, overwrite=True)
    out = validate_experiment(exp.root, results)
    out["marker_identity"] = (
        "layout match" if cfg.marker_nearest_first_camera is None
        else f"{cfg.marker_nearest_first_camera} named nearest to the first camera"
    )
    return out


def validate_cli(args) -> int:
    cfg = _config(args)
    res = validate(args.specimen, small=args.small, experiment=args.experiment, config=cfg)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f"{res['specimen']}: Table 1 (dense cloud vs CAD)")
    print(f"  3D points                  {res['n_points']}")
    print(f"  neighbours in 1 mm sphere  {res['neighbours_1mm']:.0f}")
    print(f"  mu_abs                     {res['mu_abs_um']:.1f} um   e_mu    {res['e_mu_pct']:.3f} %")
    print(f"  sigma                      {res['sigma_um']:.1f} um   e_sigma {res['e_sigma_pct']:.3f} %  (relative to the {res['e_relative_to']})")
    print(f"  mesh vertices: mu_abs {res['mesh']['mu_abs_um']:.1f} um, sigma {res['mesh']['sigma_um']:.1f} um")
    print(f"  GCP reprojection {res['gcp_reprojection_px']:.3f} px, residual {res['gcp_residual_rms_mm'] * 1e3:.1f} um")
    print(f"  cameras: centre error <= {res['camera_center_error_mm']:.3f} mm, rotation <= {res['camera_rotation_error_deg']:.3f} deg, "
          f"focal <= {res['focal_error_pct']:.3f} %, lens <= {res['lens_error_px']:.2f} px")
    print(f"  registered {res['registered_images']}/{res['total_images']} images; {res['seconds']['total']:.0f} s")
    return 0
