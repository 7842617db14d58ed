"""The strain stage's fused path: the same numbers, bit for bit, as the per-state reference computation."""

from __future__ import annotations

import dataclasses
import math
from types import SimpleNamespace

import h5py
import numpy as np
import pytest

from espi3d.results import STORED_STRAIN_FIELDS, round_for_storage
from espi3d.rig.specimens import Primitive, _grid_surface
from espi3d.strain import StrainConfig, run_strain
from espi3d.strain.core import (_gram, add_smoothing_bias, build_gauge_operator, correlation_factor, gauge_strain,
                                gauge_strain_states, gauge_support, half_gauge_support)

R = 12.0  # mm, cap radius
N_STATES = 5


def _cap(seed=0):
    """A 20 deg spherical cap (0.15 mm grid) inflating by 1e-4 per state, noise 3/3/1 nm, holes."""
    prim = Primitive("sphere", (0.0, 0.0, -R, R, -R + R * math.cos(math.radians(20.0)), 1.0), 0, True)
    v, n, f = _grid_surface(prim, 0.15)
    rng = np.random.default_rng(seed)
    sg = np.array([3.0, 3.0, 1.0]) * rng.uniform(0.8, 1.5, (N_STATES, len(v), 1))
    u = np.stack([1e-4 * s * (v - [0.0, 0.0, -R]) * 1e6 for s in range(N_STATES)]) + rng.normal(0, 1, sg.shape) * sg
    # a bump in the last state: the half gauge disagrees there (the smoothing bias is added)
    u[-1] += 400.0 * np.exp(-np.sum((v[:, :2] - [1.0, 0.5]) ** 2, axis=1) / 0.3**2)[:, None] * [0.3, 0.2, 1.0]
    u[:, :40] = np.nan
    return v, n, f, u.astype(np.float32), sg.astype(np.float32)


@pytest.fixture(scope="module")
def operators():
    v, n, f, u, sg = _cap()
    measured = np.isfinite(u).all(axis=2)
    masks = dict(support_mask=measured.all(axis=0), centre_mask=measured.any(axis=0))
    plan = gauge_support(v, 0.8, target_points=64, **masks)
    cols = np.arange(len(plan.support))
    op = build_gauge_operator(v, n, 0.8, plan=plan, **masks)
    op = dataclasses.replace(op, support=cols, variance_factor=correlation_factor(op, v, 0.3))
    half = build_gauge_operator(v, n, 0.8 / math.sqrt(2.0), plan=half_gauge_support(plan), **masks)
    half = dataclasses.replace(half, support=cols, variance_factor=correlation_factor(half, v, 0.3))
    return op, half, u[:, plan.support].astype(np.float64), sg[:, plan.support].astype(np.float64)


def _same(a, b):
    return a.shape == b.shape and np.array_equal(a, b, equal_nan=True)


@pytest.mark.parametrize("with_half", [False, True])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_fused_states_equal_the_per_state_fit_bit_for_bit(operators, with_half, dtype):
    op, half, u, sg = operators
    # states on the last axis, as the stage stores them
    new = gauge_strain_states(op, u.transpose(1, 2, 0).astype(dtype), sg.transpose(1, 2, 0).astype(dtype),
                              half if with_half else None, z=2.0)
    n_bias = 0
    for s in range(N_STATES):
        ref = gauge_strain(op, u[s].astype(dtype), sg[s].astype(dtype))
        if with_half:
            plain = ref
            ref = add_smoothing_bias(ref, gauge_strain(half, u[s].astype(dtype), sg[s].astype(dtype)), op.basis,
                                     half.basis, z=2.0)
            n_bias += int(np.sum(ref["E_sigma"] != plain["E_sigma"]))
        for name in STORED_STRAIN_FIELDS:
            assert _same(new[name][s], ref[name]), (name, s)  # float64, unrounded
    assert np.isnan(new["E"][:, :40]).all() and np.isfinite(new["E"][:, 200:]).any()
    if with_half:
        assert n_bias > 0  # the bias branch was taken somewhere


def test_fused_states_in_float32_are_the_float64_rounded(operators):
    op, half, u, sg = operators
    args = (op, u.transpose(1, 2, 0), sg.transpose(1, 2, 0), half)
    a, b = gauge_strain_states(*args), gauge_strain_states(*args, dtype=np.float32)
    for name in STORED_STRAIN_FIELDS:
        assert b[name].dtype == np.float32 and _same(a[name].astype(np.float32), b[name]), name


def test_fused_states_without_variance_factor(operators):
    op, half, u, sg = operators
    plain = dataclasses.replace(op, variance_factor=None)
    new = gauge_strain_states(plain, u.transpose(1, 2, 0), sg.transpose(1, 2, 0))
    ref = gauge_strain(plain, u[2], sg[2])
    for name in STORED_STRAIN_FIELDS:
        assert _same(new[name][2], ref[name]), name


