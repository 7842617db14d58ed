"""The whole chain (``espi3d run``, ``espi3d demo``): every stage in order, each redone only when needed.

Stages, in the order data flows: phase (Eq. 1), shape (Eq. 3, 4), matching (Eq. 5), displacement
(Eq. 2), strain, export and report (the last three when installed). Each stage's runner writes its record
(:mod:`espi3d.records`) whether it was started here or by hand, and :func:`run` decides per stage
from that record:

* **kept (current)**: same options, same inputs, outputs as written;
* **kept (made with other options)**: the record differs from run's options only in options that
  run was not asked to set (run's value is the default and no config file names it), and its files
  are unchanged: work done by hand, e.g. ``espi3d phase --no-spin``, is not discarded; the stages
  after it use it. ``overwrite=True`` or naming the option redoes it;
* **redone**, with the reason in one line: no record (never run, or interrupted: the phase stage
  then resumes from its checkpoints), an input or an output changed, or an option that run was
  asked to set differs.
"""

from __future__ import annotations

import dataclasses
import importlib
import logging
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Mapping

from . import records
from .faults import results_lock
from .memory import release_memory
from .options import ConfigError, from_mapping, to_mapping

if TYPE_CHECKING:  # pragma: no cover
    from .displacement import DisplacementConfig
    from .export.stage import ExportConfig
    from .matching import MatchingConfig
    from .phase import PhaseConfig
    from .report.stage import ReportConfig
    from .shape import ShapeConfig
    from .strain.stage import StrainConfig

log = logging.getLogger(__name__)

__all__ = ["RunConfig", "StageOutcome", "run", "demo", "stage_specs", "load_run_config"]


@dataclass(frozen=True)
class StageSpec:
    """Where a stage's runner and options live (imported only when the stage runs)."""

    name: str
    module: str
    runner: str
    config_class: str
    resumes: bool = False
    """The runner resumes unfinished work itself (phase: finished cameras and checkpoints)."""
    optional: bool = False
    """Skipped with a log line when its package is not installed."""

    def load(self) -> tuple[Callable, type]:
        mod = importlib.import_module(self.module)
        return getattr(mod, self.runner), getattr(mod, self.config_class)


_SPECS = (
    StageSpec("phase", "espi3d.phase.stage", "run_phase", "PhaseConfig", resumes=True),
    StageSpec("shape", "espi3d.shape.stage", "run_shape", "ShapeConfig"),
    StageSpec("matching", "espi3d.matching", "run_matching", "MatchingConfig"),
    StageSpec("displacement", "espi3d.displacement", "run_displacement", "DisplacementConfig"),
    StageSpec("strain", "espi3d.strain.stage", "run_strain", "StrainConfig", optional=True),
    StageSpec("export", "espi3d.export.stage", "run_export", "ExportConfig", optional=True),
    StageSpec("report", "espi3d.report.stage", "run_report", "ReportConfig", optional=True),
)


def stage_specs() -> tuple[StageSpec, ...]:
    """The stages of ``espi3d run`` whose code is present, in order."""
    out = []
    for s in _SPECS:
        if s.optional:
            try:
                runner, _ = s.load()
            except ImportError:
                continue
            if not hasattr(runner, "stage_inputs"):  # not yet a recorded runner (records.recorded)
                continue
        out.append(s)
    return tuple(out)


def _default(stage: str, **changes):
    def make():
        for s in _SPECS:
            if s.name == stage:
                try:
                    return s.load()[1](**changes)
                except ImportError:
                    return None
        raise KeyError(stage)

    return make


@dataclass(frozen=True)
class RunConfig:
    """Options of ``espi3d run``: one table per stage, as in ``run.toml``."""

    phase: PhaseConfig = field(default_factory=_default("phase", map_format="int16"))
    """Phase stage (:class:`espi3d.phase.PhaseConfig`). ``run`` stores the maps in the int16 format
    (2 bytes per pixel instead of 5, within 0.51 step of 2e-3 rad or less); ``espi3d phase`` alone
    keeps float32 unless ``--map-format int16``."""
    shape: ShapeConfig = field(default_factory=_default("shape"))
    """Shape stage (:class:`espi3d.shape.ShapeConfig`)."""
    matching: MatchingConfig = field(default_factory=_default("matching"))
    """Matching function, Eq. (5) (:class:`espi3d.matching.MatchingConfig`)."""
    displacement: DisplacementConfig = field(default_factory=_default("displacement"))
    """Displacement, Eq. (2) (:class:`espi3d.displacement.DisplacementConfig`)."""
    strain: StrainConfig | None = field(default_factory=_default("strain"))
    """Strain stage (:class:`espi3d.strain.stage.StrainConfig`)."""
    export: ExportConfig | None = field(default_factory=_default("export", formats=("paraview", "csv")))
    """Exports (:class:`espi3d.export.stage.ExportConfig`). ``run`` writes what a lab opens first, the
    ParaView series and the CSV tables; ``espi3d export`` (or ``[export] formats``) adds the rest."""
    report: ReportConfig | None = field(default_factory=_default("report"))
    """Report (:class:`espi3d.report.stage.ReportConfig`)."""
    shape_from: str = "results"
    """``results``: reconstruct the shape; ``truth``: use ``truth/`` cameras and mesh (simulated data)."""

    def __post_init__(self):
        if self.shape_from not in ("results", "truth"):
            raise ValueError(f"shape_from must be 'results' or 'truth', got {self.shape_from!r}")

    def to_tables(self) -> dict[str, Any]:
        """The full configuration as TOML tables (what ``--print-config`` writes)."""
        out: dict[str, Any] = {"shape_from": self.shape_from}
        for s in stage_specs():
            out[s.name] = to_mapping(getattr(self, s.name))
        return out


