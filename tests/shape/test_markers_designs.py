"""Markers of every design: either polarity of a disk with a cross, coded squares, and what is seen
when none is found.

The fast tests use synthetic images whose truth is exact; the slow ones simulate the small rig
with each design and run the shape stage's marker step (detection, 3D location, identity and the
similarity of Eq. 4) on the true multi-view cameras moved into an arbitrary reconstruction frame,
so that the registration accuracy of each design is compared on the same geometry.
"""

import json
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from espi3d.camera import Camera
from espi3d.errors import StageError
from espi3d.shape.gcp import (MarkerDesign, MarkerOptions, Similarity, detect_charuco_corners, detect_coded_markers,
                              detect_markers)

from test_shape_gcp import MARKERS, _camera, _render_plate


@pytest.fixture(scope="module")
def plate():
    """A plate seen at an angle: a red-disk design image, its negative, and the true centres (px)."""
    cam = _camera([60.0, -40.0, 120.0])
    img = _render_plate(cam, list(MARKERS.values()))
    truth = np.array([cam.project(np.array([v]))[0][0] for v in MARKERS.values()])
    return img, truth


def _errors(det, truth):
    return np.array([np.min(np.linalg.norm(truth - d["xy"], axis=1)) for d in det])


def test_a_brighter_cross_is_found_in_either_setting(plate):
    img, truth = plate
    neg = 255 - img  # light grey disks (~210 DN) with white crosses: the cross is the brighter
    bright = detect_markers(neg, cross="brighter")
    assert len(bright) == 4 and all(d["cross"] == "brighter" for d in bright)
    # The same sub-pixel accuracy as the darker cross (0.05 px: supersampled rendering, 1.2 DN noise).
    assert _errors(bright, truth).max() < 0.05
    # Grey levels are reported in the image given: the red disk at ~45 DN, its negative at ~210.
    assert all(d["level"] < 80 for d in detect_markers(img)) and all(d["level"] > 170 for d in bright)
    # Looking for the other polarity finds nothing, and says what it saw.
    seen = []
    assert detect_markers(neg, cross="darker", candidates=seen) == []
    assert any(c["reason"] == "no cross of enough contrast" for c in seen)


def test_auto_polarity_and_level_limits(plate):
    img, truth = plate
    both = detect_markers(255 - img, cross="auto")
    assert sorted(d["cross"] for d in both) == ["brighter"] * 4
    # A level window that excludes the disk (its level in the image given) finds nothing.
    assert detect_markers(img, MarkerOptions(min_level_dn=120.0)) == []


def _coded_image(code: int, size=(360, 300), seed=0):
    """A DICT_4X4_50 marker (black square 6 cells, white quiet zone) under a homography, and its
    true centre (COLMAP pixel convention). Rendered at 8x and area-averaged: anti-aliased edges."""
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50)
    cells = 8
    tex = np.full((cells * 40, cells * 40), 0.85)
    bits = cv2.aruco.generateImageMarker(d, code, 6 * 40, borderBits=1) > 127
    tex[40:280, 40:280] = np.where(bits, 0.85, 0.03)
    src = np.array([[0, 0], [320, 0], [320, 320], [0, 320]], np.float32)
    dst = np.array([[95.3, 70.2], [262.1, 88.7], [250.4, 231.9], [83.8, 215.5]], np.float32)
    ss = 8
    H = cv2.getPerspectiveTransform(src, dst * ss)
    big = cv2.warpPerspective(tex, H, (size[0] * ss, size[1] * ss), flags=cv2.INTER_LINEAR, borderValue=0.4)
    img = cv2.resize(big, size, interpolation=cv2.INTER_AREA) * 0.55 * 255
    img = img + np.random.default_rng(seed).normal(0, 1.2, img.shape)
    # warpPerspective maps pixel centres (OpenCV: integers): the texture centre (159.5, 159.5)
    # lands at H x in the big image, whose pixel centres are integers; /8 and +0.5 -> COLMAP.
    c = H @ np.array([159.5, 159.5, 1.0])
    centre = (c[:2] / c[2] + 0.5) / ss
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), centre


def test_coded_marker_id_and_subpixel_centre():
    img, centre = _coded_image(7)
    det = detect_coded_markers(img, "DICT_4X4_50")
    assert [d["id"] for d in det] == [7]
    # The square's edges fitted as lines: a few hundredths of a pixel on a 170 px marker.
    assert np.linalg.norm(det[0]["xy"] - centre) < 0.05
    assert detect_coded_markers(np.full((120, 160), 90, np.uint8)) == []


