"""False-alarm and detection rates of the displacement stage's consistency checks (issue 18).

For every experiment (simulated with ``espi3d simulate --small`` and run through ``espi3d run``,
or given with ``--experiments``), the displacement stage is rerun on copies of its inputs:

* correct runs that must raise no flag: the chain's own results (``correct``), the true cameras
  and specimen shape of ``truth/`` (``true_shape``), the mesh moved
  5-20 um along its normals by a smooth field (``mesh_offset``), the mesh smoothed
  (``mesh_smoothed``: three umbrella passes, the curvature rounding of a Poisson mesh);
* injected faults that must be flagged: two cameras' phase maps swapped (``swap``: the files
  exchanged and relabelled, as after a cable mix-up), ``phase_sign`` inverted (experiment.toml and
  the phase files, as if the phase stage had run with it), one camera's pose rotated 0.5 deg about
  its centre (``pose``: results/cameras.json), the wavelength 7 % too long (``wavelength``:
  experiment.toml and the phase files; invisible in the data, see espi3d.consistency).

Run::

    .venv/bin/python benchmarks/bench_checks.py --json                       # 4 rigs, seed 0
    .venv/bin/python benchmarks/bench_checks.py --experiments DIR ... --json # experiments already run

The table has one row per experiment and case: expected flag, flagged, the flags' kinds, the
largest coherent residual (nm) with its limit, the residual ratio with its limit and the smallest
p-values.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

RIGS = ("sclera", "cornea", "ball", "pyramid")
CASES = ("correct", "true_shape", "mesh_offset", "mesh_smoothed", "swap", "phase_sign", "pose", "wavelength")
EXPECT_FLAG = {"correct": False, "true_shape": False, "mesh_offset": False, "mesh_smoothed": False, "swap": True,
               "phase_sign": True, "pose": True, "wavelength": True}
POSE_DEG = 0.5
WAVELENGTH_FACTOR = 1.07


def _espi3d(*args) -> None:
    r = subprocess.run([sys.executable, "-m", "espi3d.cli", *map(str, args)], capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"espi3d {' '.join(map(str, args))} failed: {r.stderr[-2000:]}")


def simulate_and_run(work: Path, rig: str, seed: int) -> Path:
    """A --small experiment of ``rig`` through ``espi3d run`` (the report stage's failure is tolerated)."""
    exp = work / f"{rig}-seed{seed}"
    if not (exp / "results" / "displacement.h5").is_file():
        if exp.exists():
            shutil.rmtree(exp)
        _espi3d("simulate", "--specimen", rig, "--small", "--seed", seed, "--out", exp, "-q")
        try:
            _espi3d("run", exp, "-q")
        except RuntimeError:
            if not (exp / "results" / "displacement.h5").is_file():
                raise
    return exp


def _case_copy(src: Path, dst: Path) -> Path:
    """The experiment with its own experiment.toml and results inputs (raw data hard-linked, not copied)."""
    dst.mkdir(parents=True)
    for p in src.iterdir():
        if p.name == "results":
            continue
        if p.is_file():
            shutil.copy2(p, dst / p.name)
        else:  # hard links: raw data must lie inside the experiment folder (no symlinks out of it)
            shutil.copytree(p, dst / p.name, copy_function=os.link)
    res_src, res = src / "results", dst / "results"
    res.mkdir()
    for name in ("cameras.json", "matching.h5"):
        if (res_src / name).is_file():
            shutil.copy2(res_src / name, res / name)
    shutil.copytree(res_src / "shape", res / "shape")
    shutil.copytree(res_src / "phase", res / "phase")
    return dst


def _set_phase_attrs(res: Path, **attrs) -> None:
    import h5py

    for p in sorted((res / "phase").glob("*.h5")):
        with h5py.File(p, "r+") as f:
            for k, v in attrs.items():
                f.attrs[k] = v


def _edit_toml(exp: Path, key: str, fn) -> None:
    path = exp / "experiment.toml"
    text = path.read_text()
    pat = re.compile(rf"^({key}\s*=\s*)([-+0-9.eE]+)", re.M)
    if not pat.search(text):
        raise RuntimeError(f"{key} not in {path}")
    path.write_text(pat.sub(lambda m: m.group(1) + repr(fn(float(m.group(2)))), text, count=1))


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _rewrite_mesh(res: Path, fn) -> None:
    from espi3d.io import read_ply, write_ply

    path = res / "shape" / "mesh.ply"
    d = read_ply(path)
    v, f = d["vertices"], d["faces"]
    v2 = fn(v, f)
    extra = {k: a for k, a in d.items() if k not in ("vertices", "faces", "normals", "grey")}
    write_ply(path, v2, f, normals=_vertex_normals(v2, f), grey=d.get("grey"), extra=extra or None)


def _mesh_offset(v, f):
    # 5-20 um along the normals, varying over ~6 mm (a reconstruction's error is smooth)
    n = _vertex_normals(v, f)
    off_mm = 1e-3 * (12.5 + 7.5 * np.sin(2 * np.pi * v[:, 0] / 6.0 + 0.3) * np.cos(2 * np.pi * v[:, 1] / 7.0))
    return v + off_mm[:, None] * n


def _mesh_smoothed(v, f, passes: int = 3):
    for _ in range(passes):
        acc = np.zeros_like(v)
        cnt = np.zeros(len(v))
        for a, b in ((0, 1), (1, 2), (2, 0)):
            np.add.at(acc, f[:, a], v[f[:, b]])
            np.add.at(acc, f[:, b], v[f[:, a]])
            np.add.at(cnt, f[:, a], 1)
            np.add.at(cnt, f[:, b], 1)
        v = np.where(cnt[:, None] > 0, 0.5 * v + 0.5 * acc / np.maximum(cnt, 1)[:, None], v)
    return v


def _swap(res: Path, a: str, b: str) -> None:
    pa, pb, tmp = res / "phase" / f"{a}.h5", res / "phase" / f"{b}.h5", res / "phase" / "swap.tmp"
    pa.rename(tmp)
    pb.rename(pa)
    tmp.rename(pb)
    import h5py

    for name, p in ((a, pa), (b, pb)):
        with h5py.File(p, "r+") as fh:
            fh.attrs["camera"] = name  # the maps were retrieved from the other camera's frames


def _pose(res: Path, name: str, deg: float) -> None:
    path = res / "cameras.json"
    data = json.loads(path.read_text())
    cw = data["cameras"][name]["cam_from_world"]
    R, t = np.asarray(cw["rotation"]), np.asarray(cw["translation_mm"])
    c = -R.T @ t
    a = np.deg2rad(deg)
    q = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])  # about camera x
    R2 = q @ R
    cw["rotation"], cw["translation_mm"] = R2.tolist(), (-R2 @ c).tolist()
    path.write_text(json.dumps(data, indent=2))


