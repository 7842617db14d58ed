"""Export stage: writes the results into ``results/exports/`` for ParaView, MATLAB, spreadsheets, FE and mesh viewers.

``run_export`` reads the results through :func:`espi3d.results.load_results` (one state at a time)
and writes, for each format asked for (default all):

========== ==================================================================================
paraview   ``paraview/displacement.xdmf`` (+ ``derived.h5``): time series over the HDF5 files
matlab     ``matlab/<experiment>.mat`` (v5, or v7.3 when large): MATLAB's axis order, ``README``
csv        ``csv/means.csv`` (per-state means, Fig. 9) and ``csv/state_NNN.csv`` per exported state
fe         ``fe/shell.inp`` (Abaqus), ``fe/shell.msh`` (Gmsh), nodal tables and ``*BOUNDARY`` includes
ply        ``ply/state_NNN.ply``: the mesh with the scalars of one state
========== ==================================================================================

Each file is written atomically; ``exports/manifest.json`` lists them (relative paths) with the
options, and ``results/.stages/export.json`` is the stage's record (:mod:`espi3d.records`).
docs/exports.md says how to open each one.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from .. import __version__
from ..errors import Espi3dError
from ..io import atomic_write_text
from ..options import to_mapping
from ..records import check, recorded
from ..results import load_results, resolve_results_dir

__all__ = ["ExportConfig", "run_export", "FORMATS", "parse_states", "read_manifest", "main_lines"]

log = logging.getLogger(__name__)

#: Export formats, in the order they are written.
FORMATS = ("paraview", "csv", "ply", "fe", "matlab")


@dataclass(frozen=True)
class ExportConfig:
    """Options of the export stage."""

    formats: tuple[str, ...] = FORMATS
    """Formats to write (a subset of ``paraview``, ``csv``, ``ply``, ``fe``, ``matlab``)."""
    states: str = "last"
    """States of the per-state CSV tables and FE nodal tables: ``last``, ``all`` or a list ``0,5,11``."""
    ply_state: int = -1
    """State whose scalars the PLY carries (negative counts from the end; -1 = the last state)."""
    csv_chunk_rows: int = 200_000
    """Rows of a point table written at a time (bounds the memory of a full-size state)."""
    fe_min_tuple: int = 3
    """A vertex belongs to the FE mesh's measured region when its tuple has at least this many cameras."""
    matlab_v5_max_mb: float = 1024.0
    """Per-state data up to this size (MB) goes in a MAT v5 file (built in memory); larger in MAT v7.3 (HDF5, streamed)."""

    def __post_init__(self):
        if isinstance(self.formats, str):  # "paraview,csv" from a command line or a TOML string
            object.__setattr__(self, "formats", tuple(f.strip().lower() for f in self.formats.split(",") if f.strip()))
        object.__setattr__(self, "formats", tuple(self.formats))
        bad = [f for f in self.formats if f not in FORMATS]
        if bad or not self.formats:
            raise ValueError(f"unknown export format(s) {bad or list(self.formats)}; allowed: {', '.join(FORMATS)}")
        if self.csv_chunk_rows < 1:
            raise ValueError(f"csv_chunk_rows must be >= 1, got {self.csv_chunk_rows}")


def parse_states(spec: str, n_states: int) -> list[int]:
    """The state indices of a ``states`` option (``last``, ``all``, ``0,5,-1``), checked against S.

    Raises
    ------
    ValueError
        A state that is not an integer or is out of range (the message names the range).
    """
    spec = str(spec).strip().lower()
    if spec == "last":
        return [n_states - 1]
    if spec == "all":
        return list(range(n_states))
    out = []
    for tok in spec.split(","):
        try:
            i = int(tok)
        except ValueError:
            raise ValueError(f"states must be 'last', 'all' or integers separated by commas, got {spec!r}") from None
        if not -n_states <= i < n_states:
            raise ValueError(f"state {i} out of range: the experiment has {n_states} states (0..{n_states - 1})")
        out.append(i % n_states)
    return sorted(set(out))


def read_manifest(exports_dir: str | Path) -> dict:
    """The ``manifest.json`` of an exports folder, with paths made absolute.

    ``files`` maps each format to its files; ``main`` has ``paraview`` (the XDMF file to open) and
    ``means_csv`` where those were written.
    """
    exports_dir = Path(exports_dir)
    path = exports_dir / "manifest.json"
    try:
        m = json.loads(path.read_text())
    except FileNotFoundError:
        raise Espi3dError("no export manifest (run espi3d export first)", path) from None
    except json.JSONDecodeError as exc:
        raise Espi3dError(f"not a valid manifest: {exc}", path) from None
    m["files"] = {k: [exports_dir / p for p in v] for k, v in m.get("files", {}).items()}
    m["main"] = {k: exports_dir / p for k, p in m.get("main", {}).items()}
    return m


def main_lines(exports_dir: str | Path) -> list[str]:
    """The closing lines of a command that exported: where the ParaView file and the CSV means are.

    ``espi3d export`` prints them last, and so can ``espi3d demo`` and ``espi3d run``.
    """
    m = read_manifest(exports_dir)
    labels = (("paraview", "open in ParaView"), ("means_csv", "per-state means"))
    return [f"{label}: {m['main'][key]}" for key, label in labels if key in m["main"]]


def export_inputs(exp, results_dir, **_files) -> list[Path]:
    """The files the exports are made from (those of them that exist)."""
    r = Path(results_dir)
    return [p for p in (r / "displacement.h5", r / "strain.h5", r / "cameras.json", r / "shape" / "mesh.ply") if p.is_file()]


