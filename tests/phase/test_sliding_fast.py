"""The real-time path of the stage (sliding mode, fused box, int16 maps): the code's range that
the fused kernel gathers as it writes a map, and its valid count, against the plain two-pass
coder and a direct count, on small frames."""

import math

import h5py
import numpy as np
import pytest

from espi3d.phase import PhaseConfig, kernels, mapstore, phase_camera
from espi3d.phase.synthetic import SpeckleSimulator

STEP = -math.pi / 2
H, W = 48, 96
REALTIME = dict(spin=False, window_choice=0.0, map_format="int16")


def _frames(S, rate, seed, decorrelation=None):
    yy, xx = np.mgrid[:H, :W].astype(np.float32)
    bump = np.exp(-((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / (2 * (0.3 * W) ** 2))
    truth = np.stack([s * rate * bump for s in range(S)]).astype(np.float32)
    return SpeckleSimulator((H, W), seed=seed, noise_grey=2.0).stack(truth, decorrelation=decorrelation)


def _fast_and_two_pass(tmp_path, monkeypatch, frames, **kw):
    """The stage as it runs (the kernel's range) and with the range discarded (every map coded
    by the two-pass quantise_map)."""
    cfg = PhaseConfig(**REALTIME, **kw)
    fast = phase_camera(frames, tmp_path / "fast" / "c.h5", cfg, camera="c", phase_step_rad=STEP)
    quantise = mapstore.quantise_map
    given = []

    def two_pass(phase, quantum_rad, bounds, out, key_range=None):
        given.append(key_range is not None)
        return quantise(phase, quantum_rad, bounds, out)

    monkeypatch.setattr(mapstore, "quantise_map", two_pass)
    slow = phase_camera(frames, tmp_path / "slow" / "c.h5", cfg, camera="c", phase_step_rad=STEP)
    monkeypatch.undo()
    # every map but the first (zero by definition, no kernel run) came with the kernel's range
    assert given[0] is False and all(given[1:]) and len(given) > 2
    return fast, slow


def _assert_same_files(a, b):
    with h5py.File(a) as fa, h5py.File(b) as fb:
        assert sorted(fa) == sorted(fb)
        for name in fa:
            x, y = fa[name][()], fb[name][()]
            assert x.dtype == y.dtype and x.shape == y.shape, name
            assert x.tobytes() == y.tobytes(), name  # bit for bit, NaN patterns included


def test_sliding_int16_with_the_kernels_range_is_bit_identical(tmp_path, monkeypatch):
    rho = np.ones(7)
    rho[3:] = 0.93  # the speckle renews: the reference is refreshed, its maps read back
    frames = _frames(S=7, rate=1.5, seed=3, decorrelation=rho)
    fast, slow = _fast_and_two_pass(tmp_path, monkeypatch, frames, mode="sliding", chunk_states=2)
    _assert_same_files(fast, slow)
    with h5py.File(fast) as f:
        assert len(f["refresh_states"]) >= 1
        assert f["phase_q"].shape[0] == 7 * 4 - 3


def test_classic_int16_with_the_kernels_range_is_bit_identical(tmp_path, monkeypatch):
    frames = _frames(S=6, rate=2.5, seed=4)
    fast, slow = _fast_and_two_pass(tmp_path, monkeypatch, frames, window=5)
    _assert_same_files(fast, slow)


def _row_keys(phase, r0):
    """The range the fused kernel gathers: every 4th row from r0, and every row."""
    bits = phase.view(np.int32)
    lo4, hi4 = lo1, hi1 = mapstore.KEY_EMPTY
    for i in range(phase.shape[0]):
        lo, hi = mapstore.key_range_row(bits[i], np.int32(mapstore.KEY_EMPTY[0]), np.int32(mapstore.KEY_EMPTY[1]))
        lo1, hi1 = min(lo1, lo), max(hi1, hi)
        if i >= r0 and (i - r0) % 4 == 0:
            lo4, hi4 = min(lo4, lo), max(hi4, hi)
    return np.array([lo4, hi4, lo1, hi1], np.int32)


def _maps():
    """Maps inside bounds (3, 40, 5, 90): ordinary, one whose unsampled row holds a value far
    beyond the sampled rows' range (the first code saturates: coded again), one with no valid
    pixel on the sampled rows, and one with none at all."""
    rng = np.random.default_rng(7)
    bounds = (3, 40, 5, 90)
    base = np.full((H, W), np.nan, np.float32)
    inside = np.s_[bounds[0]:bounds[1], bounds[2]:bounds[3]]
    ordinary = base.copy()
    ordinary[inside] = rng.normal(0, 3, (37, 85)).astype(np.float32)
    ordinary[inside][rng.random((37, 85)) < 0.2] = np.nan
    outlier = base.copy()
    outlier[inside] = rng.uniform(-1, 1, (37, 85)).astype(np.float32)
    outlier[bounds[0] + 1, 50] = 70.0  # 70 rad on a row the first estimate skips: 35000 steps of 2e-3
    unsampled = base.copy()
    unsampled[bounds[0] + 1::4, bounds[2]:bounds[3]] = 0.25
    return bounds, {"ordinary": ordinary, "outlier": outlier, "unsampled": unsampled, "empty": base.copy()}


@pytest.mark.parametrize("name", ["ordinary", "outlier", "unsampled", "empty"])
def test_quantise_with_a_key_range_codes_as_the_two_pass_coder(name):
    bounds, maps = _maps()
    phase = maps[name]
    a = np.full((H, W), mapstore.INVALID_Q, np.int16)
    b = a.copy()
    ref = mapstore.quantise_map(phase, 2e-3, bounds, a)
    got = mapstore.quantise_map(phase, 2e-3, bounds, b, key_range=_row_keys(phase, bounds[0]))
    assert got == ref
    np.testing.assert_array_equal(a, b)
    if name == "outlier":
        # coded again around the whole range (-1 .. 70 rad), not the sampled rows' (-1 .. 1)
        assert 30 < ref[0] < 40 and ref[1] == pytest.approx(2e-3)
        assert a.max() <= 32766 and a[bounds[0] + 1, 50] > 15000


def test_fused_kernel_gathers_the_range_keeps_alive_and_counts_exactly():
    from espi3d.phase.retrieval import step_weights

    frames = _frames(S=3, rate=2.0, seed=9)
    sat = 255.0
    w_re, w_im, w_a = step_weights(4, STEP, with_mean=True)
    X, Y, A = (np.empty((H, W), np.float32) for _ in range(3))
    flags = np.empty((H, W), np.uint8)
    kernels.state_phasor(frames[0], w_re, w_im, w_a, sat, 2.0, X, Y, A, flags)
    ok = (flags == 0).astype(np.uint8)
    alive = np.zeros((H, W), np.uint8)
    alive[5:41, 7:83] = ok[5:41, 7:83]  # the pixels followed: a box below the top rows
    prev, accum = np.zeros((H, W), np.float32), np.zeros((H, W), np.float32)
    op, om = np.empty((H, W), np.float32), np.empty((H, W), np.uint8)
    r0, r1, c0, c1 = kernels.mask_bounds(alive)
    sig = kernels.speckle_signature(frames[0], ok)
    for s in (1, 2):
        plain = [a.copy() for a in (alive, prev, accum, op, om)]
        keys = np.empty(4, np.int32)
        before = np.full((H, W), 7, np.uint8)
        res = kernels.fused_box_map(frames[s], w_re, w_im, X, Y, ok, sat, 2.0, 0.25, sig, 7, alive, prev, accum, op, om,
                                    1e-12, 0.5, 4, key_range=keys, key_row0=r0, alive_before=before)
        np.testing.assert_array_equal(before, plain[0])  # alive as it was (every row), for a refresh to undo
        assert res[4] == int(om.sum()) > 0.5 * alive.sum()  # the float32 count is exact
        bits = op.view(np.int32)
        assert tuple(keys[:2]) == mapstore._finite_range(bits, r0, r1, c0, c1, 4)
        assert tuple(keys[2:]) == mapstore._finite_range(bits, r0, r1, c0, c1, 1)
        # gathering the range changes nothing else
        no_keys = kernels.fused_box_map(frames[s], w_re, w_im, X, Y, ok, sat, 2.0, 0.25, sig, 7, *plain, 1e-12, 0.5, 4)
        assert no_keys == res
        for a, b in zip(plain, (alive, prev, accum, op, om)):
            assert a.tobytes() == b.tobytes()
    with pytest.raises(ValueError, match="key_range"):
        kernels.fused_box_map(frames[1], w_re, w_im, X, Y, ok, sat, 2.0, 0.25, sig, 7, alive, prev, accum, op, om,
                              1e-12, 0.5, 4, key_range=np.empty(4, np.int64))
