"""espi3d.results: lazy reads, the normal/in-plane split, area-weighted means, xarray view, errors."""

import shutil

import h5py
import numpy as np
import pytest
from results_synth import NORMAL_NM_PER_STATE, TANGENT_NM_PER_STATE, make_results, uncovered

from espi3d.errors import Espi3dError
from espi3d.results import STRAIN_STATE_FIELDS, load_results

RTOL_F4 = 1e-5  # float32 storage of u_nm and of the normals


def test_opens_experiment_results_or_file(results_dir):
    exp = results_dir.parent
    (exp / "experiment.toml").write_text("# placeholder: only its presence marks an experiment folder\n")
    for p in (exp, results_dir, results_dir / "displacement.h5"):
        with load_results(p) as r:
            assert r.results_dir == results_dir
            assert set(r.paths) == {"displacement", "strain", "cameras", "mesh"}
            assert r.n_states == 4 and r.n_vertices == 81
            assert r.camera_names == ["cam1", "cam2", "cam3", "cam4"]
            assert sorted(r.cameras) == r.camera_names
            assert r.grey is not None and r.grey.shape == (81,)
            assert r.faces.shape[1] == 3 and r.faces.max() < r.n_vertices


def test_state_matches_file_and_known_split(results_dir):
    with load_results(results_dir) as r, h5py.File(results_dir / "displacement.h5") as f:
        for i in (1, 3):
            s = r.state(i)
            np.testing.assert_array_equal(s.u_nm, f["u_nm"][i])
            np.testing.assert_array_equal(s.sigma_nm, f["sigma_nm"][i])
            ok = s.covered
            assert not ok[uncovered(r.n_vertices)].any()
            # The synthetic field is i * (a n + b t) with t a unit tangent: closed-form split.
            np.testing.assert_allclose(s.normal_nm[ok], i * NORMAL_NM_PER_STATE, rtol=RTOL_F4)
            np.testing.assert_allclose(s.inplane_nm[ok], i * TANGENT_NM_PER_STATE, rtol=1e-4, atol=1e-3)
            np.testing.assert_allclose(s.abs_nm[ok], i * np.hypot(NORMAL_NM_PER_STATE, TANGENT_NM_PER_STATE), rtol=RTOL_F4)
            assert np.isnan(s.abs_nm[~ok]).all()
            assert s.time_s == f["time_s"][i] and s.iop_mmhg == f["iop_mmhg"][i]
        assert r.state(-1).index == r.n_states - 1
        with pytest.raises(IndexError, match="4 states"):
            r.state(4)


def test_state_strain_and_min_direction(results_dir):
    with load_results(results_dir) as r, h5py.File(results_dir / "strain.h5") as g:
        assert r.has_strain
        s = r.state(2)
        assert set(s.strain) == set(STRAIN_STATE_FIELDS) | {"direction_min"}
        for k in STRAIN_STATE_FIELDS:
            np.testing.assert_array_equal(s.strain[k], g[k][2])
        # min direction = n x max direction; the fixture's max direction is e1, so this is e2.
        ok = s.covered
        np.testing.assert_allclose(s.strain["direction_min"][ok], g["basis"][:, 1][ok], atol=1e-6)
        assert r.strain_basis.shape == (r.n_vertices, 2, 3)


def test_no_strain_file_gives_none(results_dir_no_strain):
    with load_results(results_dir_no_strain) as r:
        assert not r.has_strain and "strain" not in r.paths
        assert r.state(1).strain is None
        ds = r.to_xarray()
        assert "E" not in ds and "u_nm" in ds