def export_outputs(exp, results_dir, **_files) -> list[Path]:
    """The manifest and the files it lists (what the last export wrote)."""
    out = Path(results_dir) / "exports"
    manifest = out / "manifest.json"
    try:
        files = [out / p for v in json.loads(manifest.read_text())["files"].values() for p in v]
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        files = []
    return [manifest] + files


@dataclass(frozen=True)
class _Where:
    """The experiment as the stage records need it: its folder (or None) and results folder."""

    root: Path | None
    results_dir: Path


@recorded("export", inputs=export_inputs, outputs=export_outputs)
def _export(where: _Where, results_dir: Path, config: ExportConfig, *, overwrite: bool = False, progress=None) -> Path:
    t0 = time.perf_counter()
    with load_results(results_dir) as r:
        out = results_dir / "exports"
        try:
            states = parse_states(config.states, r.n_states)
            ply_state = parse_states(str(config.ply_state), r.n_states)[0]
        except ValueError as exc:
            raise Espi3dError(str(exc), r.paths["displacement"]) from None
        if not overwrite:
            chk = check(results_dir, "export", to_mapping(config), inputs=export_inputs(where, results_dir),
                        outputs=export_outputs(where, results_dir), experiment_root=where.root)
            if chk.current:
                log.info("exports of %s are current (%s), kept", results_dir, out / "manifest.json")
                return out
        if where.root is not None:
            name = Path(where.root).name
        else:
            name = results_dir.resolve().parent.name if results_dir.name == "results" else results_dir.resolve().name
        files: dict[str, list[Path]] = {}
        main: dict[str, Path] = {}
        n_steps = len(config.formats)

        def sub(k):
            if progress is None:
                return None
            return lambda frac, msg: progress((k + frac) / n_steps, msg)

        for k, fmt in enumerate(config.formats):
            if progress is not None:
                progress(k / n_steps, f"writing {fmt}")
            if fmt == "paraview":
                from .paraview import write_paraview

                files[fmt] = write_paraview(r, out / "paraview", progress=sub(k))
                main["paraview"] = files[fmt][0]
            elif fmt == "csv":
                from .tables import write_means_csv, write_state_csv

                means = write_means_csv(r, out / "csv" / "means.csv")
                files[fmt] = [means] + [
                    write_state_csv(r, i, out / "csv" / f"state_{i:03d}.csv", chunk_rows=config.csv_chunk_rows) for i in states
                ]
                main["means_csv"] = means
            elif fmt == "ply":
                from .mesh import write_ply_state

                files[fmt] = [write_ply_state(r, ply_state, out / "ply" / f"state_{ply_state:03d}.ply")]
            elif fmt == "fe":
                from .mesh import write_fe

                files[fmt] = write_fe(r, out / "fe", states, min_tuple=config.fe_min_tuple)
            elif fmt == "matlab":
                from .tables import write_matlab

                files[fmt] = [write_matlab(r, out / "matlab" / f"{name}.mat", v5_max_bytes=int(config.matlab_v5_max_mb * 1e6))]
        manifest = {
            "version": __version__,
            "results_dir": str(results_dir),
            "config": to_mapping(config),
            "states": states,
            "files": {k: [str(p.relative_to(out)) for p in v] for k, v in files.items()},
            "main": {k: str(p.relative_to(out)) for k, p in main.items()},
            "seconds": round(time.perf_counter() - t0, 3),
        }
        atomic_write_text(out / "manifest.json", json.dumps(manifest, indent=2))
    if progress is not None:
        progress(1.0, "exports written")
    return out


def run_export(
    experiment=None,
    results_dir: str | Path | None = None,
    config: ExportConfig | None = None,
    *,
    overwrite: bool = False,
    progress: Callable[[float, str], None] | None = None,
) -> Path:
    """Write the exports of an experiment into ``results/exports/``.

    Like every stage it records what it did in ``results/.stages/export.json``
    (:mod:`espi3d.records`) and keeps exports that are current (same options, same input files,
    outputs untouched).

    Parameters
    ----------
    experiment : Experiment, str or Path, optional
        The experiment (:func:`espi3d.experiment.load_experiment`), or a folder: an experiment's
        or a results folder. Gives the results folder and the MATLAB file's name. May be None
        when ``results_dir`` is given.
    results_dir : str or Path, optional
        The results folder (default the experiment's).
    config : ExportConfig, optional
        Default ``ExportConfig()``.
    overwrite : bool
        Write again even when the exports are current.
    progress : callable(fraction, message), optional

    Returns
    -------
    Path
        The exports folder; ``manifest.json`` in it lists what was written.

    Raises
    ------
    Espi3dError
        Missing or unreadable results (one line naming the file), a state out of range.
    """
    config = ExportConfig() if config is None else config
    root = None
    if experiment is not None and not isinstance(experiment, (str, Path)):
        root = Path(experiment.root)
        results_dir = results_dir if results_dir is not None else experiment.results_dir
    elif experiment is not None and results_dir is None:
        results_dir = experiment
    if results_dir is None:
        raise ValueError("run_export needs an experiment or a results folder")
    results_dir = resolve_results_dir(Path(results_dir))
    if root is None and results_dir.name == "results" and (results_dir.parent / "experiment.toml").is_file():
        root = results_dir.parent
    where = _Where(root, results_dir)
    return _export(where, results_dir, config, overwrite=overwrite, progress=progress)


# espi3d run checks a stage's record against these before it calls the runner.
run_export.stage_inputs = export_inputs
run_export.stage_outputs = export_outputs
