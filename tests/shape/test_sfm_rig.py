"""Structure from motion with COLMAP's rig model (``SfmOptions.rig``) on the small virtual rig."""

import dataclasses
import json
import shutil

import numpy as np
import pytest

from espi3d.shape.sfm import SfmImage, SfmOptions, image_pose, rig_bootstrap_images, rig_problem, run_sfm
from espi3d.shape.validate import align_cameras


def _grid(cams=("cam1", "cam2"), n=4):
    return [SfmImage(f"{c}/{p:04d}.png", c, p) for c in cams for p in range(n)]


def test_rig_problem_names_what_breaks_the_rig():
    assert rig_problem(_grid()) is None
    assert rig_problem(_grid(("cam1",))) == "one camera"
    ims = _grid()[:-1]  # cam2 lacks position 3
    assert "same table positions" in rig_problem(ims)
    ims = _grid()
    ims[5] = SfmImage("cam2/other.png", "cam2", 1)  # COLMAP groups frames by the name after the folder
    assert "different file names" in rig_problem(ims)
    ims = _grid()
    ims[0] = SfmImage("elsewhere/0000.png", "cam1", 0)
    assert "not a file of folder cam1/" in rig_problem(ims)


def test_rig_bootstrap_takes_the_best_tied_camera_and_its_best_partners():
    ims = _grid(("a", "b", "c"), 4)
    inl = {("a/0000.png", "b/0002.png"): 80, ("a/0001.png", "b/0003.png"): 60, ("a/0002.png", "b/0000.png"): 40,
           ("b/0001.png", "c/0003.png"): 200, ("a/0000.png", "c/0001.png"): 10}
    # b has the most cross-camera inliers (380): its sequence, then the best two of a and the one of c.
    ref, names = rig_bootstrap_images(ims, inl, min_inliers=30)
    assert ref == "b"
    assert names == [f"b/{p:04d}.png" for p in range(4)] + ["a/0000.png", "a/0001.png", "c/0003.png"]
    # c tied to nothing with enough inliers: no bootstrap (the caller maps without rig).
    del inl[("b/0001.png", "c/0003.png")]
    assert rig_bootstrap_images(ims, inl, min_inliers=30) is None


def test_unknown_rig_option_is_refused():
    with pytest.raises(ValueError, match="rig="):
        SfmOptions(rig="yes")


# The small ball (four cameras, eight table positions, 32 images), SIFT run once at the
# low-texture threshold the stage falls back to there, and no final robust adjustment (the
# same for both paths): the rig's mapping takes a few seconds.
FAST = SfmOptions(peak_threshold=0.0013, min_features_per_image=0, final_ba_loss_scale_px=0.0)


@pytest.fixture(scope="module")
def ball(tmp_path_factory):
    from espi3d.rig import RigConfig, simulate

    root = tmp_path_factory.mktemp("ball") / "exp"
    simulate(root, RigConfig.preset("ball", small=True, states=2))
    truth = json.loads((root / "truth" / "rig.json").read_text())
    cams = sorted(truth["multiview_cam_from_world"])
    images = [SfmImage(f"{c}/{p:04d}.png", c, p) for c in cams for p in range(len(truth["table_angles_deg"]))]
    return root, images, truth


def _errors(rec, images, truth):
    est = {im.name: image_pose(rec, im.name) for im in images}
    tp = {im.name: (np.array(truth["multiview_cam_from_world"][im.camera][im.position]["rotation"]),
                    np.array(truth["multiview_cam_from_world"][im.camera][im.position]["translation_mm"]))
          for im in images}
    a = align_cameras(est, tp)
    return float(a["center_errors"].max()), float(a["rotation_errors_deg"].max())


def _run(ball, work, mode):
    root, images, truth = ball
    return run_sfm(root / "multiview", images, work, dataclasses.replace(FAST, rig=mode), closed_ring=True,
                   table_angles_deg=truth["table_angles_deg"], log_path=work / "colmap.log")


@pytest.fixture(scope="module")
def rig_run(ball, tmp_path_factory):
    return _run(ball, tmp_path_factory.mktemp("sfm_rig"), "auto")


