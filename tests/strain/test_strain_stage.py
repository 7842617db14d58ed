"""The strain stage on a synthetic displacement.h5: schema, accuracy, resume, rigid-body invariance, errors."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import h5py
import numpy as np
import pytest

from espi3d.errors import StageError
from espi3d.results import ROUNDING, load_results
from espi3d.rig.specimens import Primitive, _grid_surface
from espi3d.strain import StrainConfig, run_strain
from espi3d.visibility import vertex_areas

R = 12.0  # mm, cap radius
N_STATES = 4
SIGMA_NM = np.array([3.0, 3.0, 1.0])


def _exp(root):
    """The experiment as the stage sees it: a root for the stage record and a results folder."""
    return SimpleNamespace(root=root, results_dir=root)


def _write_displacement(path, *, rigid=False, seed=0):
    prim = Primitive("sphere", (0.0, 0.0, -R, R, -R + R * math.cos(math.radians(20.0)), 1.0), 0, True)
    v, n, f = _grid_surface(prim, 0.15)
    rng = np.random.default_rng(seed)
    eps = np.linspace(0.0, 2e-4, N_STATES)  # inflation dR/R per state
    u = np.empty((N_STATES, len(v), 3))
    for s in range(N_STATES):
        u[s] = eps[s] * (v - [0.0, 0.0, -R]) * 1e6
        if rigid:  # a rigid drift growing with the state: 50 nm and 1e-5 rad per state
            ang = 1e-5 * s
            Q = np.array([[1, -ang, 0], [ang, 1, 0], [0, 0, 1.0]])
            u[s] = ((v + u[s] / 1e6) @ Q.T - v) * 1e6 + 50.0 * s
        u[s] += rng.normal(0, 1, v.shape) * SIGMA_NM
    u[:, :40] = np.nan  # never measured
    u[2, 100:110] = np.nan  # lost in one state
    with h5py.File(path, "w") as h:
        h["points_mm"] = v
        h["normals"] = n.astype(np.float32)
        h["faces"] = f.astype(np.int32)
        h["u_nm"] = u.astype(np.float32)
        h["sigma_nm"] = np.where(np.isfinite(u), np.broadcast_to(SIGMA_NM, u.shape), np.nan).astype(np.float32)
        h["tuple_size"] = np.full(len(v), 4, np.uint8)
        h["vertex_area_mm2"] = vertex_areas(v, f)
        h["time_s"] = np.arange(N_STATES, dtype=float)
        h["iop_mmhg"] = 5.0 + 5.0 * np.arange(N_STATES)
        h.attrs["complete"] = 1
    return v, eps


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    d = tmp_path_factory.mktemp("res")
    v, eps = _write_displacement(d / "displacement.h5")
    cfg = StrainConfig(gauge_mm=0.8, chunk_mb=0.5)  # small chunks: several chunks of states
    path = run_strain(_exp(d), d, cfg)
    return d, v, eps, cfg, path


def test_schema(results):
    d, v, eps, cfg, path = results
    n = len(v)
    with h5py.File(path, "r") as f:
        shapes = {k: (f[k].shape, f[k].dtype) for k in f}
        assert shapes["basis"] == ((n, 2, 3), np.float32)
        for k, tail in (("E", (3,)), ("E_sigma", (3,)), ("principal", (2,)), ("principal_sigma", (2,))):
            assert shapes[k] == ((N_STATES, n) + tail, np.float32), k
            # rounded and compressed with filters every HDF5 library has (no plugin)
            assert f[k].compression == "gzip" and f[k].shuffle and f[k].attrs["rounding"] in ("absolute", "relative")
        # functions of E and the basis are left to the results API
        for k in ("direction_max", "area_change", "equivalent", "max_shear"):
            assert k not in f, k
        assert shapes["n_gauge"] == ((n,), np.int32)
        assert shapes["time_s"][0] == (N_STATES,) and shapes["iop_mmhg"][1] == np.float64
        for a in ("gauge_mm", "rigid_body_removed", "units_json", "config_json", "version"):
            assert a in f.attrs, a
        assert int(f.attrs["complete"]) == 1 and float(f.attrs["gauge_mm"]) == 0.8
        assert "E" in json.loads(f.attrs["units_json"])
        b = f["basis"][...].astype(float)
        np.testing.assert_allclose(np.linalg.norm(np.cross(b[:, 0], b[:, 1]), axis=1), 1.0, atol=1e-6)
        # never-measured vertices get no strain; one lost in a single state keeps its gauge fit
        assert (f["n_gauge"][:40] == 0).all() and np.isnan(f["E"][-1][:40]).all()
        assert (f["n_gauge"][100:110] > 0).all() and np.isfinite(f["E"][2][100:110]).all()
    with load_results(d) as r:
        d_max = r.state(-1).strain["direction_max"].astype(float)
        ok = np.isfinite(d_max).all(axis=1)
        np.testing.assert_allclose(np.einsum("ni,ni->n", d_max[ok], np.cross(b[ok, 0], b[ok, 1])), 0.0, atol=1e-5)


def test_inflation_accuracy_and_sigma(results):
    d, v, eps, cfg, path = results
    with h5py.File(path, "r") as f:
        p = f["principal"][...].astype(float)
        ps = f["principal_sigma"][...].astype(float)
    with load_results(d) as r:
        dA = np.stack([r.state(s).strain["area_change"] for s in range(N_STATES)]).astype(float)
    inner = np.hypot(v[:, 0], v[:, 1]) < R * math.sin(math.radians(20.0)) - 1.0
    for s in range(1, N_STATES):
        e = eps[s] + eps[s] ** 2 / 2
        err = p[s][inner] - e
        # noise-only error: RMS within 1.5 x the propagated sigma (independent noise here)
        assert np.sqrt(np.nanmean(err**2)) < 1.5 * np.nanmedian(ps[s][inner]), s
        assert np.nanmedian(ps[s][inner]) < 0.1 * eps[-1]
        np.testing.assert_allclose(np.nanmedian(dA[s][inner]), (1 + eps[s]) ** 2 - 1, rtol=0.05)
    # state 0 has no deformation: zero up to the noise
    assert np.nanmax(np.abs(p[0][inner])) < 6 * np.nanmedian(ps[0][inner])


def test_skips_complete_output_and_overwrites(results):
    d, v, eps, cfg, path = results
    mtime = path.stat().st_mtime_ns
    assert (d / ".stages" / "strain.json").is_file()  # the record espi3d run reads
    assert run_strain(_exp(d), d, cfg) == path
    assert path.stat().st_mtime_ns == mtime
    # a different option is a different result: recomputed
    run_strain(_exp(d), d, StrainConfig(gauge_mm=0.9))
    with h5py.File(path, "r") as f:
        assert float(f.attrs["gauge_mm"]) == 0.9
    run_strain(_exp(d), d, cfg, overwrite=True)
    with h5py.File(path, "r") as f:
        assert float(f.attrs["gauge_mm"]) == 0.8


def test_adaptive_gauge_through_the_stage(tmp_path):
    # a uniform inflation: the smaller radii agree with the largest, which most vertices keep
    v, eps = _write_displacement(tmp_path / "displacement.h5")
    cfg = StrainConfig(gauge_mm=0.8, min_gauge_mm=0.4, ici_threshold=3.0, chunk_mb=0.5)
    path = run_strain(_exp(tmp_path), tmp_path, cfg)
    with h5py.File(path, "r") as f:
        radius = f["gauge_radius_mm"][...].astype(float)
        assert int(f.attrs["gauge_selection_state"]) == N_STATES - 1  # the largest mean |u|
        p = f["principal"][-1].astype(float)
    fitted = np.isfinite(radius)
    assert set(np.round(np.unique(radius[fitted]), 6)) <= set(np.round(cfg.radii_mm(), 6))
    assert np.mean(np.isclose(radius[fitted], 0.8)) > 0.7  # stored as float32
    inner = np.hypot(v[:, 0], v[:, 1]) < R * math.sin(math.radians(20.0)) - 1.0
    e = eps[-1] + eps[-1] ** 2 / 2
    assert abs(np.nanmedian(p[inner]) - e) < 0.05 * e


def test_rigid_body_removal_does_not_change_strain(tmp_path):
    _write_displacement(tmp_path / "displacement.h5", rigid=True)
    a = run_strain(_exp(tmp_path), tmp_path, StrainConfig(gauge_mm=0.8))
    with h5py.File(a, "r") as f:
        E0 = f["E"][...]
    b = run_strain(_exp(tmp_path), tmp_path, StrainConfig(gauge_mm=0.8, remove_rigid_body=True))
    with h5py.File(b, "r") as f:
        E1 = f["E"][...]
        assert int(f.attrs["rigid_body_removed"]) == 1
    # float64 rounding differences (~1e-11) can move a value across a rounding boundary: one quantum
    np.testing.assert_allclose(E1, E0, atol=ROUNDING["E"][1] + 1e-10, equal_nan=True)


def test_errors(tmp_path):
    with pytest.raises(StageError, match="no displacement.h5"):
        run_strain(_exp(tmp_path), tmp_path)
    with h5py.File(tmp_path / "displacement.h5", "w") as h:
        h["points_mm"] = np.zeros((3, 3))
    with pytest.raises(StageError, match="missing dataset"):
        run_strain(_exp(tmp_path), tmp_path)
    _write_displacement(tmp_path / "displacement.h5")
    with h5py.File(tmp_path / "displacement.h5", "a") as h:
        h.attrs["complete"] = 0
    with pytest.raises(StageError, match="incomplete"):
        run_strain(_exp(tmp_path), tmp_path)
    with pytest.raises(ValueError, match="gauge_mm"):
        StrainConfig(gauge_mm=0.0)


def test_cli_registers():
    from espi3d.cli import build_parser
    from espi3d.options import from_args

    a = build_parser().parse_args(["strain", "EXP", "--gauge-mm", "0.7", "--json", "--overwrite"])
    assert from_args(StrainConfig, a).gauge_mm == 0.7 and a.json and a.overwrite and a.out is None
    assert callable(a.func)


def _stored(path):
    with h5py.File(path, "r") as f:
        data = {k: f[k][...] for k in f}
        attrs = {k: f.attrs[k] for k in ("rigid_body_json", "n_support", "support_spacing_mm") if k in f.attrs}
    return data, attrs


@pytest.mark.parametrize("chunk_mb", [0.01, 256.0])
def test_blocks_of_vertices_give_identical_files(tmp_path, chunk_mb):
    # rigid-body removal on: the blocks' support displacement must be each state's corrected one
    _write_displacement(tmp_path / "displacement.h5", rigid=True)
    whole = _stored(run_strain(_exp(tmp_path), tmp_path, StrainConfig(gauge_mm=0.8, remove_rigid_body=True,
                                                                     block_vertices=10**9)))
    # 4 blocks of 700 vertices; chunk_mb 0.01 reads the support again for every block and state
    # chunk, 256 reads it once for all
    blocked = _stored(run_strain(_exp(tmp_path), tmp_path, StrainConfig(gauge_mm=0.8, remove_rigid_body=True,
                                                                       block_vertices=700, chunk_mb=chunk_mb),
                                 overwrite=True))
    assert len(whole[0]["basis"]) > 2 * 700
    assert whole[1] == blocked[1]
    assert sorted(whole[0]) == sorted(blocked[0])
    for k, a in whole[0].items():
        assert a.dtype == blocked[0][k].dtype and np.array_equal(a, blocked[0][k], equal_nan=True), k


def test_stored_strain_within_the_stated_rounding_of_the_unrounded_fit(results):
    import dataclasses
    import math

    from espi3d.results import rounding_bound
    from espi3d.strain.core import (add_smoothing_bias, build_gauge_operator, correlation_factor, gauge_strain,
                                    gauge_support, half_gauge_support)

    d, v, eps, cfg, path = results
    with h5py.File(d / "displacement.h5", "r") as f:
        pts, normals = f["points_mm"][...], f["normals"][...].astype(float)
        u, sg = f["u_nm"][...].astype(float), f["sigma_nm"][...].astype(float)
    measured = np.isfinite(u).all(axis=2)
    masks = dict(support_mask=measured.all(axis=0), centre_mask=measured.any(axis=0))
    plan = gauge_support(pts, cfg.gauge_mm, target_points=cfg.target_points, **masks)
    opts = dict(target_points=cfg.target_points, min_points=cfg.min_points,
                max_normal_angle_deg=cfg.max_normal_angle_deg, min_isotropy=cfg.min_isotropy,
                height_term=cfg.height_term, **masks)
    with h5py.File(path, "r") as f:
        ell = float(f.attrs["noise_correlation_mm"])
        assert int(f.attrs["bias_checked"]) == int(cfg.bias_check)
    # the stored sigma: correlated errors and the half-gauge's smoothing check (the stage's path)
    op = build_gauge_operator(pts, normals, cfg.gauge_mm, plan=plan, **opts)
    op = dataclasses.replace(op, variance_factor=correlation_factor(op, pts, ell))
    op_half = build_gauge_operator(pts, normals, cfg.gauge_mm / math.sqrt(2.0), plan=half_gauge_support(plan), **opts)
    op_half = dataclasses.replace(op_half, variance_factor=correlation_factor(op_half, pts, ell))
    with h5py.File(path, "r") as f:
        for s in range(N_STATES):
            ref = gauge_strain(op, u[s], sg[s])
            if cfg.bias_check:
                ref = add_smoothing_bias(ref, gauge_strain(op_half, u[s], sg[s]), op.basis, op_half.basis,
                                         z=cfg.bias_z)
            for name in ("E", "E_sigma", "principal", "principal_sigma"):
                want = ref[name].astype(np.float32)
                got = f[name][s]
                assert np.array_equal(np.isnan(got), np.isnan(want)), name
                ok = np.isfinite(want)
                diff = np.abs(got[ok].astype(float) - want[ok])
                assert (diff <= rounding_bound(want[ok], name)).all(), (name, s, diff.max())
                assert diff.max() > 0  # rounded at all: the low bits are cleared