def test_mean_curve_area_weighted(results_dir):
    with load_results(results_dir) as r:
        m = r.mean_curve()
        area = r.vertex_area_mm2
        cov = ~uncovered(r.n_vertices)
        np.testing.assert_allclose(m["mean_normal_nm"], np.arange(4) * NORMAL_NM_PER_STATE, rtol=RTOL_F4, atol=1e-4)
        np.testing.assert_allclose(m["std_normal_nm"], 0.0, atol=1e-3)  # a uniform field
        np.testing.assert_allclose(m["mean_sigma_nm"], np.sqrt(2.0**2 + 3.0**2 + 6.0**2), rtol=RTOL_F4)
        np.testing.assert_allclose(m["covered_area_mm2"][:3], area[cov].sum())
        last = cov.copy()
        last[0] = False  # vertex 0 loses its tuple in the last state
        np.testing.assert_allclose(m["covered_area_mm2"][3], area[last].sum())
        np.testing.assert_array_equal(m["iop_mmhg"], r.iop_mmhg)
        assert m["loading"].all()  # the fixture's pressure rises throughout
        # A region: only the vertices with x > 0.
        region = r.points_mm[:, 0] > 0
        mr = r.mean_curve(region)
        np.testing.assert_allclose(mr["covered_area_mm2"][1], area[cov & region].sum())
        with pytest.raises(ValueError, match="shape"):
            r.mean_curve(region[:-1])


def test_to_xarray_lazy_labelled(results_dir):
    r = load_results(results_dir)
    ds = r.to_xarray()
    assert ds["u_nm"].dims == ("state", "vertex", "component")
    assert list(ds["component"].values) == ["x", "y", "z"]
    assert ds["u_nm"].attrs["units"] == "nm" and ds["points_mm"].attrs["units"] == "mm"
    assert ds["iop_mmhg"].attrs["units"] == "mmHg"
    assert ds["E"].dims == ("state", "vertex", "strain_component")
    assert list(ds["principal_axis"].values) == ["max", "min"]
    with h5py.File(results_dir / "displacement.h5") as f:
        np.testing.assert_array_equal(ds["u_nm"].isel(state=2).values, f["u_nm"][2])
        np.testing.assert_array_equal(ds["sigma_nm"].isel(vertex=[3, 1, 7], component=2).values, f["sigma_nm"][...][:, [3, 1, 7], 2])
    np.testing.assert_array_equal(ds["iop_mmhg"].values, r.iop_mmhg)
    r.close()
    # The big variables were never read into memory: once the file is closed they cannot be.
    with pytest.raises(Espi3dError, match="after Results.close"):
        ds["u_nm"].isel(state=1).values


@pytest.mark.parametrize(
    "damage, message",
    [
        ("missing", "file not found"),
        ("garbage", "not a readable HDF5"),
        ("incomplete", "incomplete"),
        ("no_u", "missing dataset 'u_nm'"),
        ("bad_strain", "strain.h5: dataset 'E' has shape"),
    ],
)
def test_bad_files_one_line_error(tmp_path, results_dir, damage, message):
    d = tmp_path / "results"
    shutil.copytree(results_dir, d)
    disp = d / "displacement.h5"
    if damage == "missing":
        disp.unlink()
        (d / "experiment.toml").write_text("")
        target = d
    else:
        target = d
        if damage == "garbage":
            disp.write_bytes(b"not hdf5 at all")
        elif damage == "incomplete":
            with h5py.File(disp, "a") as f:
                f.attrs["complete"] = 0
        elif damage == "no_u":
            with h5py.File(disp, "a") as f:
                del f["u_nm"]
        elif damage == "bad_strain":
            with h5py.File(d / "strain.h5", "a") as f:
                del f["E"]
                f["E"] = np.zeros((4, 5, 3), np.float32)
    with pytest.raises(Espi3dError, match=message) as err:
        load_results(target)
    assert "\n" not in str(err.value)
    assert str(d) in str(err.value)


def test_not_an_experiment(tmp_path):
    with pytest.raises(Espi3dError, match="no displacement.h5"):
        load_results(tmp_path)
    with pytest.raises(Espi3dError, match="not found"):
        load_results(tmp_path / "nowhere")
