"""The fused one-pass box map (kernels.fused_box_map) against the unfused kernel chain."""

import math

import cv2
import h5py
import numpy as np
import pytest

from espi3d.phase import PhaseConfig, kernels, phase_camera
from espi3d.phase.stage import CameraRun
from espi3d.phase.filtering import estimate_noise, noise_from_sums
from espi3d.phase.retrieval import step_weights
from espi3d.phase.synthetic import SpeckleSimulator

STEP = -math.pi / 2


def _bump(h, w, peak):
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    return peak * np.exp(-((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / (2 * (0.3 * w) ** 2))


def _scene(h, w, n_steps, dtype=np.uint8, seed=0, n_states=4):
    """Speckle frames of a reference and a few loaded states, with a dark (no object) region,
    saturated speckles, a dead reference block and a reference invalid along the image edges."""
    step = STEP if n_steps == 4 else 2 * math.pi / n_steps
    obj = np.ones((h, w), bool)
    obj[h // 3:h // 3 + 9, w // 4:w // 4 + 13] = False  # no object light: no fringes
    grey = 40.0 if dtype == np.uint8 else 40.0 * 16
    sim = SpeckleSimulator((h, w), n_steps=n_steps, phase_step_rad=step, reference_grey=grey,
                           object_grey=grey * 0.6, noise_grey=1.5, object_mask=obj, dtype=dtype, seed=seed)
    stack = sim.stack(np.stack([_bump(h, w, 1.2 * s) for s in range(n_states)]))
    sat = float(np.iinfo(dtype).max)
    rng = np.random.default_rng(seed + 1)
    hot = rng.random((h, w)) < 0.01
    stack[1:, 0][:, hot] = np.iinfo(dtype).max  # saturated pixels in the loaded states
    w_re, w_im, w_a = step_weights(n_steps, step, with_mean=True)
    X = np.empty((h, w), np.float32)
    Y = np.empty_like(X)
    A = np.empty_like(X)
    flags = np.empty((h, w), np.uint8)
    kernels.state_phasor(stack[0], w_re, w_im, w_a, sat, 2.0, X, Y, A, flags)
    ok = ((flags == 0) & (np.hypot(X, Y) > 0.15 * A)).astype(np.uint8)
    ok[2 * h // 3:2 * h // 3 + 6, w // 2:w // 2 + 30] = 0  # dead block in the reference
    ok[:, :2] = 0
    ok[-1, :] = 0
    return stack, w_re, w_im, X, Y, ok, sat, kernels.speckle_signature(stack[0], ok), float(np.median(np.hypot(X, Y)))


def _old_chain(frames, wr, wi, X, Y, ok, sat, dark, wpow, sig, win, state, min_amp2, cmin, stride, cosines=(-2, -2)):
    """The unfused chain of the stage: difference planes, three box filters (and the smaller
    windows of the window choice), unwrap, noise."""
    alive, prev, accum, op, om = state
    h, w = X.shape
    Cre, Cim, Wt = (np.empty((h, w), np.float32) for _ in range(3))
    bad = np.empty((h, w), np.uint8)
    sw, sd, sc, sr = kernels.phasor_difference(frames, wr, wi, X, Y, ok, sat, dark, Cre, Cim, bad, wpow, Wt, sig)
    box = (lambda a: cv2.boxFilter(a, -1, (win, win), normalize=False, borderType=cv2.BORDER_CONSTANT))
    Fre, Fim, Fw = box(Cre), box(Cim), box(Wt)
    corr = vs = None
    if cosines[0] > -1.5:
        small = [cv2.boxFilter(a, -1, (win - dw,) * 2, normalize=False, borderType=cv2.BORDER_CONSTANT)
                 for dw in (2, 4) for a in (Cre, Cim)]
        vs = np.empty_like(Fre)
        corr = kernels.select_window(Fre, Fim, *small, *cosines, np.empty_like(Fre), vs, win)
    nv = kernels.unwrap_accumulate(Fre, Fim, np.zeros((h, w), np.uint8), alive, prev, accum, op, om, min_amp2, Fw, cmin,
                                   corr)
    s2, n = kernels.noise_samples(Cre, Cim, Fre, Fim, om, win + 2, stride, vs)
    sig_old = estimate_noise(Cre, Cim, Fre, Fim, om, window=win, method="box", stride=stride,
                             var_scale=vs) if n else float("nan")
    return (sw, sd, sc, sr, nv, s2, n), sig_old


def _state(ok):
    h, w = ok.shape
    return [ok.copy(), np.zeros((h, w), np.float32), np.zeros((h, w), np.float32), np.empty((h, w), np.float32),
            np.empty((h, w), np.uint8)]


def _compare(shape, n_steps, win, wpow, cmin, dtype, amp_frac, stride=4, seed=0, cosines=(-2.0, -2.0)):
    """Run both paths over the loaded states of a scene; return the fraction of mask pixels
    that differ (alive or output mask) over all maps."""
    h, w = shape
    stack, wr, wi, X, Y, ok, sat, sig, typ = _scene(h, w, n_steps, dtype, seed)
    min_amp2 = (amp_frac * typ) ** 2
    old, new = _state(ok), _state(ok)
    n_diff = 0
    for s in range(1, len(stack)):
        a, sig_old = _old_chain(stack[s], wr, wi, X, Y, ok, sat, 2.0, wpow, sig, win, old, min_amp2, cmin, stride,
                                cosines)
        b = kernels.fused_box_map(stack[s], wr, wi, X, Y, ok, sat, 2.0, wpow, sig, win, *new, min_amp2, cmin, stride,
                                  cosines)
        both = (old[4] != 0) & (new[4] != 0)
        n_diff += int(np.sum(old[4] != new[4])) + int(np.sum(old[0] != new[0]))
        assert both.sum() > 0.5 * ok.sum()
        # float32 box sums in another order than OpenCV's (double running sums): ~1e-7 rad
        for k in (3, 2, 1):  # phase, accum and prev, rad
            d = np.abs(new[k][both] - old[k][both])
            if cosines[0] > -1.5 and k == 3:
                # a pixel at a tie of a window-choice limit may choose the other window
                # (float32 sums in another order): rare, and off by a few limits
                assert np.mean(d > 1e-4) < 2e-3 and d.max() < 0.1, (k, np.mean(d > 1e-4), d.max())
            else:
                assert d.max() <= 1e-4, (k, d.max())
        assert np.all(np.isnan(new[3][new[4] == 0]))
        np.testing.assert_allclose(b[0], a[0], rtol=1e-5)  # sum of weights (float32 row sums)
        np.testing.assert_allclose(b[1:4], a[1:4], rtol=1e-6)  # speckle signature sums, same order
        assert abs(b[4] - a[4]) <= 1e-5 * h * w + 2  # n_valid: only threshold ties may differ
        if n_diff == 0:
            assert b[4] == a[4] and b[6] == a[6]
            np.testing.assert_allclose(b[5], a[5], rtol=1e-4)  # sum of squared noise samples, rad^2
        # the stage's noise estimate from the fused sums
        np.testing.assert_allclose(noise_from_sums(b[5], b[6], window=win, method="box"), sig_old, rtol=1e-3)
    return n_diff / (h * w * (len(stack) - 1))


@pytest.mark.parametrize("n_steps,win,wpow,dtype", [
    (4, 5, 0.25, np.uint8),   # the default configuration
    (4, 3, 1.0, np.uint8),    # generic window path
    (4, 7, 0.0, np.uint16),   # unit phasors, 16-bit frames
    (5, 5, 0.5, np.uint8),    # the N-step form
    (3, 9, 0.25, np.uint16),
])
def test_fused_map_matches_the_kernel_chain(n_steps, win, wpow, dtype):
    # odd sizes: the borders (zero padding) are not aligned to anything
    frac = _compare((61, 83), n_steps, win, wpow, cmin=0.5, dtype=dtype, amp_frac=1e-6, seed=n_steps + win)
    assert frac <= 1e-5 * 50  # a handful of pixels at exact coherence/amplitude ties at most


@pytest.mark.parametrize("win,cosines", [(7, (0.99999, 0.99995)), (5, (0.99998, -2.0)), (9, (0.999995, 0.99999))])
def test_fused_window_choice_matches_the_chain(win, cosines):
    # Limits this tight make many pixels take a smaller window: every branch is exercised.
    frac = _compare((61, 83), 4, win, 0.25, cmin=0.0, dtype=np.uint8, amp_frac=1e-6, seed=win, cosines=cosines)
    assert frac == 0
    stack, wr, wi, X, Y, ok, sat, sig, typ = _scene(61, 83, 4, np.uint8, win)
    maps = []
    for cs in (cosines, (-2.0, -2.0)):
        st = _state(ok)
        kernels.fused_box_map(stack[2], wr, wi, X, Y, ok, sat, 2.0, 0.25, sig, win, *st, 1e-12, 0.0, 4, cs)
        maps.append(st[3])
    both = np.isfinite(maps[0]) & np.isfinite(maps[1])
    assert np.mean(np.abs(maps[0] - maps[1])[both] > 1e-4) > 0.1  # the choice changed many pixels


def test_fused_map_masks_equal_without_threshold_ties():
    # No coherence test and a far amplitude threshold: no pixel sits near a threshold, so the
    # masks must be identical (and then so are n_valid and the noise sample counts).
    frac = _compare((64, 96), 4, 5, 0.25, cmin=0.0, dtype=np.uint8, amp_frac=1e-6, seed=7)
    assert frac == 0


def test_fused_map_on_a_full_size_row_has_few_tie_pixels():
    # 1280 px rows as on the rig; many pixels near the coherence threshold.
    frac = _compare((48, 1280), 4, 5, 0.25, cmin=0.5, dtype=np.uint8, amp_frac=1e-6, stride=8, seed=3)
    assert frac <= 1e-5


def test_fused_map_over_a_full_height_strip_does_not_drift():
    # 1024 rows as on the rig, the real-time 7 px window: the running vertical sums (restarted
    # every kernels.RUNNING_RESTART rows) stay at the chain's rounding to the last row.
    frac = _compare((1024, 40), 4, 7, 0.25, cmin=0.5, dtype=np.uint8, amp_frac=1e-6, stride=8, seed=5)
    assert frac <= 1e-5


def test_fused_map_rejects_bad_arguments():
    stack, wr, wi, X, Y, ok, sat, sig, _ = _scene(20, 24, 4)
    st = _state(ok)
    with pytest.raises(ValueError, match="odd"):
        kernels.fused_box_map(stack[1], wr, wi, X, Y, ok, sat, 2.0, 0.25, sig, 4, *st, 0.0, 0.5, 4)
    with pytest.raises(ValueError, match="weight_power"):
        kernels.fused_box_map(stack[1], wr, wi, X, Y, ok, sat, 2.0, 0.3, sig, 5, *st, 0.0, 0.5, 4)
    with pytest.raises(ValueError, match="shape"):
        kernels.fused_box_map(stack[1][:, :10], wr, wi, X, Y, ok, sat, 2.0, 0.25, sig, 5, *st, 0.0, 0.5, 4)


def _rig_stack(S=14, shape=(72, 100), seed=11):
    h, w = shape
    rho = np.ones(S)
    rho[5:] = 0.95  # speckle decorrelation: the reference is refreshed (one_map runs twice)
    sim = SpeckleSimulator(shape, seed=seed, noise_grey=2.0)
    return sim.stack(np.stack([_bump(h, w, 1.5 * s) for s in range(S)]).astype(np.float32), decorrelation=rho)


@pytest.mark.parametrize("mode", ["classic", "sliding"])
def test_phase_camera_fused_gives_the_same_file(tmp_path, mode):
    frames = _rig_stack(S=14 if mode == "classic" else 5)
    cfg = PhaseConfig(mode=mode, chunk_states=3, spin=False)  # the fused path runs without spin
    kw = dict(camera="c", phase_step_rad=STEP, phase_sign=-1, wavelength_nm=532.0)
    pf = phase_camera(frames, tmp_path / "fused" / "c.h5", cfg, **kw)
    po = CameraRun(frames, tmp_path / "old" / "c.h5", cfg, **kw, fused=False).run()
    with h5py.File(pf) as a, h5py.File(po) as b:
        assert sorted(a.keys()) == sorted(b.keys())
        assert dict(a.attrs) == dict(b.attrs)  # config_json, warnings, ... unchanged
        if mode == "classic":
            assert len(a["refresh_states"]) > 0  # the refresh path was exercised
        ma, mb = a["mask"][:], b["mask"][:]
        assert np.mean(ma != mb) <= 1e-5  # threshold ties only
        both = (ma != 0) & (mb != 0)
        d = np.abs(a["phase_rad"][:][both] - b["phase_rad"][:][both])
        # window-choice ties (a pixel at its limit; the sums differ in float32 order) only
        assert np.mean(d > 1e-4) <= 5e-4 and d.max() < 0.5, (np.mean(d > 1e-4), d.max())
        for k in ("modulation", "mean_intensity", "refresh_states", "reference_state", "time_s"):
            np.testing.assert_array_equal(a[k][:], b[k][:], err_msg=k)
        for k in ("correlation", "lost_fraction"):
            np.testing.assert_allclose(a[k][:], b[k][:], rtol=1e-4, atol=1e-6, err_msg=k)
        # a window-choice tie on one of the ~100 noise samples of these small maps moves the
        # estimate by a few percent (that sample leaves the kept ones and counts (7/5)^2 or
        # (7/3)^2); the kernel tests above compare the noise sums exactly
        np.testing.assert_allclose(a["noise_rad"][:], b["noise_rad"][:], rtol=0.1, atol=1e-6)
