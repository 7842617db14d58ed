"""Matching function M (Eq. 5): sub-pixel phase sampling and tuples on the synthetic rig."""

import numpy as np
import pytest
from matching_scene import ILLUM, WAVELENGTH_NM, displacement_field

from espi3d.matching import coverage, match_vertices, sample_map, sampling_plan
from espi3d.sensitivity import sensitivity_vectors
from espi3d.visibility import vertex_areas


def _linear_map(h=40, w=50):
    rows, cols = np.mgrid[0:h, 0:w]
    return 0.3 * rows - 0.2 * cols + 1.0  # value at pixel centre (c + .5, r + .5)


def _value_at(xy):
    return 0.3 * (xy[:, 1] - 0.5) - 0.2 * (xy[:, 0] - 0.5) + 1.0


def test_bilinear_is_exact_on_a_linear_map():
    rng = np.random.default_rng(0)
    xy = np.stack([rng.uniform(1, 49, 300), rng.uniform(1, 39, 300)], 1)
    v = sample_map(_linear_map(), sampling_plan(xy, (40, 50)))
    np.testing.assert_allclose(v, _value_at(xy), atol=1e-12)


def test_masked_pixels_are_never_averaged():
    m = _linear_map()
    m[10:20, 10:20] = 1e6  # garbage under the mask
    valid = np.ones(m.shape, bool)
    valid[10:20, 10:20] = False
    rng = np.random.default_rng(1)
    xy = np.stack([rng.uniform(1, 49, 2000), rng.uniform(1, 39, 2000)], 1)
    v = sample_map(m, sampling_plan(xy, m.shape), valid)
    ok = np.isfinite(v)
    assert np.abs(v[ok]).max() < 100  # no garbage leaked in
    # points whose 2x2 neighbourhood touches the mask get the exact linear value from 3 valid
    # neighbours; with only 2 (at the square's corners) the containing pixel's value, within half
    # a pixel of gradient (0.5 * 0.3 + 0.5 * 0.2)
    err = np.abs(v[ok] - _value_at(xy)[ok])
    assert np.mean(err < 1e-9) > 0.98 and err.max() <= 0.25 + 1e-12
    # and points inside the masked square are rejected
    inside = (xy[:, 0] > 10.6) & (xy[:, 0] < 19.4) & (xy[:, 1] > 10.6) & (xy[:, 1] < 19.4)
    assert inside.any() and np.isnan(v[inside]).all()


def test_no_interpolation_across_a_phase_jump():
    m = np.zeros((20, 20))
    m[:, 10:] = 2 * np.pi  # an unwrapping seam between columns 9 and 10
    xy = np.array([[10.0, 5.3], [10.2, 7.7]])  # between the centres of columns 9 and 10
    v = sample_map(m, sampling_plan(xy, m.shape), jump_rad=np.pi)
    np.testing.assert_allclose(v, [2 * np.pi, 2 * np.pi])  # the pixel that contains the point
    assert np.isfinite(sample_map(m, sampling_plan(xy, m.shape), jump_rad=None)).all()


def test_points_outside_the_image_are_nan():
    xy = np.array([[-1.0, 5.0], [5.0, 40.5], [np.nan, 3.0], [0.2, 0.2]])
    v = sample_map(_linear_map(), sampling_plan(xy, (40, 50)))
    assert np.isnan(v[:3]).all() and np.isfinite(v[3])
    with pytest.raises(ValueError, match="plan"):
        sample_map(np.zeros((10, 10)), sampling_plan(xy, (40, 50)))


def test_matching_on_the_synthetic_rig(scene):
    sc = scene
    m = match_vertices(sc.cameras, sc.verts, sc.faces, sc.normals, sc.modulation)
    cov = coverage(m.tuple_size, vertex_areas(sc.verts, sc.faces))
    # cap to 60 deg seen from 30 deg with an 80 deg grazing limit: nearly all covered, most by all four
    assert cov["coverage_pct"] > 95 and cov["coverage_4_pct"] > 65 and cov["coverage_3_pct"] > 10
    assert cov["coverage_pct"] == pytest.approx(cov["coverage_4_pct"] + cov["coverage_3_pct"])
    # the phase sampled at each matched vertex is the phase of that surface point (last state)
    E = sensitivity_vectors(sc.verts, np.array([c.center_mm for c in sc.cameras]), ILLUM)
    u = displacement_field(sc.verts, sc.amplitude_nm)
    for j, cam in enumerate(sc.cameras):
        ph = sample_map(sc.phase[j][-1], m.plans[j], sc.mask[j][-1] > 0)
        true = 2 * np.pi / WAVELENGTH_NM * np.einsum("ij,ij->i", E[j], u)
        sel = m.matched[j] & np.isfinite(ph)
        assert sel.mean() > 0.8 * m.matched[j].mean()
        err = ph[sel] - true[sel]
        assert np.sqrt(np.mean(err**2)) < 1.3 * sc.noise_rad  # rad: noise plus sub-pixel interpolation
        # the vertex's pixel really looks at the vertex (analytic ray cast of the scene)
        r = np.floor(m.xy[j, sel, 1]).astype(int)
        c = np.floor(m.xy[j, sel, 0]).astype(int)
        d = np.linalg.norm(sc.hits[j][r, c] - sc.verts[sel], axis=1)
        assert np.nanpercentile(d, 99) < 0.3  # mm: within ~1 px footprint (0.1 mm), more at grazing


def test_modulation_threshold_removes_cameras(scene):
    sc = scene
    mods = [m.copy() for m in sc.modulation]
    mods[0][:] = 0.01  # camera 1 sees only noise
    m = match_vertices(sc.cameras, sc.verts, sc.faces, sc.normals, mods, min_modulation=0.05)
    assert not m.matched[0].any() and m.visible[0].any()
    assert m.tuple_size.max() == 3


def test_coverage_vertex_share():
    c = coverage(np.array([0, 3, 4, 4]))
    assert c == {"coverage_pct": 75.0, "coverage_4_pct": 50.0, "coverage_3_pct": 25.0, "weighting": "vertex"}
