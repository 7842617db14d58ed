"""Scaling of ``espi3d batch``: a small study with 1 and 2 local workers, the scheduler's overhead per task, a projection.

A study of ``--experiments`` copies of one ``--small`` simulated experiment runs the chain (to
``--until``, the shape from ``truth/`` unless ``--reconstruct``) on a LocalCluster of 1 and of 2
worker processes, after the single-process path (``espi3d run``'s function, one experiment after
another) as the baseline. Measured:

* ``wall_s`` of each run (graph submitted to the last row in), the cluster's start-up and a
  warm-up study (one experiment per worker: imports and numba compilation) apart;
* ``task_compute_s``: the sum of the tasks' own seconds on the workers (their busy time, from
  the scheduler's task stream);
* the scheduler's overhead per task two ways: no-op tasks through the same cluster (the pure
  cost of a task: submit, schedule, run, report), and ``(wall x workers - task_s) / tasks`` of
  the real runs (everything that is not a stage: imports on a fresh worker, waiting on the
  chain's order, the scheduler);
* whether every run's results have the content of the single-process ones
  (:func:`espi3d.engine.content_digest`).

The projection for N machines of ``--workers-per-machine`` workers: a study of E experiments of
k tasks each, with c seconds of task work per experiment and o seconds of overhead per task,
takes about ``max(E (c + k o) / (N w), c + k o)``, the last term one experiment's tasks in turn
(an upper bound of its critical path: its cameras run side by side). Printed for the
measured study size and for ``--project-experiments``.

Run: ``.venv/bin/python benchmarks/bench_scale.py --json`` (a few minutes on two cores).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _noop(i):
    return i


def _simulate(root: Path) -> Path:
    exp = root / "source"
    r = subprocess.run([sys.executable, "-m", "espi3d.cli", "simulate", "--small", "--states", "4", "--out", str(exp), "-q"],
                       capture_output=True, text=True)
    if r.returncode:
        sys.exit(f"simulate failed: {r.stderr[-2000:]}")
    return exp


def _study(source: Path, folder: Path, n: int) -> list[Path]:
    shutil.rmtree(folder, ignore_errors=True)
    return [Path(shutil.copytree(source, folder / f"exp{i}", ignore=shutil.ignore_patterns("results"))) for i in range(n)]


def _noop_overhead(client, n_tasks: int) -> float:
    client.gather(client.map(_noop, range(20), pure=False))  # warm
    t0 = time.perf_counter()
    client.gather(client.map(_noop, range(n_tasks), pure=False))
    return (time.perf_counter() - t0) / n_tasks


def _task_seconds(results: Path, stages) -> dict[str, float]:
    """Seconds of each stage, from the records written on the workers."""
    out = {}
    for s in stages:
        p = results / ".stages" / f"{s}.json"
        if p.is_file():
            out[s] = float(json.loads(p.read_text()).get("seconds") or 0.0)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--experiments", type=int, default=4, help="experiments in the study (default 4)")
    ap.add_argument("--until", default="displacement", help="last stage run (default displacement)")
    ap.add_argument("--reconstruct", action="store_true", help="reconstruct the shape (default: truth/'s)")
    ap.add_argument("--max-workers", type=int, default=2, help="largest local cluster (default 2)")
    ap.add_argument("--workers-per-machine", type=int, default=2, help="workers per machine in the projection")
    ap.add_argument("--project-experiments", type=int, default=48, help="study size of the projection (default 48)")
    ap.add_argument("--noop-tasks", type=int, default=400, help="no-op tasks timed per cluster")
    ap.add_argument("--keep", type=Path, default=None, help="work in this folder and keep it (default a temporary one)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args()

    from distributed import Client, LocalCluster, get_task_stream

    from espi3d.batch import run_batch
    from espi3d.engine import content_digest
    from espi3d.pipeline import RunConfig, run, stage_specs

    names = [s.name for s in stage_specs()]
    stages = tuple(names[:names.index(args.until) + 1])
    cfg = RunConfig() if args.reconstruct else dataclasses.replace(RunConfig(), shape_from="truth")
    work = args.keep or Path(tempfile.mkdtemp(prefix="bench_scale_"))
    work.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()
    source = _simulate(work) if not (work / "source" / "experiment.toml").is_file() else work / "source"
    n_cams = len(__import__("espi3d.experiment", fromlist=["x"]).load_experiment(source).camera_names)
    tasks_per_exp = len(stages) + (n_cams + 1 if "phase" in stages else 0) + 1  # + plan and cameras, + row

    # Baseline: the single-process path, one experiment after another.
    run(_study(source, work / "warm", 1)[0], None, cfg, stages=stages)  # imports and numba, untimed
    exps = _study(source, work / "study", args.experiments)
    t0 = time.perf_counter()
    for e in exps:
        run(e, None, cfg, stages=stages)
    single_s = time.perf_counter() - t0
    reference = [content_digest(e / "results", e) for e in exps]
    busy_single = sum(sum(_task_seconds(e / "results", stages).values()) for e in exps)

    runs = []
    for w in range(1, args.max_workers + 1):
        exps = _study(source, work / "study", args.experiments)
        t0 = time.perf_counter()
        with LocalCluster(n_workers=w, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
                Client(cluster) as client:
            start_s = time.perf_counter() - t0
            # Warm-up, untimed in wall_s: each worker imports the stages and compiles numba's
            # kernels once (a cluster's workers pay it once, not per task).
            _study(source, work / "warm", w)
            t1 = time.perf_counter()
            run_batch(work / "warm", work / "out", cfg, stages=stages, client=client)
            warm_s = time.perf_counter() - t1
            t1 = time.perf_counter()
            with get_task_stream(client) as stream:
                res = run_batch(work / "study", work / "out", cfg, stages=stages, client=client)
            wall = time.perf_counter() - t1
            noop = _noop_overhead(client, args.noop_tasks)
        task_s = sum(float(r["wall_s"] or 0) for r in res["rows"])  # per experiment: first task to last
        busy = sum(ss["stop"] - ss["start"] for t in stream.data for ss in t["startstops"] if ss["action"] == "compute")
        n_tasks = len(stream.data)
        identical = all(content_digest(e / "results", e) == ref for e, ref in zip(exps, reference))
        runs.append({
            "workers": w, "cluster_start_s": round(start_s, 2), "warmup_s": round(warm_s, 2), "wall_s": round(wall, 2),
            "tasks": n_tasks, "task_compute_s": round(busy, 2), "experiment_span_s": round(task_s, 2),
            "failed": res["failed"], "identical_to_single_process": identical,
            "noop_overhead_per_task_ms": round(1e3 * noop, 2),
            "run_overhead_per_task_s": round((wall * w - busy) / n_tasks, 3),
        })

    w1, wn = runs[0], runs[-1]
    per_exp_s = w1["task_compute_s"] / args.experiments
    overhead = w1["run_overhead_per_task_s"]
    critical = per_exp_s + tasks_per_exp * overhead  # one experiment's tasks in turn: an upper bound
    proj = {}
    for n in (1, 2, 4, 8, 16, 32):
        workers = n * args.workers_per_machine
        for e_count in sorted({args.experiments, args.project_experiments}):
            t = max(e_count * (per_exp_s + tasks_per_exp * overhead) / workers, critical)
            proj.setdefault(f"{n}_machines", {})[f"{e_count}_experiments_s"] = round(t, 1)
    out = {
        "machine": {"cpus": os.cpu_count(), "load_avg_at_start": [round(x, 2) for x in load0]},
        "study": {"experiments": args.experiments, "stages": list(stages), "shape_from": cfg.shape_from,
                  "tasks_per_experiment": tasks_per_exp, "cameras": n_cams},
        "single_process": {"wall_s": round(single_s, 2), "stage_s": round(busy_single, 2)},
        "runs": runs,
        "speedup": {f"{wn['workers']}_over_1_workers": round(w1["wall_s"] / wn["wall_s"], 3),
                    "1_worker_over_single_process": round(single_s / w1["wall_s"], 3)},
        "overhead_per_task_s": {"noop": round(wn["noop_overhead_per_task_ms"] / 1e3, 5), "in_run_1_worker": overhead,
                                "in_run_%d_workers" % wn["workers"]: wn["run_overhead_per_task_s"]},
        "projection": {"model": "wall = max(E (c + k o) / (N w), c + k o)", "c_task_s_per_experiment": round(per_exp_s, 2),
                       "k_tasks_per_experiment": tasks_per_exp, "o_overhead_per_task_s": overhead,
                       "w_workers_per_machine": args.workers_per_machine, "wall_s": proj},
    }
    if args.keep is None:
        shutil.rmtree(work, ignore_errors=True)
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        for r in runs:
            print(f"{r['workers']} worker(s): {r['wall_s']:.1f} s (start {r['cluster_start_s']:.1f} s), identical "
                  f"{r['identical_to_single_process']}, overhead/task {r['run_overhead_per_task_s']:.3f} s "
                  f"(no-op {r['noop_overhead_per_task_ms']:.1f} ms)")
        print(f"single process: {single_s:.1f} s; speed-up {out['speedup']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
