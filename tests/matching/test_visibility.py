"""Visibility (depth test + grazing limit) against analytic truth."""

import numpy as np
import pytest
from matching_scene import R_MM, THETA_MAX, cap_mesh, rig_cameras

from espi3d.camera import Camera, look_at
from espi3d.visibility import (
    depth_buffer,
    orient_normals,
    smooth_normals,
    vertex_areas,
    vertex_normals,
    visible_vertices,
)

H_MM, S_MM = 5.0, 1.0  # bump height and width: an optic-nerve-head-like stump that hides what is behind it


def _height(x, y):
    return H_MM * np.exp(-(x**2 + y**2) / (2 * S_MM**2))


def _bump_mesh(step=0.15, half=8.0):
    g = np.arange(-half, half + 1e-9, step)
    X, Y = np.meshgrid(g, g)
    V = np.stack([X.ravel(), Y.ravel(), _height(X, Y).ravel()], axis=1)
    n = len(g)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    F = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    # analytic normals of z = h(x, y)
    hx = -X.ravel() / S_MM**2 * V[:, 2]
    hy = -Y.ravel() / S_MM**2 * V[:, 2]
    N = np.stack([-hx, -hy, np.ones_like(hx)], 1)
    return V, F, N / np.linalg.norm(N, axis=1, keepdims=True)


def _truth_unoccluded(cam, V):
    """Ray-march every vertex -> camera centre against the analytic height field."""
    c = cam.center_mm
    d = c - V
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    ts = np.arange(0.05, (H_MM + 0.5) / d[:, 2].min(), 0.01)  # mm along the ray, until above the bump
    hidden = np.zeros(len(V), bool)
    for t in ts:
        p = V + t * d
        hidden |= p[:, 2] < _height(p[:, 0], p[:, 1]) - 1e-6
    return ~hidden


@pytest.fixture(scope="module")
def bump():
    V, F, N = _bump_mesh()
    R, t = look_at(250.0 * np.array([np.sin(np.deg2rad(40)), 0.0, np.cos(np.deg2rad(40))]), [0.0, 0.0, 0.0])
    cam = Camera("cam1", "OPENCV", 320, 256, (2500.0, 2500.0, 161.0, 127.0, -0.08, 0.02, 2e-4, -1e-4), R, t)
    return V, F, N, cam


def test_depth_buffer_of_a_plane_is_exact():
    # a plane z = 0 seen obliquely: the buffer depth at each pixel equals the ray-plane distance
    g = np.linspace(-20, 20, 41)
    X, Y = np.meshgrid(g, g)
    V = np.stack([X.ravel(), Y.ravel(), np.zeros(X.size)], 1)
    idx = np.arange(41 * 41).reshape(41, 41)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    F = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    R, t = look_at([100.0, 50.0, 200.0], [0.0, 0.0, 0.0])
    cam = Camera("c", "PINHOLE", 200, 160, (2000.0, 2000.0, 100.0, 80.0), R, t)
    zb = depth_buffer(cam, V, F)
    rows, cols = np.mgrid[0:160, 0:200]
    o, dirs = cam.pixel_to_ray(np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5], 1))
    tt = -o[2] / dirs[:, 2]
    z_true = (tt[:, None] * dirs) @ cam.rotation[2]
    z = zb.ravel()
    ok = np.isfinite(z)
    assert ok.mean() > 0.9
    np.testing.assert_allclose(z[ok], z_true[ok], rtol=1e-9)  # perspective-correct depth is exact on a plane


def test_self_occlusion_precision_recall(bump):
    V, F, N, cam = bump
    vis, xy, cosv = visible_vertices(cam, V, F, N, max_view_angle_deg=80.0)
    truth = _truth_unoccluded(cam, V) & (cosv >= np.cos(np.deg2rad(80.0))) & cam.in_image(xy, 1.0)
    hidden_by_bump = (~_truth_unoccluded(cam, V)) & (cosv > 0.3)  # facing the camera but behind the stump
    assert hidden_by_bump.sum() > 100  # the scene really tests occlusion, not just back-faces
    tp = np.sum(vis & truth)
    precision = tp / vis.sum()
    recall = tp / truth.sum()
    # misclassified vertices are those within about a pixel of the occlusion boundary
    assert precision > 0.99, precision
    assert recall > 0.98, recall
    # the stump's shadow is found; the few misses lie within a pixel of its edge
    assert np.sum(vis & hidden_by_bump) <= 0.05 * hidden_by_bump.sum()


def test_normals_alone_would_be_wrong(bump):
    # the grazing test alone accepts the vertices behind the stump: the depth test is needed
    V, F, N, cam = bump
    vis, xy, cosv = visible_vertices(cam, V, F, N)
    by_normal = (cosv >= np.cos(np.deg2rad(80.0))) & cam.in_image(xy, 1.0)
    assert (by_normal & ~vis).sum() > 100


