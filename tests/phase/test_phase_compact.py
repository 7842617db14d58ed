"""The int16 map format: rounding within half a step, readable by read_maps and by plain h5py,
and the same chain (refresh, resume, sliding) as the float32 format."""

import math

import h5py
import numpy as np
import pytest

from espi3d.phase import PhaseConfig, phase_camera
from espi3d.phase import mapstore
from espi3d.phase.synthetic import SpeckleSimulator

STEP = -math.pi / 2
H, W = 64, 128  # 16 KiB per int16 map: written by direct I/O where the file system allows


def _stack(S, rate, seed, decorrelation=None):
    yy, xx = np.mgrid[:H, :W].astype(np.float32)
    bump = np.exp(-((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / (2 * (0.3 * W) ** 2))
    truth = np.stack([s * rate * bump for s in range(S)]).astype(np.float32)
    return SpeckleSimulator((H, W), seed=seed, noise_grey=2.0).stack(truth, decorrelation=decorrelation)


def _pair(tmp_path, frames, **kw):
    a = phase_camera(frames, tmp_path / "f32" / "c.h5", PhaseConfig(**kw), camera="c", phase_step_rad=STEP)
    b = phase_camera(frames, tmp_path / "i16" / "c.h5", PhaseConfig(map_format="int16", **kw), camera="c",
                     phase_step_rad=STEP)
    return a, b


def _check_rounding(a, b, refreshed=False):
    with h5py.File(a) as fa, h5py.File(b) as fb:
        assert "phase_rad" not in fb and "mask" not in fb and fb["phase_q"].dtype == np.int16
        pa, ma = mapstore.read_maps(fa, 0, mapstore.map_shape(fa)[0])
        pb, mb = mapstore.read_maps(fb, 0, mapstore.map_shape(fb)[0])
        step = fb["map_quantum_rad"][:]
        noise = fb["noise_rad"][:].astype(np.float64)
        # plain h5py reads the same values: offset + code * step, -32768 where invalid
        q = fb["phase_q"][:]
        plain = np.where(q == -32768, np.nan, fb["map_offset_rad"][:][:, None, None] + q * step[:, None, None])
        np.testing.assert_allclose(plain, pb, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(ma, mb)  # the same valid pixels
    np.testing.assert_array_equal(mb.astype(bool), np.isfinite(pb))
    err = np.abs(np.where(ma != 0, pa - pb, 0)).max(axis=(1, 2))
    with h5py.File(b) as fb:
        refresh = fb["refresh_states"][:]
    # A refreshed reference continues from the stored map, so each refresh so far adds its
    # map's rounding: half a step per map in the chain (0.51 with the float32 arithmetic of the
    # code), plus the float32 rounding of a value
    # of up to |phase| ~ 40 rad (2.4e-6 rad).
    chain = np.array([0.51 * (step[m] + sum(step[r] for r in refresh if r < m)) for m in range(len(step))])
    assert not refreshed or len(refresh)
    assert np.all(err <= chain + 4e-6), (err, chain)
    assert err.max() > step.min() / 8  # really rounded (not stored at float precision)
    ok = np.isfinite(noise) & (noise > 0)
    assert np.all(step[ok] <= np.minimum(2e-3, noise[ok] / 20) * (1 + 1e-6))  # 1 / float32(1 / step)
    return pa, pb, step


def test_int16_maps_round_within_half_a_step_of_float32(tmp_path):
    frames = _stack(S=10, rate=2.0, seed=5)
    a, b = _pair(tmp_path, frames, chunk_states=3, window=5)
    _check_rounding(a, b)
    assert b.stat().st_size < 0.5 * a.stat().st_size


def test_int16_refresh_and_sliding_follow_the_float32_chain(tmp_path):
    rho = np.ones(16)
    rho[4:] = 0.95  # the speckle renews: the reference is refreshed from a stored map
    frames = _stack(S=16, rate=1.5, seed=2, decorrelation=rho)
    a, b = _pair(tmp_path / "classic", frames)
    with h5py.File(a) as fa, h5py.File(b) as fb:
        assert len(fa["refresh_states"]) >= 2
        np.testing.assert_array_equal(fa["refresh_states"][:], fb["refresh_states"][:])
    pa, pb, step = _check_rounding(a, b, refreshed=True)
    a, b = _pair(tmp_path / "sliding", frames[:6], mode="sliding")
    _check_rounding(a, b)


def test_int16_interrupted_run_resumes_to_the_same_bytes(tmp_path):
    frames = _stack(S=14, rate=1.0, seed=3)
    cfg = PhaseConfig(chunk_states=2, checkpoint_states=4, map_format="int16")
    full = phase_camera(frames, tmp_path / "full" / "c.h5", cfg, camera="c", phase_step_rad=STEP)
    out = tmp_path / "res" / "c.h5"

    class Stop(Exception):
        pass

    def stop_after(frac, msg):
        if frac > 0.6:
            raise Stop

    with pytest.raises(Stop):
        phase_camera(frames, out, cfg, camera="c", phase_step_rad=STEP, progress=stop_after)
    phase_camera(frames, out, cfg, camera="c", phase_step_rad=STEP)
    with h5py.File(full) as fa, h5py.File(out) as fb:
        for k in ("phase_q", "map_offset_rad", "map_quantum_rad", "noise_rad", "refresh_states"):
            np.testing.assert_array_equal(fa[k][:], fb[k][:], err_msg=k)


def test_quantise_map_widens_the_step_for_a_large_span():
    phase = np.linspace(-400, 400, H * W, dtype=np.float32).reshape(H, W)  # 800 rad: 2e-3 cannot span it
    phase[0, :5] = np.nan
    out = np.full((H, W), mapstore.INVALID_Q, np.int16)
    off, step = mapstore.quantise_map(phase, 2e-3, (0, H, 0, W), out)
    assert 2e-3 < step < 1.2 * 800 / 65532
    dec, mask = mapstore.decode_maps(out[None], [off], [step])
    assert (out[0, :5] == mapstore.INVALID_Q).all() and not mask[0, 0, :5].any()
    assert np.nanmax(np.abs(dec[0] - phase)) <= 0.51 * step + 1e-4
    with pytest.raises(ValueError):
        PhaseConfig(map_format="float16")


def test_quantise_map_codes_again_when_unsampled_rows_reach_beyond_the_range():
    rng = np.random.default_rng(0)
    phase = rng.normal(size=(H, W)).astype(np.float32)
    phase[1, 7] = 300.0  # a row the first, every-4th-row range does not see
    out = np.full((H, W), mapstore.INVALID_Q, np.int16)
    off, step = mapstore.quantise_map(phase, 2e-3, (0, H, 0, W), out)
    dec, _ = mapstore.decode_maps(out[None], [off], [step])
    assert step > 300 / 65532  # the whole range, not the sampled one
    assert np.abs(dec[0] - phase).max() <= 0.51 * step + 1e-4
