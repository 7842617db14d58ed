"""End to end over the virtual rig: simulate -> phase -> matching + displacement -> evaluate (slow)."""

import json
import os

import h5py
import pytest

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def rig_run(tmp_path_factory):
    from espi3d.displacement import run_displacement
    from espi3d.experiment import load_experiment
    from espi3d.phase.stage import run_phase
    from espi3d.rig import RigConfig, simulate

    root = tmp_path_factory.mktemp("rig") / "sclera"
    simulate(root, RigConfig.preset("sclera", small=True))
    exp = load_experiment(root)
    run_phase(exp, exp.results_dir)
    t = exp.truth_dir
    path = run_displacement(exp, exp.results_dir, cameras_json=t / "cameras.json", mesh_ply=t / "shape.ply")
    return exp, path


def test_rig_accuracy(rig_run):
    from espi3d.evaluate import evaluate

    exp, path = rig_run
    ev = evaluate(exp, exp.results_dir)
    # measured 2026-12-14 on the small sclera (seed 0, 7 px window, 82 deg grazing limit): coverage
    # 96 %, normal 2.9 nm, in-plane 5.6 nm, 64 % within 1 sigma (90 % within 2); the limits leave
    # room for other seeds
    assert ev["coverage_pct"] > 80
    assert ev["rms_normal_nm"] < 6.0
    assert ev["rms_inplane_nm"] < 15.0
    assert 55 < ev["sigma_coverage_pct"] < 80
    assert ev["consistency_ok"], ev["consistency_flags"]


def test_rig_swapped_camera_is_flagged(rig_run, tmp_path):
    from espi3d.displacement import run_displacement

    exp, _ = rig_run
    names = exp.camera_names
    order = [names[2], names[1], names[0], names[3]]
    for name, src in zip(names, order):
        os.symlink(exp.results_dir / "phase" / f"{src}.h5", tmp_path / f"{name}.h5")
    t = exp.truth_dir
    p = run_displacement(exp, tmp_path / "out", cameras_json=t / "cameras.json", mesh_ply=t / "shape.ply",
                         phase_dir=tmp_path)
    with h5py.File(p, "r") as f:
        flags = json.loads(f.attrs["consistency_json"])["flags"]
    assert any("spatially coherent" in fl for fl in flags), flags
