"""The chain of ``espi3d run`` as a Dask graph: one task per camera for phase, one per later stage.

The graph of one experiment (keys carry the experiment's index and a token of the submission):

* ``phase-plan``: the phase stage's record is checked once (:func:`espi3d.pipeline._plan_stage`);
* ``phase-<camera>`` for every camera, in parallel: :func:`espi3d.phase.stage.phase_camera` writes
  ``results/phase/<camera>.h5`` (atomically, resuming from its checkpoint). The phase of one camera
  is one task, not one per chunk of states: the temporal unwrapping adds each state's increment to
  the previous state's phase and the reference refresh chains the states, so a chunk needs the one
  before it;
* ``phase``: the phase runner finds every camera complete and writes the stage's record;
* ``shape``, ``matching``, ``displacement``, ``strain``, ``export``, ``report``: one task each, in
  that order, each the stage's own runner through :func:`espi3d.pipeline._run_stage`, so each
  writes its one output atomically and its record, and a stage whose record is current is kept.
  The graph therefore resumes from what is complete, whoever made it (a previous graph, a killed
  worker's retry, ``espi3d run`` or the stage's own command).

Tasks never raise: a failure is returned as :class:`Failed` and the later tasks of the same
experiment pass it on, so that one broken experiment of a study does not stop the others, and
the same graph runs on a ``distributed`` scheduler or on a local pool. A task takes the results
folder's lock (:func:`espi3d.faults.results_lock`); the camera tasks, which run together, share it
(``flock`` shared), so another ``espi3d`` process writing the same folder is still refused.

Workers read the experiment and write the results at the paths the client gives: on a cluster
they must be the same path on every machine (docs/cluster.md).
"""

from __future__ import annotations

# cv2 before pycolmap (the shape stage), as in espi3d.cli: a worker imports this module first.
import cv2  # noqa: F401, I001

import contextlib
import logging
import os
import time
import traceback
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

from . import records
from .errors import Espi3dError

log = logging.getLogger(__name__)

#: Seconds to wait for a scheduler to answer before giving up with one line.
CONNECT_TIMEOUT_S = 10.0

__all__ = ["Job", "Failed", "TaskResult", "experiment_graph", "open_client", "run_on_dask", "raise_failure", "content_digest"]


@dataclass(frozen=True)
class Job:
    """One experiment to run: what every task of its graph needs (sent to the workers)."""

    experiment: Path
    """Experiment folder, as the workers see it."""
    results: Path
    """Results folder (default ``<experiment>/results``)."""
    config: Any = None
    """:class:`espi3d.pipeline.RunConfig` (None: the defaults)."""
    explicit: Mapping[str, set[str]] | None = None
    """Per stage, the options asked for (as :func:`espi3d.pipeline.run`'s ``explicit``)."""
    overwrite: bool = False
    """Redo every stage."""
    stages: tuple[str, ...] | None = None
    """The stages to run (None: every stage of ``espi3d run``); later ones are left out."""
    started_by: str = "by espi3d run"
    """Written into each stage's record."""

    def load(self):
        from .experiment import load_experiment
        from .pipeline import RunConfig

        return load_experiment(self.experiment, results_dir=self.results), self.config or RunConfig()

    def specs(self):
        from .pipeline import stage_specs

        specs = stage_specs()
        if self.stages is None:
            return specs
        unknown = set(self.stages) - {s.name for s in specs}
        if unknown:
            raise Espi3dError(f"unknown stage {sorted(unknown)[0]!r} (stages: {', '.join(s.name for s in specs)})")
        return tuple(s for s in specs if s.name in self.stages)


@dataclass(frozen=True)
class Failed:
    """A task's failure, passed on by the later tasks of the same experiment."""

    stage: str
    message: str
    """One line: ``<stage>: <error>``."""
    expected: bool
    """An :class:`~espi3d.errors.Espi3dError` (one line for the user) rather than a bug."""
    traceback: str = ""


@dataclass(frozen=True)
class TaskResult:
    """A stage task's outcome with the wall-clock times it ran on its worker."""

    outcome: Any
    """:class:`espi3d.pipeline.StageOutcome`."""
    start_unix: float
    end_unix: float
    worker_pid: int = field(default_factory=os.getpid)


def _first_failure(values: Iterable) -> Failed | None:
    return next((v for v in values if isinstance(v, Failed)), None)