def test_sphere_cap_visibility_is_the_analytic_one():
    V, F, N = cap_mesh(30)
    for cam in rig_cameras():
        vis, xy, cosv = visible_vertices(cam, V, F, N, max_view_angle_deg=75.0)
        o = cam.center_mm - V
        o /= np.linalg.norm(o, axis=1, keepdims=True)
        truth = (np.einsum("ij,ij->i", N, o) >= np.cos(np.deg2rad(75.0))) & cam.in_image(xy, 1.0)
        # a convex cap hides nothing from itself: visibility = front-facing within the grazing limit
        assert np.mean(vis == truth) > 0.998


def test_vertex_normals_and_areas_of_the_cap():
    V, F, N = cap_mesh(30)
    n = vertex_normals(V, F)
    assert np.einsum("ij,ij->i", n, N).min() > 0.99
    area_true = 2 * np.pi * R_MM**2 * (1 - np.cos(THETA_MAX))
    assert vertex_areas(V, F).sum() == pytest.approx(area_true, rel=2e-3)  # chordal triangles: -O(h^2)


def test_inward_normals_are_flipped():
    V, F, N = cap_mesh(10)
    cams = rig_cameras()
    np.testing.assert_allclose(orient_normals(-N, V, cams), N)
    np.testing.assert_allclose(orient_normals(N, V, cams), N)


def test_bad_grazing_limit():
    V, F, N = cap_mesh(5)
    with pytest.raises(ValueError, match="max_view_angle_deg"):
        visible_vertices(rig_cameras()[0], V, F, N, max_view_angle_deg=120.0)


def test_smoothing_restores_the_normals_of_a_rough_mesh():
    V, F, N = cap_mesh(30)
    rng = np.random.default_rng(3)
    noisy = N + rng.normal(0, 0.3, N.shape)  # ~17 deg scatter, like a Poisson mesh at its vertex spacing
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
    sm = smooth_normals(noisy, F, 10)
    ang = lambda a: np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, N), -1, 1)))  # noqa: E731
    assert np.median(ang(noisy)) > 12
    assert np.median(ang(sm)) < 4  # deg; the 10-ring average spans ~1/6 of the cap's curvature radius
    np.testing.assert_allclose(smooth_normals(noisy, F, 0), noisy)


def test_precision_recall_against_the_rig_ray_caster():
    """Visibility of the rig's sclera (with its optic nerve head stump) vs the rig's own ray caster."""
    rig = pytest.importorskip("espi3d.rig")
    from espi3d.rig.render import make_cameras
    from espi3d.rig.specimens import build_specimen, cast_rays, specimen_mesh

    spec = build_specimen("sclera")
    cams = make_cameras(rig.RigConfig.preset("sclera", small=True), spec)
    V, N, F = specimen_mesh(spec, 0.15)
    for cam in cams:
        vis, xy, cosv = visible_vertices(cam, V, F, N, max_view_angle_deg=80.0)
        d = V - cam.center_mm
        dist = np.linalg.norm(d, axis=1)
        t, _, _ = cast_rays(spec, cam.center_mm, d / dist[:, None])
        unoccluded = t >= dist - 0.01  # mm: the first hit is the vertex itself
        truth = unoccluded & (cosv >= np.cos(np.deg2rad(80.0))) & cam.in_image(xy, 1.0)
        assert np.sum(~unoccluded & (cosv > 0.3)) > 300  # the stump hides surface that faces the camera
        tp = np.sum(vis & truth)
        # measured: precision >= 0.9990, recall >= 0.9983 for the four cameras
        assert tp / vis.sum() > 0.997, cam.name
        assert tp / truth.sum() > 0.995, cam.name


def test_occlusion_margin_keeps_smooth_surfaces_and_drops_what_a_shrunk_occluder_lets_through(bump):
    V, F, N, cam = bump
    # the mesh of a reconstruction rounds the stump: depth-test against a stump 5 % lower
    low = V.copy()
    low[:, 2] *= 0.95
    zb = depth_buffer(cam, low, F)
    truth = _truth_unoccluded(cam, V)
    plain, xy, cosv = visible_vertices(cam, V, F, N, max_view_angle_deg=80.0, zbuf=zb)
    margin, _, _ = visible_vertices(cam, V, F, N, max_view_angle_deg=80.0, zbuf=zb, occlusion_margin_px=3.0)
    assert not np.any(margin & ~plain)  # the margin only removes
    leaked = plain & ~truth  # just behind the stump's true silhouette
    assert leaked.sum() > 10
    assert np.sum(margin & ~truth) <= 0.1 * leaked.sum()
    # what it costs: a thin band along the contour (3 px of the stump's silhouette)
    assert np.sum(plain & ~margin) < 0.05 * plain.sum()
    # a convex cap has no occluding contour inside the image: nothing is dropped
    Vc, Fc, Nc = cap_mesh(30)
    for c in rig_cameras():
        a = visible_vertices(c, Vc, Fc, Nc, max_view_angle_deg=75.0)[0]
        b = visible_vertices(c, Vc, Fc, Nc, max_view_angle_deg=75.0, occlusion_margin_px=3.0)[0]
        assert np.mean(a == b) > 0.999
