"""Peak memory of the shape stage's dense step, alone, from the stage's saved SfM model.

The dense step (rectified pairs, SGBM, the voxel fusion, outlier removal, normals) is run on an
experiment whose shape stage has finished (``results/shape/colmap``, in the world frame), with
the stage's default options. A thread samples the resident memory every 50 ms and files each
sample under the innermost espi3d functions the main thread is in, so the peak is attributed to
the step that makes it. A digest of the cloud (points, grey, normals, support) shows whether two
revisions give the same cloud bit for bit: run it with ``PYTHONPATH`` set to each revision's
``src`` (a git worktree) on the same experiment.

Usage::

    python benchmarks/bench_dense_memory.py EXPERIMENT [--json]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import threading
import time
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap)
import numpy as np


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS"):
                return int(line.split()[1]) / 1024
    return float("nan")


def _where(thread_id: int, depth: int = 3) -> str:
    """The innermost ``depth`` espi3d functions of a thread's stack, outermost first."""
    frame = sys._current_frames().get(thread_id)
    names = []
    while frame is not None:
        if "espi3d" in frame.f_code.co_filename:
            names.append(frame.f_code.co_name)
        frame = frame.f_back
    return "/".join(reversed(names[:depth])) or "(outside espi3d)"


def dense_memory(experiment: Path) -> dict:
    """Run the dense step of ``experiment``'s shape stage and return its wall time, peaks and digest."""
    import pycolmap

    from espi3d.experiment import load_experiment
    from espi3d.shape import stage as st

    exp = load_experiment(experiment)
    model = exp.results_dir / "shape" / "colmap"
    if not model.is_dir():
        raise SystemExit(f"{model}: no SfM model (run espi3d shape first)")
    config = st.ShapeConfig()
    images, paths = st._images(exp)
    rec = pycolmap.Reconstruction(str(model))
    cams = st.colmap_to_cameras(rec)
    grey = {im.name: st._grey(paths[im.name]) for im in images}
    main = threading.main_thread().ident
    peaks: dict[str, float] = {}
    done = threading.Event()

    def sample():
        while not done.is_set():
            where, rss = _where(main), _rss_mb()
            peaks[where] = max(peaks.get(where, 0.0), rss)
            time.sleep(0.05)

    start_mb = _rss_mb()
    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    t0 = time.perf_counter()
    cloud, pairs = st._dense(exp, rec, images, cams, grey, config, lambda f, m: None, exp.root / "multiview")
    wall = time.perf_counter() - t0
    done.set()
    sampler.join()
    digest = hashlib.sha256()
    for key in ("points", "grey", "normals", "support"):
        digest.update(np.ascontiguousarray(cloud[key]).tobytes())
    top = sorted(peaks.items(), key=lambda kv: -kv[1])[:12]
    return {
        "experiment": str(experiment),
        "wall_s": wall,
        "start_rss_mb": start_mb,
        "peak_rss_mb": max(peaks.values()) if peaks else start_mb,
        "peak_rss_mb_by_step": {k: round(v) for k, v in top},
        "points": int(len(cloud["points"])),
        "raw_points": int(cloud["raw_points"]),
        "pairs": len(pairs),
        "cloud_sha256": digest.hexdigest(),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("experiment", type=Path, help="experiment folder whose shape stage has run")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args(argv)
    res = dense_memory(args.experiment)
    if args.json:
        print(json.dumps(res, indent=1))
    else:
        print(f"dense step: {res['wall_s']:.0f} s, peak {res['peak_rss_mb']:.0f} MB (start {res['start_rss_mb']:.0f} MB), "
              f"{res['points']} points, cloud {res['cloud_sha256'][:16]}")
        for k, v in res["peak_rss_mb_by_step"].items():
            print(f"  {v:6d} MB  {k}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
