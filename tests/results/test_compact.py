"""Compact results: the rounding of every stored per-state field is within its stated bound, and
the files use only filters every HDF5 library has (shuffle, deflate)."""

from __future__ import annotations

import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from results_synth import make_results

from espi3d import results as R
from espi3d.results import ROUNDING, derive_strain, load_results, round_for_storage, rounding_bound

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "matching"))


def _values(rng, n=20000):
    """Displacement-like, strain-like and awkward values: both signs, zeros, tiny, NaN and inf."""
    x = np.concatenate([rng.normal(0, 300.0, n), rng.normal(0, 3e-4, n), 10.0 ** rng.uniform(-40, 6, n),
                        [0.0, -0.0, np.nan, np.inf, -np.inf, 3.4e38, 1e-45]])
    return x * np.where(rng.random(len(x)) < 0.5, -1, 1)


@pytest.mark.parametrize("name", sorted(ROUNDING))
def test_rounding_within_the_stated_bound_and_clears_low_bits(name):
    x32 = _values(np.random.default_rng(3)).astype(np.float32)
    q = round_for_storage(x32, name)
    assert q.dtype == np.float32 and q.shape == x32.shape
    fin = np.isfinite(x32)
    np.testing.assert_array_equal(q[~fin], x32[~fin])  # NaN (no tuple) and inf are kept
    diff = np.abs(q[fin].astype(np.float64) - x32[fin])
    assert (diff <= rounding_bound(x32[fin], name)).all(), diff.max()
    kind, amount = ROUNDING[name]
    if kind == "absolute":
        k = q[fin].astype(np.float64) / amount
        assert np.array_equal(k, np.rint(k))  # multiples of the quantum
    else:
        low = np.uint32((1 << (23 - amount)) - 1)
        below_max = fin & (np.abs(x32) < 3e38)  # next to the float32 maximum a value is kept unrounded
        assert not np.any(q[below_max].view(np.uint32) & low)  # mantissa bits below the kept ones are 0
    assert np.count_nonzero(diff) > 0.5 * diff.size  # rounding happened: the test can fail
    # idempotent: a stage's rounded output passes through an export unchanged
    np.testing.assert_array_equal(round_for_storage(q, name), q)


def test_compact_dataset_opens_with_plain_h5py(tmp_path):
    rng = np.random.default_rng(0)
    u = rng.normal(0, 200, (3, 5000, 3)).astype(np.float32)
    with h5py.File(tmp_path / "x.h5", "w") as f:
        ds = R.create_compact(f, "u_nm", u.shape, (1, 4096, 3))
        ds[...] = round_for_storage(u, "u_nm")
    with h5py.File(tmp_path / "unrounded.h5", "w") as f:
        f.create_dataset("u_nm", data=u, chunks=(1, 4096, 3), shuffle=True, compression="gzip", compression_opts=R.GZIP_LEVEL)
    with h5py.File(tmp_path / "x.h5", "r") as f:
        ds = f["u_nm"]
        # only the filters built into every HDF5 library: MATLAB, ParaView, h5py need no plugin
        assert set(ds._filters) == {"shuffle", "gzip"} and ds.chunks == (1, 4096, 3)
        assert ds.attrs["rounding"] == "absolute" and ds.attrs["quantum"] == 2.0**-7
        assert np.abs(ds[...] - u).max() <= ds.attrs["max_rounding_error"]
    # the rounding is what makes it compact: white noise of 200 nm (the worst case: no
    # smoothness for deflate to use) packs 15 % smaller than unrounded, to under 75 % of float32
    size = (tmp_path / "x.h5").stat().st_size
    assert size < 0.85 * (tmp_path / "unrounded.h5").stat().st_size and size < 0.75 * u.nbytes


def test_api_derives_the_fields_strain_h5_leaves_out(tmp_path):
    compact = make_results(tmp_path / "a", derived_strain=False)
    with load_results(compact) as r, h5py.File(compact / "strain.h5") as g:
        assert "direction_max" not in g and r.has_strain
        s = r.state(2)
        want = derive_strain(g["E"][2], g["basis"][...])
        for name in R.DERIVED_STRAIN_FIELDS:
            np.testing.assert_array_equal(s.strain[name], want[name])
            np.testing.assert_array_equal(r.read_state_field(name, 2, slice(3, 20)), want[name][3:20])
        np.testing.assert_allclose(s.strain["direction_min"], np.cross(r.normals, want["direction_max"]), atol=1e-6)
        ds = r.to_xarray()
        np.testing.assert_array_equal(ds["area_change"].isel(state=2).values, want["area_change"])
        np.testing.assert_array_equal(ds["direction_max"].isel(state=[1, 2], vertex=[4, 7, 9]).values,
                                      np.stack([derive_strain(g["E"][k], g["basis"][...])["direction_max"][[4, 7, 9]]
                                                for k in (1, 2)]))
        # the E of the fixture has E11 > E22 and small E12: the max direction lies near e1
        ok = np.isfinite(want["direction_max"]).all(axis=1)
        assert np.all(np.abs(np.einsum("ij,ij->i", want["direction_max"][ok], g["basis"][:, 0][ok])) > 0.95)


@pytest.mark.slow
def test_displacement_stage_stores_float32_within_the_stated_rounding(tmp_path, monkeypatch):
    """The same small run with today's plain float32 and with the rounding: differences within the bound."""
    from matching_scene import make_scene, write_stage_inputs

    from espi3d.displacement import run_displacement

    scene = make_scene(n_states=3, n_rings=24)
    plain = write_stage_inputs(scene, tmp_path / "plain")
    with monkeypatch.context() as m:
        m.setattr(R, "round_for_storage", lambda v, name: np.asarray(v, dtype=np.float32))
        p_plain = run_displacement(plain, plain.results_dir)
    rounded = write_stage_inputs(scene, tmp_path / "rounded")
    p_round = run_displacement(rounded, rounded.results_dir)
    with h5py.File(p_plain) as a, h5py.File(p_round) as b:
        for name in ("u_nm", "sigma_nm", "residual_chi2"):
            x, y = a[name][...], b[name][...]
            assert set(b[name]._filters) == {"shuffle", "gzip"} and b[name].chunks[0] == 1
            assert np.array_equal(np.isnan(x), np.isnan(y)), name
            ok = np.isfinite(x)
            diff = np.abs(y[ok].astype(np.float64) - x[ok])
            assert (diff <= rounding_bound(x[ok], name)).all(), (name, diff.max())
            assert diff.max() > 0, name
            assert float(b[name].attrs["max_rounding_error"]) == float(rounding_bound(1.0, name))
