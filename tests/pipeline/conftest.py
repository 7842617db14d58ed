"""A tiny simulated experiment shared by the pipeline tests (the small rig with 4 states)."""

from __future__ import annotations

import subprocess
import sys

import pytest


def espi3d(*args, **kw):
    """Run the ``espi3d`` command in a subprocess."""
    return subprocess.run([sys.executable, "-m", "espi3d.cli", *map(str, args)], capture_output=True, text=True, **kw)


@pytest.fixture(scope="session")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny") / "exp"
    r = espi3d("simulate", "--small", "--states", "4", "--out", root, "-q")
    assert r.returncode == 0, r.stderr[-2000:]
    return root