def _flat_keys(d: Mapping[str, Any], prefix: str = "") -> set[str]:
    keys = set()
    for k, v in d.items():
        keys |= _flat_keys(v, f"{prefix}{k}.") if isinstance(v, Mapping) else {prefix + k}
    return keys


def _non_default_keys(cfg, default) -> set[str]:
    """The options of ``cfg`` that differ from run's default for the stage."""
    if cfg is None or default is None:
        return set()
    return {k for k, *_ in records._diff(to_mapping(default), to_mapping(cfg))}


def load_run_config(tables: Mapping[str, Any] | None = None, *, source: str = "run.toml",
                    base: RunConfig | None = None) -> tuple[RunConfig, dict[str, set[str]]]:
    """A :class:`RunConfig` from TOML tables, and the options each table names.

    Raises
    ------
    ConfigError
        A table or key that does not exist (removed in this version, or misspelt), a wrong type
        or an invalid value; one line naming it.
    """
    tables = dict(tables or {})
    base = base or RunConfig()
    specs = {s.name: s for s in stage_specs()}
    unknown = [k for k in tables if k not in specs and k != "shape_from"]
    if unknown:
        raise ConfigError(f"{source}: unknown table or key {unknown[0]!r} (known: shape_from, "
                          f"{', '.join(specs)})")
    changes: dict[str, Any] = {}
    named: dict[str, set[str]] = {}
    for name, spec in specs.items():
        table = tables.get(name, {})
        if not isinstance(table, Mapping):
            raise ConfigError(f"{source}: {name} must be a table ([{name}]), got {table!r}")
        _, cls = spec.load()
        changes[name] = from_mapping(cls, table, base=getattr(base, name), source=f"{source} [{name}]")
        named[name] = _flat_keys(table)
    if "shape_from" in tables:
        changes["shape_from"] = tables["shape_from"]
    try:
        return dataclasses.replace(base, **changes), named
    except ValueError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def read_run_toml(path: Path) -> dict[str, Any]:
    """The tables of a ``run.toml`` (one-line error when unreadable)."""
    try:
        return tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such config file") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: not a readable TOML file ({exc})") from None


@dataclass
class StageOutcome:
    """What :func:`run` did with one stage."""

    stage: str
    action: str
    """``ran``, ``kept`` or ``from truth``."""
    reason: str
    seconds: float | None = None
    outputs: list[Path] = field(default_factory=list)

    def line(self) -> str:
        """One line for the terminal."""
        if self.action == "ran":
            return f"{self.stage:<13} {self.seconds:8.1f} s  ({self.reason})"
        return f"{self.stage:<13} {self.action}: {self.reason}"


def _stage_files(spec: StageSpec, exp, config: RunConfig) -> dict[str, Path]:
    """Extra file arguments of a runner: the shape taken from ``truth/`` for matching and displacement."""
    if spec.name not in ("matching", "displacement"):
        return {}
    from .matching import shape_source

    return shape_source(exp, config.shape_from)


def _decide(spec: StageSpec, chk: records.Check, explicit: set[str], overwrite: bool) -> tuple[str, str]:
    """(``keep`` or ``run``, reason) for one stage."""
    if overwrite:
        return "run", "--overwrite"
    if chk.current:
        return "keep", "current"
    if chk.files_ok and chk.config_changes and not ({k for k, *_ in chk.config_changes} & explicit):
        who = (chk.record or {}).get("started_by") or "by hand"
        return "keep", (f"made {who} with other options ({records.describe_changes(chk.config_changes)}, "
                        f"recorded -> run's default); --overwrite or naming them in --config redoes it")
    return "run", chk.reason


