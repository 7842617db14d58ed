"""``espi3d evaluate`` on a truth another simulator wrote: no rig.json, or a rig.json that is not ours."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from espi3d.evaluate import evaluate, own_rig_json
from espi3d.experiment import load_experiment
from test_evaluate_inputs import N_POINTS, _cap, _write_results, _write_truth
from test_experiment_loader import S, make_experiment


@pytest.fixture(scope="module")
def foreign(tmp_path_factory):
    """A tiny experiment whose truth is only the sampled field (a 10 nm per state lift); results off by 1 nm in z."""
    root = make_experiment(tmp_path_factory.mktemp("foreign") / "exp")
    points, normals = _cap(4000, np.random.default_rng(5))
    u = np.zeros((S, len(points), 3))
    u[..., 2] = 10.0 * np.arange(S)[:, None]
    (root / "truth").mkdir()
    _write_truth(root / "truth" / "displacement.h5", points, normals, u)
    (root / "results").mkdir()
    est = u[:, :N_POINTS].copy()
    est[1:, :, 2] += 1.0
    _write_results(root / "results" / "displacement.h5", points[:N_POINTS], est)
    return root


def _check(res):
    assert res["truth_method"] == "local linear fit on truth/displacement.h5"
    # The 1 nm offset of every deformed state, measured against the sampled truth.
    assert res["states"][-1]["rms_vector_nm"] == pytest.approx(1.0, abs=0.01)


def test_truth_without_rig_json(foreign):
    assert own_rig_json(foreign / "truth") is None
    _check(evaluate(load_experiment(foreign)))


@pytest.mark.parametrize("text", [
    json.dumps({"simulator": "other-lab-sim 2.1", "cameras": 5, "config": {"specimen": "cap"}}),
    json.dumps({"seed": 3, "stump_height_mm": 0.8}),  # no simulator, no config: not espi3d's
    "[1, 2, 3]",
])
def test_another_simulators_rig_json_is_not_read_as_ours(foreign, tmp_path, text):
    root = tmp_path / "exp"
    shutil.copytree(foreign, root)
    (root / "truth" / "rig.json").write_text(text)
    assert own_rig_json(root / "truth") is None
    _check(evaluate(load_experiment(root)))


def test_our_rig_json_is_recognised(tmp_path):
    (tmp_path / "rig.json").write_text(json.dumps({"simulator": "espi3d.rig", "config": {}}))
    assert own_rig_json(tmp_path) == tmp_path / "rig.json"
    (tmp_path / "rig.json").write_text(json.dumps({"config": {"seed": 1}}))  # before the simulator key
    assert own_rig_json(tmp_path) == tmp_path / "rig.json"