def test_charuco_corners_with_their_ids():
    """A 5x4 ChArUco board under a homography: the 12 inner corners, each with its id, sub-pixel."""
    d = MarkerDesign(design="charuco", charuco_squares=(5, 4), charuco_square_mm=10.0, charuco_marker_mm=7.0)
    board = cv2.aruco.CharucoBoard((5, 4), 10.0, 7.0, cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    tex = board.generateImage((1000, 800), marginSize=0).astype(np.float64) / 255 * 0.82 + 0.03  # 200 px squares
    ss = 4
    src = np.array([[0, 0], [1000, 0], [1000, 800], [0, 800]], np.float32)
    dst = np.array([[40.3, 52.1], [420.6, 30.2], [455.1, 330.8], [25.7, 300.4]], np.float32)
    H = cv2.getPerspectiveTransform(src, dst * ss)
    big = cv2.warpPerspective(tex, H, (480 * ss, 360 * ss), flags=cv2.INTER_LINEAR, borderValue=0.5)
    img = cv2.resize(big, (480, 360), interpolation=cv2.INTER_AREA) * 0.55 * 255
    img = np.clip(np.rint(img + np.random.default_rng(1).normal(0, 1.2, img.shape)), 0, 255).astype(np.uint8)
    det = detect_charuco_corners(img, d)
    assert sorted(c["id"] for c in det) == list(range(12))
    # True corner k: board corner (mm, row by row) -> texture pixel corner (20 px/mm, OpenCV centres
    # at integers: -0.5) -> H -> /ss, +0.5 (COLMAP).
    corners_mm = board.getChessboardCorners()[:, :2]
    q = np.c_[corners_mm * 20.0 - 0.5, np.ones(len(corners_mm))] @ H.T
    truth = (q[:, :2] / q[:, 2:] + 0.5) / ss
    err = np.array([np.linalg.norm(c["xy"] - truth[c["id"]]) for c in det])
    bias = np.mean([c["xy"] - truth[c["id"]] for c in det], axis=0)
    assert err.max() < 0.15 and np.linalg.norm(bias) < 0.05, (err, bias)  # OpenCV's saddle-point refinement, ~75 px squares


def test_marker_design_checks_its_values():
    assert MarkerDesign().polarities == ("darker", "brighter")
    assert MarkerDesign(cross="brighter").polarities == ("brighter",)
    assert MarkerDesign(disk_diameter_mm=5.0, cross_width_mm=0.4).cross_ratio == pytest.approx(0.16)
    with pytest.raises(ValueError, match="design"):
        MarkerDesign(design="circles")
    with pytest.raises(ValueError, match="not an OpenCV dictionary"):
        MarkerDesign(design="aruco", aruco_dictionary="DICT_9X9_1")


# --- the marker step of the shape stage on the small rig, each design -------------------------
DESIGNS = ("disk_cross", "dark_disk_bright_cross", "aruco")


@pytest.fixture(scope="module")
def rigs(tmp_path_factory):
    """The small ball rig with each marker design (two states: only the multi-view images count)."""
    from espi3d.rig import RigConfig, simulate

    out = {}
    for design in DESIGNS:
        root = tmp_path_factory.mktemp(design) / "exp"
        simulate(root, RigConfig.preset("ball", small=True, states=2, marker_design=design))
        out[design] = root
    return out


# An arbitrary reconstruction frame: COLMAP's scale, orientation and origin are its own.
_ANGLE = np.radians(37.0)
_S0 = Similarity(0.037, np.array([[np.cos(_ANGLE), 0.0, np.sin(_ANGLE)], [0.0, 1.0, 0.0],
                                  [-np.sin(_ANGLE), 0.0, np.cos(_ANGLE)]]), np.array([0.4, -1.2, 3.3]))


def _true_cameras(root: Path, frame: Similarity) -> dict[str, Camera]:
    """Every multi-view image's true camera, in the reconstruction frame ``X_r = frame(X_w)``."""
    from espi3d.camera import load_cameras

    rig = json.loads((root / "truth" / "rig.json").read_text())
    cams = load_cameras(root / "truth" / "cameras.json")
    out = {}
    Rs = frame.rotation
    for cam, poses in rig["multiview_cam_from_world"].items():
        files = sorted((root / "multiview" / cam).iterdir())
        c = cams[cam]
        for f, pose in zip(files, poses):
            R, t = np.array(pose["rotation"]), np.array(pose["translation_mm"])
            # x_c = R X_w + t, X_w = Rs^T (X_r - t_s) / s; scaled so the camera frame is in recon units.
            R2 = R @ Rs.T
            t2 = frame.scale * t - R2 @ frame.translation
            out[f"{cam}/{f.name}"] = Camera(f"{cam}/{f.name}", c.model, c.width, c.height, c.params, R2, t2)
    return out


def _marker_step(root: Path, strip_design: bool = False):
    from espi3d.experiment import load_experiment, read_image
    from espi3d.shape import ShapeConfig
    from espi3d.shape.sfm import SfmImage
    from espi3d.shape.stage import find_gcps

    if strip_design:  # no [gcp.marker]: the detector must find the polarity itself
        p = root / "experiment.toml"
        p.write_text(re.sub(r"\[gcp\.marker\]\n(?:[^\[\n][^\n]*\n|\n)*", "", p.read_text()))
    exp = load_experiment(root)
    rcams = _true_cameras(root, _S0)
    images = [SfmImage(f"{c}/{p.name}", c, j) for c in exp.camera_names for j, p in enumerate(exp.multiview_images(c))]
    grey = {im.name: read_image(root / "multiview" / im.name) for im in images}
    gcp = find_gcps(exp, rcams, images, grey, ShapeConfig(), root / "multiview")
    # Registration: the fitted similarity must undo the frame, seen at the camera centres.
    centres = np.array([c.center_mm for c in rcams.values()])
    true_world = (centres - _S0.translation) @ _S0.rotation / _S0.scale
    centre_err = np.linalg.norm(gcp.S.apply(centres) - true_world, axis=1).max()
    return exp, gcp, centre_err


@pytest.mark.slow
def test_every_design_registers_as_well_as_todays(rigs):
    figures = {}
    for design in DESIGNS:
        exp, gcp, centre_err = _marker_step(rigs[design])
        assert len(gcp.assignment) == 4, design  # every marker located and named
        assert gcp.cross == {"disk_cross": "darker", "dark_disk_bright_cross": "brighter", "aruco": "code"}[design]
        if design == "aruco":
            assert sorted(gcp.assignment) == ["1", "2", "3", "4"]
        figures[design] = (gcp.rms_mm, centre_err)
    ref_rms, ref_centre = figures["disk_cross"]
    # Today's design: ~10 um GCP residual, camera centres within ~0.1 mm (0.13 mm pixels).
    assert ref_rms < 0.03 and ref_centre < 0.3
    for design, (rms, centre) in figures.items():
        # The same accuracy within a factor 2 (plus 5 um / 0.05 mm: the figures are a few um).
        assert rms < 2 * ref_rms + 0.005, (design, figures)
        assert centre < 2 * ref_centre + 0.05, (design, figures)


@pytest.mark.slow
def test_dark_disks_without_a_design_are_found_by_polarity(rigs, tmp_path):
    import shutil

    root = tmp_path / "exp"
    shutil.copytree(rigs["dark_disk_bright_cross"], root)
    exp, gcp, centre_err = _marker_step(root, strip_design=True)
    assert exp.gcp_marker == {}
    assert gcp.cross == "brighter" and len(gcp.assignment) == 4
    assert centre_err < 0.3


@pytest.mark.slow
def test_markers_not_found_say_what_was_seen(rigs, tmp_path):
    import shutil

    root = tmp_path / "exp"
    shutil.copytree(rigs["dark_disk_bright_cross"], root)
    p = root / "experiment.toml"
    # The wrong polarity named: the disks are seen, their crosses are not darker.
    p.write_text(p.read_text().replace('cross = "brighter"', 'cross = "darker"'))
    with pytest.raises(StageError) as e:
        _marker_step(root)
    line = f"error: {e.value}"
    row = re.search(r"^\| `shape-markers-not-found` \|.*\| `(error: [^`]*)` \| 2 \|",
                    (Path(__file__).resolve().parents[2] / "docs" / "errors.md").read_text(), re.M).group(1)
    pattern = re.escape(row).replace("EXP", re.escape(str(root))).replace("…", ".*")
    assert re.fullmatch(pattern, line), line
    assert "\n" not in line and "darker cross: 0 detections" in line and "px" in line
