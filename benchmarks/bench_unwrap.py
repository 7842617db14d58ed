"""Spatial unwrapping: espi3d's quality-guided and WLS unwrappers against skimage.restoration.unwrap_phase.

The test map is a full-size (1024 x 1280) filtered ESPI phase change: a smooth inflation bump of
~16 fringes plus tilt, speckle-like phase noise (sigma 0.25 rad), and a mask (an elliptic
specimen with a masked slot and masked dust spots) outside of which the wrapped phase is pure
noise, as the modulation mask of a real map leaves it. The same masked map goes to every
method (skimage gets it as a masked array). Correct = the unwrapped value minus the truth is
the same 2-pi multiple as at the map's median, on the valid pixels.

``--real`` adds the real maps: every residue-free shearography map of
``../shared/data/real/shearography_wrapped`` (full size, 1050 x 1920) unwrapped exactly, its
phase times ``--factor`` (48) wrapped again: real noise and fringe shapes made residue-rich;
correct = the right 2-pi multiple against that truth, on every pixel.

Run: ``python benchmarks/bench_unwrap.py --json [--real]``: medians of ``--repeat`` runs after a
warm-up, the methods taking turns run by run, so that a change in the machine's load falls on
all of them alike and the speed ratios hold even on a loaded machine. ``real_summary`` gives the
slowest ratio and the smallest correctness margin over the real maps.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from espi3d.phase import SPATIAL_METHODS as METHODS  # noqa: E402  (every spatial unwrapper espi3d offers)


def make_map(shape=(1024, 1280), seed=0):
    h, w = shape
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:h, :w].astype(np.float64)
    truth = 100.0 * np.exp(-(((xx - 0.48 * w) / (0.33 * w)) ** 2 + ((yy - 0.52 * h) / (0.33 * h)) ** 2))
    truth += 0.01 * xx - 0.006 * yy
    mask = ((xx - w / 2) / (0.45 * w)) ** 2 + ((yy - h / 2) / (0.45 * h)) ** 2 < 1
    mask[h // 2 - 4:h // 2 + 4, w // 4:w // 2] = False
    for _ in range(12):  # dust
        cy, cx = rng.integers(100, h - 100), rng.integers(100, w - 100)
        mask[(yy - cy) ** 2 + (xx - cx) ** 2 < rng.uniform(4, 15) ** 2] = False
    wrapped = np.angle(np.exp(1j * (truth + rng.normal(0, 0.25, truth.shape))))
    wrapped[~mask] = rng.uniform(-np.pi, np.pi, (~mask).sum())
    modulation = np.where(mask, rng.uniform(0.3, 0.7, truth.shape), 0.02)
    return truth, wrapped.astype(np.float32), mask, modulation.astype(np.float32)


def fraction_correct(u, truth, mask):
    d = np.asarray(u, dtype=np.float64)[mask] - truth[mask]
    ok = np.isfinite(d)
    k = np.rint((d[ok] - np.median(d[ok])) / (2 * np.pi))
    return float(np.sum(k == 0) / mask.sum())


def _time(fns: dict, repeat: int) -> dict:
    """Median wall time (s) and last output of each function, taking turns; ``{name: (t, out)}``."""
    outs = {name: fn() for name, fn in fns.items()}  # warm-up (JIT)
    times = {name: [] for name in fns}
    for _ in range(repeat):
        for name, fn in fns.items():
            t = time.perf_counter()
            outs[name] = fn()
            times[name].append(time.perf_counter() - t)
    return {name: (float(np.median(times[name])), outs[name]) for name in fns}


def _rows(timed: dict, score) -> dict:
    """The JSON entry of each method: time, fraction correct, speed ratio against skimage."""
    t_sk = timed["skimage"][0]
    rows = {}
    for name, (t, u) in timed.items():
        rows[name] = {"time_s": round(t, 4), "fraction_correct": score(u)}
        if name != "skimage":
            rows[name]["speedup_vs_skimage"] = round(t_sk / t, 2)
    return rows


def real_maps(factor: float, repeat: int) -> list[dict]:
    """Every unwrapper on the residue-rich real maps: fraction correct and time, per map."""
    import glob
    from pathlib import Path

    import cv2
    from skimage.restoration import unwrap_phase

    from espi3d.phase import residues, unwrap_spatial, wrap

    folder = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "real" / "shearography_wrapped"
    out = []
    for f in sorted(glob.glob(str(folder / "*.png"))):
        p = cv2.imread(f, cv2.IMREAD_GRAYSCALE).astype(np.float64) / 255 * 2 * np.pi - np.pi
        if np.abs(residues(p)).sum():
            continue  # its exact unwrapping is path-dependent: no truth
        truth = unwrap_phase(p) * factor
        w = wrap(truth).astype(np.float32)
        ok = np.ones(w.shape, bool)
        row = {"map": Path(f).name, "residues": int(np.abs(residues(w)).sum())}
        fns = {"skimage": lambda: unwrap_phase(w)}
        fns.update({m: (lambda m=m: unwrap_spatial(w, method=m)) for m in METHODS})
        row.update(_rows(_time(fns, repeat), lambda u: fraction_correct(u, truth, ok)))
        out.append(row)
    return out


def real_summary(rows: list[dict]) -> dict:
    """Per method, the slowest speed ratio against skimage and the smallest correctness margin."""
    return {m: {"min_speedup_vs_skimage": min(r[m]["speedup_vs_skimage"] for r in rows),
                "min_fraction_correct_minus_skimage": min(r[m]["fraction_correct"] - r["skimage"]["fraction_correct"]
                                                          for r in rows)}
            for m in METHODS}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--real", action="store_true", help="also the residue-rich real shearography maps")
    ap.add_argument("--factor", type=float, default=48.0, help="phase factor that makes the real maps residue-rich")
    args = ap.parse_args(argv)

    from skimage.restoration import unwrap_phase

    from espi3d.phase import unwrap_spatial

    truth, wrapped, mask, modulation = make_map()
    res = {"benchmark": "bench_unwrap", "shape": list(wrapped.shape), "valid_fraction": float(mask.mean()),
           "python": platform.python_version(), "cpus": os.cpu_count(), "load_avg_before": os.getloadavg()}
    fns = {"skimage": lambda: np.ma.filled(unwrap_phase(np.ma.array(wrapped, mask=~mask)), np.nan)}
    fns.update({m: (lambda m=m: unwrap_spatial(wrapped, weights=modulation, mask=mask, method=m)) for m in METHODS})
    res.update(_rows(_time(fns, args.repeat), lambda u: fraction_correct(u, truth, mask)))
    res["speedup_vs_skimage"] = res["quality"]["speedup_vs_skimage"]
    if args.real:
        res["real"] = real_maps(args.factor, args.repeat)
        res["real_summary"] = real_summary(res["real"])
    res["load_avg_after"] = os.getloadavg()
    if args.json:
        print(json.dumps(res, indent=1))
    else:
        for k, v in res.items():
            print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
