"""Wrap-respecting filters (box/gauss sin-cos, repeated, WFF) and the residual-noise estimate."""

import math

import numpy as np
import pytest

from espi3d.phase import complex_difference, estimate_noise, filter_phase, filter_phasor, residues, retrieve, wrap
from espi3d.phase.synthetic import SpeckleSimulator

STEP = -math.pi / 2


def _speckle_pair(shape=(192, 224), seed=0, noise=2.0, fringes=3.0):
    """Complex difference of a speckle state pair whose phase change wraps several times."""
    h, w = shape
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    truth = fringes * 2 * np.pi * (((xx - w / 2) / w) ** 2 + ((yy - h / 2) / h) ** 2)  # rad
    sim = SpeckleSimulator(shape, seed=seed, noise_grey=noise)
    ref = retrieve(sim.frames(np.zeros(shape)), STEP)
    re, im, bad = complex_difference(sim.frames(truth), ref, STEP)
    return truth, re, im, bad


def _err(re, im, truth, border=8):
    e = wrap(np.arctan2(im, re) - truth)
    return e[border:-border, border:-border]


@pytest.mark.parametrize("method,window,passes", [("box", 5, 1), ("box", 5, 2), ("gauss", 7, 1), ("wff", 32, 1)])
def test_filter_lowers_phase_error_and_residues(method, window, passes):
    truth, re, im, _ = _speckle_pair(noise=10.0)  # heavy camera noise: many residues
    raw = _err(re, im, truth)
    fr, fi = filter_phasor(re, im, method=method, window=window, passes=passes)
    filt = _err(fr, fi, truth)
    rms_raw = np.sqrt(np.mean(raw**2))
    rms_f = np.sqrt(np.mean(filt**2))
    # Raw speckle phase: dark speckles give errors of order 1 rad; a window of ~10 speckles
    # averages them down by well over 3x.
    assert rms_f < rms_raw / 3, (rms_raw, rms_f)
    n_raw = np.abs(residues(np.arctan2(im, re))).sum()
    n_f = np.abs(residues(np.arctan2(fi, fr))[8:-8, 8:-8]).sum()
    assert n_raw > 200 and n_f < n_raw / 20, (n_raw, n_f)


def test_masked_pixels_carry_no_weight():
    truth, re, im, _ = _speckle_pair(noise=0.5)
    fr0, fi0 = filter_phasor(re, im, window=5)
    # garbage in a masked block must not change the result one window away from it
    re2, im2 = re.copy(), im.copy()
    re2[50:80, 50:80] = 0
    im2[50:80, 50:80] = 0
    fr2, fi2 = filter_phasor(re2, im2, window=5)
    re3, im3 = re2.copy(), im2.copy()
    fr3, fi3 = filter_phasor(re3, im3, window=5)
    assert np.array_equal(fr2, fr3)
    far = np.ones(truth.shape, bool)
    far[47:83, 47:83] = False
    np.testing.assert_allclose(fr2[far], fr0[far], rtol=1e-5, atol=1e-2)


def test_sin_cos_filter_of_wrapped_map():
    rng = np.random.default_rng(2)
    yy, xx = np.mgrid[:128, :128].astype(np.float32)
    truth = 0.15 * xx + 0.1 * yy  # ~5 fringes across
    noisy = wrap(truth + rng.normal(0, 0.6, truth.shape))
    mask = np.ones(truth.shape, bool)
    mask[:, :10] = False
    out = filter_phase(noisy, mask=mask, window=7)
    assert np.isnan(out[:, :10]).all()
    e = wrap(out - truth)[8:-8, 18:-8]
    # sigma 0.6 rad over 49 independent pixels -> ~0.09 rad
    assert np.sqrt(np.mean(e**2)) < 0.12


def test_noise_estimate_tracks_true_error():
    for noise, fringes in ((1.0, 1.0), (6.0, 1.0)):
        truth, re, im, bad = _speckle_pair(noise=noise, fringes=fringes, seed=5)
        fr, fi = filter_phasor(re, im, window=5)
        est = estimate_noise(re, im, fr, fi, ~bad, window=5, stride=2)
        true = np.sqrt(np.mean(_err(fr, fi, truth, border=12) ** 2))
        # The estimator assumes the error of the 11x11 window is the projection of the 5x5
        # one; speckle weighting and fringe curvature bias it, within a factor 1.5.
        assert true / 1.5 < est < true * 1.5, (noise, est, true)


def test_unknown_filter_is_a_clear_error():
    z = np.zeros((8, 8), np.float32)
    with pytest.raises(ValueError, match="not one of"):
        filter_phasor(z, z, method="median")


@pytest.mark.parametrize("angle_deg", [0, 30, 60, 90, 112.5, 150])
def test_spin_window_follows_fringes_of_any_direction(angle_deg):
    from espi3d.phase.filtering import spin_correction

    # Steep fringes along a direction (0.2-0.8 rad/px, curving slowly): across them the 7 px
    # box averages speckles of phases up to 4 rad apart; the window along the fringe does not.
    h, w = 160, 176
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    a = math.radians(angle_deg)
    across = (xx - w / 2) * math.cos(a) + (yy - h / 2) * math.sin(a)
    truth = (0.5 * across + 0.0015 * across**2).astype(np.float32)  # 0.2-0.8 rad/px
    sim = SpeckleSimulator((h, w), seed=int(angle_deg), noise_grey=2.0)
    ref = retrieve(sim.frames(np.zeros((h, w))), STEP)
    re, im, _ = complex_difference(sim.frames(truth), ref, STEP)
    fr, fi = filter_phasor(re, im, method="box", window=7)
    valid = np.zeros((h, w), bool)
    valid[16:-16, 16:-16] = True
    corr, vs = spin_correction(re, im, fr, fi, valid, window=7)
    e_box = wrap(np.arctan2(fi, fr) - truth)[valid]
    e_spin = wrap(np.arctan2(fi, fr) + corr - truth)[valid]
    used = vs[valid] != 1
    assert used.mean() > 0.95  # the fringes have a direction everywhere (> 0.05 rad/px)
    assert np.all(corr[~valid] == 0) and np.all(vs[~valid] == 1)
    # every used pixel counts the window's noise: 7^2 over its 33 or 37 pixels
    assert np.all((vs[valid][used] > 49 / 38) & (vs[valid][used] < 49 / 32))
    rms_box, rms_spin = np.sqrt(np.mean(e_box**2)), np.sqrt(np.mean(e_spin**2))
    assert rms_spin < 0.5 * rms_box, (rms_box, rms_spin)  # measured 0.10 against 0.32-0.36 rad
    assert abs(np.mean(e_spin)) < 0.03, np.mean(e_spin)  # no bias left (measured < 0.002)
