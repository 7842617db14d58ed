"""``espi3d phase EXPERIMENT``: speckle frames -> results/phase/<camera>.h5."""

from __future__ import annotations

import argparse
import dataclasses
import logging
from pathlib import Path

from .filtering import FILTER_METHODS
from .stage import MODES, UNWRAP_METHODS, PhaseConfig

log = logging.getLogger(__name__)


def _run(args) -> int:
    from ..experiment import load_experiment
    from .stage import run_phase

    exp = load_experiment(args.experiment)
    changes = {
        k: getattr(args, k)
        for k in ("filter", "window", "passes", "spin", "window_choice", "mode", "unwrap", "workers", "min_modulation",
                  "refresh_correlation")
        if getattr(args, k) is not None
    }
    config = dataclasses.replace(PhaseConfig(), **changes)
    out = args.out if args.out is not None else exp.results_dir
    try:
        from rich.progress import Progress
    except ImportError:  # pragma: no cover - rich is a dependency
        Progress = None
    if Progress is not None:
        with Progress(transient=True) as bar:
            task = bar.add_task("phase", total=1.0)
            paths = run_phase(exp, out, config, overwrite=args.overwrite,
                              progress=lambda frac, msg: bar.update(task, completed=frac, description=msg))
    else:
        paths = run_phase(exp, out, config, overwrite=args.overwrite)
    for cam, p in paths.items():
        print(f"{cam}: {p}")
    return 0


def register(subparsers) -> None:
    d = PhaseConfig()
    p = subparsers.add_parser(
        "phase",
        help="retrieve, filter and unwrap the ESPI phase change of every camera",
        description="Phase retrieval (Eq. 1, N-step least squares), wrap-respecting filtering and temporal or "
        "spatial unwrapping; writes results/phase/<camera>.h5 (resumable: finished cameras are skipped).",
    )
    p.add_argument("experiment", type=Path)
    p.add_argument("--out", type=Path, help="results folder (default: EXPERIMENT/results)")
    p.add_argument("--filter", choices=FILTER_METHODS, help=f"filter of the complex phase change (default {d.filter})")
    p.add_argument("--window", type=int, help=f"filter window, px (default {d.window})")
    p.add_argument("--passes", type=int, help=f"filter repetitions (default {d.passes})")
    p.add_argument("--spin", action=argparse.BooleanOptionalAction, default=None,
                   help=f"oriented (spin) window along the fringes where they have a direction: most accurate on "
                        f"sharp features; --no-spin is the real-time configuration (one fused pass) "
                        f"(default {'--spin' if d.spin else '--no-spin'})")
    p.add_argument("--window-choice", dest="window_choice", type=float,
                   help=f"per-pixel choice of a smaller box where the window smooths the fringe itself, "
                        f"limit in noise standard deviations; 0 = off (default {d.window_choice})")
    p.add_argument("--mode", choices=MODES, help=f"one map per state (classic) or per frame (sliding); default {d.mode}")
    p.add_argument("--unwrap", choices=UNWRAP_METHODS, help=f"unwrapping (default {d.unwrap})")
    p.add_argument("--workers", type=int, help=f"processes, one camera each (default {d.workers})")
    p.add_argument("--min-modulation", dest="min_modulation", type=float,
                   help=f"minimum fringe contrast B/A of a valid pixel (default {d.min_modulation})")
    p.add_argument("--refresh-correlation", dest="refresh_correlation", type=float,
                   help=f"refresh the reference below this correlation; 0 = never (default {d.refresh_correlation})")
    p.add_argument("--overwrite", action="store_true", help="redo cameras that are already complete")
    p.set_defaults(func=_run)
