"""Poisson surface: a sampled hemisphere comes back as a trimmed mesh on the sphere."""

import numpy as np
import pytest

from espi3d.errors import StageError
from espi3d.shape.mesh import MeshOptions, poisson_mesh, subdivide, trim_mesh
from espi3d.visibility import vertex_normals


def _hemisphere(R=12.0, spacing=0.6, seed=0):
    rng = np.random.default_rng(seed)
    n = int(2 * np.pi * R * R / spacing**2)
    v = rng.normal(size=(n, 3))
    v[:, 2] = np.abs(v[:, 2])
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return R * v, v


def test_poisson_mesh_of_a_hemisphere(tmp_path):
    R = 12.0
    pts, nrm = _hemisphere(R)
    grey = (128 + 100 * nrm[:, 0]).astype(np.uint8)
    m = poisson_mesh(pts, nrm, grey, MeshOptions(), work_dir=tmp_path)
    r = np.linalg.norm(m["vertices"], axis=1)
    # Automatic depth ~7 over a 24 mm box: 0.19 mm cells; the surface sits within a fraction.
    assert m["depth"] >= 6
    assert np.median(np.abs(r - R)) < 0.03
    # Trimmed to the points: nothing more than the trim distance (3 x the ~0.3 mm spacing)
    # below the hemisphere's rim (Poisson closes the surface underneath; the trim removes it).
    assert m["vertices"][:, 2].min() > -1.0
    # Normals point outwards, grey follows the nearest points.
    assert np.mean(np.sum(m["normals"] * m["vertices"], axis=1) > 0) > 0.99
    assert abs(np.corrcoef(m["grey"], m["vertices"][:, 0])[0, 1]) > 0.9


def test_too_few_points_is_an_error():
    with pytest.raises(StageError, match="too few"):
        poisson_mesh(np.zeros((10, 3)), np.tile([0, 0, 1.0], (10, 1)), np.zeros(10, np.uint8))


def test_subdivide_and_trim():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    f = np.array([[0, 1, 2], [1, 3, 2]])
    v2, f2 = subdivide(v, f)
    assert len(f2) == 8 and len(v2) == 4 + 5  # five distinct edges
    n = vertex_normals(v2, f2)
    np.testing.assert_allclose(n, np.tile([0, 0, 1.0], (len(v2), 1)), atol=1e-12)
    keep = np.array([True, True, True, False])
    v3, f3, idx = trim_mesh(v, f, keep)
    assert len(f3) == 1 and list(idx) == [0, 1, 2]
