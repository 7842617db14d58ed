"""Command of the strain stage: ``espi3d strain EXPERIMENT``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..options import add_arguments, from_args
from .stage import StrainConfig


def _strain_cli(args) -> int:
    import h5py

    from ..experiment import load_experiment
    from .stage import run_strain

    from ..progress import Progress

    cfg = from_args(StrainConfig, args)
    exp = load_experiment(args.experiment, results_dir=args.out)
    with Progress(quiet=args.quiet) as prog:
        path = run_strain(exp, Path(exp.results_dir), cfg, overwrite=args.overwrite, progress=prog.stage("strain"))
    with h5py.File(path, "r") as f:
        n_gauge = f["n_gauge"][...]
        last = f["principal"][-1]
        summary = {
            "strain": str(path),
            "gauge_mm": float(f.attrs["gauge_mm"]),
            "n_vertices": int(len(n_gauge)),
            "n_vertices_with_strain": int(np.sum(n_gauge > 0)),
            "mean_gauge_points": float(n_gauge[n_gauge > 0].mean()) if np.any(n_gauge > 0) else 0.0,
            "rigid_body_removed": bool(f.attrs["rigid_body_removed"]),
            "last_state_median_principal_microstrain": [
                float(np.nanmedian(last[:, k]) * 1e6) if np.isfinite(last[:, k]).any() else None for k in range(2)
            ],
            "last_state_median_principal_sigma_microstrain": [
                float(np.nanmedian(f["principal_sigma"][-1][:, k]) * 1e6)
                if np.isfinite(last[:, k]).any() else None for k in range(2)
            ],
        }
    if args.json:
        print(json.dumps(summary, indent=1))
        return 0
    if args.quiet:
        print(path)
        return 0
    print(f"{path}: strain at {summary['n_vertices_with_strain']} of {summary['n_vertices']} vertices "
          f"(gauge {summary['gauge_mm']:g} mm, {summary['mean_gauge_points']:.0f} points per gauge)")
    med, sig = summary["last_state_median_principal_microstrain"], summary["last_state_median_principal_sigma_microstrain"]
    if med[0] is not None:
        print(f"last state: median principal strains {med[0]:.1f} / {med[1]:.1f} microstrain "
              f"(median sigma {sig[0]:.1f} / {sig[1]:.1f})")
    return 0


def register(subparsers, common=None) -> None:
    """Add ``espi3d strain`` to an argparse subparsers object (``common``: a parent parser)."""
    p = subparsers.add_parser(
        "strain", parents=[common] if common is not None else [],
        help="surface strain over a gauge (Green-Lagrange, principal, J, von Mises) -> results/strain.h5",
        description="Reads results/displacement.h5 by chunks of states and writes results/strain.h5: per vertex "
        "and state the Green-Lagrange strain in a stored tangent basis, principal strains and directions, "
        "area change, von Mises equivalent strain and their sigma, fitted over a gauge. See docs/strain.md.",
    )
    p.add_argument("experiment", type=Path, help="the experiment folder")
    p.add_argument("--out", type=Path, default=None,
                   help="results folder holding displacement.h5 (default EXPERIMENT/results)")
    p.add_argument("--overwrite", action="store_true", help="recompute even if a complete strain.h5 exists")
    p.add_argument("--json", action="store_true", help="print a machine-readable summary")
    add_arguments(p, StrainConfig)
    p.set_defaults(func=_strain_cli)