def test_rig_registers_every_image_as_frames_of_one_rig(rig_run, ball):
    _, images, truth = ball
    rec, info = rig_run
    n_cams = len(truth["multiview_cam_from_world"])
    assert info["rig"]["used"] and info["rig"]["why_not"] is None
    assert info["registered_images"] == info["total_images"] == len(images)
    # One rig of the four cameras, one frame per table position holding its four images.
    assert rec.num_rigs() == 1 and next(iter(rec.rigs.values())).num_sensors() == n_cams
    assert rec.num_frames() == len(images) // n_cams
    assert all(len(list(f.image_ids)) == n_cams for f in rec.frames.values())
    # The sensor poses came from a model of one camera's sequence and the best-tied images of the others.
    assert info["rig"]["bootstrap_images"] < len(images) // 2


def test_rig_poses_match_the_truth(rig_run, ball):
    _, images, truth = ball
    centre_mm, rotation_deg = _errors(rig_run[0], images, truth)
    # Small rig (0.16 mm pixels at 256 mm), these options: one pose per image measured 0.67 mm and
    # 0.24 deg at most, the rig 0.62 mm and 0.21 deg; worse than one pose per image by a fifth fails.
    assert centre_mm < 0.8, centre_mm
    assert rotation_deg < 0.29, rotation_deg
    # Each camera's rotation between table positions is the table's (only the table turns):
    # measured 0.008 deg with the rig, 0.055 deg without.
    assert rig_run[1]["table_angle_error_deg"] < 0.03


def _same(rec_a, rec_b, names) -> bool:
    for n in names:
        a, b = rec_a.find_image_with_name(n).cam_from_world(), rec_b.find_image_with_name(n).cam_from_world()
        if not (np.array_equal(np.asarray(a.rotation.quat), np.asarray(b.rotation.quat))
                and np.array_equal(np.asarray(a.translation), np.asarray(b.translation))):
            return False
    return all(np.array_equal(rec_a.cameras[i].params, rec_b.cameras[i].params) for i in rec_a.cameras)


@pytest.mark.slow
def test_rig_is_as_good_as_one_pose_per_image_and_repeatable(rig_run, ball, tmp_path):
    _, images, truth = ball
    rec, info = _run(ball, tmp_path / "none", "none")
    assert not info["rig"]["used"] and info["rig"]["why_not"] == "rig='none'"
    assert rec.num_frames() == len(images)  # one frame (and pose) per image
    c_rig, r_rig = _errors(rig_run[0], images, truth)
    c_one, r_one = _errors(rec, images, truth)
    assert c_rig <= max(1.25 * c_one, c_one + 0.1), (c_rig, c_one)
    assert r_rig <= max(1.25 * r_one, r_one + 0.05), (r_rig, r_one)
    again, _ = _run(ball, tmp_path / "again", "auto")
    assert _same(again, rig_run[0], [im.name for im in images])  # one thread: the same bits


@pytest.mark.slow
def test_auto_without_a_rig_is_the_plain_path(ball, tmp_path):
    root, images, _ = ball
    # Other file names in one camera's folder: COLMAP cannot group the frames, 'auto' is the plain path, bit for bit.
    renamed = tmp_path / "renamed"
    shutil.copytree(root / "multiview", renamed)
    ims = []
    for im in images:
        name = im.name if im.camera != "cam2" else f"cam2/view{im.position:02d}.png"
        if name != im.name:
            (renamed / im.name).rename(renamed / name)
        ims.append(SfmImage(name, im.camera, im.position))
    rec_auto, info = run_sfm(renamed, ims, tmp_path / "a", dataclasses.replace(FAST, rig="auto"), closed_ring=True)
    assert not info["rig"]["used"] and "different file names" in info["rig"]["why_not"]
    rec_none, _ = run_sfm(renamed, ims, tmp_path / "n", dataclasses.replace(FAST, rig="none"), closed_ring=True)
    assert _same(rec_auto, rec_none, [im.name for im in ims])
