"""Fixtures of the report tests: the --small run (shared with tests/figures) and its report, built once."""

import pytest
from report_small_run import REPORT_CONFIG
from report_small_run import small_run as _small_run


@pytest.fixture(scope="session")
def small_run(tmp_path_factory):
    return _small_run(tmp_path_factory)


@pytest.fixture(scope="session")
def small_report(small_run):
    """Path of the small run's results/report/index.html (figures at a low dpi to keep the tests short)."""
    from espi3d.report import run_report

    return run_report(small_run, small_run.results_dir, REPORT_CONFIG)
