"""``espi3d evaluate`` on damaged, truncated or incomplete inputs: one line naming the file, never a fallback."""

from __future__ import annotations

import os
import shutil

import h5py
import numpy as np
import pytest

from bad_input_cases import catalogue, line_pattern, scribble
from espi3d.errors import Espi3dError
from espi3d.evaluate import evaluate
from espi3d.experiment import load_experiment
from test_experiment_loader import S, make_experiment

N_POINTS = 200


def _cap(n: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Points on a spherical cap of radius 10 mm (the truth's dense sample) and their outward normals."""
    theta = np.arccos(rng.uniform(np.cos(0.5), 1.0, n))
    phi = rng.uniform(0, 2 * np.pi, n)
    normals = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=1)
    return 10.0 * normals - [0, 0, 10.0], normals


def _write_truth(path, points, normals, u):
    with h5py.File(path, "w") as f:
        f["points_mm"], f["normals"], f["u_nm"] = points, normals, u.astype(np.float32)
        f["time_s"], f["iop_mmhg"] = np.arange(S) * 0.5, 5 + np.arange(S) * 0.5


def _write_results(path, points, u, *, complete=True, drop=None):
    with h5py.File(path, "w") as f:
        data = {"points_mm": points, "u_nm": u.astype(np.float32), "sigma_nm": np.ones_like(u, np.float32),
                "tuple_size": np.full(len(points), 4, np.int8), "vertex_area_mm2": np.full(len(points), 0.01)}
        for k, v in data.items():
            if k != drop:
                f[k] = v
        if complete:
            f.attrs["complete"] = 1


@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """A tiny experiment with a truth and a results/displacement.h5 equal to it (a uniform 10 nm lift)."""
    root = make_experiment(tmp_path_factory.mktemp("eval") / "exp")
    rng = np.random.default_rng(3)
    points, normals = _cap(4000, rng)
    u = np.zeros((S, len(points), 3))
    u[..., 2] = 10.0 * np.arange(S)[:, None]
    (root / "truth").mkdir()
    _write_truth(root / "truth" / "displacement.h5", points, normals, u)
    (root / "results").mkdir()
    _write_results(root / "results" / "displacement.h5", points[:N_POINTS], u[:, :N_POINTS])
    return root


def test_evaluate_intact_inputs(simulated):
    """The control: the same files undamaged evaluate, with an error of zero (results = truth)."""
    res = evaluate(load_experiment(simulated))
    assert res["states"][-1]["rms_vector_nm"] < 1e-3  # nm: float32 storage of a 20 nm field


def _truncate(path):
    os.truncate(path, os.path.getsize(path) // 2)


EVAL_CASES = {
    "eval-results-truncated": lambda r: _truncate(r / "results" / "displacement.h5"),
    "eval-results-damaged": lambda r: scribble(r / "results" / "displacement.h5", 800, 1800),
    "eval-results-incomplete": lambda r: _rewrite_results(r, complete=False),
    "eval-results-no-dataset": lambda r: _rewrite_results(r, drop="sigma_nm"),
    "eval-results-missing": lambda r: (r / "results" / "displacement.h5").unlink(),
    "eval-truth-truncated": lambda r: _truncate(r / "truth" / "displacement.h5"),
    "eval-truth-no-dataset": lambda r: _drop(r / "truth" / "displacement.h5", "normals"),
    "eval-rig-json-corrupt": lambda r: (r / "truth" / "rig.json").write_text('{"config": {"seed": 1, '),
    "eval-rig-json-not-a-rig": lambda r: (r / "truth" / "rig.json").write_text('{"config": {"specimen": 7}}'),
}


def _rewrite_results(root, **kw):
    with h5py.File(root / "results" / "displacement.h5", "r") as f:
        points, u = f["points_mm"][...], f["u_nm"][...]
    _write_results(root / "results" / "displacement.h5", points, u, **kw)


def _drop(path, name):
    with h5py.File(path, "a") as f:
        del f[name]


@pytest.mark.parametrize("case", sorted(EVAL_CASES))
def test_evaluate_bad_input(case, simulated, tmp_path, capfd):
    root = tmp_path / "exp"
    shutil.copytree(simulated, root)
    EVAL_CASES[case](root)
    row = catalogue()[case]
    exp = load_experiment(root)
    with pytest.raises(Espi3dError) as info:
        evaluate(exp)
    assert line_pattern(row["line"], EXP=str(root)).fullmatch(f"error: {info.value}"), str(info.value)
    assert row["exit"] == "2"
    assert capfd.readouterr() == ("", "")
