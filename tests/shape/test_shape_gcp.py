"""Ground control points: detection, triangulation, identity and the similarity of Eq. (4)."""

import numpy as np
import pytest

from espi3d.camera import Camera, look_at
from espi3d.errors import StageError
from espi3d.shape.gcp import MarkerOptions, detect_markers, identify_markers, refine_point, triangulate, umeyama

F_PX = 1600.0  # a 25 mm lens on 15.6 um pixels


def _camera(center, size=(480, 400), params=None):
    R, t = look_at(center, [0.0, 0.0, 0.0])
    w, h = size
    params = params or (F_PX, F_PX, w / 2 + 3.1, h / 2 - 2.4, -0.12, 0.15, 2e-4, -3e-4)
    return Camera("c", "OPENCV", w, h, params, R, t)


def _render_plate(cam, markers, radius=2.5, half_width=0.2, ss=3, seed=0):
    """Grey image of the plane z = 0: a blotchy print, marker disks (0.3) with black crosses."""
    rng = np.random.default_rng(seed)
    h, w = cam.height, cam.width
    off = (np.arange(ss) + 0.5) / ss
    yy, xx = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    acc = np.zeros((h, w))
    coarse = rng.uniform(0.08, 0.8, (64, 64))
    for oy in off:
        for ox in off:
            xy = np.stack([(xx + ox).ravel(), (yy + oy).ravel()], 1)
            o, d = cam.pixel_to_ray(xy)
            s = -o[2] / d[:, 2]
            p = o + s[:, None] * d
            # print: 0.6 mm squares of random grey
            ix = np.clip(((p[:, 0] + 19.2) / 0.6).astype(int), 0, 63)
            iy = np.clip(((p[:, 1] + 19.2) / 0.6).astype(int), 0, 63)
            a = coarse[iy, ix]
            for c in markers:
                dx, dy = p[:, 0] - c[0], p[:, 1] - c[1]
                disk = dx * dx + dy * dy <= radius**2
                a[disk] = 0.30
                a[disk & ((np.abs(dx) <= half_width) | (np.abs(dy) <= half_width))] = 0.03
            acc += a.reshape(h, w)
    img = 255 * 0.55 * acc / ss**2
    img += rng.normal(0, 1.2, img.shape)  # shot + read noise at ~40 DN
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


MARKERS = {"M1": [-10.0, -10.0, 0.0], "M2": [10.0, -10.0, 0.0], "M3": [10.0, 10.0, 0.0], "M4": [-10.0, 9.0, 0.0]}


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(1)
    src = rng.normal(size=(6, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.linalg.det(q))
    dst = 36.4 * src @ R.T + [1.0, -2.0, 200.0]
    S = umeyama(src, dst)
    assert S.scale == pytest.approx(36.4, rel=1e-12)
    np.testing.assert_allclose(S.rotation, R, atol=1e-12)
    np.testing.assert_allclose(S.apply(src), dst, atol=1e-9)


def test_markers_detected_subpixel():
    cam = _camera([60.0, -40.0, 120.0])
    img = _render_plate(cam, list(MARKERS.values()))
    det = detect_markers(img)
    truth = {k: cam.project(np.array([v]))[0][0] for k, v in MARKERS.items()}
    assert len(det) == 4
    for d in det:
        err = min(np.linalg.norm(d["xy"] - t) for t in truth.values())
        # The cross centre is the exact projection of the marker centre; 4x4 supersampling
        # and 1.2 DN noise leave a few hundredths of a pixel.
        assert err < 0.05


def test_no_marker_no_detection():
    cam = _camera([60.0, -40.0, 120.0])
    img = _render_plate(cam, [])
    assert detect_markers(img) == []


def test_triangulate_and_refine_through_distortion():
    X = np.array([3.0, -4.0, 1.5])
    cams = [_camera(c) for c in ([60.0, -40.0, 120.0], [-50.0, -45.0, 125.0], [0.0, 70.0, 110.0])]
    xy = np.array([c.project(X[None])[0][0] for c in cams])
    X0 = triangulate(cams, xy)
    np.testing.assert_allclose(X0, X, atol=1e-6)
    noisy = xy + np.random.default_rng(0).normal(0, 0.05, xy.shape)
    Xr = refine_point(cams, noisy, X0)
    assert np.linalg.norm(Xr - X) < 0.01  # mm: 0.05 px at ~45 px/mm


def test_identify_markers_asymmetric_layout():
    rng = np.random.default_rng(2)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    R = q * np.sign(np.linalg.det(q))
    world = np.array(list(MARKERS.values()))
    order = [2, 0, 3, 1]
    recon = [(world[k] - [1.0, 2.0, 3.0]) @ R / 30.0 for k in order]
    cams = np.array([(np.array([0.0, 0.0, 150.0]) - [1.0, 2.0, 3.0]) @ R / 30.0])
    assignment, S, rms = identify_markers(recon, MARKERS, camera_centers=cams)
    ids = sorted(MARKERS)
    assert {k: ids[order[i]] for i, k in enumerate(range(4))} == {i: m for m, i in assignment.items()}
    assert rms < 1e-9 and S.scale == pytest.approx(30.0)


def test_identify_markers_symmetric_layout_needs_a_hint():
    square = {"M1": [-15.0, -15.0, 0.0], "M2": [15.0, -15.0, 0.0], "M3": [15.0, 15.0, 0.0], "M4": [-15.0, 15.0, 0.0]}
    recon = [np.array(v) / 10.0 for v in square.values()]
    cam = np.array([20.0, 20.0, 20.0])  # nearest to M3 = recon[2]
    with pytest.raises(StageError, match="symmetric"):
        identify_markers(recon, square, camera_centers=cam[None])
    assignment, S, _ = identify_markers(
        recon, square, camera_centers=cam[None], first_camera_center=cam, nearest_to_first_camera="M3"
    )
    assert assignment == {"M1": 0, "M2": 1, "M3": 2, "M4": 3}


def test_too_few_markers_is_an_error():
    with pytest.raises(StageError, match="at least 3"):
        identify_markers([np.zeros(3), np.ones(3)], MARKERS)