def _guarded(stage: str, fn: Callable, *args):
    """``fn(*args)``, or the first :class:`Failed` among the args, or the failure of ``fn``."""
    failed = _first_failure(args)
    if failed is not None:
        return failed
    try:
        return fn(*args)
    except Exception as exc:  # noqa: BLE001 - every failure becomes the experiment's error line
        line = " ".join(str(exc).split()) or type(exc).__name__
        if not isinstance(exc, Espi3dError):
            line = f"{type(exc).__name__}: {line}"
        return Failed(stage, f"{stage}: {line}", isinstance(exc, Espi3dError), traceback.format_exc())


@contextlib.contextmanager
def _shared_lock(results: Path):
    """Hold the results folder's lock shared: the camera tasks of one experiment run together,
    another writer (holding it exclusively) is refused as by :func:`espi3d.faults.results_lock`."""
    from .faults import open_lock
    from .io import ensure_results_dir

    fd = open_lock(ensure_results_dir(results), shared=True)
    try:
        yield
    finally:
        os.close(fd)


def _spec(name: str):
    from .pipeline import _SPECS

    return next(s for s in _SPECS if s.name == name)


# --------------------------------------------------------------------------- tasks


def _phase_plan(job: Job):
    from .pipeline import RunConfig, _plan_stage

    exp, config = job.load()
    with records_started_by(job.started_by):
        return _plan_stage(_spec("phase"), exp, job.results, config, RunConfig(), job.explicit, job.overwrite)


def _phase_camera(job: Job, camera: str, plan):
    """One camera's phase file (nothing when the stage is kept or the file is complete)."""
    from .phase.stage import _camera_job, _is_complete

    action, _, redo = plan
    t0 = time.time()
    if action == "run":
        exp, config = job.load()
        out = Path(job.results) / "phase" / f"{camera}.h5"
        with _shared_lock(job.results):
            out.parent.mkdir(parents=True, exist_ok=True)
            if redo:  # as run_phase(overwrite=True) does for each camera
                for q in (out, out.with_name(f".{out.name}.part"), out.with_name(f".{out.stem}.resume.npz")):
                    q.unlink(missing_ok=True)
            if redo or not (out.exists() and _is_complete(out, config.phase)):
                threads = cv2.getNumThreads()
                try:  # one OpenCV thread per camera, as in the phase stage's own pool
                    _camera_job((exp.root, job.results, camera, out, config.phase))
                finally:  # not for the worker's later tasks (the shape stage's)
                    cv2.setNumThreads(threads)
    return t0, time.time()


def _stage(job: Job, name: str, plan=None, *after):
    """One stage through its runner (kept when its record is current); a :class:`TaskResult`."""
    from .faults import results_lock
    from .pipeline import RunConfig, _run_stage

    t0 = time.time()
    exp, config = job.load()
    if plan is not None:  # phase: the cameras are done; the runner only checks them and records
        plan = (plan[0], plan[1], False)
    with records_started_by(job.started_by), results_lock(job.results, f"espi3d run ({name} task)"):
        outcome = _run_stage(_spec(name), exp, job.results, config, RunConfig(), job.explicit, job.overwrite,
                             None, plan=plan)
    start = min([t0, *(a[0] for a in after if isinstance(a, tuple))])  # phase: from its first camera
    if outcome.action == "ran":
        outcome.seconds = time.time() - start
    return TaskResult(outcome, start, time.time())


@contextlib.contextmanager
def records_started_by(who: str):
    token = records._started_by.set(who)
    try:
        yield
    finally:
        records._started_by.reset(token)


# --------------------------------------------------------------------------- graph


def experiment_graph(job: Job, *, name: str = "exp", token: str | None = None) -> tuple[dict[str, Any], list[str]]:
    """The Dask graph of one experiment's chain.

    Parameters
    ----------
    job : Job
    name : str
        Part of every key (an experiment's index in a study).
    token : str, optional
        Part of every key, so that two submissions to one scheduler never share a key (default: random).

    Returns
    -------
    delayed : dict
        Stage name -> :class:`dask.delayed.Delayed` whose value is a :class:`TaskResult` (or a
        :class:`Failed`), in the chain's order; they share the camera tasks and each depends on
        the one before.
    keys : list of str
        The keys of every task (for diagnostics).
    """
    from dask import delayed

    token = token or uuid.uuid4().hex[:8]
    exp_cams = _camera_names(job.experiment)
    out: dict[str, Any] = {}
    keys: list[str] = []

    def task(key, stage, fn, *args):
        keys.append(f"{key}-{name}-{token}")
        return delayed(_guarded, pure=False)(stage, fn, *args, dask_key_name=keys[-1])

    prev = None
    for spec in job.specs():
        if spec.name == "phase":
            plan = task("phase-plan", "phase", _phase_plan, job)
            cams = [task(f"phase-{c}", "phase", _phase_camera, job, c, plan) for c in exp_cams]
            prev = out["phase"] = task("phase", "phase", _stage, job, "phase", plan, *cams)
        else:
            args = (prev,) if prev is not None else ()
            prev = out[spec.name] = task(spec.name, spec.name, _stage_after, job, spec.name, *args)
    return out, keys