def run(
    experiment,
    out_dir: str | Path | None = None,
    config: RunConfig | None = None,
    *,
    overwrite: bool = False,
    progress: Callable[[str, float, str], None] | None = None,
    explicit: Mapping[str, set[str]] | None = None,
    announce: Callable[[StageOutcome], None] | None = None,
    stages: tuple[str, ...] | None = None,
) -> dict:
    """Run every stage of the chain on an experiment, redoing only what is not current.

    Parameters
    ----------
    experiment : str, Path or Experiment
        The experiment folder (or a loaded :class:`~espi3d.experiment.Experiment`).
    out_dir : str or Path, optional
        Results folder; default ``<experiment>/results``.
    config : RunConfig, optional
        Per-stage options (default: every stage's defaults).
    overwrite : bool
        Redo every stage even when it is current.
    progress : callable, optional
        ``progress(stage, fraction, message)``.
    explicit : mapping, optional
        Per stage, the options the caller asked for (``run.toml``'s keys). Default: the options
        whose value differs from the stage's default. A recorded stage that differs from
        ``config`` only in other options is kept (see the module docstring).
    announce : callable, optional
        Called with each :class:`StageOutcome` as soon as the stage is decided or done.
    stages : tuple of str, optional
        Only these stages (default: all); the later ones are left as they are.

    Returns
    -------
    dict
        ``results`` (Path), ``outcomes`` (list of :class:`StageOutcome`), ``seconds`` (stage ->
        s, the stages that ran), ``skipped`` (the stages kept), and each stage's outputs by name.
    """
    from .experiment import Experiment, load_experiment

    exp = experiment if isinstance(experiment, Experiment) else load_experiment(experiment, results_dir=out_dir)
    results = Path(out_dir) if out_dir is not None else Path(exp.results_dir)
    config = config or RunConfig()
    outcomes: list[StageOutcome] = []
    defaults = RunConfig()  # run's own defaults: an option differing from them counts as asked for
    token = records._started_by.set("by espi3d run")
    try:
        with results_lock(results, "espi3d run"):
            for spec in stage_specs():
                if stages is not None and spec.name not in stages:
                    continue
                outcome = _run_stage(spec, exp, results, config, defaults, explicit, overwrite, progress)
                outcomes.append(outcome)
                if announce:
                    announce(outcome)
    finally:
        records._started_by.reset(token)
    res: dict[str, Any] = {
        "results": results,
        "outcomes": outcomes,
        "seconds": {o.stage: o.seconds for o in outcomes if o.action == "ran"},
        "skipped": [o.stage for o in outcomes if o.action != "ran"],
    }
    for o in outcomes:
        res[o.stage] = o.outputs
    res["displacement"] = results / "displacement.h5"
    return res


def _plan_stage(spec, exp, results, config, defaults, explicit, overwrite) -> tuple[str, str, bool]:
    """(``keep``/``run``/``from truth``, reason, redo): what :func:`run` does with one stage, decided
    from its record; ``redo`` tells a resuming stage to discard its finished parts."""
    if spec.name == "shape" and config.shape_from == "truth":
        return "from truth", "cameras and mesh of truth/ (--shape-from truth)", False
    runner, _ = spec.load()
    cfg = getattr(config, spec.name)
    files = _stage_files(spec, exp, config)
    ins = runner.stage_inputs(exp, results, **files)
    outs = runner.stage_outputs(exp, results, **files)
    chk = records.check(results, spec.name, to_mapping(cfg), inputs=ins, outputs=outs, experiment_root=exp.root)
    asked = set(explicit[spec.name]) if explicit is not None and spec.name in explicit else _non_default_keys(cfg, getattr(defaults, spec.name))
    action, reason = _decide(spec, chk, asked, overwrite)
    # A resuming stage keeps its finished parts unless its inputs changed or all is asked anew.
    redo = overwrite or not spec.resumes or chk.inputs_changed or "output" in chk.reason
    return action, reason, redo


def _run_stage(spec, exp, results, config, defaults, explicit, overwrite, progress, plan=None) -> StageOutcome:
    """Decide (or take ``plan``, from :func:`_plan_stage`) and run one stage."""
    action, reason, redo = plan or _plan_stage(spec, exp, results, config, defaults, explicit, overwrite)
    if action == "from truth":
        return StageOutcome("shape", "from truth", reason)
    runner, _ = spec.load()
    files = _stage_files(spec, exp, config)
    outs = runner.stage_outputs(exp, results, **files)
    if action == "keep":
        if progress:
            progress(spec.name, 1.0, "kept")
        return StageOutcome(spec.name, "kept", reason, outputs=outs)
    cb = (lambda f, m="": progress(spec.name, f, m)) if progress else None
    t0 = time.perf_counter()
    try:
        runner(exp, results, getattr(config, spec.name), overwrite=redo, progress=cb, **files)
    finally:
        release_memory()
    if progress:
        progress(spec.name, 1.0, "done")
    return StageOutcome(spec.name, "ran", reason, time.perf_counter() - t0, outs)


def demo(out: str | Path, *, specimen: str = "sclera", small: bool = False, seed: int = 0,
         config: RunConfig | None = None, progress=None, announce=None) -> dict:
    """Simulate the default experiment (unless already there) and run the chain on it.

    Returns the :func:`run` result with ``"evaluation"`` (the figures of ``espi3d evaluate``).
    """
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
    res = run(exp, config=config, progress=progress, announce=announce)
    res["evaluation"] = _evaluation(exp, Path(res["results"]))
    return res


def _evaluation(exp, results: Path) -> dict:
    """``espi3d evaluate``'s figures: those the report stage wrote for these results, or computed now."""
    import json

    from .evaluate import evaluate

    saved = results / "report" / "evaluation.json"
    disp = results / "displacement.h5"
    if saved.is_file() and disp.is_file() and saved.stat().st_mtime >= disp.stat().st_mtime:
        try:
            return json.loads(saved.read_text())
        except ValueError:
            pass
    return evaluate(exp, results)

