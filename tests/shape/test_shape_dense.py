"""CPU dense stereo and fusion on views rendered by the virtual rig (truth: the ball's sphere)."""

import numpy as np
import pytest

from espi3d.shape.dense import (
    DenseOptions,
    DenseView,
    VoxelFusion,
    discontinuity_mask,
    estimate_normals,
    rectify_pair,
    remove_statistical_outliers,
    stereo_pair_points,
)


C_BALL = np.array([0.0, 0.0, -11.95])
R_BALL = 11.95  # the 23.90 mm ball bearing


def _albedo(p, seed=0):
    """Aperiodic paint: a sum of 24 random 3D sinusoids (0.5-2 mm wavelengths), contrast-stretched."""
    rng = np.random.default_rng(seed)
    k = rng.normal(size=(24, 3))
    k *= (2 * np.pi / rng.uniform(0.5, 2.0, 24) / np.linalg.norm(k, axis=1))[:, None]
    ph = rng.uniform(0, 2 * np.pi, 24)
    a = np.sin(p @ k.T + ph).sum(axis=1) / np.sqrt(12)
    return 1 / (1 + np.exp(-2.5 * a))


def _render(cam, ss=2, noise_dn=1.0, seed=0):
    h, w = cam.height, cam.width
    acc = np.zeros(h * w)
    for oy in (np.arange(ss) + 0.5) / ss:
        for ox in (np.arange(ss) + 0.5) / ss:
            yy, xx = np.mgrid[0:h, 0:w]
            o, d = cam.pixel_to_ray(np.stack([(xx + ox).ravel(), (yy + oy).ravel()], 1))
            oc = o - C_BALL
            b = d @ oc
            disc = b * b - (oc @ oc - R_BALL**2)
            hit = disc > 0
            t = -b - np.sqrt(np.where(hit, disc, 0))
            p = o + t[:, None] * d
            acc += np.where(hit, 0.1 + 0.8 * _albedo(p), 0.02)
    img = 255 * acc / ss**2 + np.random.default_rng(seed).normal(0, noise_dn, h * w)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8).reshape(h, w)


@pytest.fixture(scope="module")
def ball_views():
    from espi3d.camera import Camera, look_at

    views = []
    for k, az in enumerate((45.0, 65.0)):  # a 20 deg table step
        a = np.radians(az)
        centre = np.array([np.cos(a), np.sin(a), np.sqrt(3)]) * 120.0  # 30 deg tilt, 240 mm away
        R, t = look_at(centre, [0.0, 0.0, -6.0])
        cam = Camera("c", "SIMPLE_PINHOLE", 240, 200, (1000.0, 120.0, 100.0), R, t)
        views.append(DenseView(f"v{k}", cam, _render(cam, seed=k)))
    return views, C_BALL, R_BALL


def _sphere_samples(c, R, n=400, seed=0):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    v[:, 2] = np.abs(v[:, 2])
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return c + R * v


def test_rectified_frame_is_orthonormal(ball_views):
    views, c, R = ball_views
    rect = rectify_pair(views[0].camera, views[1].camera, _sphere_samples(c, R))
    if rect["swap"]:
        rect = rectify_pair(views[1].camera, views[0].camera, _sphere_samples(c, R))
    Rn = rect["Rn"]
    np.testing.assert_allclose(Rn @ Rn.T, np.eye(3), atol=1e-12)
    base = views[1].camera.center_mm - views[0].camera.center_mm
    # The rectified x axis is the baseline (up to the order of the pair).
    assert abs(abs(Rn[0] @ base) - np.linalg.norm(base)) < 1e-9


