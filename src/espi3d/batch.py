"""A study (``espi3d batch``): the chain on many experiments as one Dask graph, one row each in ``study.csv``.

A study is a folder whose subfolders are experiments (those holding ``experiment.toml`` or an
``espi/`` folder, so that a broken experiment is listed rather than ignored), or a CSV file whose
first column lists experiment folders (a header cell ``path`` and ``#`` comment lines are
skipped; relative paths are relative to the CSV's folder). Every experiment's graph
(:func:`espi3d.engine.experiment_graph`, results in ``<experiment>/results``) is submitted at once,
so the scheduler spreads the cameras and the experiments over the workers; each experiment ends
with a row task that reads its figures on the worker. A failing experiment fails only its own
row, and ``study.csv`` is written (atomically) when every row is in.

Columns of ``study.csv``:

* ``path``: the experiment as listed; ``status``: ``ok`` (stages ran), ``skipped`` (every stage
  was current: nothing to do) or ``failed``;
* ``coverage_pct``: the share of the surface with a displacement (area-weighted, displacement.h5);
* ``rms_normal_nm``, ``rms_abs_nm``: errors against the truth of a simulated experiment (as
  ``espi3d evaluate``); ``mean_abs_last_nm``: the area-weighted mean |u| at the last state,
  for experiments without truth;
* ``wall_s``: seconds from the experiment's first task to its last, on the workers;
* ``stages_run``: the stages that ran; ``error``: the failure's one line.
"""

from __future__ import annotations

import contextlib
import csv
import io
import logging
import time
import uuid
from dataclasses import replace
from pathlib import Path
from typing import Any, Callable, Sequence

from .engine import Failed, Job, TaskResult, _guarded, experiment_graph, open_client
from .errors import Espi3dError

log = logging.getLogger(__name__)

__all__ = ["COLUMNS", "read_study", "experiment_row", "run_batch"]

COLUMNS = ("path", "status", "coverage_pct", "rms_normal_nm", "rms_abs_nm", "mean_abs_last_nm", "wall_s",
           "stages_run", "error")


def read_study(study: str | Path) -> list[tuple[str, Path]]:
    """The experiments of a study: (as listed, absolute folder) in order.

    Raises
    ------
    Espi3dError
        The study is missing, not a folder or a CSV, lists nothing, or lists a folder twice.
    """
    study = Path(study)
    if study.is_dir():
        listed = [(p.name, p.resolve()) for p in sorted(study.iterdir())
                  if p.is_dir() and not p.name.startswith(".") and ((p / "experiment.toml").is_file() or (p / "espi").is_dir())]
    elif study.is_file():
        try:
            text = study.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise Espi3dError(f"not a readable CSV file ({exc})", study) from None
        listed = []
        for row in csv.reader(io.StringIO(text)):
            cell = row[0].strip() if row else ""
            if not cell or cell.startswith("#") or (not listed and cell.lower() == "path"):
                continue
            p = Path(cell).expanduser()
            listed.append((cell, (p if p.is_absolute() else study.parent / p).resolve()))
    else:
        raise Espi3dError("no such study folder or CSV file", study)
    if not listed:
        raise Espi3dError("the study lists no experiment (a folder of experiment folders, or a CSV of their paths)", study)
    seen: dict[Path, str] = {}
    for name, p in listed:
        if p in seen:
            raise Espi3dError(f"experiment {name!r} is listed twice (as {seen[p]!r} too)", study)
        seen[p] = name
    return listed


def _mean_abs_last(results: Path) -> float | None:
    import numpy as np

    from .results import load_results

    with load_results(results) as r:
        a = np.asarray(r.state(r.n_states - 1).abs_nm, np.float64)
        w = np.asarray(r.vertex_area_mm2, np.float64)
    ok = np.isfinite(a) & (w > 0)
    return float(np.sum(a[ok] * w[ok]) / np.sum(w[ok])) if ok.any() else None


def experiment_row(job: Job, *stage_results) -> dict[str, Any]:
    """The ``study.csv`` row of one experiment from its stage tasks' results (run on a worker)."""
    row: dict[str, Any] = dict.fromkeys(COLUMNS, "")
    row["path"] = str(job.experiment)
    done = [r for r in stage_results if isinstance(r, TaskResult)]
    if done:
        row["wall_s"] = round(max(r.end_unix for r in done) - min(r.start_unix for r in done), 3)
    row["stages_run"] = " ".join(r.outcome.stage for r in done if r.outcome.action == "ran")
    failed = next((r for r in stage_results if isinstance(r, Failed)), None)
    if failed is not None:
        row.update(status="failed", error=failed.message)
        return row
    row["status"] = "ok" if row["stages_run"] else "skipped"
    figures = _guarded("figures", _figures, job)
    if isinstance(figures, Failed):
        row.update(status="failed", error=figures.message)
    else:
        row.update(figures)
    return row


