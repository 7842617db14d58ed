"""Fixtures of the export tests: the synthetic results folder of tests/results (results_synth.py), exported once."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "results"))

from results_synth import make_results  # noqa: E402

from espi3d.export import run_export  # noqa: E402


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """(results folder, exports folder) of a synthetic experiment with strain, every format, states 1 and 3."""
    from espi3d.export import ExportConfig

    results = make_results(tmp_path_factory.mktemp("exp") / "results")
    out = run_export(None, results, ExportConfig(states="1,3", csv_chunk_rows=7))
    return results, out
