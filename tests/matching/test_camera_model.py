"""Camera model of Eq. (3): round trips and agreement with COLMAP's own projection."""

import cv2  # noqa: F401  (before pycolmap: see espi3d.cli)
import numpy as np
import pycolmap
import pytest

from espi3d.camera import CAMERA_MODELS, Camera, look_at, pixel_to_index

# Realistic intrinsics (f ~ 5000 px for a 50 mm lens on 4.8 um pixels at 640x512) and mild distortion.
PARAMS = {
    "SIMPLE_PINHOLE": (5000.0, 321.0, 255.0),
    "PINHOLE": (5000.0, 4990.0, 321.0, 255.0),
    "SIMPLE_RADIAL": (5000.0, 321.0, 255.0, -0.3),
    "RADIAL": (5000.0, 321.0, 255.0, -0.3, 0.8),
    "OPENCV": (5000.0, 4990.0, 321.0, 255.0, -0.3, 0.8, 1e-3, -2e-3),
    "FULL_OPENCV": (5000.0, 4990.0, 321.0, 255.0, -0.3, 0.8, 1e-3, -2e-3, 0.5, 0.05, 0.02, 0.01),
}


def _camera(model):
    R, t = look_at([120.0, -80.0, 210.0], [0.0, 0.0, -3.0])
    return Camera("cam", model, 640, 512, PARAMS[model], R, t)


def _points_in_view(cam, n=500, seed=0):
    rng = np.random.default_rng(seed)
    xy = np.stack([rng.uniform(0, cam.width, n), rng.uniform(0, cam.height, n)], axis=1)
    o, d = cam.pixel_to_ray(xy)
    depth = rng.uniform(200.0, 300.0, n)
    return xy, o + d * depth[:, None]


def test_look_at_is_a_rotation_and_looks_at_target():
    R, t = look_at([120.0, -80.0, 210.0], [0.0, 0.0, -3.0])
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    cam = Camera("c", "PINHOLE", 640, 512, (5000.0, 5000.0, 320.0, 256.0), R, t)
    xy, z = cam.project(np.array([[0.0, 0.0, -3.0]]))
    np.testing.assert_allclose(xy[0], [320.0, 256.0], atol=1e-9)  # target on the principal point
    assert z[0] > 0
    np.testing.assert_allclose(cam.center_mm, [120.0, -80.0, 210.0], atol=1e-9)


@pytest.mark.parametrize("model", sorted(CAMERA_MODELS))
def test_project_then_pixel_to_ray_round_trip(model):
    cam = _camera(model)
    xy, pts = _points_in_view(cam)
    xy2, z = cam.project(pts)
    np.testing.assert_allclose(xy2, xy, atol=1e-6)  # px; Newton undistortion converges to 1e-14
    assert np.all(z > 0)
    o, d = cam.pixel_to_ray(xy2)
    # the point lies on its pixel's ray: distance from the ray, mm
    v = pts - o
    off = v - np.einsum("ij,ij->i", v, d)[:, None] * d
    assert np.abs(np.linalg.norm(off, axis=1)).max() < 1e-6
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)


@pytest.mark.parametrize("model", sorted(CAMERA_MODELS))
def test_projection_matches_pycolmap(model):
    cam = _camera(model)
    _, pts = _points_in_view(cam, seed=1)
    pc = pycolmap.Camera(model=model, width=cam.width, height=cam.height, params=list(cam.params))
    ref = np.asarray(pc.img_from_cam(cam.world_to_cam(pts)))
    xy, _ = cam.project(pts)
    np.testing.assert_allclose(xy, ref, atol=1e-6)  # px: same formulas as COLMAP's models.h
    # and the inverse: COLMAP's cam_from_img gives the normalised ray (x/z, y/z)
    back = np.asarray(pc.cam_from_img(xy))
    o, d = cam.pixel_to_ray(xy)
    dc = d @ cam.rotation.T
    np.testing.assert_allclose(dc[:, :2] / dc[:, 2:], back[:, :2], atol=1e-8)


def test_points_behind_camera_do_not_project():
    cam = _camera("OPENCV")
    behind = cam.center_mm - 50.0 * cam.optical_axis
    xy, z = cam.project(behind[None])
    assert z[0] < 0 and np.isnan(xy).all()


def test_pixel_centre_convention():
    # the centre of pixel [row 3, col 7] is (x, y) = (7.5, 3.5)
    np.testing.assert_allclose(pixel_to_index(np.array([[7.5, 3.5]])), [[3.0, 7.0]])
