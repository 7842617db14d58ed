"""``espi3d validate-shape``: the paper's Table 1 on the virtual rig (simulate, reconstruct, compare).

The shape stage itself knows nothing of the rig; this module simulates a specimen, runs the stage
and compares with the truth through :mod:`espi3d.shape.validate`.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

from ..options import add_arguments, from_args


def validate(specimen: str = "ball", *, small: bool = False, experiment: Path | None = None, config=None,
             work: Path | None = None, progress=None) -> dict:
    """Simulate (unless ``experiment``), reconstruct and compare with the truth (Table 1 and cameras)."""
    from ..experiment import load_experiment
    from ..shape import ShapeConfig, run_shape
    from ..shape.validate import validate_experiment
    from .config import RigConfig
    from .writer import simulate

    if experiment is None:
        work = Path(work or tempfile.mkdtemp(prefix="espi3d-validate-"))
        experiment = work / f"{specimen}{'-small' if small else ''}"
        # The shape stage needs the multi-view images; two ESPI states keep the simulation short.
        simulate(experiment, RigConfig.preset(specimen, small=small, states=2), force=True,
                 progress=(lambda f, m: progress(0.25 * f, m)) if progress else None)
    exp = load_experiment(experiment)
    cfg = config or ShapeConfig()
    results = Path(tempfile.mkdtemp(prefix="results-", dir=work)) if work else exp.results_dir
    run_shape(exp, results, cfg, overwrite=True, progress=(lambda f, m: progress(0.25 + 0.75 * f, m)) if progress else None)
    out = validate_experiment(exp.root, results)
    out["marker_identity"] = json.loads((results / "shape" / "summary.json").read_text())["gcp"]["identity"]
    return out


def _print(res: dict) -> None:
    print(f"{res['specimen']}: Table 1 (dense cloud vs CAD)")
    print(f"  3D points                  {res['n_points']}")
    print(f"  neighbours in 1 mm sphere  {res['neighbours_1mm']:.0f}")
    print(f"  mu_abs                     {res['mu_abs_um']:.1f} um   e_mu    {res['e_mu_pct']:.3f} %")
    print(f"  sigma                      {res['sigma_um']:.1f} um   e_sigma {res['e_sigma_pct']:.3f} %  "
          f"(relative to the {res['e_relative_to']})")
    print(f"  mesh vertices: mu_abs {res['mesh']['mu_abs_um']:.1f} um, sigma {res['mesh']['sigma_um']:.1f} um")
    print(f"  GCP reprojection {res['gcp_reprojection_px']:.3f} px, residual {res['gcp_residual_rms_mm'] * 1e3:.1f} um")
    print(f"  cameras: centre error <= {res['camera_center_error_mm']:.3f} mm, rotation <= "
          f"{res['camera_rotation_error_deg']:.3f} deg, focal <= {res['focal_error_pct']:.3f} %, "
          f"lens <= {res['lens_error_px']:.2f} px")
    print(f"  registered {res['registered_images']}/{res['total_images']} images; {res['seconds']['total']:.0f} s")


def validate_cli(args) -> int:
    from ..shape import ShapeConfig

    from ..progress import Progress

    with Progress(quiet=args.quiet) as prog:
        res = validate(args.specimen, small=args.small, experiment=args.experiment, config=from_args(ShapeConfig, args),
                       progress=prog.stage("validate-shape"))
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        _print(res)
    return 0


def register(subparsers, common) -> None:
    from ..shape import ShapeConfig

    v = subparsers.add_parser("validate-shape", parents=[common],
                              help="simulate a rig specimen, reconstruct it and print the Table 1 figures")
    v.add_argument("--specimen", choices=("ball", "pyramid", "sclera", "cornea"), default="ball",
                   help="specimen of the virtual rig")
    v.add_argument("--small", action="store_true", help="the small fast rig (320x256, 8 positions)")
    v.add_argument("--experiment", type=Path, default=None, help="use this simulated experiment instead of simulating")
    v.add_argument("--json", action="store_true", help="print the figures as JSON")
    add_arguments(v, ShapeConfig)
    v.set_defaults(func=validate_cli)
