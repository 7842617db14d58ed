"""Fixtures of the matching tests; the scene builders live in matching_scene.py (a unique module name)."""

import pytest
from matching_scene import make_scene


@pytest.fixture(scope="session")
def scene():
    return make_scene()


@pytest.fixture(scope="session")
def scene_white():
    return make_scene(noise_rad=0.05, corr_px=0.0, seed=1, n_states=3)
