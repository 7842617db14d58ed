"""``espi3d run`` and ``espi3d demo``: the whole chain from one command, options from flags or run.toml."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from .options import add_arguments, from_args, to_toml

_EVAL_KEYS = ("coverage_pct", "coverage_4_pct", "coverage_3_pct", "rms_normal_nm", "rms_inplane_nm",
              "rms_abs_nm", "worst_state_rel_err_pct", "sigma_coverage_pct")


def _config(args):
    """RunConfig from defaults, then ``--config FILE``, then ``--<stage>.<option>`` flags."""
    from .pipeline import load_run_config, read_run_toml, stage_specs

    tables = read_run_toml(args.config) if getattr(args, "config", None) else {}
    cfg, named = load_run_config(tables, source=str(getattr(args, "config", None) or "run options"))
    changes = {}
    for s in stage_specs():
        _, cls = s.load()
        sub = _Sub(args, s.name)
        changes[s.name] = from_args(cls, sub, base=getattr(cfg, s.name), source=f"--{s.name}.* flags")
        named[s.name] = named[s.name] | {k[len("cfg:"):] for k in vars(sub)}
    import dataclasses

    cfg = dataclasses.replace(cfg, **changes)
    if getattr(args, "shape_from", None):
        cfg = dataclasses.replace(cfg, shape_from=args.shape_from)
    return cfg, named


class _Sub:
    """The ``--<stage>.`` flags of a namespace, seen as a stage command's own flags."""

    def __init__(self, args, stage):
        p = f"cfg:{stage}."
        for k, v in vars(args).items():
            if k.startswith(p):
                setattr(self, "cfg:" + k[len(p):], v)


def _print_outcomes(res: dict, quiet: bool) -> None:
    if not quiet:
        print(f"results: {res['results']}")
        line = shell_coverage_line(Path(res["results"]) / "displacement.h5")
        if line:
            print(line)
    for path, label in _final_paths(res):
        print(f"{label}: {path}")


def shell_coverage_line(path: Path) -> str | None:
    """"coverage: X% of the shell ..." from displacement.h5's coverage_json (None without the file)."""
    import h5py

    if not path.is_file():
        return None
    try:
        with h5py.File(path, "r") as f:
            cov = json.loads(f.attrs["coverage_json"])
    except (OSError, KeyError, ValueError):
        return None
    a, sh = cov["area"], cov.get("shell")
    what = "measured" if "with_tuple" in cov else "with a tuple"  # older files counted every tuple
    if not sh:
        return f"coverage: {a['coverage_pct']:.1f}% of the surface {what}"
    return (f"coverage: {sh['coverage_pct']:.1f}% of the shell {what} ({sh['coverage_4_pct']:.1f}% 4-tuples; "
            f"the shell is {sh['shell_area_pct']:.1f}% of the mesh; whole mesh {a['coverage_pct']:.1f}%)")


def _final_paths(res: dict) -> list[tuple[Path, str]]:
    """The files a user opens next: the results, the ParaView series, the means table, the report."""
    r = Path(res["results"])
    out = [(p, label) for p, label in ((r / "displacement.h5", "displacement"), (r / "strain.h5", "strain"))
           if p.is_file()]
    if (r / "exports" / "manifest.json").is_file():
        from .export.stage import read_manifest

        main = read_manifest(r / "exports")["main"]
        out += [(main[k], label) for k, label in (("paraview", "open in ParaView"), ("means_csv", "per-state means"))
                if k in main]
    if (r / "report" / "index.html").is_file():
        out.append((r / "report" / "index.html", "report"))
    return out


def _announce(quiet: bool):
    def say(outcome):
        if not quiet:
            print(outcome.line(), flush=True)

    return say


def _run_cli(args) -> int:
    from .pipeline import run
    from .progress import Progress

    cfg, named = _config(args)
    if args.print_config:
        sys.stdout.write(to_toml(cfg.to_tables()))
        return 0
    if args.experiment is None:
        from .errors import Espi3dError

        raise Espi3dError("espi3d run: give the EXPERIMENT folder (or --print-config)")
    if getattr(args, "scheduler", None):
        from .engine import run_on_dask

        res = run_on_dask(args.experiment, args.out, cfg, scheduler=args.scheduler, overwrite=args.overwrite,
                          explicit=named, announce=_announce(args.quiet or args.json))
    else:
        with Progress(quiet=args.quiet, transient=False) as prog:
            res = run(args.experiment, args.out, cfg, overwrite=args.overwrite, progress=prog.update,
                      explicit=named, announce=_announce(args.quiet or args.json))
    if args.json:
        print(json.dumps(_summary(res), indent=1))
    else:
        _print_outcomes(res, args.quiet)
    return 0


