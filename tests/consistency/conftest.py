"""Fixtures of the consistency-check tests: the synthetic sphere-cap scene of tests/matching, built once."""

import sys
from pathlib import Path

import pytest

# the scene builder is shared with the matching tests (tests/matching/matching_scene.py)
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "matching"))

from matching_scene import make_scene  # noqa: E402


@pytest.fixture(scope="module")
def cap_scene():
    # four states up to 400 nm, 0.05 rad phase noise correlated over 2 px (a filtered phase map)
    return make_scene(n_states=4, seed=3)
