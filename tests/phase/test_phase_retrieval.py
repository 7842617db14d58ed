"""Phase retrieval (Eq. 1, N-step least squares), modulation and exposure flags on synthetic frames."""

import math

import numpy as np
import pytest

from espi3d.phase import complex_difference, phase_difference, retrieve, step_weights, wrap
from espi3d.phase import kernels
from espi3d.phase.synthetic import SpeckleSimulator

ATAN2_TOL = 3.5e-7  # rad: polynomial atan2 in float32 vs float64 np.arctan2 (the float32 ulp at pi is 2.4e-7)


def _fringe_frames(phi, n, step, a=100.0, b=60.0, dtype=np.float32):
    d = step * np.arange(n)[:, None, None]
    return (a + b * np.cos(phi[None] + d)).astype(dtype)


def test_atan2_poly_accuracy_and_quadrants():
    rng = np.random.default_rng(0)
    y = rng.normal(size=(300, 400)).astype(np.float32)
    x = rng.normal(size=(300, 400)).astype(np.float32)
    # axes and the origin: atan2 conventions
    y[0, :6] = [0, 1, 0, -1, 0, 1]
    x[0, :6] = [1, 0, -1, 0, 0, 1]
    out = kernels.atan2_map(y, x, np.empty_like(x))
    ref = np.arctan2(y.astype(np.float64), x.astype(np.float64))
    ref[0, 4] = 0.0
    assert np.max(np.abs(out - ref)) <= ATAN2_TOL


@pytest.mark.parametrize("n,step", [(4, -math.pi / 2), (4, math.pi / 2), (3, 2 * math.pi / 3), (5, -math.pi / 2), (6, 1.0)])
def test_least_squares_retrieval_recovers_phase_and_modulation(n, step):
    yy, xx = np.mgrid[:40, :50]
    phi = wrap(0.3 * xx - 0.2 * yy)
    r = retrieve(_fringe_frames(phi, n, step), step)
    err = wrap(r.phase_rad - phi)
    assert np.max(np.abs(err)) < 1e-4  # rad, float32 arithmetic only (noise-free frames)
    np.testing.assert_allclose(r.mean_intensity, 100.0, atol=1e-3)
    np.testing.assert_allclose(r.modulation, 0.6, atol=1e-4)


def test_four_step_is_papers_eq1():
    rng = np.random.default_rng(1)
    f = rng.integers(10, 240, (4, 30, 30)).astype(np.uint8)
    i1, i2, i3, i4 = f.astype(np.float64)
    # docs/experiment-format.md: phase_step_rad = -pi/2 -> phi = -atan((I4 - I2) / (I1 - I3)) (four-quadrant)
    expected = np.arctan2(-(i4 - i2), i1 - i3)
    got = retrieve(f, -math.pi / 2).phase_rad
    assert np.max(np.abs(wrap(got - expected))) < 1e-6
    # +pi/2: phi = atan((I4 - I2) / (I1 - I3))
    got = retrieve(f, math.pi / 2).phase_rad
    assert np.max(np.abs(wrap(got - np.arctan2(i4 - i2, i1 - i3)))) < 1e-6
    w_re, w_im = step_weights(4, -math.pi / 2)
    np.testing.assert_allclose(w_re, [0.5, 0, -0.5, 0], atol=1e-7)
    np.testing.assert_allclose(w_im, [0, 0.5, 0, -0.5], atol=1e-7)


def test_step_weights_reject_degenerate_steps():
    with pytest.raises(ValueError, match="at least 3"):
        step_weights(2, math.pi / 2)
    with pytest.raises(ValueError, match="multiples of pi"):
        step_weights(4, math.pi)


def test_saturation_and_underexposure_flags():
    phi = np.zeros((8, 8))
    f = np.clip(_fringe_frames(phi, 4, -math.pi / 2), 0, 255).astype(np.uint8)
    f[:, 0, 0] = 255  # saturated in every frame
    f[1, 0, 1] = 255  # one frame saturated
    f[:, 1, 0] = 1  # dark
    r = retrieve(f, -math.pi / 2, dark_level=2.0)
    assert r.saturated[0, 0] and r.saturated[0, 1] and not r.saturated[2, 2]
    assert r.underexposed[1, 0] and not r.underexposed[2, 2]
    assert r.modulation[1, 0] == 0.0  # no fringe where the frames are constant


def test_phase_difference_one_arctangent_matches_two():
    """arg(z_cur conj z_ref) equals the wrapped difference of the two retrieved phases."""
    sim = SpeckleSimulator((64, 80), seed=3, noise_grey=0.0)
    yy, xx = np.mgrid[:64, :80]
    dphi = 0.08 * xx + 0.05 * yy
    ref = sim.frames(np.zeros((64, 80)))
    cur = sim.frames(dphi)
    one = phase_difference(cur, ref, -math.pi / 2)
    two = wrap(retrieve(cur, -math.pi / 2).phase_rad - retrieve(ref, -math.pi / 2).phase_rad)
    ok = np.isfinite(one)
    assert ok.mean() > 0.8
    assert np.max(np.abs(wrap(one[ok] - two[ok]))) < 1e-4  # rad, float32 rounding
    # and both follow the truth where the speckle is bright enough (8-bit quantisation)
    rr = retrieve(ref, -math.pi / 2)
    good = ok & (rr.amplitude > 10)
    assert np.sqrt(np.mean(wrap(one - dphi)[good] ** 2)) < 0.05  # rad, quantisation of B >= 10 DN


def test_complex_difference_marks_bad_pixels():
    sim = SpeckleSimulator((32, 32), seed=4)
    ref = retrieve(sim.frames(np.zeros((32, 32))), -math.pi / 2)
    cur = sim.frames(np.full((32, 32), 0.5))
    cur[:, 5, 5] = 255
    re, im, bad = complex_difference(cur, ref, -math.pi / 2)
    assert bad[5, 5] and re[5, 5] == 0 and im[5, 5] == 0
