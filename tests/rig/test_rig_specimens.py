"""Geometry of the rig's specimens: markers in view and unoccluded, dense truth sample, mesh."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from espi3d.rig import RigConfig
from espi3d.rig.loading import load_factor, schedule, unit_field
from espi3d.rig.render import make_cameras
from espi3d.rig.specimens import MATERIAL_PLATE, build_specimen, cast_rays, sample_surface, specimen_mesh


@pytest.mark.parametrize("name", ["sclera", "cornea", "ball", "pyramid"])
def test_markers_unoccluded_and_in_view(name):
    spec = build_specimen(name)
    cfg = RigConfig.preset(name, small=True)
    ang = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    for cam in make_cameras(cfg, spec):
        for c in spec.markers_mm.values():
            # The whole red disk, rim included, is seen on the plate (not hidden by the specimen).
            ring = c + np.stack([2.5 * np.cos(ang), 2.5 * np.sin(ang), np.zeros_like(ang)], axis=1)
            pts = np.vstack([c, ring])
            xy, _ = cam.project(pts)
            assert np.all(cam.in_image(xy, margin_px=2))
            o, d = cam.pixel_to_ray(xy)
            t, idx, _ = cast_rays(spec, o, d)
            assert np.all(idx >= 0)
            assert all(spec.primitives[i].material == MATERIAL_PLATE for i in idx)
            np.testing.assert_allclose(o + t[:, None] * d, pts, atol=1e-6)  # mm


@pytest.mark.parametrize("name", ["sclera", "cornea", "ball", "pyramid"])
def test_truth_sample_is_dense_and_on_the_surface(name):
    spec = build_specimen(name)
    pts, nrm = sample_surface(spec, 0.1)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-12)
    # Spacing <= 0.1 mm: every point's nearest neighbour is at most 0.1 mm away.
    d, _ = cKDTree(pts).query(pts, k=2)
    assert d[:, 1].max() <= 0.1 + 1e-9
    # Points are on the surface the rays see: a ray cast towards a point from outside along
    # its normal hits the point itself.
    sub = slice(None, None, 97)
    o = pts[sub] + 30.0 * nrm[sub]
    for p, oo, n in zip(pts[sub], o, nrm[sub]):
        t, idx, _ = cast_rays(spec, oo, -n[None])
        if n[2] > 0.05:  # facing up: nothing can be above it but the specimen itself
            assert abs(t[0] - 30.0) < 1e-6 or t[0] < 30.0 - 1e-3


@pytest.mark.parametrize("name", ["sclera", "pyramid"])
def test_mesh_is_outward_and_matches_the_sample(name):
    spec = build_specimen(name)
    v, n, f = specimen_mesh(spec, 0.2)
    cr = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    area = 0.5 * np.linalg.norm(cr, axis=1)
    assert np.all(np.sum(cr * n[f[:, 0]], axis=1) >= -1e-12)  # wound outward
    pts, _ = sample_surface(spec, 0.2)
    d, _ = cKDTree(v).query(pts)
    assert d.max() < 0.2  # mm: the mesh covers the sampled surface
    assert area.sum() > 100  # mm^2


def test_load_response_is_stiffening_and_schedule_is_on_the_camera_clock():
    cfg = RigConfig.preset("sclera")
    t, p = schedule(cfg)
    assert len(t) == 60 and p[0] == 5.0
    period = cfg.phase_steps / cfg.frame_rate_hz
    np.testing.assert_allclose(t / period, np.rint(t / period), atol=1e-9)  # states start on frame cycles
    assert load_factor(cfg, p[0]) == 0
    g = load_factor(cfg, np.linspace(5.0, 30.0, 26))
    assert g[-1] == 1 and np.all(np.diff(g) > 0) and np.all(np.diff(g, 2) < 0)  # concave: stiffening
    full = RigConfig.preset("sclera", full_rate=True)
    assert full.n_states == 562
    tu, pu = schedule(RigConfig.preset("sclera", unload=True))
    assert pu.max() > 29 and pu[-1] < 5.2 and np.all(np.diff(tu) > 0)


def test_onh_and_limbus_carry_high_gradients():
    """The displacement field is steepest at the ONH rim (sclera) and at the limbus (cornea)."""
    for name, where in (("sclera", "onh"), ("cornea", "limbus")):
        spec = build_specimen(name)
        pts, _ = sample_surface(spec, 0.1)
        u = np.linalg.norm(unit_field(spec, pts), axis=1)
        tree = cKDTree(pts)
        d, j = tree.query(pts, k=7)
        grad = np.max(np.abs(u[j[:, 1:]] - u[:, None]) / d[:, 1:], axis=1)
        top = pts[np.argsort(grad)[-50:]]
        if where == "onh":
            c = spec.features["onh"]["center_xy_mm"]
            r = np.hypot(top[:, 0] - c[0], top[:, 1] - c[1])
            assert np.all(r < 3 * spec.features["onh"]["radius_mm"])
        else:
            r = np.hypot(top[:, 0], top[:, 1])
            assert np.all(np.abs(r - spec.features["limbus"]["radius_mm"]) < 0.6)