def test_pair_points_lie_on_the_ball(ball_views):
    views, c, R = ball_views
    out = stereo_pair_points(views[0], views[1], _sphere_samples(c, R), DenseOptions())
    assert out is not None
    pts, grey, view = out
    on_ball = pts[:, 2] > c[2]  # the upper half: no cup or plate there
    d = np.abs(np.linalg.norm(pts[on_ball] - c, axis=1) - R)
    assert on_ball.sum() > 3000
    # 1 px of disparity is 0.7 mm of depth here (Z^2 / f B = 240^2 / (1000 * 83)), and SGBM's
    # sub-pixel disparities scatter by ~0.1-0.3 px.
    # The silhouette against the dark room gives some wild matches (the fusion's multi-view
    # support removes them); most points are on the ball.
    good = d < 0.3
    assert good.mean() > 0.7
    assert np.median(d[good]) < 0.15  # mm: ~0.2 px of disparity (measured 0.11)
    assert np.all(np.sum(view * (pts - c) / R, axis=1)[on_ball][d < 0.1] > -0.2)  # seen from outside


def test_voxel_fusion_averages_and_drops_lonely_points():
    rng = np.random.default_rng(3)
    base = rng.uniform(0, 1, (500, 3))
    f = VoxelFusion(0.05)
    view = np.tile([0, 0, 1.0], (500, 1))
    f.add(base, np.full(500, 100.0), view)
    f.add(base + 1e-4, np.full(500, 120.0), view)
    f.add(np.array([[5.0, 5.0, 5.0]]), np.array([10.0]), view[:1])  # an isolated outlier
    pts, grey, v, support = f.result(min_support=2)
    assert not np.any(np.all(np.abs(pts - 5.0) < 0.1, axis=1))
    assert np.allclose(grey[support >= 2].min(), 110.0) or grey.min() >= 100.0


def test_normals_of_a_plane_face_the_viewer():
    rng = np.random.default_rng(4)
    p = np.c_[rng.uniform(0, 1, (2000, 2)), np.zeros(2000)]
    n = estimate_normals(p, np.tile([0, 0, 1.0], (2000, 1)), k=12)
    np.testing.assert_allclose(n, np.tile([0, 0, 1.0], (2000, 1)), atol=1e-6)


def test_discontinuity_mask_flags_steps_and_unmatched_pixels_only():
    H, W = 40, 60
    cols = np.arange(W, dtype=np.float32)
    disp = np.broadcast_to(20.0 + 0.3 * cols, (H, W)).copy()  # a slanted plane: 0.3 px/px, no jump
    disp[:, 30:] += 5.0  # an occluding edge between columns 29 and 30
    valid = np.ones((H, W), bool)
    valid[5:10, 5:10] = False  # an unmatched blob
    m = discontinuity_mask(disp, valid, jump_px=1.0, radius_px=2)
    assert m[:, 27:33].all() and not m[:, 33:].any()  # the two pixels of the step, each grown by 2 px
    assert not m[:, 12:27].any()  # the slant itself is no discontinuity
    assert not m[3:12, 3:12].any()  # unmatched pixels count only with invalid=True
    mi = discontinuity_mask(disp, valid, jump_px=1.0, radius_px=2, invalid=True)
    # the blob's rim (rows 4-10, its pixels and their valid neighbours) grown by 2 px
    assert mi[2:13, 5:10].all() and not mi[1, 5] and not mi[13, 8] and not mi[20, 5]
    assert not mi[20:, 12:27].any()


def test_edge_erosion_drops_the_silhouette_mismatches(ball_views):
    # Against the dark room the ball's silhouette is an occluding edge: SGBM fattens it
    # (background pixels get the ball's disparity), which the erosion of the default options
    # removes, so fewer points lie off the sphere than without it.
    views, c, R = ball_views
    frac_off = []
    for erode in (0, DenseOptions().edge_erode_px):
        pts, _, _ = stereo_pair_points(views[0], views[1], _sphere_samples(c, R), DenseOptions(edge_erode_px=erode))
        d = np.abs(np.linalg.norm(pts - c, axis=1) - R)
        frac_off.append(np.mean(d > 0.3))  # mm: > 0.4 px of disparity off the ball
    assert DenseOptions().edge_erode_px > 0
    assert frac_off[1] < 0.5 * frac_off[0], frac_off  # measured 0.098 -> 0.030


