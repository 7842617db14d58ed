"""Test matrix of the rig family (issue 18): the whole chain on each rig, scored against its truth.

Per rig of :data:`espi3d.rig.RIGS` (or ``--rigs a,b``): ``espi3d simulate --rig NAME --small``,
``espi3d run`` (no option beyond what ``experiment.toml`` states) and ``espi3d evaluate --json``,
then, from ``results/displacement.h5`` and the rig's truth, per region (``rim``: the lowest mm of
the shell, ``stump``: the optic-nerve stump and its base, ``rest``; :func:`espi3d.rig.true_regions`),
which ``evaluate`` does not give:

* ``worst_state_of_limit``: the worst state's RMS |u| error over ``max(2 % of mean |u|, 3 nm)``
  (1.0 = at the limit; from evaluate's per-state figures);
* ``coverage_pct`` (evaluate: area share of the true specimen's reconstructed surface with a
  displacement) and ``run_coverage_pct`` (the shell's coverage that ``espi3d run`` prints, from
  ``displacement.h5``'s ``coverage_json``: no truth used); issue 19 asks them within 1 point;
* ``sigma1_pct`` / ``sigma2_pct``: share of error components (x, y, z) within 1 / 2 reported
  sigma, over all deformed states, area-weighted (evaluate's definition), overall and per region;
* per region: ``rms_vector_nm`` (RMS length of the error vector), ``covered_area_mm2`` (mesh area
  with a tuple, on the true surface), ``true_area_mm2`` (the region's area on ``truth/shape.ply``);
  their ratio shows where the reconstruction stops short (a rim it does not reach);
* ``consistency_ok`` and ``consistency_flags`` (evaluate, from the displacement stage);
* ``shell_precision_pct`` / ``shell_recall_pct``: the specimen region's scores (evaluate's ``region``).

A rig whose run fails is reported with the stage's last error line. Usage::

    python benchmarks/bench_rigs.py --json                          # every rig (about 5 min each, 2 cores)
    python benchmarks/bench_rigs.py --rigs three_cam,grazing_rim --workdir /tmp/scratch/me/rigs --keep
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

import numpy as np

_CLI = "import sys; from espi3d.cli import main; sys.exit(main())"


def _espi3d(args: list[str], log_path: Path, timeout_s: float) -> tuple[int, float, str]:
    """Run ``espi3d ARGS``; its exit status, wall seconds and stdout (stderr goes to ``log_path``)."""
    t0 = time.perf_counter()
    with open(log_path, "ab") as log:
        try:
            p = subprocess.run([sys.executable, "-c", _CLI, *args], stdout=subprocess.PIPE, stderr=log,
                               timeout=timeout_s)
            rc, out = p.returncode, p.stdout.decode(errors="replace")
        except subprocess.TimeoutExpired:
            rc, out = 124, ""
    return rc, time.perf_counter() - t0, out


def _last_error(log_path: Path) -> str:
    lines = [ln.strip() for ln in log_path.read_text(errors="replace").splitlines() if ln.strip()]
    return lines[-1] if lines else ""


def region_figures(exp_root: Path, max_dist_mm: float = 0.5) -> dict:
    """Sigma shares, RMS errors and covered areas per region (rim, stump, rest) and overall.

    Vertices farther than ``max_dist_mm`` from the truth surface sample (the mount, the plate)
    or past the shell's edge (a clamp touching the rim) are left out, by evaluate's own test
    (``espi3d.evaluate._over_surface``), so the overall shares are evaluate's.
    """
    import h5py
    from scipy.spatial import cKDTree

    from espi3d.evaluate import _over_surface
    from espi3d.io import read_ply
    from espi3d.rig import true_regions
    from espi3d.rig.loading import true_field

    with h5py.File(exp_root / "truth" / "displacement.h5", "r") as f:
        tp = f["points_mm"][...]
        tn = f["normals"][...]
    with h5py.File(exp_root / "results" / "displacement.h5", "r") as f:
        pts = f["points_mm"][...]
        tsize = f["tuple_size"][...]
        area = f["vertex_area_mm2"][...].astype(np.float64) if "vertex_area_mm2" in f else np.ones(len(pts))
        dist, _ = cKDTree(tp).query(pts)
        near = (dist <= max_dist_mm) & _over_surface(tp, tn, pts)
        regions = true_regions(exp_root, pts)
        load, base = true_field(exp_root, pts)
        names = ("all", "rim", "stump", "rest")
        masks = {"all": near, **{r: near & regions[r] for r in names[1:]}}
        acc = {r: {"w1": 0.0, "w2": 0.0, "wc": 0.0, "sq": 0.0, "wv": 0.0} for r in names}
        for s in range(1, f["u_nm"].shape[0]):
            u = f["u_nm"][s].astype(np.float64)
            sg = f["sigma_nm"][s].astype(np.float64)
            err = u - load[s] * base
            ok = np.isfinite(err).all(axis=1)
            for r in names:
                m = masks[r] & ok
                okc = m[:, None] & np.isfinite(sg)
                wc = np.broadcast_to(area[:, None], sg.shape)[okc]
                a = acc[r]
                a["w1"] += float(np.sum(wc * (np.abs(err) <= sg)[okc]))
                a["w2"] += float(np.sum(wc * (np.abs(err) <= 2 * sg)[okc]))
                a["wc"] += float(np.sum(wc))
                a["sq"] += float(np.sum(area[m] * np.sum(err[m] ** 2, axis=1)))
                a["wv"] += float(np.sum(area[m]))
    truth = read_ply(exp_root / "truth" / "shape.ply")
    tv, tf = np.asarray(truth["vertices"], np.float64), np.asarray(truth["faces"], np.int64)
    tri = 0.5 * np.linalg.norm(np.cross(tv[tf[:, 1]] - tv[tf[:, 0]], tv[tf[:, 2]] - tv[tf[:, 0]]), axis=1)
    tarea = np.bincount(tf.ravel(), np.repeat(tri / 3.0, 3), minlength=len(tv))
    tregions = true_regions(exp_root, tv)
    out = {}
    for r in names:
        a = acc[r]
        m = masks[r]
        true_area = float(tarea.sum() if r == "all" else tarea[tregions[r]].sum())
        out[r] = {
            "sigma1_pct": 100 * a["w1"] / a["wc"] if a["wc"] > 0 else None,
            "sigma2_pct": 100 * a["w2"] / a["wc"] if a["wc"] > 0 else None,
            "rms_vector_nm": float(np.sqrt(a["sq"] / a["wv"])) if a["wv"] > 0 else None,
            "mesh_area_mm2": float(area[m].sum()),
            "covered_area_mm2": float(area[m & (tsize >= 3)].sum()),
            "true_area_mm2": true_area,
            "tuple3_area_pct": (float(100 * area[m & (tsize == 3)].sum() / area[m & (tsize >= 3)].sum())
                                if area[m & (tsize >= 3)].sum() > 0 else None),
        }
    return out


def _complete(exp: Path, name: str, seed: int) -> bool:
    """The experiment is this rig's (seed included) and its displacement stage finished."""
    import h5py

    try:
        rig = json.loads((exp / "truth" / "rig.json").read_text())["config"]
        with h5py.File(exp / "results" / "displacement.h5", "r") as f:
            done = f.attrs.get("complete") == 1
    except (OSError, ValueError, KeyError):
        return False
    return done and rig.get("family", "default") == name and rig.get("seed") == seed and rig.get("width_px") == 320


