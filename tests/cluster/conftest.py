"""Fixtures of the cluster tests: one small experiment, its single-process results, a two-process LocalCluster."""

from __future__ import annotations

import pytest
from cluster_helpers import STAGES, espi3d, truth_config


@pytest.fixture(scope="session")
def small_exp(tmp_path_factory):
    """A ``--small`` sclera with 4 states (seed 0)."""
    root = tmp_path_factory.mktemp("cluster") / "exp"
    r = espi3d("simulate", "--small", "--states", "4", "--out", root, "-q")
    assert r.returncode == 0, r.stderr[-2000:]
    return root


@pytest.fixture(scope="session")
def reference(small_exp, tmp_path_factory):
    """The single-process path's results (``espi3d run``'s function): (results folder, content digest)."""
    from espi3d.engine import content_digest
    from espi3d.pipeline import run

    out = tmp_path_factory.mktemp("reference") / "results"
    run(small_exp, out, truth_config(), stages=STAGES)
    return out, content_digest(out, small_exp)


@pytest.fixture(scope="module")
def client():
    """A real two-process cluster, one thread per worker, as on two machines."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as cluster, \
            Client(cluster) as c:
        yield c
