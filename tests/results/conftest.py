"""Fixtures of the results-API tests: a synthetic results folder (results_synth.py, a unique module name)."""

import pytest
from results_synth import make_results


@pytest.fixture(scope="module")
def results_dir(tmp_path_factory):
    return make_results(tmp_path_factory.mktemp("synth") / "results")


@pytest.fixture(scope="module")
def results_dir_no_strain(tmp_path_factory):
    return make_results(tmp_path_factory.mktemp("synth_nostrain") / "results", strain=False)