def bench_rig(name: str, workdir: Path, *, seed: int, timeout_s: float, reuse: bool = False) -> dict:
    """Simulate, run and evaluate one rig; its figures (or where it failed)."""
    exp = workdir / name
    log = workdir / f"{name}.log"
    res: dict = {"rig": name}
    if reuse and _complete(exp, name, seed):
        res["reused"] = True
    else:
        log.write_text("")
        rc, t, _ = _espi3d(["simulate", "--rig", name, "--small", "--seed", str(seed), "--out", str(exp), "--force",
                            "-q"], log, timeout_s)
        res["simulate_s"] = round(t, 1)
        if rc != 0:
            return {**res, "failed": "simulate", "error": _last_error(log)}
        rc, t, _ = _espi3d(["run", str(exp), "--overwrite", "-q"], log, timeout_s)
        res["run_s"] = round(t, 1)
        if rc != 0:
            return {**res, "failed": "run", "rc": rc, "error": _last_error(log)}
    import tomllib

    toml = tomllib.loads((exp / "experiment.toml").read_text())
    res["cameras"] = len(toml["cameras"])
    rc, t, out = _espi3d(["evaluate", str(exp), "--json", "-q"], log, timeout_s)
    if rc != 0:
        return {**res, "failed": "evaluate", "error": _last_error(log)}
    ev = json.loads(out)
    import h5py

    with h5py.File(exp / "results" / "displacement.h5", "r") as f:
        run_cov = json.loads(f.attrs["coverage_json"]).get("shell", {}).get("coverage_pct")
    deformed = [st for st in ev["states"] if not st.get("reference")]
    region = ev.get("region") or {}
    res.update({
        "worst_state_of_limit": max((st["rms_abs_nm"] / st["limit_nm"] for st in deformed
                                     if np.isfinite(st["rms_abs_nm"]) and st["limit_nm"] > 0), default=None),
        "all_states_within_limit": ev["all_states_within_limit"],
        "coverage_pct": ev["coverage_pct"],
        "run_coverage_pct": run_cov,
        "coverage_3_pct": ev["coverage_3_pct"],
        "rms_abs_nm": ev["rms_abs_nm"],
        "sigma1_pct_evaluate": ev["sigma_coverage_pct"],
        "sigma2_pct_evaluate": ev["sigma2_coverage_pct"],
        "consistency_ok": ev["consistency_ok"],
        "consistency_flags": ev["consistency_flags"],
        "shell_precision_pct": region.get("precision_pct"),
        "shell_recall_pct": region.get("recall_pct"),
        "region_evaluate": region,
        "regions": region_figures(exp),
    })
    return res


