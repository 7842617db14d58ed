"""Structure from motion on real photographs (Middlebury temple/dino sparse rings).

No markers and no rig structure: the reconstruction is aligned to the true camera centres by
a similarity and the centre and rotation errors are checked.
"""

import numpy as np
import pytest

from espi3d.errors import StageError
from espi3d.shape.sfm import SfmImage, SfmOptions, image_pose, run_sfm
from espi3d.shape.validate import align_cameras, load_middlebury


# Middlebury's sparse rings are not in ring order in their file names (latitude flips), and
# 16 views are cheap: match every pair.
# 640x480 photographs: SIFT on the 2x upsampled image (first octave -1) finds enough features.
OPTIONS = SfmOptions(
    matching="exhaustive", first_octave=-1, max_num_features=8192, abs_pose_min_num_inliers=15, init_min_num_inliers=50
)


def test_temple_cameras_match_ground_truth(middlebury_temple, tmp_path):
    names, truth = load_middlebury(middlebury_temple)
    images = [SfmImage(n, "cam", i) for i, n in enumerate(names)]
    rec, info = run_sfm(middlebury_temple, images, tmp_path / "sfm", OPTIONS, log_path=tmp_path / "colmap.log")
    assert info["registered_images"] == len(names) == 16
    est = {n: image_pose(rec, n) for n in names}
    res = align_cameras(est, {n: (R, t) for n, (K, R, t) in truth.items()})
    r = res["ring_radius"]
    # Centres within 1 % (median) and 2 % (max) of the ring radius (measured: 0.4 %, 0.9 %).
    assert np.median(res["center_errors"]) < 0.01 * r
    assert np.max(res["center_errors"]) < 0.02 * r
    # Rotations: the principal point stays at the image centre (fixed during self-calibration)
    # while the true one is 18 px off, which tilts every view by ~0.7 deg (measured 0.4-1.4).
    assert np.median(res["rotation_errors_deg"]) < 1.2
    assert np.max(res["rotation_errors_deg"]) < 2.0
    # Self-calibrated focal length within 5 % of the truth (1520 px). A 24 deg field of view
    # leaves focal length and distance nearly interchangeable; COLMAP's multi-threaded mapper
    # is not bit-repeatable and runs gave 1.8-3.5 %.
    f_true = truth[names[0]][0][0, 0]
    f_est = rec.cameras[next(iter(rec.cameras))].params[0]
    assert abs(f_est - f_true) / f_true < 0.05
    assert (tmp_path / "colmap.log").stat().st_size > 0


@pytest.mark.slow
def test_dino_textureless_is_a_clear_error(middlebury_dino, tmp_path):
    folder = middlebury_dino
    names, _ = load_middlebury(folder)
    images = [SfmImage(n, "cam", i) for i, n in enumerate(names)]
    # The dark, nearly textureless dino yields ~300 SIFT features an image: SfM cannot chain
    # the 16 views and must say so instead of returning a partial model.
    with pytest.raises(StageError, match="not registered|no model|split"):
        run_sfm(folder, images, tmp_path / "sfm", OPTIONS, log_path=tmp_path / "colmap.log")