def test_voxel_fusion_sums_do_not_depend_on_the_batching():
    # One bincount over every point in arrival order is the definition; merging batch by batch
    # must give the same sums bit for bit (same additions, same order).
    rng = np.random.default_rng(5)
    batches = [(rng.normal(0, 1, (n, 3)), rng.uniform(0, 255, n), rng.normal(0, 1, (n, 3)))
               for n in (3000, 1, 5000, 2500)]
    every = VoxelFusion(0.2)
    once = VoxelFusion(0.2)
    for p, g, v in batches:
        every.add(p, g, v)
        every._merge()
        once.add(p, g, v)
    once._merge()
    P = np.concatenate([b[0] for b in batches])
    G = np.concatenate([b[1] for b in batches])
    V = np.concatenate([b[2] for b in batches])
    keys = every._encode(np.floor((P - every._origin) / 0.2).astype(np.int64))
    uniq, inv = np.unique(keys, return_inverse=True)
    for f in (every, once):
        np.testing.assert_array_equal(f._keys, uniq)
        for k in range(3):
            np.testing.assert_array_equal(f._sum[:, k], np.bincount(inv, P[:, k], len(uniq)))
            np.testing.assert_array_equal(f._view[:, k], np.bincount(inv, V[:, k], len(uniq)))
        np.testing.assert_array_equal(f._grey, np.bincount(inv, G, len(uniq)))
        np.testing.assert_array_equal(f._count, np.bincount(inv, minlength=len(uniq)))
    for a, b in zip(every.result(2), once.result(2)):
        np.testing.assert_array_equal(a, b)


def test_voxel_fusion_support_counts_the_27_neighbours():
    # the neighbourhood support against a plain count over a dict of voxels; batches that land
    # before, between and after the grid's voxels (the in-place merge's three cases)
    rng = np.random.default_rng(8)
    f = VoxelFusion(0.1)
    seen = {}
    for lo, hi, n in ((0.0, 1.0, 4000), (-1.0, -0.5, 500), (2.0, 2.5, 500), (0.2, 0.4, 3000), (-2, 3, 200)):
        p = rng.uniform(lo, hi, (n, 3))
        f.add(p, np.zeros(n), np.ones((n, 3)))
        f._merge()
        for ijk in map(tuple, np.floor((p - f._origin) / 0.1).astype(int)):
            seen[ijk] = seen.get(ijk, 0) + 1
    keys = f._keys.copy()
    assert np.all(np.diff(keys) > 0) and len(keys) == len(seen)
    pts, _, _, support = f.result(min_support=1)
    offsets = [(a, b, c) for a in (-1, 0, 1) for b in (-1, 0, 1) for c in (-1, 0, 1)]
    ref = {k: sum(seen.get((k[0] + a, k[1] + b, k[2] + c), 0) for a, b, c in offsets) for k in seen}
    got = {tuple(ijk): int(s) for ijk, s in zip(f._decode(keys), support)}
    assert got == ref


def test_outlier_removal_drops_the_far_points_whatever_the_chunk():
    rng = np.random.default_rng(6)
    p = np.c_[rng.uniform(0, 1, (3000, 2)), rng.normal(0, 1e-3, 3000)]
    p[:5, 2] = 0.5  # five points far off the plane
    whole = remove_statistical_outliers(p, 12, 2.5, chunk=len(p))
    assert not whole[:5].any() and whole[5:].mean() > 0.97
    np.testing.assert_array_equal(remove_statistical_outliers(p, 12, 2.5, chunk=7), whole)


def test_normals_do_not_depend_on_the_chunk():
    # each point's fit reads only its own neighbours: any chunk gives the same bits
    rng = np.random.default_rng(7)
    p = np.c_[rng.uniform(0, 1, (5000, 2)), rng.normal(0, 1e-3, 5000)]
    p[:, 2] += 0.2 * p[:, 0] ** 2  # a curved sheet
    view = np.tile([0, 0, 1.0], (5000, 1))
    whole = estimate_normals(p, view, k=16, smooth=True, chunk=len(p))
    for chunk in (333, 4999):
        for a, b in zip(estimate_normals(p, view, k=16, smooth=True, chunk=chunk), whole):
            np.testing.assert_array_equal(a, b)
