"""FE mesh (Abaqus .inp, Gmsh .msh, nodal tables) and PLY exports, read back with meshio and plyfile."""

import h5py
import meshio
import numpy as np

from espi3d.export.mesh import boundary_vertices, crop_measured
from espi3d.io import read_ply


def grid_faces(n):
    f = []
    for r in range(n - 1):
        for c in range(n - 1):
            a, b, d, e = r * n + c, r * n + c + 1, (r + 1) * n + c, (r + 1) * n + c + 1
            f += [(a, b, e), (a, e, d)]
    return np.array(f)


def test_crop_and_boundary_on_a_grid():
    faces = grid_faces(4)  # 16 vertices, 4 inner ones (5, 6, 9, 10)
    np.testing.assert_array_equal(boundary_vertices(faces), [0, 1, 2, 3, 4, 7, 8, 11, 12, 13, 14, 15])
    measured = np.ones(16, bool)
    measured[15] = False  # a corner loses its triangles, and vertex 10 comes onto the boundary
    vertex, tri = crop_measured(faces, measured)
    assert 15 not in vertex and len(tri) == len(faces) - 2
    assert 10 in vertex[boundary_vertices(tri)]
    np.testing.assert_array_equal(np.sort(vertex[np.unique(tri)]), vertex)


def test_abaqus_and_gmsh_read_back(exported):
    results, out = exported
    text = (out / "fe" / "shell.inp").read_text()
    assert "*ELEMENT, TYPE=S3" in text and "*NSET, NSET=MEASURED" in text and "*NSET, NSET=BOUNDARY" in text
    inp = meshio.read(out / "fe" / "shell.inp")
    with h5py.File(results / "displacement.h5") as f:
        measured = f["tuple_size"][...] >= 3
        vertex, tri = crop_measured(f["faces"][...], measured)
        np.testing.assert_allclose(inp.points, f["points_mm"][...][vertex], rtol=1e-9)  # %.9e
        np.testing.assert_array_equal(inp.cells_dict["triangle"], tri)
        assert len(inp.point_sets["MEASURED"]) == len(vertex)
        np.testing.assert_array_equal(np.sort(inp.point_sets["BOUNDARY"]), boundary_vertices(tri))
        msh = meshio.read(out / "fe" / "shell.msh")
        u3 = f["u_nm"][3][vertex] * 1e-6
        np.testing.assert_allclose(msh.point_data["u_mm_state_003"], u3, rtol=1e-6)
        np.testing.assert_array_equal(msh.point_data["vertex"], vertex)


def test_nodal_table_and_boundary_include(exported):
    results, out = exported
    with h5py.File(results / "displacement.h5") as f:
        vertex, _ = crop_measured(f["faces"][...], f["tuple_size"][...] >= 3)
        u = f["u_nm"][3]
    table = np.loadtxt(out / "fe" / "nodal_state_003.csv", delimiter=",", comments="#", skiprows=2)
    nodes = table[:, 0].astype(int)
    np.testing.assert_array_equal(vertex[nodes - 1], table[:, 1])  # node labels are 1-based
    np.testing.assert_allclose(table[:, 2:5], u[table[:, 1].astype(int)] * 1e-6, rtol=1e-6)
    assert np.isfinite(table).all()  # uncovered nodes are left out
    lines = (out / "fe" / "boundary_state_003.inp").read_text().splitlines()
    assert lines[1] == "*BOUNDARY"
    bc = np.array([[float(x) for x in ln.split(",")] for ln in lines[2:]])
    assert len(bc) == 3 * len(table)
    np.testing.assert_array_equal(bc[:, 1], bc[:, 2])
    np.testing.assert_allclose(bc[:, 3].reshape(-1, 3), table[:, 2:5], rtol=1e-9)


def test_ply_scalars_of_the_last_state(exported):
    results, out = exported
    (ply,) = list((out / "ply").iterdir())
    assert ply.name == "state_003.ply"
    m = read_ply(ply)
    with h5py.File(results / "displacement.h5") as f, h5py.File(results / "strain.h5") as g:
        np.testing.assert_array_equal(m["vertices"], f["points_mm"][...])
        np.testing.assert_array_equal(m["faces"], f["faces"][...])
        np.testing.assert_array_equal(m["w_nm"], f["u_nm"][3, :, 2])
        np.testing.assert_array_equal(m["E_min"], g["principal"][3, :, 1])
        np.testing.assert_allclose(m["abs_nm"], np.linalg.norm(f["u_nm"][3], axis=1), rtol=1e-6)
