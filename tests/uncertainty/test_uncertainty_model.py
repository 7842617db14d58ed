"""The sigma model's terms on synthetic inputs whose answer is known, and the drop rule."""

import math

import numpy as np
import pytest

from espi3d import uncertainty as unc
from espi3d.camera import Camera, look_at
from espi3d.displacement import DisplacementConfig
from espi3d.matching import sampling_plan

H, W = 64, 80


def _grid():
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float64)
    return xx, yy


def test_filter_bias_of_a_quadratic_phase_is_the_box_window_second_moment():
    # phi = c (x^2 + y^2) / 2: a box of w px shifts the mean by c (w^2 - 1) / 12 (variance of a
    # uniform w-point window per axis, times phi_xx / 2 = c / 2, two axes); the RMS over a 5 px
    # box of a constant bias is that bias
    xx, yy = _grid()
    c = 0.01
    phi = c * ((xx - 40) ** 2 + (yy - 32) ** 2) / 2
    valid = np.ones((H, W), bool)
    for w in (5, 7):
        b = unc.filter_bias_rad(phi, valid, w)
        inner = b[12:-12, 12:-12]
        assert np.allclose(inner, c * (w * w - 1) / 12, rtol=1e-6)


def test_filter_bias_is_zero_on_a_linear_phase_even_where_the_mask_cuts_the_window():
    # a linear field is no curvature: its box mean at a cut window is the centroid's value, which
    # the estimator removes (else the mask's edge would read as bias)
    xx, yy = _grid()
    phi = 0.3 * xx - 0.2 * yy + 1.0
    valid = np.ones((H, W), bool)
    valid[:, 50:] = False  # a vertical edge
    valid[:10, :] = False
    b = unc.filter_bias_rad(phi, valid, 7)
    # pixels next to the edge whose 3 x 3 fill and central differences stay linear
    assert np.max(b[14:-8, 4:46]) < 1e-9
    assert np.all(b[~valid] == 0)
    assert np.all(unc.filter_bias_rad(phi, valid, 1) == 0)  # no filter, no bias


def _camera(center=(0.0, 0.0, 100.0), f=1000.0):
    R, t = look_at(center, (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0))
    return Camera("cam1", "PINHOLE", W, H, (f, f, W / 2, H / 2), R, t)


def test_normal_pixel_shift_of_a_fronto_parallel_plane():
    # camera at height D above the plane z = 0, normal +z: raising a point at lateral X by h moves
    # its image by f X / (D - h) - f X / D, i.e. f X / D^2 per mm; on the axis it does not move
    cam = _camera()
    pts = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, -3.0, 0.0]])
    n = np.tile([0.0, 0.0, 1.0], (3, 1))
    s = unc.normal_pixel_shift([cam], pts, n, step_mm=1e-6)[0]
    assert np.allclose(s[0], 0.0, atol=1e-3)
    assert abs(np.hypot(*s[1]) - 1000.0 * 2.0 / 100.0**2) < 1e-3
    assert abs(np.hypot(*s[2]) - 1000.0 * 3.0 / 100.0**2) < 1e-3


def test_state_terms_on_a_plane_with_known_gradient_and_position_error():
    # linear phase of gradient g (rad/px) along x, vertices with position uncertainty sigma_h and a
    # known pixel shift per mm along the normal: mesh term = |g . shift| * sigma_h * lambda / 2 pi,
    # filter term 0 (no curvature)
    xx, yy = _grid()
    g = 0.25
    phi = g * xx
    valid = np.ones((H, W), bool)
    xy = np.array([[20.5, 20.5], [40.2, 30.7], [60.0, 40.0]])
    plan = sampling_plan(xy, (H, W))
    matched = np.ones((1, 3), bool)
    shift = np.array([[[2.0, 5.0], [0.5, 0.0], [-1.0, 3.0]]])
    sigma_h = np.array([0.01, 0.1, 0.05])
    to_nm = 532.0 / (2 * math.pi)
    filt, mesh = unc.state_terms([(phi, valid)], [plan], matched, [(7, 1)], shift, sigma_h, to_nm)
    assert np.allclose(filt, 0.0, atol=1e-6)
    assert np.allclose(mesh[0], np.abs(g * shift[0, :, 0]) * sigma_h * to_nm, rtol=1e-5)
    # an unmatched camera contributes nothing
    filt, mesh = unc.state_terms([(phi, valid)], [plan], np.zeros((1, 3), bool), [(7, 1)], shift, sigma_h, to_nm)
    assert not filt.any() and not mesh.any()


def test_model_variance_carries_the_terms_through_the_operator():
    rng = np.random.default_rng(0)
    P = rng.normal(size=(5, 3, 4))
    t = np.abs(rng.normal(size=(4, 5)))
    v = unc.model_variance(P, t)
    for i in range(5):
        cov = P[i] @ np.diag(t[:, i] ** 2) @ P[i].T
        assert np.allclose(v[i], np.diag(cov))
    assert np.all(unc.model_variance(P, np.zeros((4, 5))) == 0)  # no term: sigma unchanged


def test_drop_mask_drops_exactly_those_above_the_ratio_of_the_median():
    s = np.array([[1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0], [7.0, 0, 0], [np.nan, 0, 0], [100.0, 0, 0]])
    shell = np.array([True, True, True, True, True, False])
    # median over the measured shell vertices: 2.5; limit 2 x 2.5 = 5 -> 7 and 100 go
    assert unc.drop_mask(s, 2.0, within=shell).tolist() == [False, False, False, True, False, True]
    assert not unc.drop_mask(s, 0.0).any()


def test_config_checks_the_sigma_model_options():
    assert DisplacementConfig().sigma_model == "noise"  # opt-in (docs/measurements.md)
    with pytest.raises(ValueError):
        DisplacementConfig(sigma_model="bogus")
    with pytest.raises(ValueError):
        DisplacementConfig(drop_sigma_ratio=-1.0)


def test_drop_mask_keeps_points_whose_sigma_is_noise_alone():
    s = np.array([[1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0], [7.0, 0, 0], [8.0, 0, 0]])
    model = np.array([[0.0, 0, 0], [0.0, 0, 0], [0.0, 0, 0], [4.0, 0, 0], [1.0, 0, 0]])
    # median 3, limit 2 x 3 = 6: 7 nm with a 2 nm bias term (>= 0.5 x 3 nm) goes, 8 nm with 1 nm stays
    assert unc.drop_mask(s, 2.0, model_var=model, bias_ratio=0.5).tolist() == [False, False, False, True, False]


def test_refilter_noise_gain_is_the_noise_share_of_the_bias_estimate():
    # box-filtered white noise (the phase stage's residual noise) has no bias, yet re-filtering it
    # changes it: the mean square of the estimate over the map's variance is refilter_noise_gain
    import cv2

    rng = np.random.default_rng(3)
    white = rng.normal(0.0, 1.0, (400, 400))
    nf = cv2.blur(white, (7, 7), borderType=cv2.BORDER_REFLECT)
    b = unc.filter_bias_rad(nf, np.ones(nf.shape, bool), 7)[20:-20, 20:-20]
    gain = np.mean(b**2) / np.var(nf)
    # 360^2 px with a ~7 px correlation: a few thousand independent samples, a few % scatter
    assert gain == pytest.approx(unc.refilter_noise_gain(7), rel=0.1)
