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


@pytest.fixture(scope="module")
def exported_compact(tmp_path_factory):
    """(results, exports) of a strain.h5 without the derived fields (as the strain stage writes it): ParaView only."""
    from results_synth import make_results

    from espi3d.export import ExportConfig, run_export

    results = make_results(tmp_path_factory.mktemp("compact") / "results", derived_strain=False)
    return results, run_export(None, results, ExportConfig(formats=("paraview",)))


def _bound(h, name):
    """The largest rounding error the file states for a dataset of derived.h5."""
    return float(h[name].attrs["max_rounding_error"])


def test_every_state_and_array_matches_the_files(exported):
    results, out = exported
    series = read_series(out / "paraview" / "displacement.xdmf")
    with (h5py.File(results / "displacement.h5") as f, h5py.File(results / "strain.h5") as g,
          h5py.File(out / "paraview" / "derived.h5") as h):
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
            # Derived arrays: float32 of float64 sums (rtol 1e-6), rounded as derived.h5 states
            np.testing.assert_allclose(point["abs_nm"], np.linalg.norm(u, axis=1), rtol=1e-6, atol=_bound(h, "abs_nm"))
            np.testing.assert_allclose(point["normal_nm"], np.einsum("ij,ij->i", u, normals), rtol=1e-5,
                                       atol=1e-4 + _bound(h, "normal_nm"))
            for name, (src, comp) in {"E11": ("E", 0), "E22": ("E", 1), "E12": ("E", 2), "E_max": ("principal", 0),
                                      "E_min": ("principal", 1), "E_max_sigma": ("principal_sigma", 0)}.items():
                np.testing.assert_array_equal(point[name], g[src][i, :, comp])
            for name in ("direction_max", "area_change", "equivalent", "max_shear"):
                np.testing.assert_array_equal(point[name], g[name][i])
            dmin = np.cross(normals, g["direction_max"][i].astype(np.float64))
            np.testing.assert_allclose(point["direction_min"], dmin, atol=1e-6 + _bound(h, "direction_min"))
            assert field["iop_mmhg"][0] == f["iop_mmhg"][i] and field["state"][0] == i


def test_derived_strain_fields_come_from_derived_h5(exported_compact):
    """strain.h5 without direction_max etc.: the series has them, from E and the basis, within the stated rounding."""
    from espi3d.results import derive_strain

    results, out = exported_compact
    xdmf = out / "paraview" / "displacement.xdmf"
    assert "derived.h5:/direction_max" in xdmf.read_text()
    series = read_series(xdmf)
    with h5py.File(results / "strain.h5") as g, h5py.File(out / "paraview" / "derived.h5") as h:
        assert "direction_max" not in g
        for i, t in enumerate(sorted(series)):
            point = series[t][2]
            want = derive_strain(g["E"][i], g["basis"][...])
            for name in ("direction_max", "area_change", "equivalent", "max_shear"):
                assert h[name].compression == "gzip" and h[name].shuffle
                np.testing.assert_allclose(point[name], want[name], rtol=0, atol=_bound(h, name))
            np.testing.assert_array_equal(point["E_max"], g["principal"][i, :, 0])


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