def _figures(job: Job) -> dict[str, Any]:
    import json

    import h5py

    from .experiment import load_experiment
    from .pipeline import _evaluation

    disp = Path(job.results) / "displacement.h5"
    if not disp.is_file():
        return {}
    out: dict[str, Any] = {}
    with h5py.File(disp, "r") as f:
        cov = json.loads(f.attrs.get("coverage_json", "{}"))
    if "area" in cov:
        out["coverage_pct"] = round(float(cov["area"]["coverage_pct"]), 3)
    exp = load_experiment(job.experiment, results_dir=job.results)
    if exp.truth_dir is not None:
        ev = _evaluation(exp, Path(job.results))
        out.update({k: round(float(ev[k]), 4) for k in ("rms_normal_nm", "rms_abs_nm") if k in ev})
    else:
        m = _mean_abs_last(Path(job.results))
        out["mean_abs_last_nm"] = "" if m is None else round(m, 4)
    return out


def write_study_csv(path: Path, rows: Sequence[dict]) -> Path:
    """Write ``study.csv`` atomically."""
    from .io import atomic_write_text

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=COLUMNS, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: r.get(k, "") for k in COLUMNS})
    return atomic_write_text(path, buf.getvalue())


def run_batch(study: str | Path, out: str | Path | None = None, config=None, *, scheduler: str | None = None,
              workers: int | None = None, overwrite: bool = False, explicit=None,
              stages: Sequence[str] | None = None, client=None,
              announce: Callable[[dict], None] | None = None) -> dict:
    """Run the chain on every experiment of a study and write ``study.csv``.

    Parameters
    ----------
    study : str or Path
        A folder of experiment folders, or a CSV listing them (see the module docstring), at a
        path every worker sees.
    out : str or Path, optional
        Folder of ``study.csv`` (default: the study folder, or the CSV's folder).
    config, overwrite, explicit
        As for :func:`espi3d.pipeline.run`, the same for every experiment.
    scheduler, workers, client
        As for :func:`espi3d.engine.run_on_dask`.
    stages : sequence of str, optional
        Only these stages (default every stage).
    announce : callable, optional
        Called with each row as its experiment finishes.

    Returns
    -------
    dict
        ``rows`` (list of dict, in the study's order), ``csv`` (Path), ``failed`` (int), ``wall_s``.

    Raises
    ------
    Espi3dError
        Bad input to the batch itself (the study, ``out``, the scheduler), one line.
    """
    study = Path(study)
    listed = read_study(study)
    out_dir = Path(out) if out is not None else (study if study.is_dir() else study.parent)
    csv_path = (out_dir / "study.csv").resolve()
    if study.is_file() and csv_path == study.resolve():
        raise Espi3dError("study.csv would replace the study's own list; give another --out", study)
    if out_dir.exists() and not out_dir.is_dir():
        raise Espi3dError("--out is a file, not a folder", out_dir)
    base = Job(Path("."), Path("."), config, explicit, overwrite, tuple(stages) if stages else None, "by espi3d batch")
    base.specs()  # an unknown stage is one line before any work
    t0 = time.perf_counter()
    token = uuid.uuid4().hex[:8]
    rows: list[dict | None] = [None] * len(listed)
    from dask import delayed
    from distributed import as_completed

    with open_client(scheduler, workers) if client is None else contextlib.nullcontext(client) as cl:
        tasks = []
        for i, (name, root) in enumerate(listed):
            job = replace(base, experiment=root, results=root / "results")
            graph, _ = experiment_graph(job, name=str(i), token=token)
            tasks.append(delayed(experiment_row, pure=False)(job, *graph.values(), dask_key_name=f"row-{i}-{token}"))
        futures = cl.compute(tasks)
        index = {f.key: i for i, f in enumerate(futures)}
        for fut in as_completed(futures):
            i = index[fut.key]
            row = fut.result()
            row["path"] = listed[i][0]
            rows[i] = row
            if announce:
                announce(row)
    out_dir.mkdir(parents=True, exist_ok=True)
    write_study_csv(csv_path, rows)
    return {"rows": rows, "csv": csv_path, "failed": sum(r["status"] == "failed" for r in rows),
            "wall_s": time.perf_counter() - t0}
