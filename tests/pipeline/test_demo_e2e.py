"""End to end over the virtual rig: ``espi3d demo --small``, then ``espi3d run`` resumes."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

def _espi3d(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "espi3d.cli", *args], capture_output=True, text=True, cwd=cwd)


@pytest.mark.slow
def test_demo_small_then_resume(tmp_path):
    out = tmp_path / "demo"
    r = _espi3d("demo", "--small", "--out", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "rms_normal_nm" in r.stdout
    for f in ("results/phase/cam1.h5", "results/cameras.json", "results/shape/mesh.ply", "results/matching.h5",
              "results/displacement.h5", "results/strain.h5", "results/exports/paraview/displacement.xdmf",
              "results/exports/csv/means.csv", "results/report/index.html"):
        assert (out / f).is_file(), f
    # demo ends with where to look next
    tail = r.stdout.strip().splitlines()[-4:]
    assert any(ln.startswith("open in ParaView: ") and ln.endswith("displacement.xdmf") for ln in tail), tail
    assert any(ln.startswith("per-state means: ") and ln.endswith("means.csv") for ln in tail), tail
    assert tail[-1] == f"report: {out / 'results' / 'report' / 'index.html'}", tail

    ev = _espi3d("evaluate", str(out), "--json")
    assert ev.returncode == 0, ev.stderr
    e = json.loads(ev.stdout)
    # The small rig (320x256 px, 12 states) with the reconstructed shape, not the truth:
    assert e["coverage_pct"] >= 85.0  # %, 3- and 4-tuples (full size reaches more)
    assert e["rms_normal_nm"] <= 6.0  # nm
    assert e["rms_inplane_nm"] <= 15.0  # nm
    assert 50.0 <= e["sigma_coverage_pct"] <= 95.0  # % of errors within 1 sigma
    assert e["consistency_ok"]

    # A second run finds every stage current; losing an output redoes that stage and those after it
    # whose inputs it changed (the same result: the later stages are kept when it is bit-identical).
    again = _espi3d("run", str(out))
    assert again.returncode == 0, again.stderr[-2000:]
    stages = ("phase", "shape", "matching", "displacement", "strain", "export", "report")
    assert sum(again.stdout.count(f"{s:<13} kept: current") for s in stages) == len(stages), again.stdout
    (out / "results" / "displacement.h5").unlink()
    redo = _espi3d("run", str(out))
    assert redo.returncode == 0, redo.stderr[-2000:]
    assert "displacement  " in redo.stdout and "output " in redo.stdout and "is missing" in redo.stdout
    assert sum(redo.stdout.count(f"{s:<13} kept: current") for s in stages[:4] if s != "displacement") == 3
    assert (out / "results" / "displacement.h5").is_file()


def test_run_on_a_bad_experiment_is_one_line(tmp_path):
    r = _espi3d("run", str(tmp_path / "missing"))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
