"""Each bad experiment of docs/errors.md gives its catalogued line from the loader, and nothing else."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from bad_input_cases import CASES, catalogue, line_pattern
from espi3d.errors import Espi3dError
from espi3d.experiment import load_experiment
from test_experiment_loader import make_experiment


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return make_experiment(tmp_path_factory.mktemp("bad") / "exp")


def damaged(base, tmp_path, case):
    root = tmp_path / "exp"
    shutil.copytree(base, root, symlinks=True)
    CASES[case](root)
    return root


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_input(case, base, tmp_path, capfd):
    root = damaged(base, tmp_path, case)
    row = catalogue()[case]
    with pytest.raises(Espi3dError) as info:
        load_experiment(root)
    assert line_pattern(row["line"], EXP=str(root)).fullmatch(f"error: {info.value}"), str(info.value)
    assert row["exit"] == "2"
    # nothing from libpng, libjpeg, tifffile or h5py on the terminal besides the one line
    assert capfd.readouterr() == ("", "")


def test_byte_order_mark_is_accepted(base, tmp_path):
    root = tmp_path / "exp"
    shutil.copytree(base, root)
    for name in ("pressure.csv", "experiment.toml"):
        (root / name).write_bytes(b"\xef\xbb\xbf" + (root / name).read_bytes())
    exp = load_experiment(root)
    np.testing.assert_allclose(exp.iop_mmhg, [5.0, 5.5, 6.0])
    assert exp.toml["name"] == "tiny"
