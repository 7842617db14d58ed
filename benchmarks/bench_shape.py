"""Where the time of ``espi3d shape`` goes, on the default rig (or a given experiment).

Usage::

    python benchmarks/bench_shape.py [--experiment DIR] [--specimen sclera] [--small] [--json]

Times every step of the stage (SIFT, matching, mapping, markers, dense, mesh) from the stage's
own summary, and, as a baseline measured in the same run, structure from motion with
exhaustive matching against the ring matching on the same subset of table positions (the
ratio shows what the pair selection saves; it grows with the number of positions).
Reports ``uptime`` (the machine is shared) and the run metadata.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)


def _uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=5).stdout.strip()
    except Exception:
        return "unknown"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--experiment", type=Path, default=None)
    ap.add_argument("--specimen", default="sclera")
    ap.add_argument("--small", action="store_true")
    ap.add_argument("--baseline-positions", type=int, default=6, help="table positions in the matching baseline")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    from espi3d.experiment import load_experiment
    from espi3d.shape import ShapeConfig, run_shape
    from espi3d.shape.sfm import SfmImage, SfmOptions, run_sfm

    work = Path(tempfile.mkdtemp(prefix="bench-shape-"))
    root = args.experiment
    t_sim = None
    if root is None:
        from espi3d.rig import RigConfig, simulate

        t0 = time.perf_counter()
        root = simulate(work / "exp", RigConfig.preset(args.specimen, small=args.small, states=2))
        t_sim = time.perf_counter() - t0
    exp = load_experiment(root)
    meta = {"uptime_before": _uptime(), "cpus": os.cpu_count(), "python": sys.version.split()[0], "platform": platform.platform()}

    # Baseline: exhaustive vs ring matching on the first positions of every camera.
    ims = [
        SfmImage(f"{c}/{p.name}", c, j)
        for c in exp.camera_names
        for j, p in enumerate(exp.multiview_images(c)[: args.baseline_positions])
    ]
    base = {}
    for matching in ("ring", "exhaustive"):
        t0 = time.perf_counter()
        try:
            _, info = run_sfm(exp.root / "multiview", ims, work / f"sfm-{matching}", SfmOptions(matching=matching), log_path=work / "colmap.log")
            base[matching] = {"seconds": time.perf_counter() - t0, "pairs": info["pairs"], **info["seconds"]}
        except Exception as exc:  # a subset may not reconstruct; the timing is still wanted
            base[matching] = {"seconds": time.perf_counter() - t0, "error": str(exc)}

    cfg = ShapeConfig()
    t0 = time.perf_counter()
    out = run_shape(exp, work / "results", cfg, overwrite=True)
    total = time.perf_counter() - t0
    s = json.loads((out / "summary.json").read_text())
    steps = {**{f"sfm.{k}": v for k, v in s["sfm"]["seconds"].items()}, **{k: v for k, v in s["seconds"].items() if k not in ("sfm", "total")}}
    res = {
        "experiment": str(root),
        "images": s["total_images"],
        "simulate_s": t_sim,
        "shape_total_s": total,
        "steps_s": steps,
        "steps_fraction": {k: v / total for k, v in steps.items()},
        "baseline_matching": base,
        "exhaustive_over_ring": (base["exhaustive"]["seconds"] / base["ring"]["seconds"]) if base["ring"]["seconds"] else None,
        "dense_points": s["dense"]["n_points"],
        "meta": meta | {"uptime_after": _uptime()},
    }
    if args.json:
        print(json.dumps(res, indent=2))
    else:
        print(f"espi3d shape on {res['images']} images: {total:.1f} s  ({meta['uptime_before']})")
        for k, v in sorted(steps.items(), key=lambda kv: -kv[1]):
            print(f"  {k:16s} {v:8.1f} s  {100 * v / total:5.1f} %")
        r, e = base["ring"], base["exhaustive"]
        print(f"  baseline ({len(ims)} images): ring {r['seconds']:.1f} s ({r.get('pairs')} pairs), "
              f"exhaustive {e['seconds']:.1f} s ({e.get('pairs')} pairs): x{res['exhaustive_over_ring']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
