"""``espi3d batch``: the chain on every experiment of a study, on a Dask cluster or a local pool; ``study.csv``."""

from __future__ import annotations

import json
from pathlib import Path

_STAGES = ("phase", "shape", "matching", "displacement", "strain", "export", "report")


def _batch_cli(args) -> int:
    from .batch import run_batch
    from .errors import Espi3dError
    from .pipeline import stage_specs
    from .pipeline_cli import _config

    cfg, named = _config(args)
    if args.workers is not None and args.workers < 1:
        raise Espi3dError(f"--workers must be at least 1, got {args.workers}")
    stages = None
    if args.until:
        names = [s.name for s in stage_specs()]
        if args.until not in names:
            raise Espi3dError(f"--until {args.until}: that stage is not installed (stages: {', '.join(names)})")
        stages = tuple(names[:names.index(args.until) + 1])
    quiet = args.quiet or args.json

    def say(row):
        if not quiet:
            what = row["error"] if row["status"] == "failed" else f"{row['wall_s']} s"
            print(f"{row['path']:<24} {row['status']:<8} {what}", flush=True)

    res = run_batch(args.study, args.out, cfg, scheduler=args.scheduler, workers=args.workers,
                    overwrite=args.overwrite, explicit=named, stages=stages, announce=say)
    if args.json:
        print(json.dumps({"csv": str(res["csv"]), "failed": res["failed"], "wall_s": res["wall_s"], "rows": res["rows"]},
                         indent=1, default=str))
    elif not args.quiet:
        print(f"study: {res['csv']} ({len(res['rows'])} experiments, {res['failed']} failed, {res['wall_s']:.1f} s)")
    return 1 if res["failed"] else 0


def register(sub, common) -> None:
    from .pipeline_cli import _add_stage_flags

    p = sub.add_parser("batch", parents=[common],
                       help="the whole chain on every experiment of a study (a Dask cluster or local processes)",
                       description="Run every stage on each experiment of STUDY as one Dask graph (one task per "
                       "camera for phase, one per later stage), resuming from what is complete, and write "
                       "study.csv: one row per experiment. Exit 1 when an experiment failed (the others carry on).")
    p.add_argument("study", type=Path, help="a folder of experiment folders, or a CSV whose first column lists them")
    p.add_argument("--out", type=Path, default=None,
                   help="folder of study.csv (default the study folder, or the CSV's folder); each experiment's "
                   "results folder is EXPERIMENT/results")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="address of a running Dask scheduler (tcp://host:8786); default a local cluster")
    p.add_argument("--workers", type=int, default=None,
                   help="worker processes of the local cluster (default one per CPU core, at most one per 2.5 GB of memory; not with --scheduler)")
    p.add_argument("--until", default=None, choices=_STAGES, help="run the chain up to this stage only")
    p.add_argument("--config", type=Path, default=None, help="run.toml, for every experiment (as for espi3d run)")
    p.add_argument("--overwrite", action="store_true", help="redo every stage of every experiment")
    p.add_argument("--shape-from", choices=("results", "truth"), default=None,
                   help="reconstruct the shape (default) or take truth/ of simulated experiments")
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    _add_stage_flags(p)
    p.set_defaults(func=_batch_cli)
