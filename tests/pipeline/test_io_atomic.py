"""Atomic writes and PLY round trips."""

import numpy as np
import pytest

from espi3d.errors import Espi3dError
from espi3d.io import atomic_path, atomic_write_text, read_ply, read_ply_vertex_property, write_ply


def test_atomic_path_keeps_old_file_on_failure(tmp_path):
    target = tmp_path / "out.txt"
    atomic_write_text(target, "old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]  # no temporary left behind


def test_ply_mesh_roundtrip(tmp_path):
    rng = np.random.default_rng(1)
    v = rng.normal(size=(50, 3)) * 10
    f = rng.integers(0, 50, size=(30, 3))
    n = rng.normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    g = rng.integers(0, 255, 50).astype(np.uint8)
    write_ply(tmp_path / "m.ply", v, f, normals=n, grey=g, extra={"quality": np.arange(50, dtype=np.float32)})
    d = read_ply(tmp_path / "m.ply")
    np.testing.assert_array_equal(d["vertices"], v)  # float64 kept exactly
    np.testing.assert_array_equal(d["faces"], f)
    np.testing.assert_allclose(d["normals"], n, atol=1e-6)  # stored as float32
    np.testing.assert_array_equal(d["grey"], g)
    np.testing.assert_array_equal(d["quality"], np.arange(50))
    assert d["faces"].dtype == np.int64
    # one column without parsing the mesh (the report's texture)
    np.testing.assert_array_equal(read_ply_vertex_property(tmp_path / "m.ply", "red"), g)
    np.testing.assert_array_equal(read_ply_vertex_property(tmp_path / "m.ply", "quality"), np.arange(50))
    assert read_ply_vertex_property(tmp_path / "m.ply", "shell") is None


def test_read_ply_polygons_and_ascii(tmp_path):
    # an ASCII file: the face lists as written, whichever way plyfile hands them over
    (tmp_path / "q.ply").write_text(
        "ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
        "element face 2\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n1 1 0\n"
        "3 0 1 2\n3 1 3 2\n")
    np.testing.assert_array_equal(read_ply(tmp_path / "q.ply")["faces"], [[0, 1, 2], [1, 3, 2]])


def test_read_ply_errors(tmp_path):
    with pytest.raises(Espi3dError, match="not found"):
        read_ply(tmp_path / "none.ply")
    (tmp_path / "bad.ply").write_text("garbage")
    with pytest.raises(Espi3dError, match="not a readable PLY"):
        read_ply(tmp_path / "bad.ply")
    with pytest.raises(Espi3dError, match="not a readable PLY"):
        read_ply_vertex_property(tmp_path / "bad.ply", "red")
