"""CSV and MATLAB exports read back with NumPy/SciPy: shapes, axis order and values."""

import h5py
import numpy as np
import scipy.io

from espi3d.results import load_results, round_for_storage


def read_csv(path):
    with open(path) as fh:
        lines = [ln for ln in fh if not ln.startswith("#")]
    names = lines[0].strip().split(",")
    data = np.loadtxt(lines[1:], delimiter=",", ndmin=2)
    return {n: data[:, k] for k, n in enumerate(names)}


def test_state_csv_rows_are_covered_vertices(exported):
    results, out = exported
    assert sorted(p.name for p in (out / "csv").iterdir()) == ["means.csv", "state_001.csv", "state_003.csv"]
    with h5py.File(results / "displacement.h5") as f:
        u = f["u_nm"][3]
        t = read_csv(out / "csv" / "state_003.csv")
        covered = np.flatnonzero(np.isfinite(u).all(axis=1))
        # Written in blocks of 7 rows (the fixture's csv_chunk_rows): all rows, in vertex order.
        np.testing.assert_array_equal(t["vertex"], covered)
        np.testing.assert_allclose(np.column_stack([t["u_nm"], t["v_nm"], t["w_nm"]]), u[covered], atol=5e-4)  # %.3f
        np.testing.assert_allclose(t["x_mm"], f["points_mm"][:, 0][covered], atol=5e-6)  # %.5f
        np.testing.assert_allclose(t["abs_nm"], np.linalg.norm(u[covered], axis=1), atol=1e-3)
        np.testing.assert_array_equal(t["tuple_size"], f["tuple_size"][...][covered])
    with h5py.File(results / "strain.h5") as g:
        np.testing.assert_allclose(t["E_max"], g["principal"][3, covered, 0], rtol=1e-6)


def test_means_csv_is_the_mean_curve(exported):
    results, out = exported
    t = read_csv(out / "csv" / "means.csv")
    with load_results(results) as r:
        m = r.mean_curve()
    np.testing.assert_array_equal(t["state"], np.arange(4))
    np.testing.assert_allclose(t["iop_mmhg"], m["iop_mmhg"])
    for key in ("mean_abs_nm", "mean_normal_nm", "std_normal_nm", "mean_sigma_nm"):
        np.testing.assert_allclose(t[key], m[key], atol=5e-5)  # %.4f
    assert (t["loading"] == 1).all()


def test_matlab_order_and_values(exported):
    results, out = exported
    (mat,) = list((out / "matlab").iterdir())
    m = scipy.io.loadmat(mat)
    with h5py.File(results / "displacement.h5") as f, h5py.File(results / "strain.h5") as g:
        s, n, _ = f["u_nm"].shape
        assert m["u_nm"].shape == (n, 3, s) and m["sigma_nm"].shape == (n, 3, s)
        assert m["abs_nm"].shape == (n, s) and m["iop_mmhg"].shape == (s, 1)
        assert m["principal"].shape == (n, 2, s) and m["area_change"].shape == (n, s)
        for i in range(s):
            # rounded as the results are (the stages' files pass through unchanged: the rounding is idempotent)
            np.testing.assert_array_equal(m["u_nm"][:, :, i], round_for_storage(f["u_nm"][i], "u_nm"))
            np.testing.assert_array_equal(m["E"][:, :, i], round_for_storage(g["E"][i], "E"))
        np.testing.assert_array_equal(m["faces"], f["faces"][...] + 1)  # MATLAB indexes from 1
        np.testing.assert_array_equal(m["points_mm"], f["points_mm"][...])
    readme = str(m["README"][0])
    assert "N x 3 x S" in readme and "nm" in readme and "faces 1-based" in readme
    assert str(m["camera_names"][0]) == "cam1,cam2,cam3,cam4"


def test_matlab_v73_when_large(exported, tmp_path):
    """Above the v5 size limit the file is MAT v7.3: HDF5 behind MATLAB's header, axes reversed."""
    import h5py

    from espi3d.export.tables import write_matlab

    results, _ = exported
    with load_results(results) as r:
        path = write_matlab(r, tmp_path / "big.mat", v5_max_bytes=0)
        s, n = r.n_states, r.n_vertices
    head = path.read_bytes()[:128]
    assert head.startswith(b"MATLAB 7.3 MAT-file") and head[124:128] == b"\x00\x02IM"
    with h5py.File(path) as m, h5py.File(results / "displacement.h5") as f:
        # MATLAB shows an HDF5 dataset with its axes reversed: (S, 3, N) here is N x 3 x S there.
        assert m["u_nm"].shape == (s, 3, n) and m["u_nm"].attrs["MATLAB_class"] == b"single"
        assert set(m["u_nm"]._filters) == {"shuffle", "gzip"}  # filters MATLAB's own v7.3 files use
        for i in range(s):
            np.testing.assert_array_equal(m["u_nm"][i].T, round_for_storage(f["u_nm"][i], "u_nm"))
        np.testing.assert_array_equal(m["faces"][...].T, f["faces"][...] + 1)
        assert m["iop_mmhg"].shape == (1, s) and m["iop_mmhg"].attrs["MATLAB_class"] == b"double"
        readme = m["README"][...].ravel().astype("<u2").tobytes().decode("utf-16-le")
        assert readme.startswith("espi3d results, MAT v7.3") and m["README"].attrs["MATLAB_class"] == b"char"
