"""ParaView export: VTK's XDMF reader (the one ParaView uses) gives every state and every array of the files."""

import shutil

import h5py
import numpy as np
import pytest

vtk = pytest.importorskip("vtk")
from vtk.util.numpy_support import vtk_to_numpy  # noqa: E402


def read_series(xdmf):
    """{time: (points, triangles, point arrays, field arrays)} of every time step of an XDMF file."""
    reader = vtk.vtkXdmfReader()
    reader.SetFileName(str(xdmf))
    reader.UpdateInformation()
    times = reader.GetOutputInformation(0).Get(vtk.vtkStreamingDemandDrivenPipeline.TIME_STEPS())
    out = {}
    for t in times:
        reader.UpdateTimeStep(t)
        grid = reader.GetOutputDataObject(0)
        pd, fd = grid.GetPointData(), grid.GetFieldData()
        cells = vtk_to_numpy(grid.GetCells().GetConnectivityArray()).reshape(-1, 3)
        out[t] = (
            vtk_to_numpy(grid.GetPoints().GetData()),
            cells,
            {pd.GetArrayName(k): vtk_to_numpy(pd.GetArray(k)) for k in range(pd.GetNumberOfArrays())},
            {fd.GetArrayName(k): vtk_to_numpy(fd.GetArray(k)) for k in range(fd.GetNumberOfArrays())},
        )
    return out


def test_every_state_and_array_matches_the_files(exported):
    results, out = exported
    series = read_series(out / "paraview" / "displacement.xdmf")
    with h5py.File(results / "displacement.h5") as f, h5py.File(results / "strain.h5") as g:
        np.testing.assert_array_equal(sorted(series), f["time_s"][...])
        normals = f["normals"][...].astype(np.float64)
        for i, t in enumerate(f["time_s"][...]):
            pts, tri, point, field = series[t]
            np.testing.assert_array_equal(pts, f["points_mm"][...])
            np.testing.assert_array_equal(tri, f["faces"][...])
            np.testing.assert_array_equal(point["displacement_nm"], f["u_nm"][i])
            np.testing.assert_array_equal(point["sigma_nm"], f["sigma_nm"][i])
            np.testing.assert_array_equal(point["tuple_size"], f["tuple_size"][...])
            np.testing.assert_array_equal(point["condition"], f["condition"][...])
            u = f["u_nm"][i].astype(np.float64)
            # Derived arrays: float32 of float64 sums, so within float32 rounding of |u|.
            np.testing.assert_allclose(point["abs_nm"], np.linalg.norm(u, axis=1), rtol=1e-6)
            np.testing.assert_allclose(point["normal_nm"], np.einsum("ij,ij->i", u, normals), rtol=1e-5, atol=1e-4)
            for name, (src, comp) in {"E11": ("E", 0), "E22": ("E", 1), "E12": ("E", 2), "E_max": ("principal", 0),
                                      "E_min": ("principal", 1), "E_max_sigma": ("principal_sigma", 0)}.items():
                np.testing.assert_array_equal(point[name], g[src][i, :, comp])
            for name in ("direction_max", "area_change", "equivalent", "max_shear"):
                np.testing.assert_array_equal(point[name], g[name][i])
            dmin = np.cross(normals, g["direction_max"][i].astype(np.float64))
            np.testing.assert_allclose(point["direction_min"], dmin, atol=1e-6)
            assert field["iop_mmhg"][0] == f["iop_mmhg"][i] and field["state"][0] == i


def test_references_are_relative(exported, tmp_path):
    """The XDMF file points into the results folder by relative paths: a moved folder still opens."""
    results, _ = exported
    moved = tmp_path / "elsewhere" / "results"
    shutil.copytree(results, moved)
    series = read_series(moved / "exports" / "paraview" / "displacement.xdmf")
    with h5py.File(moved / "displacement.h5") as f:
        assert len(series) == f["u_nm"].shape[0]
        last = series[max(series)][2]["displacement_nm"]
        np.testing.assert_array_equal(last, f["u_nm"][-1])
    assert str(results) not in (moved / "exports" / "paraview" / "displacement.xdmf").read_text()
