"""The whole chain: phase, shape, matching + displacement (``espi3d run``, ``espi3d demo``).

Each stage is skipped when its outputs are newer than its inputs and were made with the same
configuration. That is recorded, per stage, in ``results/.stages/<stage>.json`` (configuration
hash, the size and modification time of every input file, the outputs), written atomically
*after* the stage's outputs, so a run interrupted mid-stage redoes that stage (the stages
themselves resume at a finer grain: the phase stage skips finished cameras) and a finished
stage is never redone.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from . import __version__
from .errors import StageError
from .io import atomic_write_text

log = logging.getLogger(__name__)

__all__ = ["RunConfig", "run", "stage_is_current", "demo"]

STAGES = ("phase", "shape", "displacement")


def _default_phase():
    from .phase import PhaseConfig

    return PhaseConfig()


def _default_shape():
    from .shape import ShapeConfig

    return ShapeConfig()


def _default_displacement():
    from .displacement import DisplacementConfig

    return DisplacementConfig()


@dataclass(frozen=True)
class RunConfig:
    """Options of ``espi3d run``: one configuration per stage."""

    phase: object = field(default_factory=_default_phase)
    """Phase stage options (:class:`espi3d.phase.PhaseConfig`)."""
    shape: object = field(default_factory=_default_shape)
    """Shape stage options (:class:`espi3d.shape.ShapeConfig`)."""
    displacement: object = field(default_factory=_default_displacement)
    """Matching and displacement options (:class:`espi3d.displacement.DisplacementConfig`)."""
    shape_from: str = "results"
    """``results``: reconstruct the shape; ``truth``: use ``truth/`` cameras and mesh (simulated data)."""

    def __post_init__(self):
        if self.shape_from not in ("results", "truth"):
            raise ValueError(f"shape_from must be 'results' or 'truth', got {self.shape_from!r}")


def _config_hash(cfg) -> str:
    d = dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else cfg
    text = json.dumps(d, sort_keys=True, default=str)
    return hashlib.sha256((text + __version__).encode()).hexdigest()[:16]


def _files(paths) -> list[Path]:
    out = []
    for p in paths:
        p = Path(p)
        if p.is_dir():
            out.extend(sorted(q for q in p.rglob("*") if q.is_file() and not q.name.startswith(".")))
        elif p.is_file():
            out.append(p)
    return out


def _fingerprint(paths) -> dict[str, list[int]]:
    fp = {}
    for f in _files(paths):
        st = f.stat()
        fp[str(f)] = [st.st_size, st.st_mtime_ns]
    return fp


def _record_path(results: Path, stage: str) -> Path:
    return results / ".stages" / f"{stage}.json"


def stage_is_current(results: Path, stage: str, cfg, inputs, outputs) -> bool:
    """True when ``stage`` finished with this configuration and its inputs have not changed."""
    rec = _record_path(results, stage)
    if not rec.is_file():
        return False
    try:
        data = json.loads(rec.read_text())
    except json.JSONDecodeError:
        return False
    if data.get("config_hash") != _config_hash(cfg):
        return False
    if not all(Path(o).exists() for o in outputs):
        return False
    return data.get("inputs") == _fingerprint(inputs)


def _record(results: Path, stage: str, cfg, inputs, outputs, seconds: float) -> None:
    data = {
        "stage": stage,
        "config_hash": _config_hash(cfg),
        "config": dataclasses.asdict(cfg) if dataclasses.is_dataclass(cfg) else cfg,
        "inputs": _fingerprint(inputs),
        "outputs": [str(o) for o in outputs],
        "seconds": seconds,
        "espi3d_version": __version__,
    }
    atomic_write_text(_record_path(results, stage), json.dumps(data, indent=1, default=str))


def _espi_inputs(exp) -> list[Path]:
    paths = [exp.root / "experiment.toml", exp.root / "pressure.csv"]
    for c in exp.camera_names:
        e = exp._espi[c]
        paths.append(Path(e["path"]))
    return paths


def run(
    experiment,
    out_dir: str | Path | None = None,
    config: RunConfig | None = None,
    *,
    overwrite: bool = False,
    progress: Callable[[str, float, str], None] | None = None,
) -> dict:
    """Run phase, shape, matching and displacement on an experiment.

    Parameters
    ----------
    experiment : str, Path or Experiment
        The experiment folder (or a loaded :class:`~espi3d.experiment.Experiment`).
    out_dir : str or Path, optional
        Results folder; default ``<experiment>/results``.
    config : RunConfig, optional
        Per-stage options.
    overwrite : bool
        Redo every stage even when it is current.
    progress : callable, optional
        ``progress(stage, fraction, message)``.

    Returns
    -------
    dict
        ``{"results": Path, "displacement": Path, "seconds": {stage: s}, "skipped": [stage, ...]}``.
    """
    from .experiment import Experiment, load_experiment

    exp = experiment if isinstance(experiment, Experiment) else load_experiment(experiment, results_dir=out_dir)
    results = Path(out_dir) if out_dir is not None else exp.results_dir
    results.mkdir(parents=True, exist_ok=True)
    config = config or RunConfig()
    seconds: dict[str, float] = {}
    skipped: list[str] = []

    def cb(stage):
        return (lambda f, m="": progress(stage, f, m)) if progress else None

    # --- phase ---
    from .phase import run_phase

    phase_dir = results / "phase"
    phase_out = [phase_dir / f"{c}.h5" for c in exp.camera_names]
    inputs = _espi_inputs(exp)
    if not overwrite and stage_is_current(results, "phase", config.phase, inputs, phase_out):
        skipped.append("phase")
    else:
        t0 = time.perf_counter()
        run_phase(exp, results, config.phase, overwrite=overwrite, progress=cb("phase"))
        seconds["phase"] = time.perf_counter() - t0
        _record(results, "phase", config.phase, inputs, phase_out, seconds["phase"])
    if progress:
        progress("phase", 1.0, "done")

    # --- shape ---
    if config.shape_from == "truth":
        if exp.truth_dir is None:
            raise StageError("--shape-from truth needs a simulated experiment with truth/", exp.root)
        cameras_json = exp.truth_dir / "cameras.json"
        mesh_ply = exp.truth_dir / "shape.ply"
        skipped.append("shape")
    else:
        from .shape import run_shape

        cameras_json = results / "cameras.json"
        mesh_ply = results / "shape" / "mesh.ply"
        shape_out = [cameras_json, mesh_ply]
        inputs = [exp.root / "experiment.toml"] + [p for c in exp.camera_names for p in exp.multiview_images(c)]
        if not overwrite and stage_is_current(results, "shape", config.shape, inputs, shape_out):
            skipped.append("shape")
        else:
            t0 = time.perf_counter()
            run_shape(exp, results, config.shape, overwrite=True, progress=cb("shape"))
            seconds["shape"] = time.perf_counter() - t0
            _record(results, "shape", config.shape, inputs, shape_out, seconds["shape"])
    if progress:
        progress("shape", 1.0, "done")

    # --- matching + displacement ---
    from .displacement import run_displacement

    disp = results / "displacement.h5"
    inputs = [exp.root / "experiment.toml", cameras_json, mesh_ply] + phase_out
    dcfg = {"displacement": config.displacement, "shape_from": config.shape_from}
    if not overwrite and stage_is_current(results, "displacement", dcfg, inputs, [disp]):
        skipped.append("displacement")
    else:
        t0 = time.perf_counter()
        run_displacement(
            exp,
            results,
            config.displacement,
            cameras_json=cameras_json,
            mesh_ply=mesh_ply,
            phase_dir=phase_dir,
            overwrite=True,
            progress=cb("displacement"),
        )
        seconds["displacement"] = time.perf_counter() - t0
        _record(results, "displacement", dcfg, inputs, [disp], seconds["displacement"])
    if progress:
        progress("displacement", 1.0, "done")
    return {"results": results, "displacement": disp, "seconds": seconds, "skipped": skipped}


def demo(out: str | Path, *, specimen: str = "sclera", small: bool = False, seed: int = 0,
         config: RunConfig | None = None, progress=None) -> dict:
    """Simulate the default experiment (unless already there) and run the chain on it.

    Returns the :func:`run` result with ``"evaluation"`` (the figures of ``espi3d evaluate``).
    """
    from .evaluate import evaluate
    from .experiment import load_experiment
    from .rig import RigConfig, simulate

    out = Path(out)
    if not (out / "experiment.toml").is_file():
        t0 = time.perf_counter()
        if progress:
            progress("simulate", 0.0, f"writing the virtual rig's {specimen} experiment to {out}")
        simulate(out, dataclasses.replace(RigConfig.preset(specimen, small=small), seed=seed))
        if progress:
            progress("simulate", 1.0, f"{time.perf_counter() - t0:.0f} s")
    exp = load_experiment(out)
    res = run(exp, config=config, progress=progress)
    res["evaluation"] = evaluate(exp, res["results"])
    return res


# --- CLI ---------------------------------------------------------------------------------------
class _Progress:
    """One rich progress display with a bar per stage."""

    def __init__(self):
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        self.p = Progress(
            TextColumn("[bold]{task.fields[stage]:<12}"),
            BarColumn(),
            TextColumn("{task.percentage:>3.0f}%"),
            TimeElapsedColumn(),
            TextColumn("{task.fields[msg]}"),
            transient=False,
        )
        self.tasks = {}

    def __enter__(self):
        self.p.__enter__()
        return self

    def __exit__(self, *exc):
        self.p.__exit__(*exc)

    def __call__(self, stage: str, fraction: float, message: str = ""):
        if stage not in self.tasks:
            self.tasks[stage] = self.p.add_task("", total=1.0, stage=stage, msg="")
        self.p.update(self.tasks[stage], completed=min(max(fraction, 0.0), 1.0), msg=message[:60])


def _print_run(res: dict) -> None:
    for s in STAGES:
        if s in res["seconds"]:
            print(f"  {s:<13} {res['seconds'][s]:8.1f} s")
        elif s in res["skipped"]:
            print(f"  {s:<13}  skipped (current)")
    print(f"results: {res['results']}")
    print(f"displacement: {res['displacement']}")


def _run_cli(args) -> int:
    cfg = RunConfig(shape_from=args.shape_from)
    with _Progress() as prog:
        res = run(args.experiment, args.out, cfg, overwrite=args.overwrite, progress=prog)
    _print_run(res)
    return 0


def _demo_cli(args) -> int:
    cfg = RunConfig(shape_from=args.shape_from)
    with _Progress() as prog:
        res = demo(args.out, specimen=args.specimen, small=args.small, seed=args.seed, config=cfg, progress=prog)
    _print_run(res)
    ev = res["evaluation"]
    print("accuracy against the rig's ground truth (espi3d evaluate):")
    for k in ("coverage_pct", "coverage_4_pct", "coverage_3_pct", "rms_normal_nm", "rms_inplane_nm",
              "rms_abs_nm", "worst_state_rel_err_pct", "sigma_coverage_pct"):
        if k in ev:
            print(f"  {k:<26} {ev[k]:.3f}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("run", help="phase, shape, matching and displacement in one command (resumable)")
    p.add_argument("experiment", type=Path)
    p.add_argument("--out", type=Path, default=None, help="results folder (default EXPERIMENT/results)")
    p.add_argument("--overwrite", action="store_true", help="redo every stage")
    p.add_argument("--shape-from", choices=("results", "truth"), default="results",
                   help="reconstruct the shape (default) or take truth/ of a simulated experiment")
    p.set_defaults(func=_run_cli)
    p = sub.add_parser("demo", help="simulate the default experiment on the virtual rig and run it")
    p.add_argument("--out", type=Path, default=Path("espi3d-demo"), help="experiment folder (default ./espi3d-demo)")
    p.add_argument("--specimen", default="sclera", choices=("sclera", "cornea", "ball", "pyramid"))
    p.add_argument("--small", action="store_true", help="the reduced rig used by the tests (seconds)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--shape-from", choices=("results", "truth"), default="results")
    p.set_defaults(func=_demo_cli)