def apply_case(case: str, exp: Path, camera_names: list[str]) -> None:
    """Change the copied experiment ``exp`` as ``case`` says (see the module docstring)."""
    res = exp / "results"
    if case == "correct":
        return
    if case == "true_shape":
        shutil.copy2(exp / "truth" / "cameras.json", res / "cameras.json")
        (res / "shape" / "mesh.ply").unlink()
        shutil.copy2(exp / "truth" / "shape.ply", res / "shape" / "mesh.ply")
    elif case == "mesh_offset":
        _rewrite_mesh(res, _mesh_offset)
    elif case == "mesh_smoothed":
        _rewrite_mesh(res, _mesh_smoothed)
    elif case == "swap":
        _swap(res, camera_names[0], camera_names[1])
    elif case == "phase_sign":
        _edit_toml(exp, "phase_sign", lambda x: -int(x))
        _set_phase_attrs(res, phase_sign=-1)
    elif case == "pose":
        _pose(res, camera_names[1], POSE_DEG)
    elif case == "wavelength":
        _edit_toml(exp, "wavelength_nm", lambda x: round(x * WAVELENGTH_FACTOR, 3))
        from espi3d.experiment import load_experiment

        _set_phase_attrs(res, wavelength_nm=float(load_experiment(exp).wavelength_nm))
    else:
        raise ValueError(f"unknown case {case!r}; allowed: {CASES}")


def _kinds(flags: list[str]) -> list[str]:
    out = []
    for fl in flags:
        if "spatially coherent" in fl:
            out.append("systematic")
        elif fl.startswith("residuals"):
            out.append("ratio")
        else:
            out.append(fl.split(":", 1)[0])
    return out


def _worst(values, limits):
    v = np.array([np.nan if x is None else x for x in values], float)
    lim = np.array([np.nan if x is None else x for x in limits], float)
    ok = np.isfinite(v) & np.isfinite(lim)
    if not ok.any():
        return None, None
    i = int(np.nanargmax(np.where(ok, v - lim, -np.inf)))
    return float(v[i]), float(lim[i])