@pytest.mark.parametrize("k", [0, 1, 5, 8, 63, 128, 129, 300, 1100])
def test_gram_is_numpys_pairwise_sum(k):
    rng = np.random.default_rng(k)
    X = rng.normal(size=(50, k, 4))
    w = np.where(rng.random((50, k)) < 0.3, 0.0, rng.random((50, k)))
    wX = X * w[..., None]
    G = _gram(X, w)
    for i in range(4):
        for j in range(i, 4):  # the upper triangle is summed, the lower one mirrors it
            assert np.array_equal(G[:, i, j], np.sum(wX[..., i] * X[..., j], axis=1)), (i, j)
            assert np.array_equal(G[:, j, i], G[:, i, j])


def _write_displacement(path):
    v, n, f, u, sg = _cap(seed=1)
    with h5py.File(path, "w") as h:
        h["points_mm"] = v
        h["normals"] = n.astype(np.float32)
        h["faces"] = f.astype(np.int32)
        h["u_nm"] = u
        h["sigma_nm"] = np.where(np.isfinite(u), sg, np.nan).astype(np.float32)
        h["tuple_size"] = np.full(len(v), 4, np.uint8)
        h["time_s"] = np.arange(N_STATES, dtype=float)
        h["iop_mmhg"] = 5.0 + 5.0 * np.arange(N_STATES)
        h.attrs["complete"] = 1
    return v, n, u, sg


def _stored(path):
    with h5py.File(path, "r") as f:
        return {k: f[k][...] for k in f}


def test_stage_equals_the_per_state_reference_at_any_block_and_chunk(tmp_path, monkeypatch):
    import espi3d.strain.stage as stage

    in_file = []
    close = stage._SupportStore.close
    monkeypatch.setattr(stage._SupportStore, "close", lambda self: (in_file.append(self._file is not None),
                                                                   close(self))[1])
    v, n, u, sg = _write_displacement(tmp_path / "displacement.h5")
    exp = SimpleNamespace(root=tmp_path, results_dir=tmp_path)
    base = dict(gauge_mm=0.8, noise_correlation_mm=0.3)
    # whole chunks written directly (one block), h5py's own writes (blocks of 500 rows, less than a
    # chunk), and the support states held in a temporary file (chunk_mb too small for memory)
    runs = [dict(block_vertices=10**9), dict(block_vertices=500, chunk_mb=1.0), dict(chunk_mb=0.05)]
    files = []
    for extra in runs:
        run_strain(exp, tmp_path, StrainConfig(**base, **extra), overwrite=True)
        files.append(_stored(tmp_path / "strain.h5"))
    assert in_file == [False, False, True]  # the last run's support states went through a file
    assert not [p.name for p in tmp_path.iterdir() if p.name.startswith(".strain")]  # nothing left behind
    for other in files[1:]:
        assert sorted(other) == sorted(files[0])
        for k in files[0]:
            assert files[0][k].dtype == other[k].dtype and _same(files[0][k], other[k]), k
    # the per-state reference computation, rounded as the stage rounds
    measured = np.isfinite(u).all(axis=2)
    masks = dict(support_mask=measured.all(axis=0), centre_mask=measured.any(axis=0))
    plan = gauge_support(v, 0.8, target_points=64, **masks)
    op = build_gauge_operator(v, n.astype(np.float32).astype(float), 0.8, plan=plan, **masks)
    op = dataclasses.replace(op, variance_factor=correlation_factor(op, v, 0.3))
    half = build_gauge_operator(v, n.astype(np.float32).astype(float), 0.8 / math.sqrt(2.0),
                                plan=half_gauge_support(plan), **masks)
    half = dataclasses.replace(half, variance_factor=correlation_factor(half, v, 0.3))
    for s in range(N_STATES):
        us, ss = u[s].astype(float), sg[s].astype(float)
        ref = add_smoothing_bias(gauge_strain(op, us, ss), gauge_strain(half, us, ss), op.basis, half.basis, z=2.0)
        for name in STORED_STRAIN_FIELDS:
            assert _same(files[0][name][s], round_for_storage(ref[name], name)), (name, s)


@pytest.mark.parametrize("n_s, block, chunk_mb", [(2250, 65536, 256.0), (60, 65536, 256.0), (7, 500, 0.01),
                                                  (120, 1000, 1e4)])
def test_state_batches_are_bounded_by_chunk_mb_not_by_the_states(n_s, block, chunk_mb):
    from espi3d.strain.stage import _state_batches

    batches = _state_batches(n_s, block, chunk_mb)
    assert batches[0][0] == 0 and batches[-1][1] == n_s
    assert all(a[1] == b[0] for a, b in zip(batches, batches[1:]))  # every state once, in order
    sizes = [b - a for a, b in batches]
    # a batch's float32 results (10 values per row) within a quarter of chunk_mb, or one state
    assert max(sizes) <= 32 and (max(sizes) == 1 or max(sizes) * block * 40 <= chunk_mb * 1e6 / 4)
    assert max(sizes) - min(sizes) <= max(sizes) // 2 + 1  # no sliver at the end
