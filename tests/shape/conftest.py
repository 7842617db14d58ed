"""Shared helpers of the shape tests."""

from pathlib import Path

import pytest


def shared_dir() -> Path:
    """``<repo>/../shared`` (the real third-party data)."""
    return Path(__file__).resolve().parents[2] / ".." / "shared"


@pytest.fixture(scope="session")
def middlebury_temple() -> Path:
    p = shared_dir() / "data" / "real" / "templeSparseRing"
    if not p.exists():
        pytest.skip("Middlebury temple data not found under ../shared/data/real")
    return p.resolve()


@pytest.fixture(scope="session")
def middlebury_dino() -> Path:
    p = shared_dir() / "data" / "real" / "dinoSparseRing"
    if not p.exists():
        pytest.skip("Middlebury dino data not found under ../shared/data/real")
    return p.resolve()
