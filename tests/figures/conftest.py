"""Fixtures of the figure tests: the --small run of tests/report (one run for both folders)."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "report"))

from report_small_run import small_run as _small_run  # noqa: E402


@pytest.fixture(scope="session")
def small_run(tmp_path_factory):
    return _small_run(tmp_path_factory)
