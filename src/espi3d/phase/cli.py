"""``espi3d phase EXPERIMENT``: speckle frames -> results/phase/<camera>.h5 (Eq. 1, filtering, unwrapping)."""

from __future__ import annotations

import json
from pathlib import Path

from ..options import add_arguments, from_args
from .stage import PhaseConfig


def _run(args) -> int:
    from ..experiment import load_experiment
    from ..progress import Progress
    from .stage import run_phase

    config = from_args(PhaseConfig, args)
    exp = load_experiment(args.experiment, results_dir=args.out)
    with Progress(quiet=args.quiet) as prog:
        paths = run_phase(exp, exp.results_dir, config, overwrite=args.overwrite, progress=prog.stage("phase"))
    if args.json:
        print(json.dumps({c: str(p) for c, p in paths.items()}, indent=1))
    elif not args.quiet:
        for cam, p in paths.items():
            print(f"{cam}: {p}")
    return 0


def register(subparsers, common) -> None:
    p = subparsers.add_parser(
        "phase", parents=[common],
        help="retrieve, filter and unwrap the ESPI phase change of every camera",
        description="Phase retrieval (Eq. 1, N-step least squares), wrap-respecting filtering and temporal or "
        "spatial unwrapping; writes results/phase/<camera>.h5 (resumable: finished cameras are skipped).",
    )
    p.add_argument("experiment", type=Path, help="experiment folder")
    p.add_argument("--out", type=Path, help="results folder (default: EXPERIMENT/results)")
    p.add_argument("--overwrite", action="store_true", help="redo cameras that are already complete")
    p.add_argument("--json", action="store_true", help="print the written files as JSON")
    add_arguments(p, PhaseConfig)
    p.set_defaults(func=_run)
