"""Benchmark of the displacement solve (Eq. 2) and the phase sampling of the matching function.

Times, on a synthetic 4-camera geometry at 30 deg (the paper's layout):

* ``prepare``: the per-vertex operators ``P = (E^T W E)^-1 E^T W`` (once per experiment);
* ``solve``: applying them to all states (einsum over blocks of states), with sigma and residuals;
* ``sample``: sampling one state's phase map of every camera at all vertices (precomputed
  bilinear plan, jump/mask checks);
* ``naive``: the baseline, ``np.linalg.lstsq`` per vertex and state in a Python loop, measured in
  the same run on a subset and reported per vertex-state.

Usage::

    python benchmarks/bench_displacement.py [--vertices 100000] [--states 50] [--json]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import numpy as np

from espi3d.camera import Camera, look_at
from espi3d.displacement import prepare_solver, solve_states
from espi3d.matching import sample_map, sampling_plan
from espi3d.sensitivity import sensitivity_vectors


def _setup(n_vertices: int, n_states: int, width: int, height: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    # points on a 12 mm sphere cap, cameras 250 mm away at 30 deg, beam straight down
    th = np.arccos(rng.uniform(np.cos(np.deg2rad(60)), 1.0, n_vertices))
    ph = rng.uniform(0, 2 * np.pi, n_vertices)
    pts = 12.0 * np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], 1) - [0, 0, 12.0]
    cams = []
    for k in range(4):
        az = np.deg2rad(45 + 90 * k)
        c = 250.0 * np.array([0.5 * np.cos(az), 0.5 * np.sin(az), np.cos(np.deg2rad(30))])
        R, t = look_at(c, [0, 0, -3.0])
        cams.append(Camera(f"cam{k + 1}", "OPENCV", width, height,
                           (5000.0, 5000.0, width / 2, height / 2, -0.1, 0.05, 1e-4, 1e-4), R, t))
    E = sensitivity_vectors(pts, np.array([c.center_mm for c in cams]), np.array([0.0, 0.0, -1.0]))
    matched = rng.random((4, n_vertices)) > 0.1
    d = rng.normal(0, 100.0, (n_states, 4, n_vertices))
    sig = np.full_like(d, 4.0)
    plans = [sampling_plan(c.project(pts)[0], (height, width)) for c in cams]
    maps = rng.normal(0, 1, (4, height, width)).astype(np.float32)
    mask = np.ones((height, width), bool)
    return E, matched, d, sig, plans, maps, mask


def _median_time(fn, repeat: int) -> float:
    fn()  # warm-up (numba, caches)
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--vertices", type=int, default=100_000)
    ap.add_argument("--states", type=int, default=50)
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=1024)
    ap.add_argument("--block", type=int, default=16, help="states per einsum block (as the stage's chunk)")
    ap.add_argument("--naive-vertices", type=int, default=2000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    E, matched, d, sig, plans, maps, mask = _setup(args.vertices, args.states, args.width, args.height)
    n, s = args.vertices, args.states
    d = np.where(matched[None], d, np.nan)

    t_prep = _median_time(lambda: prepare_solver(E, matched), args.repeat)
    solver = prepare_solver(E, matched)

    def solve_all():
        for s0 in range(0, s, args.block):
            solve_states(solver, d[s0:s0 + args.block], sig[s0:s0 + args.block], return_residuals=True)

    t_solve = _median_time(solve_all, args.repeat)
    t_sample = _median_time(lambda: [sample_map(maps[j], plans[j], mask) for j in range(4)], args.repeat)

    m = min(args.naive_vertices, n)

    def naive():
        out = np.empty((m, 3))
        for v in range(m):
            k = matched[:, v]
            if k.sum() >= 3:
                out[v] = np.linalg.lstsq(E[k, v], d[0, k, v], rcond=None)[0]
        return out

    t_naive = _median_time(naive, args.repeat) / m  # per vertex-state
    t_fast = t_solve / (n * s)  # per vertex-state
    res = {
        "benchmark": "displacement",
        "vertices": n,
        "states": s,
        "image_px": [args.height, args.width],
        "prepare_s": t_prep,
        "solve_all_states_s": t_solve,
        "solve_states_per_s": s / t_solve,
        "solve_vertex_states_per_s": n * s / t_solve,
        "sample_one_state_4_cameras_s": t_sample,
        "states_per_s_with_sampling": 1.0 / (t_solve / s + t_sample),
        "naive_lstsq_vertex_states_per_s": 1.0 / t_naive,
        "speedup_vs_naive": t_naive / t_fast,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
        "repeat": args.repeat,
    }
    if args.json:
        print(json.dumps(res, indent=1))
    else:
        for k, v in res.items():
            print(f"{k:<34} {v:.4g}" if isinstance(v, float) else f"{k:<34} {v}")
    return res


if __name__ == "__main__":
    main()