def _stage_after(job: Job, name: str, *before):
    """A stage after another (``before``, passed only to order the tasks)."""
    return _stage(job, name)


def _camera_names(experiment: Path) -> list[str]:
    """The camera names, read on the client (a broken experiment gives none: its plan task fails)."""
    from .experiment import load_experiment

    try:
        return list(load_experiment(experiment).camera_names)
    except Exception:  # noqa: BLE001 - reported by the experiment's first task, on the worker
        return []


# --------------------------------------------------------------------------- client


@contextlib.contextmanager
def open_client(scheduler: str | None = None, workers: int | None = None):
    """A ``distributed`` client: of the scheduler at ``scheduler``, or (None or ``"local"``) of a local cluster of
    ``workers`` processes (one thread each; default :func:`default_workers`) closed on exit.

    Raises
    ------
    Espi3dError
        dask.distributed is not installed, or the scheduler cannot be reached (one line).
    """
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise Espi3dError("the Dask engine needs dask and distributed (pip install 'dask[distributed]')") from None
    if scheduler not in (None, "local"):
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as exc:
            raise Espi3dError(f"cannot reach the Dask scheduler at {scheduler} ({' '.join(str(exc).split())})") from None
        try:
            yield client
        finally:
            client.close()
        return
    n = workers if workers is not None else default_workers()
    if n < 1:
        raise Espi3dError(f"--workers must be at least 1, got {n}")
    if not log.isEnabledFor(logging.DEBUG):  # the local cluster's start and stop lines only with -v
        for name in ("distributed", "bokeh", "tornado"):
            logging.getLogger(name).setLevel(logging.WARNING)
    # No per-worker memory limit: a stage bounds its own memory (about 2 GB), and dask's limit,
    # memory / workers, would kill a worker that a stage's peak crosses; the default count leaves
    # each worker that much instead.
    with LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None,
                      memory_limit=0) as cluster, Client(cluster) as client:
        yield client


#: Memory a worker may need at a stage's peak (the stages are bounded to about 2 GB).
WORKER_MEMORY_BYTES = 2.5e9


