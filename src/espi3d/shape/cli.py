"""``espi3d shape EXPERIMENT``: SfM with self-calibration, GCPs (Eq. 4), dense cloud and mesh."""

from __future__ import annotations

import json
from pathlib import Path

from ..options import add_arguments, from_args


def register(subparsers, common) -> None:
    from .stage import ShapeConfig

    p = subparsers.add_parser("shape", parents=[common],
                              help="multi-view 3D reconstruction: cameras, dense cloud and mesh (results/shape)")
    p.add_argument("experiment", type=Path, help="experiment folder")
    p.add_argument("--out", type=Path, default=None, help="results folder (default: EXPERIMENT/results)")
    p.add_argument("--overwrite", action="store_true", help="replace existing shape results")
    p.add_argument("--json", action="store_true", help="print the stage's summary as JSON")
    add_arguments(p, ShapeConfig)
    p.set_defaults(func=run_cli)


def summary_line(s: dict, path: Path) -> str:
    """One line of the shape stage's figures."""
    return (f"shape: {s['registered_images']}/{s['total_images']} images, {s['dense']['n_points']} points, "
            f"mesh {s['mesh']['n_vertices']} vertices; GCP reprojection {s['gcp']['reprojection_px']:.3f} px, "
            f"residual {s['gcp']['rms_residual_mm'] * 1e3:.1f} um; {s['seconds']['total']:.0f} s -> {path}")


def run_cli(args) -> int:
    from ..experiment import load_experiment
    from ..progress import Progress
    from .stage import ShapeConfig, run_shape

    config = from_args(ShapeConfig, args)
    exp = load_experiment(args.experiment, results_dir=args.out)
    with Progress(quiet=args.quiet) as prog:
        path = run_shape(exp, exp.results_dir, config, overwrite=args.overwrite, progress=prog.stage("shape"))
    s = json.loads((path / "summary.json").read_text())
    if args.json:
        print(json.dumps(s, indent=1))
    elif not args.quiet:
        print(summary_line(s, path))
    return 0
