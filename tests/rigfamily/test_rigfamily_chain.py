"""The whole chain on rigs other than the default one (issue 18): what holds today.

Each rig is simulated at --small size and run from raw data with no option beyond what its
experiment.toml states (phase, shape, matching, displacement), then scored by evaluate. What
does not hold yet on these rigs (every state within max(2 % of mean |u|, 3 nm): the worst state
is 1.27x the limit on three cameras, 1.44x on the coded square; sigma coverage) is measured by
benchmarks/bench_rigs.py; here the worst state is only held below twice its limit.
"""

from __future__ import annotations

import json

import cv2  # noqa: F401  (before anything that may import pycolmap)
import h5py
import pytest

from espi3d.evaluate import evaluate
from espi3d.experiment import load_experiment
from espi3d.pipeline import run
from espi3d.rig import rig_preset, simulate


def _worst_of_limit(ev: dict) -> float:
    """The worst deformed state's RMS |u| error over its limit max(2 % of mean |u|, 3 nm)."""
    return max(s["rms_abs_nm"] / s["limit_nm"] for s in ev["states"][1:])


def _run_and_evaluate(tmp_path, name: str) -> dict:
    exp = tmp_path / name
    simulate(exp, rig_preset(name, small=True, seed=0))
    run(exp, stages=("phase", "shape", "matching", "displacement"))
    ev = evaluate(load_experiment(exp))
    # the shell's coverage as run prints it (no truth) against evaluate's over the true specimen
    # (issue 19: within 1 point; 0.09 / 0.20 points apart on these two rigs)
    with h5py.File(exp / "results" / "displacement.h5", "r") as f:
        printed = json.loads(f.attrs["coverage_json"])["shell"]["coverage_pct"]
    assert abs(printed - ev["coverage_pct"]) < 1.0, (printed, ev["coverage_pct"])
    return ev


@pytest.mark.slow
def test_three_cameras_run_from_raw_data(tmp_path):
    """Three cameras 120 deg apart: every covered point is a 3-tuple, and the chain copes."""
    ev = _run_and_evaluate(tmp_path, "three_cam")
    # three cameras at 30 deg see the whole cap but the lowest mm of its flanks (each point of
    # the rim is seen by two cameras at most): 84.5 % with a tuple, 69.8 % measured (a tuple and a
    # displacement in some state; at 320x256 the phase is invalid at many tuples' pixels)
    assert ev["coverage_pct"] > 65.0
    assert ev["coverage_4_pct"] == 0.0
    assert ev["consistency_ok"], ev["consistency_flags"]
    assert ev["region"]["precision_pct"] > 98.0 and ev["region"]["recall_pct"] > 98.0
    assert _worst_of_limit(ev) < 2.0  # 1.27 measured (the target, 1.0, does not hold yet)


@pytest.mark.slow
def test_coded_targets_on_a_square_run_from_raw_data(tmp_path):
    """ArUco markers on a square (no layout asymmetry) and a tilted beam: found, and accurate."""
    ev = _run_and_evaluate(tmp_path, "aruco_square")
    assert ev["coverage_pct"] > 80.0  # 85.5 % measured (97.3 % with a tuple)
    assert ev["consistency_ok"], ev["consistency_flags"]
    assert ev["region"]["precision_pct"] > 98.0 and ev["region"]["recall_pct"] > 98.0
    # the target, every state within its limit, does not hold yet: 1.44x measured at the peak,
    # the error growing with |u| (0.48x at the first state)
    assert _worst_of_limit(ev) < 2.0
