"""Where the time of ``espi3d shape`` goes, on the default rig (or a given experiment).

Usage::

    python benchmarks/bench_shape.py [--experiment DIR] [--specimen sclera] [--small] [--json]

Times every step of the stage (SIFT, matching, mapping, markers, dense, mesh) from the stage's
own summary, and, as a baseline measured in the same run, structure from motion with
exhaustive matching against the ring matching on the same subset of table positions (the
ratio shows what the pair selection saves; it grows with the number of positions).
Reports ``uptime`` (the machine is shared) and the run metadata.

``--real FOLDER`` instead runs structure from motion on a Middlebury ring (e.g.
``../shared/data/real/templeRing``: images and ``*_par.txt``) with espi3d's defaults (order
unknown) and with plain pycolmap defaults, in the same run, and reports registered images,
camera-centre errors (% of the ring radius, after a similarity fit), rotation errors and times.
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
    ap.add_argument("--real", type=Path, default=None, help="a Middlebury ring folder: espi3d vs plain pycolmap")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.real is not None:
        res = real_ring(args.real)
        print(json.dumps(res, indent=2) if args.json else "\n".join(f"{k}: {v}" for k, v in res.items()))
        return 0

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


def _ring_errors(rec, truth) -> dict:
    import numpy as np

    from espi3d.shape.validate import align_cameras, reconstruction_poses

    if rec is None:
        return {"registered": 0}
    r = align_cameras(reconstruction_poses(rec), {n: (R, t) for n, (K, R, t) in truth.items()})
    pct = 100 * r["center_errors"] / r["ring_radius"]
    return {"registered": len(r["names"]), "centre_mean_pct": float(np.mean(pct)), "centre_max_pct": float(np.max(pct)),
            "rotation_mean_deg": float(np.mean(r["rotation_errors_deg"])),
            "rotation_max_deg": float(np.max(r["rotation_errors_deg"]))}


def real_ring(folder: Path) -> dict:
    """espi3d's SfM defaults against plain pycolmap defaults on one Middlebury ring (same run)."""
    from espi3d.shape.sfm import SfmImage, SfmOptions, run_sfm
    from espi3d.shape.validate import load_middlebury, plain_colmap

    work = Path(tempfile.mkdtemp(prefix="bench-shape-real-"))
    names, truth = load_middlebury(folder)
    res = {"folder": str(folder), "images": len(names), "uptime_before": _uptime()}
    t0 = time.perf_counter()
    try:
        rec, info = run_sfm(folder, [SfmImage(n, "cam", i) for i, n in enumerate(names)], work / "espi3d",
                            SfmOptions(require_all=False), ordered=False, log_path=work / "colmap.log")
        res["espi3d"] = _ring_errors(rec, truth) | {"attempts": info["attempts"], "pairs": info["pairs"]}
    except Exception as exc:  # a failure is a result too
        rec, res["espi3d"] = None, {"registered": 0, "error": str(exc)}
    res["espi3d"]["seconds"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    res["plain_pycolmap"] = _ring_errors(plain_colmap(folder, names, work / "plain"), truth)
    res["plain_pycolmap"]["seconds"] = time.perf_counter() - t0
    res["uptime_after"] = _uptime()
    return res


if __name__ == "__main__":
    sys.exit(main())