def run_case(src: Path, case: str, work: Path, keep: bool = False) -> dict:
    """Displacement on a copy of ``src`` with ``case`` applied; the row of the table."""
    import h5py

    from espi3d.displacement import run_displacement
    from espi3d.experiment import load_experiment

    dst = work / f"{src.name}--{case}"
    if dst.exists():
        shutil.rmtree(dst)
    try:
        _case_copy(src, dst)
        apply_case(case, dst, list(load_experiment(src).camera_names))
        exp = load_experiment(dst, results_dir=dst / "results")
        t0 = time.perf_counter()
        path = run_displacement(exp, exp.results_dir, overwrite=True)
        seconds = time.perf_counter() - t0
        with h5py.File(path, "r") as f:
            cons = json.loads(f.attrs["consistency_json"])
    finally:
        if not keep and dst.exists():
            shutil.rmtree(dst)
    sys_v, sys_lim = _worst(cons.get("systematic_nm", []), cons.get("systematic_limit_nm", []))
    rat_v, rat_lim = _worst(cons.get("residual_ratio", []), cons.get("residual_ratio_limit", []))
    flags = cons.get("flags", [])
    return {
        "experiment": src.name, "case": case, "expect_flag": EXPECT_FLAG[case], "flagged": bool(flags),
        "correct": bool(flags) == EXPECT_FLAG[case], "kinds": _kinds(flags),
        "systematic_nm": sys_v, "systematic_limit_nm": sys_lim, "systematic_p_min": cons.get("systematic_p_min"),
        "residual_ratio": rat_v, "residual_ratio_limit": rat_lim, "residual_ratio_p_min": cons.get("residual_ratio_p_min"),
        "residual_coherence_max": cons.get("residual_coherence_max"),
        "normal_slope_nm_per_mmhg": cons.get("normal_slope_nm_per_mmhg"), "seconds": round(seconds, 1),
        "flags": flags,
    }


def _fmt(x, spec=".2f"):
    return "-" if x is None else format(x, spec)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rigs", default=",".join(RIGS), help="specimens to simulate (comma-separated)")
    ap.add_argument("--seeds", default="0", help="simulation seeds (comma-separated)")
    ap.add_argument("--experiments", nargs="*", type=Path, default=None,
                    help="experiments already through espi3d run (instead of simulating)")
    ap.add_argument("--cases", default=",".join(CASES), help=f"cases (comma-separated) of {','.join(CASES)}")
    ap.add_argument("--work", type=Path, default=None, help="scratch folder (default: a temporary one, removed)")
    ap.add_argument("--keep", action="store_true", help="keep the per-case copies")
    ap.add_argument("--json", action="store_true", help="print the table as JSON")
    args = ap.parse_args(argv)
    cases = [c for c in args.cases.split(",") if c]
    for c in cases:
        if c not in CASES:
            ap.error(f"unknown case {c!r}; allowed: {', '.join(CASES)}")
    tmp = None
    work = args.work
    if work is None:
        tmp = tempfile.TemporaryDirectory(prefix="bench_checks_")
        work = Path(tmp.name)
    work.mkdir(parents=True, exist_ok=True)
    try:
        exps = args.experiments or [simulate_and_run(work, rig, int(seed)) for rig in args.rigs.split(",")
                                    for seed in args.seeds.split(",")]
        rows = []
        for e in exps:
            for c in cases:
                rows.append(run_case(Path(e), c, work, keep=args.keep))
                if not args.json:
                    r = rows[-1]
                    print(f"{r['experiment']:<24} {r['case']:<14} expect {str(r['expect_flag']):<5} flagged "
                          f"{str(r['flagged']):<5} {','.join(r['kinds']) or '-':<22} systematic "
                          f"{_fmt(r['systematic_nm'])}/{_fmt(r['systematic_limit_nm'])} nm  ratio "
                          f"{_fmt(r['residual_ratio'])}/{_fmt(r['residual_ratio_limit'])}", flush=True)
    finally:
        if tmp is not None:
            tmp.cleanup()
    n_ok = [r for r in rows if not r["expect_flag"]]
    n_fault = [r for r in rows if r["expect_flag"]]
    summary = {
        "false_alarms": sum(r["flagged"] for r in n_ok), "correct_runs": len(n_ok),
        "detected": sum(r["flagged"] for r in n_fault), "faults": len(n_fault),
        "detected_without_wavelength": sum(r["flagged"] for r in n_fault if r["case"] != "wavelength"),
        "faults_without_wavelength": sum(1 for r in n_fault if r["case"] != "wavelength"),
    }
    if args.json:
        print(json.dumps({"rows": rows, "summary": summary}, indent=1))
    else:
        print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
