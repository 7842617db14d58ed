"""Benchmark of the strain stage (``espi3d strain``: results/displacement.h5 -> results/strain.h5).

Times :func:`espi3d.strain.run_strain` on an experiment's ``results/displacement.h5`` (or on a
``--small`` sclera it simulates, with the truth's mesh and cameras): wall and CPU seconds, peak
resident memory, and the stage's parts (the seconds spent in each of its functions, the rest
under ``other``):

* ``coverage``: which vertices have a displacement in every / some state (a read of ``u_nm``);
* ``noise_correlation``: the correlation length of the errors from the 4-tuple residuals;
* ``support_plan``: the support subsample of the gauges;
* ``read_support``: the support points' displacement and sigma of every state;
* ``operator``: the gauge operators, block by block (both radii with the bias check);
* ``correlation_factor``: their variance factors for correlated errors;
* ``fit``: applying them to every state (the current fused pass; ``gauge_strain`` and
  ``add_smoothing_bias`` state by state in older revisions);
* ``write``: rounding, compressing and writing the strain (current revision; older ones write
  through h5py inside ``other``).

With ``--against REV`` the same is measured for revision REV, checked out in a temporary git
worktree and run in the same sitting (so the ratio holds on a loaded machine), and the two
``strain.h5`` files are compared dataset by dataset (``identical``: same dtype, shape and
values, NaN where NaN). Each revision runs in its own process, after a warm-up on a tiny mesh
(Numba's compilation is not timed).

Usage::

    python benchmarks/bench_strain.py [--experiment DIR] [--against REV] [--states 60] [--json]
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
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# run in a fresh interpreter with the revision's sources first on the path
_RUNNER = r'''
import json, resource, sys, time
from pathlib import Path

import h5py
import numpy as np

import espi3d.strain.stage as stage
from espi3d.strain import StrainConfig, run_strain

out_dir, config = Path(sys.argv[1]), json.loads(sys.argv[2])
parts = {}


def wrap(owner, name, part):
    fn = getattr(owner, name, None)
    if fn is None:
        return

    def timed(*a, **k):
        t0 = time.perf_counter()
        try:
            return fn(*a, **k)
        finally:
            parts[part] = parts.get(part, 0.0) + time.perf_counter() - t0

    setattr(owner, name, timed)


# warm-up on a tiny plane: Numba compiles (or loads its cache) outside the timing
warm = out_dir / "warm-up"
warm.mkdir()
g = np.linspace(0.0, 3.0, 40)
xy = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
rng = np.random.default_rng(0)
with h5py.File(warm / "displacement.h5", "w") as h:
    h["points_mm"] = np.c_[xy, np.zeros(len(xy))]
    h["normals"] = np.tile(np.float32([0, 0, 1]), (len(xy), 1))
    h["u_nm"] = rng.normal(0, 3, (2, len(xy), 3)).astype(np.float32)
    h["sigma_nm"] = np.full((2, len(xy), 3), 3.0, np.float32)
    h["tuple_size"] = np.full(len(xy), 4, np.uint8)
    h["time_s"] = np.arange(2.0)
    h["iop_mmhg"] = np.arange(2.0)
    h.attrs["complete"] = 1
run_strain(None, warm, StrainConfig(**config), overwrite=True)

for owner, name, part in [
    (stage, "_measured_vertices", "coverage"),
    (stage, "_noise_correlation", "noise_correlation"),
    (stage, "gauge_support", "support_plan"),
    (stage, "_support_states", "read_support"),
    (stage, "build_gauge_operator", "operator"),
    (stage, "correlation_factor", "correlation_factor"),
    (stage, "gauge_strain_states", "fit"),
    (stage, "gauge_strain", "fit"),
    (stage, "add_smoothing_bias", "fit"),
]:
    wrap(owner, name, part)
if hasattr(stage, "_ChunkStates"):
    wrap(stage._ChunkStates, "write", "write")
t0, c0 = time.perf_counter(), time.process_time()
run_strain(None, out_dir, StrainConfig(**config), overwrite=True)
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
parts["other"] = max(wall - sum(parts.values()), 0.0)
print(json.dumps({"wall_s": wall, "cpu_s": cpu,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                  "parts_s": {k: round(v, 3) for k, v in sorted(parts.items())}}))
'''


def _simulate(folder: Path, states: int) -> Path:
    """A ``--small`` default sclera with ``states`` states, up to its displacement (truth's mesh)."""
    exe = [sys.executable, "-m", "espi3d"]
    exp = folder / "sclera"
    for cmd in (["simulate", "--specimen", "sclera", "--small", "--states", str(states), "--out", str(exp)],
                ["phase", str(exp)], ["displacement", str(exp), "--shape-from", "truth"]):
        subprocess.run(exe + ["-q"] + cmd, check=True, stdout=subprocess.DEVNULL)
    return exp / "results"


def _results_dir(path: Path) -> Path:
    path = Path(path)
    return path if (path / "displacement.h5").is_file() else path / "results"


def _measure(src: Path, displacement: Path, work: Path, config: dict) -> dict:
    """One revision's stage on ``displacement`` (linked into ``work``), in a fresh process."""
    work.mkdir(parents=True)
    (work / "displacement.h5").symlink_to(displacement.resolve())
    env = dict(os.environ, PYTHONPATH=str(src) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    done = subprocess.run([sys.executable, "-c", _RUNNER, str(work), json.dumps(config)], env=env, check=True,
                          capture_output=True, text=True)
    res = json.loads(done.stdout.strip().splitlines()[-1])
    print(f"{src}: {json.dumps(res)}", file=sys.stderr, flush=True)  # the figures so far, if a later run fails
    return res


def _compare(a: Path, b: Path) -> dict:
    """Per dataset of two strain.h5 files: same dtype, shape and values (NaN where NaN)."""
    import h5py
    import numpy as np

    out = {}
    with h5py.File(a, "r") as fa, h5py.File(b, "r") as fb:
        for name in sorted(set(fa) | set(fb)):
            if name not in fa or name not in fb:
                out[name] = False
                continue
            x, y = fa[name], fb[name]
            same = x.dtype == y.dtype and x.shape == y.shape
            if same:
                for s0 in range(0, max(x.shape[0], 1), 8):  # by states: bounded memory
                    xs, ys = x[s0:s0 + 8], y[s0:s0 + 8]
                    if not np.array_equal(xs, ys, equal_nan=xs.dtype.kind == "f"):
                        same = False
                        break
            out[name] = bool(same)
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--experiment", type=Path, default=None,
                    help="experiment (or results) folder with displacement.h5 (default: simulate a --small sclera)")
    ap.add_argument("--states", type=int, default=60, help="states of the simulated sclera")
    ap.add_argument("--against", default=None, help="also time this git revision (tag, branch or commit)")
    ap.add_argument("--no-bias-check", action="store_true", help="without the half-gauge's second fit")
    ap.add_argument("--block-vertices", type=int, default=None, help="StrainConfig.block_vertices (default its own)")
    ap.add_argument("--chunk-mb", type=float, default=None, help="StrainConfig.chunk_mb (default its own)")
    ap.add_argument("--scratch", type=Path, default=None, help="folder for the temporary files (default: system temp)")
    ap.add_argument("--json", action="store_true", help="print the results as JSON")
    args = ap.parse_args(argv)

    config = {"bias_check": not args.no_bias_check}
    if args.block_vertices is not None:
        config["block_vertices"] = args.block_vertices
    if args.chunk_mb is not None:
        config["chunk_mb"] = args.chunk_mb
    tmp = Path(tempfile.mkdtemp(prefix="bench-strain-", dir=args.scratch))
    worktree = None
    try:
        results = _results_dir(args.experiment) if args.experiment else _simulate(tmp, args.states)
        import h5py

        with h5py.File(results / "displacement.h5", "r") as f:
            n_s, n_p = f["u_nm"].shape[:2]
        res = {"benchmark": "strain", "displacement": str(results / "displacement.h5"), "n_states": int(n_s),
               "n_vertices": int(n_p), "config": config}
        res["current"] = _measure(ROOT / "src", results / "displacement.h5", tmp / "current", config)
        if args.against:
            worktree = tmp / "against-src"
            subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(worktree), args.against],
                           check=True, capture_output=True)
            rev = subprocess.run(["git", "-C", str(worktree), "rev-parse", "HEAD"], check=True, capture_output=True,
                                 text=True).stdout.strip()
            res["against"] = {"rev": args.against, "commit": rev,
                              **_measure(worktree / "src", results / "displacement.h5", tmp / "against", config)}
            res["speedup_against"] = res["against"]["wall_s"] / res["current"]["wall_s"]
            res["cpu_speedup_against"] = res["against"]["cpu_s"] / res["current"]["cpu_s"]
            res["datasets_identical"] = _compare(tmp / "current" / "strain.h5", tmp / "against" / "strain.h5")
            res["identical"] = all(res["datasets_identical"].values())
        res.update(python=platform.python_version(), machine=platform.machine(), cpus=os.cpu_count(),
                   load_avg=os.getloadavg())
    finally:
        if worktree is not None:
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(worktree)],
                           capture_output=True)
        shutil.rmtree(tmp, ignore_errors=True)
    if args.json:
        print(json.dumps(res, indent=1))
    else:
        for k, v in res.items():
            print(f"{k:<22} {v}")
    return res


if __name__ == "__main__":
    main()
