"""evaluate_strain on a synthetic ball experiment: the stage's output scored against the rig's truth."""

from __future__ import annotations

import json
from types import SimpleNamespace

import h5py
import numpy as np
import pytest

from espi3d.evaluate import evaluate_strain
from espi3d.rig import RigConfig, true_displacement
from espi3d.rig.specimens import build_specimen, sample_surface, specimen_mesh
from espi3d.strain import StrainConfig, run_strain
from espi3d.visibility import vertex_areas

SIGMA_NM = 0.5  # small noise: the 12-state small ball peaks at 350 nm (40 microstrain)


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    root = tmp_path_factory.mktemp("ballexp")
    cfg = RigConfig.preset("ball", small=True)
    (root / "truth").mkdir()
    (root / "truth" / "rig.json").write_text(json.dumps({"config": cfg.to_dict()}))
    spec = build_specimen("ball")
    tp, tn = sample_surface(spec, 0.4)
    keep = tp[:, 2] > -9.0
    with h5py.File(root / "truth" / "displacement.h5", "w") as h:
        h["points_mm"], h["normals"] = tp[keep], tn[keep]
    v, n, f = specimen_mesh(spec, 0.35)
    inside = np.all(v[f][:, :, 2] > -8.0, axis=1)
    f = f[inside]
    used = np.unique(f)
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    v, n, f = v[used], n[used], remap[f]
    rng = np.random.default_rng(0)
    u = true_displacement(cfg, v, np.arange(cfg.n_states)) + rng.normal(0, SIGMA_NM, (cfg.n_states, len(v), 3))
    res = root / "results"
    res.mkdir()
    with h5py.File(res / "displacement.h5", "w") as h:
        h["points_mm"], h["normals"], h["faces"] = v, n.astype(np.float32), f.astype(np.int32)
        h["u_nm"] = u.astype(np.float32)
        h["sigma_nm"] = np.full(u.shape, SIGMA_NM, np.float32)
        h["tuple_size"] = np.full(len(v), 4, np.uint8)
        h["vertex_area_mm2"] = vertex_areas(v, f)
        h["time_s"] = np.arange(cfg.n_states, dtype=float)
        h["iop_mmhg"] = np.linspace(5, 30, cfg.n_states)
        h.attrs["complete"] = 1
    run_strain(SimpleNamespace(root=root, results_dir=res), res, StrainConfig(gauge_mm=1.0))
    return SimpleNamespace(root=root, truth_dir=root / "truth", results_dir=res)


def test_evaluate_strain_scores_the_stage(experiment):
    r = evaluate_strain(experiment, experiment.results_dir)
    last = r["last_state"]
    assert len(r["states"]) == 11 and last["state"] == 11
    assert last["rms_true_max_ue"] > 10.0  # a real strain to score
    # noise 0.5 nm over a 1 mm gauge: errors of a few percent, well within the 10 % limit
    assert last["max_err_pct_of_rms_true"] < 10.0 and last["pass"]
    assert r["overall"]["rms_max_err_ue"] < 0.1 * r["overall"]["rms_true_max_ue"]
    assert r["crease_area_pct"] == 0.0  # a ball has no crease
    for row in (last, r["overall"]):
        assert 0 < row["principal_sigma_coverage_pct"] <= row["principal_sigma2_coverage_pct"] <= 100


def test_evaluate_strain_sees_a_wrong_strain(experiment, tmp_path):
    import shutil

    res = tmp_path / "results"
    res.mkdir()
    shutil.copy(experiment.results_dir / "displacement.h5", res)
    shutil.copy(experiment.results_dir / "strain.h5", res)
    with h5py.File(res / "strain.h5", "a") as h:
        h["principal"][...] = h["principal"][...] * 1.3  # 30 % too large
    r = evaluate_strain(experiment, res)
    assert 25.0 < r["last_state"]["max_err_pct_of_rms_true"] < 35.0
    assert not r["last_state"]["pass"]