def _fmt(x, spec=".1f") -> str:
    return "-" if x is None else format(x, spec)


def table(rows: list[dict]) -> str:
    """A Markdown table of the main figures of each rig."""
    head = ("| rig | cams | worst state / limit | coverage % (run / evaluate) | 1 sigma % (rim, stump) | 2 sigma % (rim, stump) "
            "| RMS err nm rest / rim / stump | rim covered / true mm2 | consistency | shell P / R % |")
    lines = [head, "|" + " --- |" * (head.count("|") - 1)]
    for r in rows:
        if "failed" in r:
            lines.append(f"| {r['rig']} | {r.get('cameras', '-')} | FAILED in {r['failed']}: {r['error'][:120]} |"
                         + " |" * 7)
            continue
        g = r["regions"]
        s1 = f"{_fmt(g['all']['sigma1_pct'])} ({_fmt(g['rim']['sigma1_pct'])}, {_fmt(g['stump']['sigma1_pct'])})"
        s2 = f"{_fmt(g['all']['sigma2_pct'])} ({_fmt(g['rim']['sigma2_pct'])}, {_fmt(g['stump']['sigma2_pct'])})"
        rms = " / ".join(_fmt(g[k]["rms_vector_nm"]) for k in ("rest", "rim", "stump"))
        rim = f"{g['rim']['covered_area_mm2']:.1f} / {g['rim']['true_area_mm2']:.1f}"
        cons = "ok" if r["consistency_ok"] else "FLAG: " + "; ".join(str(x)[:80] for x in r["consistency_flags"])
        lines.append(f"| {r['rig']} | {r['cameras']} | {_fmt(r['worst_state_of_limit'], '.2f')} | "
                     f"{_fmt(r['run_coverage_pct'])} / {_fmt(r['coverage_pct'])} | {s1} | {s2} | {rms} | {rim} | {cons} | "
                     f"{_fmt(r['shell_precision_pct'])} / {_fmt(r['shell_recall_pct'])} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    from espi3d.rig import RIGS

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rigs", help=f"comma-separated rigs (default: all of {', '.join(RIGS)})")
    ap.add_argument("--workdir", type=Path, help="where the experiments go (default: a temporary folder)")
    ap.add_argument("--keep", action="store_true", help="keep the experiments (default: deleted at the end)")
    ap.add_argument("--reuse", action="store_true",
                    help="score an experiment of the same rig and seed already run in WORKDIR instead of redoing it")
    ap.add_argument("--seed", type=int, default=0, help="simulation seed (default 0)")
    ap.add_argument("--timeout-s", type=float, default=1800.0, help="limit per command (default 1800 s)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON (else a Markdown table)")
    args = ap.parse_args(argv)
    names = args.rigs.split(",") if args.rigs else list(RIGS)
    unknown = [n for n in names if n not in RIGS]
    if unknown:
        ap.error(f"unknown rig(s) {', '.join(unknown)}; the family: {', '.join(RIGS)}")
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="bench_rigs_"))
    workdir.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()
    rows = []
    try:
        for n in names:
            rows.append(bench_rig(n, workdir, seed=args.seed, timeout_s=args.timeout_s, reuse=args.reuse))
            print(f"{n}: {'failed in ' + rows[-1]['failed'] if 'failed' in rows[-1] else 'done'}", file=sys.stderr)
    finally:
        if not args.keep:
            for n in names:
                shutil.rmtree(workdir / n, ignore_errors=True)
            if args.workdir is None:
                shutil.rmtree(workdir, ignore_errors=True)
    doc = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                       "load_avg_start": load0, "load_avg_end": os.getloadavg()},
           "seed": args.seed, "rigs": rows}
    print(json.dumps(doc, indent=1) if args.json else table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
