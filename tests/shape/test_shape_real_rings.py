"""SfM and dense stereo on real photographs against ground truth, and against plain COLMAP.

Middlebury's rings (640x480, calibrated cameras in ``*_par.txt``): the file names are not in
ring order, there are no markers, so espi3d's defaults must find the pairs from the images,
choose the SIFT and mapper settings from the image size and refine the principal point (a
12 deg half field of view). The plain pycolmap baseline (its defaults end to end) is run in
the same test, on the same machine.
"""

import numpy as np
import pytest

from espi3d.shape.reconstruct import find_images, reconstruct
from espi3d.shape.sfm import SfmImage, SfmOptions, resolve_options, run_sfm, views_within
from espi3d.shape.validate import align_cameras, load_middlebury, plain_colmap, reconstruction_poses, silhouette_fraction

from conftest import shared_dir


@pytest.fixture(scope="module")
def temple_ring():
    p = shared_dir() / "data" / "real" / "templeRing"
    if not p.exists():
        pytest.skip("Middlebury templeRing not found under ../shared/data/real")
    return p.resolve()


def _errors(rec, truth):
    res = align_cameras(reconstruction_poses(rec), {n: (R, t) for n, (K, R, t) in truth.items()})
    return res, 100 * res["center_errors"] / res["ring_radius"]


def test_options_follow_the_image_size():
    small = resolve_options(SfmOptions(), (640, 480), 47, ordered=False)
    rig = resolve_options(SfmOptions(), (1280, 1024), 80, ordered=True)
    # 640x480: the upsampled octave, 8192 features, thresholds ~ sqrt(area) (15 / 50).
    assert (small.first_octave, small.max_num_features, small.max_image_size) == (-1, 8192, 640)
    assert (small.abs_pose_min_num_inliers, small.init_min_num_inliers) == (15, 50)
    assert small.matching == "similarity"  # order unknown and too many images for every pair
    # The rig keeps the values measured on it (Table 1).
    assert (rig.first_octave, rig.max_num_features, rig.max_image_size) == (0, 4096, 1280)
    assert (rig.abs_pose_min_num_inliers, rig.init_min_num_inliers, rig.matching) == (30, 100, "ring")
    assert resolve_options(SfmOptions(), (640, 480), 16, ordered=False).matching == "exhaustive"
    # A value given explicitly is kept.
    assert resolve_options(SfmOptions(first_octave=0), (640, 480), 16).first_octave == 0


def _look_at(C, target):
    """cam_from_world rotation of a camera at C looking at target (rows: x, y, optical axis)."""
    z = (target - C) / np.linalg.norm(target - C)
    x = np.cross([0.0, 0.0, 1.0], z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z])


def test_views_within_closes_a_ring_gap_and_skips_far_views():
    # Views every 10 deg from 0 to 320 deg (a 40 deg gap between the ends), looking at the
    # centre: with 45 deg, the pairs 10-40 deg apart and no others, the gap's two ends included.
    deg = np.arange(0.0, 321.0, 10.0)
    a = np.radians(deg)
    C = np.stack([np.cos(a), np.sin(a), np.zeros(len(a))], 1)
    R = np.array([_look_at(c, np.zeros(3)) for c in C])
    pairs = set(views_within(R, C, np.zeros(3), 45.0))
    for i in range(len(C)):
        for j in range(i + 1, len(C)):
            d = min(deg[j] - deg[i], 360 - (deg[j] - deg[i]))
            assert ((i, j) in pairs) == (d <= 40), (deg[i], deg[j])
    assert (0, len(C) - 1) in pairs
    # Parallel optical axes but far apart: the rays to the scene point are 90 deg apart.
    R2 = np.stack([np.eye(3), np.eye(3)])
    C2 = np.array([[0.0, 0, -1], [1.0, 0, 0]])
    assert views_within(R2, C2, np.zeros(3), 45.0) == []


@pytest.mark.slow
def test_temple_ring_defaults_beat_plain_colmap(temple_ring, tmp_path):
    names, truth = load_middlebury(temple_ring)
    assert len(names) == 47
    images = [SfmImage(n, "cam", i) for i, n in enumerate(names)]
    rec, info = run_sfm(temple_ring, images, tmp_path / "sfm", ordered=False, log_path=tmp_path / "colmap.log")
    assert info["registered_images"] == 47
    assert info["principal_point_refined"]
    res, pct = _errors(rec, truth)
    base = plain_colmap(temple_ring, names, tmp_path / "plain")
    assert base.num_reg_images() == 47
    _, base_pct = _errors(base, truth)
    # Camera centres, % of the ring radius (measured: espi3d mean 0.113, max 0.37; plain
    # pycolmap 0.868, max 3.66).
    assert np.mean(pct) <= 0.5 * np.mean(base_pct)
    assert np.mean(pct) <= 0.25
    # Rotations, every view: the principal point (true one 18 px off centre) refined in the
    # final robust adjustment, and the ring's 32 deg gap (views 5 and 41) closed by the nearby
    # views of the first model (measured mean 0.138 deg, max 0.222 at view 6; 0.39 at view 41
    # with the gap open; plain pycolmap mean 0.797, max 1.11).
    assert info["attempts"][-1].endswith("matched and triangulated")
    assert np.mean(res["rotation_errors_deg"]) <= 0.3
    assert np.max(res["rotation_errors_deg"]) <= 0.3


@pytest.mark.slow
def test_dino_registers_at_least_what_plain_colmap_does(middlebury_dino, tmp_path):
    names, _ = load_middlebury(middlebury_dino)
    images = [SfmImage(n, "cam", i) for i, n in enumerate(names)]
    rec, info = run_sfm(middlebury_dino, images, tmp_path / "sfm", SfmOptions(require_all=False), ordered=False)
    base = plain_colmap(middlebury_dino, names, tmp_path / "plain")
    n_base = base.num_reg_images() if base is not None else 0
    assert info["registered_images"] >= n_base
    assert len(info["attempts"]) >= 1 and info["unregistered"] == [n for n in names if rec.find_image_with_name(n)
                                                                   is None or not rec.find_image_with_name(n).has_pose]


@pytest.mark.slow
def test_temple_dense_points_inside_silhouettes(middlebury_temple, tmp_path):
    import cv2
    from espi3d.shape.gcp import umeyama

    names, truth = load_middlebury(middlebury_temple)
    assert len(find_images(middlebury_temple)) == len(names)
    res = reconstruct(middlebury_temple, tmp_path)
    assert res["summary"]["registered_images"] == 16
    est = reconstruction_poses(res["reconstruction"])
    ce = np.array([-R.T @ t for R, t in (est[n] for n in names)])
    ct = np.array([-R.T @ t for R, t in ((truth[n][1], truth[n][2]) for n in names)])
    S = umeyama(ce, ct)
    pts = S.apply(res["cloud"]["points"])
    grey = {n: cv2.imread(str(middlebury_temple / n), cv2.IMREAD_GRAYSCALE) for n in names}
    frac = silhouette_fraction(pts, truth, grey)
    # The fused cloud lies on the temple: >= 99 % of it inside every true silhouette (3 px of
    # slack for the calibration; measured 99.6 %); the same cloud 1.2x too large has 70 % in
    # the worst view, points uniform in its bounding box 54 %.
    assert min(frac.values()) >= 0.99
    # Fusion keeps most stereo points: a 0.75 px voxel (measured 88 %; 15 % at 0.2 px and a
    # few % at the rig's former 0.03 mm, 0.1 px here, where the support test finds no partner).
    d = res["summary"]["dense"]
    assert d["n_points"] >= 0.5 * d["raw_points"]
