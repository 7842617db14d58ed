"""Benchmark of the whole chain (``espi3d run``): wall, CPU and peak memory of every stage.

Every stage of ``espi3d run`` (phase, shape, match, displacement, strain, export, report) runs as
its own ``espi3d <stage> EXPERIMENT --out RESULTS --overwrite`` process in a fresh results folder,
so each figure is that of the stage alone: ``wall_s``, ``cpu_s`` (user + system of the process and
its threads and children) and ``peak_rss_mb`` (the largest resident set of the process tree).
Sub-steps are taken from what the stages record: the shape stage's ``shape/summary.json``
(SfM features / matching / mapping, GCP, dense, mesh) and the displacement stage's
``timings_json`` attribute (read, sampling, solve, checks, write).

``--against REV`` runs the same stages with the code of a git revision (checked out into a
temporary worktree and put first on ``PYTHONPATH``, which wins over the editable install; that
revision also simulates the experiment, which both read), in the same run: the two versions take turns stage by stage (and which goes first alternates), so
that a ratio holds on a machine whose load changes. The JSON states the machine (CPU count, load
average at the start and the end).

Usage::

    python benchmarks/bench_run.py --json                      # the default sclera
    python benchmarks/bench_run.py --small --json              # a quick check (small frames and mesh)
    python benchmarks/bench_run.py --experiment DIR --against ecdf64e --json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

STAGES = (
    ("phase", "phase"),
    ("shape", "shape"),
    ("matching", "match"),
    ("displacement", "displacement"),
    ("strain", "strain"),
    ("export", "export"),
    ("report", "report"),
)
"""(stage name, CLI command) in the order of ``espi3d run``."""

_CLI = "import sys; from espi3d.cli import main; sys.exit(main())"


def _env(src: Path) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(src) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def run_timed(cmd: list[str], env: dict, log_path: Path) -> dict:
    """Run ``cmd`` to its end; its wall and CPU seconds, peak RSS (MB) and exit status.

    ``os.wait4`` gives the resources of the process and of the children it waited for (COLMAP's
    and Numba's threads are the process's own).
    """
    with open(log_path, "ab") as log:
        log.write(("\n$ " + " ".join(cmd) + "\n").encode())
        log.flush()
        t0 = time.perf_counter()
        proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
        _, status, ru = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
    return {"wall_s": wall, "cpu_s": ru.ru_utime + ru.ru_stime, "peak_rss_mb": ru.ru_maxrss / 1024.0,
            "returncode": proc.returncode}


def _has_command(python: str, env: dict, command: str) -> bool:
    r = subprocess.run([python, "-c", _CLI, command, "--help"], env=env, capture_output=True)
    return r.returncode == 0


def sub_steps(stage: str, results: Path) -> dict:
    """The sub-step seconds a stage recorded in its outputs (empty when it records none)."""
    if stage == "shape":
        try:
            summary = json.loads((results / "shape" / "summary.json").read_text())
        except (OSError, ValueError):
            return {}
        steps = {f"sfm_{k}_s": v for k, v in (summary.get("sfm", {}).get("seconds") or {}).items()}
        steps.update({f"{k}_s": v for k, v in (summary.get("seconds") or {}).items()})
        return steps
    if stage == "displacement":
        try:
            import h5py

            with h5py.File(results / "displacement.h5", "r") as f:
                return {f"{k}_s": v for k, v in json.loads(f.attrs.get("timings_json", "{}")).items()}
        except (OSError, ValueError, ImportError):
            return {}
    return {}


def _runner_seconds(stage: str, results: Path) -> float | None:
    # the runner's own time in its record (without the interpreter's start and the imports)
    try:
        return json.loads((results / ".stages" / f"{stage}.json").read_text()).get("seconds")
    except (OSError, ValueError):
        return None


class Version:
    """One code version under test: its source folder, results folder and per-stage figures."""

    def __init__(self, label: str, src: Path, rev: str, work: Path):
        self.label, self.src, self.rev = label, src, rev
        self.results = work / label / "results"
        if self.results.exists():
            shutil.rmtree(self.results)
        self.results.mkdir(parents=True)
        self.env = _env(src)
        self.log = work / label / "log.txt"
        self.stages: dict[str, dict] = {}
        self.failed: str | None = None

    def run_stage(self, stage: str, command: str, experiment: Path) -> None:
        if self.failed:
            return
        if not _has_command(sys.executable, self.env, command):
            self.stages[stage] = {"skipped": f"no '{command}' command in this version"}
            return
        res = run_timed([sys.executable, "-c", _CLI, "-q", command, str(experiment), "--out", str(self.results),
                         "--overwrite"], self.env, self.log)
        res["runner_s"] = _runner_seconds(stage, self.results)
        steps = sub_steps(stage, self.results)
        if steps:
            res["steps"] = steps
        self.stages[stage] = res
        if res["returncode"] != 0:
            self.failed = f"{stage} exited with {res['returncode']} (see {self.log})"

    def summary(self) -> dict:
        ran = [s for s in self.stages.values() if "wall_s" in s]
        return {"code": str(self.src), "revision": self.rev,
                "total_wall_s": sum(s["wall_s"] for s in ran), "total_cpu_s": sum(s["cpu_s"] for s in ran),
                "peak_rss_mb": max((s["peak_rss_mb"] for s in ran), default=None),
                "failed": self.failed, "stages": self.stages}


def _git(*args: str) -> str:
    return subprocess.run(["git", "-C", str(REPO), *args], capture_output=True, text=True, check=True).stdout.strip()


def _revision() -> str:
    try:
        rev = _git("rev-parse", "--short", "HEAD")
        return rev + ("+dirty" if _git("status", "--porcelain", "--untracked-files=no") else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _speedups(new: dict, old: dict) -> dict:
    out = {"total": old["total_wall_s"] / new["total_wall_s"] if new["total_wall_s"] > 0 else None, "stages": {}}
    for stage, s in new["stages"].items():
        o = old["stages"].get(stage, {})
        if "wall_s" in s and "wall_s" in o and s["wall_s"] > 0:
            out["stages"][stage] = o["wall_s"] / s["wall_s"]
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--experiment", type=Path, help="an existing experiment folder (default: simulate one)")
    ap.add_argument("--specimen", default="sclera", help="specimen to simulate (default sclera)")
    ap.add_argument("--small", action="store_true", help="simulate the small experiment (a quick check)")
    ap.add_argument("--against", metavar="REV", help="also time this git revision (tag, commit), in the same run")
    ap.add_argument("--stages", default=",".join(s for s, _ in STAGES),
                    help="comma-separated stages, in order from phase (default: all of espi3d run)")
    ap.add_argument("--workdir", type=Path, help="where results go (default: a temporary folder, removed)")
    ap.add_argument("--keep", action="store_true", help="keep the work folder (results, logs, worktree)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args(argv)

    wanted = [s.strip() for s in args.stages.split(",") if s.strip()]
    unknown = sorted(set(wanted) - {s for s, _ in STAGES})
    if unknown:
        ap.error(f"unknown stages {unknown}; known: {[s for s, _ in STAGES]}")
    stages = [(s, c) for s, c in STAGES if s in wanted]
    work = Path(args.workdir) if args.workdir else Path(tempfile.mkdtemp(prefix="bench_run_"))
    work.mkdir(parents=True, exist_ok=True)
    result = {"benchmark": "run", "cpu_count": os.cpu_count(), "load_average_start": list(os.getloadavg()),
              "python": platform.python_version(), "machine": platform.machine(), "started_unix": time.time()}
    worktree = None
    try:
        current = Version("current", REPO / "src", _revision(), work)
        versions = [current]
        if args.against:
            worktree = work / "worktree"
            if worktree.exists():
                subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(worktree)],
                               capture_output=True)
            _git("worktree", "add", "--detach", str(worktree), args.against)
            versions.append(Version("against", worktree / "src", _git("rev-parse", "--short", args.against), work))
        experiment = args.experiment
        if experiment is None:
            experiment = work / "experiment"
            if experiment.exists():
                shutil.rmtree(experiment)
            cmd = [sys.executable, "-c", _CLI, "-q", "simulate", "--specimen", args.specimen, "--out", str(experiment)]
            # the older revision writes it: a newer espi3d reads older experiments, not the reverse
            maker = versions[-1]
            result["simulate"] = run_timed(cmd + (["--small"] if args.small else []), maker.env, work / "simulate.log")
            result["simulate"]["code"] = maker.label
            if result["simulate"]["returncode"] != 0:
                raise SystemExit(f"simulate failed; see {work / 'simulate.log'}")
        result["experiment"] = str(Path(experiment).resolve())
        for i, (stage, command) in enumerate(stages):
            # the versions take turns, the first alternating, so that a load change hits both
            order = versions if i % 2 == 0 else versions[::-1]
            for v in order:
                v.run_stage(stage, command, Path(experiment).resolve())
        cur = current.summary()
        result.update({"total_wall_s": cur["total_wall_s"], "total_cpu_s": cur["total_cpu_s"],
                       "stages": cur["stages"], "revision": cur["revision"], "failed": cur["failed"]})
        if args.against:
            old = versions[1].summary()
            result["against"] = old
            result["speedup_against"] = _speedups(cur, old)
        result["load_average_end"] = list(os.getloadavg())
        result["work"] = str(work) if args.keep or args.workdir else None
    finally:
        if worktree is not None and not args.keep:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(worktree)], capture_output=True)
        if not args.keep and not args.workdir:
            shutil.rmtree(work, ignore_errors=True)
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print(f"load average {result['load_average_start'][0]:.2f} -> {result['load_average_end'][0]:.2f}, "
              f"{result['cpu_count']} CPUs")
        for stage, s in result["stages"].items():
            if "wall_s" in s:
                line = f"{stage:<13} {s['wall_s']:8.1f} s wall {s['cpu_s']:8.1f} s cpu {s['peak_rss_mb']:8.0f} MB"
                if "speedup_against" in result and stage in result["speedup_against"]["stages"]:
                    line += f"  x{result['speedup_against']['stages'][stage]:.2f}"
                print(line)
            else:
                print(f"{stage:<13} {s.get('skipped', '')}")
        print(f"{'total':<13} {result['total_wall_s']:8.1f} s wall")
    return result


if __name__ == "__main__":
    main()
