"""Benchmark of memory against the length of a test: peak RSS of every stage at two state counts.

A `--small` simulated experiment (320x256 frames, the small mesh) is made at each state count
(``espi3d simulate --small --states S``), and every stage of ``espi3d run`` plus ``espi3d
evaluate`` runs on it as its own process (``espi3d <stage> EXPERIMENT --out RESULTS``), so each
figure is that stage's alone: ``peak_rss_mb`` (``ru_maxrss`` of the process from ``os.wait4``),
``wall_s``, ``cpu_s``. The ratio of the peaks (larger state count over smaller) is printed per
stage: a stage whose memory is bounded by its chunk settings stays near 1 (issue 15: within
10 %), one that holds all states grows with the ratio of the state counts. The size of every
result file is reported too (``files_mb``).

Usage::

    python benchmarks/bench_memory.py --json                         # 60 and 600 states
    python benchmarks/bench_memory.py --states 12,60 --stages displacement,strain --json
    python benchmarks/bench_memory.py --states 60,2250 --workdir /tmp/mem --keep
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_run import _CLI, REPO, STAGES, _env, _revision, run_timed  # noqa: E402

#: The stages measured: those of ``espi3d run`` and ``evaluate`` (stage name, CLI command, extra arguments).
MEMORY_STAGES = tuple((s, c, ["--no-evaluate"] if c == "report" else []) for s, c in STAGES) + (
    ("evaluate", "evaluate", []),
)


def _file_sizes(results: Path) -> dict[str, float]:
    """MB of every file under the results folder (relative path -> MB), and the total."""
    sizes = {}
    for p in sorted(results.rglob("*")):
        if p.is_file() and not p.is_symlink():
            sizes[str(p.relative_to(results))] = p.stat().st_size / 1e6
    sizes["total"] = sum(sizes.values())
    return sizes


def measure(n_states: int, stages, work: Path, env: dict, specimen: str) -> dict:
    """Simulate a ``--small`` experiment of ``n_states`` states and run every stage on it, each a process."""
    exp = work / f"states_{n_states}" / "experiment"
    results = work / f"states_{n_states}" / "results"
    for p in (exp, results):
        if p.exists():
            shutil.rmtree(p)
    results.mkdir(parents=True)
    log = work / f"states_{n_states}" / "log.txt"
    out = {"n_states": n_states, "stages": {}}
    sim = run_timed([sys.executable, "-c", _CLI, "-q", "simulate", "--specimen", specimen, "--small", "--states",
                     str(n_states), "--out", str(exp)], env, log)
    out["simulate"] = sim
    if sim["returncode"] != 0:
        out["failed"] = f"simulate exited with {sim['returncode']} (see {log})"
        return out
    for stage, command, extra in stages:
        res = run_timed([sys.executable, "-c", _CLI, "-q", command, str(exp), "--out", str(results), *extra],
                        env, log)
        out["stages"][stage] = res
        if res["returncode"] != 0:
            out["failed"] = f"{stage} exited with {res['returncode']} (see {log})"
            break
    out["files_mb"] = _file_sizes(results)
    # each run's figures are kept beside its results too (a long second run may be cut short)
    (work / f"states_{n_states}" / "result.json").write_text(json.dumps(out, indent=1))
    return out


def ratios(small: dict, large: dict) -> dict[str, float]:
    """Peak RSS of each stage at the larger state count over that at the smaller."""
    out = {}
    for stage, s in large["stages"].items():
        o = small["stages"].get(stage)
        if o and o.get("returncode") == 0 and s.get("returncode") == 0 and o["peak_rss_mb"] > 0:
            out[stage] = s["peak_rss_mb"] / o["peak_rss_mb"]
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--states", default="60,600", help="the two state counts, comma-separated (default 60,600)")
    ap.add_argument("--specimen", default="sclera", help="specimen to simulate (default sclera)")
    ap.add_argument("--stages", default=",".join(s for s, _, _ in MEMORY_STAGES),
                    help="comma-separated stages, in order from phase (default: those of espi3d run and evaluate)")
    ap.add_argument("--workdir", type=Path, help="where experiments and results go (default: a temporary folder, removed)")
    ap.add_argument("--keep", action="store_true", help="keep the work folder")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args(argv)

    counts = [int(x) for x in args.states.split(",") if x.strip()]
    if len(counts) != 2 or min(counts) < 2:
        ap.error("--states takes two state counts >= 2, e.g. 60,600")
    wanted = [s.strip() for s in args.stages.split(",") if s.strip()]
    known = [s for s, _, _ in MEMORY_STAGES]
    if set(wanted) - set(known):
        ap.error(f"unknown stages {sorted(set(wanted) - set(known))}; known: {known}")
    stages = [t for t in MEMORY_STAGES if t[0] in wanted]
    work = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="bench_memory_"))
    work.mkdir(parents=True, exist_ok=True)
    env = _env(REPO / "src")
    result = {"benchmark": "memory", "revision": _revision(), "cpu_count": os.cpu_count(),
              "load_average_start": list(os.getloadavg()), "python": platform.python_version(),
              "started_unix": time.time(), "specimen": f"{args.specimen} --small"}
    try:
        runs = [measure(n, stages, work, env, args.specimen) for n in sorted(counts)]
    finally:
        if not args.keep and not args.workdir:
            shutil.rmtree(work, ignore_errors=True)
    result["runs"] = runs
    result["peak_rss_ratio"] = ratios(runs[0], runs[1])
    result["load_average_end"] = list(os.getloadavg())
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        a, b = runs
        print(f"peak RSS (MB) at {a['n_states']} and {b['n_states']} states, --small {args.specimen}")
        for stage, _, _ in stages:
            sa, sb = a["stages"].get(stage), b["stages"].get(stage)
            if sa and sb and "peak_rss_mb" in sa and "peak_rss_mb" in sb:
                r = result["peak_rss_ratio"].get(stage)
                print(f"{stage:<13} {sa['peak_rss_mb']:8.0f} {sb['peak_rss_mb']:8.0f}  x{r:.2f}   "
                      f"({sa['wall_s']:.0f} s, {sb['wall_s']:.0f} s)" if r else f"{stage:<13} failed")
        for run in runs:
            if run.get("failed"):
                print(f"{run['n_states']} states: {run['failed']}")
            if "files_mb" in run:
                print(f"{run['n_states']} states: results {run['files_mb']['total']:.0f} MB")
    return result


if __name__ == "__main__":
    main()