def default_workers() -> int:
    """Worker processes of a local cluster: one per CPU core, at most one per 2.5 GB of memory."""
    import psutil

    return max(1, min(os.cpu_count() or 1, int(psutil.virtual_memory().total // WORKER_MEMORY_BYTES)))


def raise_failure(failed: Failed) -> None:
    """Raise a task's failure in the client: one line for an expected fault, else with the worker's traceback."""
    if failed.expected:
        raise Espi3dError(failed.message)
    raise RuntimeError(f"{failed.message}\n--- on the worker ---\n{failed.traceback}")


def run_on_dask(experiment, out_dir=None, config=None, *, scheduler: str | None = None, workers: int | None = None,
                overwrite: bool = False, explicit=None, stages: Sequence[str] | None = None,
                announce: Callable | None = None, client=None) -> dict:
    """:func:`espi3d.pipeline.run` on a Dask cluster: the same stages, records and files.

    Parameters
    ----------
    experiment : str or Path
        Experiment folder, at a path every worker sees.
    out_dir : str or Path, optional
        Results folder (default ``<experiment>/results``), likewise shared.
    config, overwrite, explicit, announce
        As for :func:`espi3d.pipeline.run`.
    scheduler : str, optional
        Address of a running scheduler (``tcp://host:8786``); default a local cluster.
    workers : int, optional
        Processes of the local cluster.
    stages : sequence of str, optional
        Only these stages (default every stage).
    client : distributed.Client, optional
        Use this client (``scheduler`` and ``workers`` are then ignored).

    Returns
    -------
    dict
        As :func:`espi3d.pipeline.run`'s, with ``wall_s``.

    Raises
    ------
    Espi3dError
        A stage's expected fault (its one line), or the scheduler cannot be reached.
    """
    exp_path = Path(experiment).resolve()
    if not (exp_path / "experiment.toml").is_file():
        from .experiment import load_experiment

        load_experiment(exp_path)  # its one-line error
    results = Path(out_dir).resolve() if out_dir is not None else exp_path / "results"
    job = Job(exp_path, results, config, explicit, overwrite, tuple(stages) if stages else None)
    t0 = time.perf_counter()
    with contextlib.ExitStack() as stack:
        client = client or stack.enter_context(open_client(scheduler, workers))
        graph, _ = experiment_graph(job)
        futures = client.compute(list(graph.values()))
        outcomes = []
        for fut in futures:  # in the chain's order, announced as each stage finishes
            value = fut.result()
            if isinstance(value, Failed):
                raise_failure(value)
            outcomes.append(value.outcome)
            if announce:
                announce(value.outcome)
    res: dict[str, Any] = {
        "results": results,
        "outcomes": outcomes,
        "seconds": {o.stage: o.seconds for o in outcomes if o.action == "ran"},
        "skipped": [o.stage for o in outcomes if o.action != "ran"],
        "wall_s": time.perf_counter() - t0,
    }
    for o in outcomes:
        res[o.stage] = o.outputs
    res["displacement"] = results / "displacement.h5"
    return res


def content_digest(results_dir: str | Path, experiment_root: str | Path | None = None) -> dict[str, str]:
    """Relative path -> digest of what every file of a results folder holds, to compare two runs.

    HDF5 files are digested by content (every dataset's dtype, shape and bytes, every attribute),
    not by their bytes, which hold object-creation times (the phase files'); so are the identities
    of HDF5 inputs that ``sources_json`` attributes list (their sizes are kept), and the results
    folder's own path, written there too, is replaced by ``<results>`` (and ``experiment_root`` by
    ``<experiment>``, to compare copies of an experiment). Other files are digested by
    their bytes, except the stage records (``.stages/``), of which the options and the names of
    the input and output files are digested (they also hold times and process ids), and JSON
    files. Wall-clock timings (HDF5 attributes and JSON keys named ``timings...``, ``seconds`` or
    ``wall_s``) are left out, they differ from run to run. Locks and
    temporary files are left out.
    """
    import hashlib
    import json

    import h5py
    import numpy as np

    root = Path(results_dir).resolve()
    exp_root = str(Path(experiment_root).resolve()) if experiment_root is not None else "\0"
    out = {}
    for p in sorted(q for q in root.rglob("*") if q.is_file()):
        rel = p.relative_to(root).as_posix()
        if p.name == ".lock" or (p.name.startswith(".") and p.parent.name != ".stages"):
            continue
        h = hashlib.blake2b(digest_size=16)
        if p.suffix == ".h5":
            with h5py.File(p, "r") as f:
                def add(name, obj):
                    for k in sorted(k for k in obj.attrs if not _is_timing(k)):
                        v = obj.attrs[k]
                        if isinstance(v, (str, bytes)):
                            v = _without_h5_digests((v.decode() if isinstance(v, bytes) else v).replace(str(root), "<results>").replace(exp_root, "<experiment>"))
                        h.update(f"{name}@{k}=".encode() + np.asarray(v).tobytes())
                    if isinstance(obj, h5py.Dataset):
                        a = np.asarray(obj[()])
                        h.update(f"{name}:{a.dtype}{a.shape}".encode() + a.tobytes())

                add("/", f)
                f.visititems(add)
        elif p.parent.name == ".stages":
            rec = json.loads(p.read_text())
            h.update(json.dumps([rec.get("config"), sorted(rec.get("inputs", {})), sorted(rec.get("outputs", {}))],
                                sort_keys=True, default=str).encode())
        elif p.suffix == ".json":
            h.update(json.dumps(_drop_timings(json.loads(p.read_text())), sort_keys=True).encode())
        else:
            h.update(p.read_bytes())
        out[rel] = h.hexdigest()
    return out


def _without_h5_digests(text: str) -> str:
    """A ``sources_json`` with the digests of its HDF5 files dropped (sizes kept); other text as is."""
    import json

    try:
        data = json.loads(text)
    except ValueError:
        return text
    if not isinstance(data, dict) or not isinstance(data.get("files"), dict):
        return text
    data["files"] = {k: (v[0] if k.endswith(".h5") and isinstance(v, list) else v) for k, v in data["files"].items()}
    return json.dumps(data, sort_keys=True)


def _is_timing(key: str) -> bool:
    """A wall-clock measurement (``timings_json``, ``timings``, ``seconds``, ``wall_s``)."""
    return key.startswith("timings") or key in ("seconds", "wall_s")


def _drop_timings(value):
    if isinstance(value, dict):
        return {k: _drop_timings(v) for k, v in value.items() if not _is_timing(str(k))}
    if isinstance(value, list):
        return [_drop_timings(v) for v in value]
    return value