def _summary(res: dict) -> dict:
    return {
        "results": str(res["results"]),
        "stages": [{"stage": o.stage, "action": o.action, "reason": o.reason, "seconds": o.seconds,
                    "outputs": [str(p) for p in o.outputs]} for o in res["outcomes"]],
        "files": {label: str(p) for p, label in _final_paths(res)},
        **({"evaluation": res["evaluation"]} if "evaluation" in res else {}),
    }


def _demo_cli(args) -> int:
    from .pipeline import demo
    from .progress import Progress

    cfg, _ = _config(args)
    with Progress(quiet=args.quiet, transient=False) as prog:
        res = demo(args.out, specimen=args.specimen, small=args.small, seed=args.seed, config=cfg,
                   progress=prog.update, announce=_announce(args.quiet or args.json))
    if args.json:
        print(json.dumps(_summary(res), indent=1, default=str))
        return 0
    ev = res["evaluation"]
    print("accuracy against the rig's ground truth (espi3d evaluate):")
    for k in _EVAL_KEYS:
        if k in ev:
            print(f"  {k:<26} {ev[k]:.3f}")
    reg = ev.get("region") or {}
    for k in ("precision_pct", "recall_pct", "coverage_specimen_pct"):
        if reg.get(k) is not None:
            print(f"  {'shell_' + k:<26} {reg[k]:.3f}")
    _print_outcomes(res, False)
    return 0


def _add_stage_flags(p) -> None:
    from .pipeline import stage_specs

    for s in stage_specs():
        _, cls = s.load()
        add_arguments(p, cls, prefix=s.name, title=f"{s.name} stage (also [{s.name}] in --config)")


def register(sub, common) -> None:
    p = sub.add_parser("run", parents=[common],
                       help="the whole chain: phase, shape, displacement, strain, exports, report (resumable)",
                       description="Run every stage; a stage whose record matches is kept, one whose options "
                       "or inputs changed is redone (one line says which and why).")
    p.add_argument("experiment", type=Path, nargs="?", help="experiment folder")
    p.add_argument("--out", type=Path, default=None, help="results folder (default EXPERIMENT/results)")
    p.add_argument("--config", type=Path, default=None,
                   help="run.toml with a table per stage ([phase], [shape], ...; see --print-config)")
    p.add_argument("--print-config", action="store_true", help="print the full configuration as TOML and exit")
    p.add_argument("--overwrite", action="store_true", help="redo every stage, even current ones")
    p.add_argument("--shape-from", choices=("results", "truth"), default=None,
                   help="reconstruct the shape (default) or take truth/ of a simulated experiment")
    p.add_argument("--json", action="store_true", help="print what each stage did as JSON")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the stages as a Dask graph on the scheduler at ADDRESS (tcp://host:8786); the "
                   "experiment and --out must be at the same path on every worker (docs/cluster.md)")
    _add_stage_flags(p)
    p.set_defaults(func=_run_cli)

    p = sub.add_parser("demo", parents=[common], help="simulate the default experiment on the virtual rig and run it")
    p.add_argument("--out", type=Path, default=Path("espi3d-demo"),
                   help="the experiment folder to write (default ./espi3d-demo); results go to OUT/results")
    p.add_argument("--specimen", default="sclera", choices=("sclera", "cornea", "ball", "pyramid"),
                   help="specimen of the virtual rig")
    p.add_argument("--small", action="store_true", help="the reduced rig used by the tests (seconds)")
    p.add_argument("--seed", type=int, default=0, help="random seed of the simulation")
    p.add_argument("--config", type=Path, default=None, help="run.toml (as for espi3d run)")
    p.add_argument("--shape-from", choices=("results", "truth"), default=None,
                   help="reconstruct the shape (default) or take truth/")
    p.add_argument("--json", action="store_true", help="print the outcome and the accuracy as JSON")
    p.set_defaults(func=_demo_cli)
