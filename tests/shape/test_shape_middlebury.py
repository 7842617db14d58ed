"""Structure from motion on real photographs (Middlebury temple/dino sparse rings).

No markers and no rig structure: the reconstruction is aligned to the true camera centres by
a similarity and the centre and rotation errors are checked. Default options throughout: they
follow the images (640x480: upsampled SIFT octave, 8192 features, thresholds from the image
area; 16 views: every pair matched, since the file names are not in ring order).
"""

import numpy as np
import pytest

from espi3d.errors import StageError
from espi3d.shape.sfm import SfmImage, SfmOptions, image_pose, run_sfm
from espi3d.shape.validate import align_cameras, load_middlebury


def test_temple_cameras_match_ground_truth(middlebury_temple, tmp_path):
    names, truth = load_middlebury(middlebury_temple)
    images = [SfmImage(n, "cam", i) for i, n in enumerate(names)]
    rec, info = run_sfm(middlebury_temple, images, tmp_path / "sfm", ordered=False, log_path=tmp_path / "colmap.log")
    assert info["registered_images"] == len(names) == 16
    assert info["options"]["first_octave"] == -1 and info["options"]["matching"] == "exhaustive"
    est = {n: image_pose(rec, n) for n in names}
    res = align_cameras(est, {n: (R, t) for n, (K, R, t) in truth.items()})
    r = res["ring_radius"]
    # Centres within 0.3 % (median) and 0.6 % (max) of the ring radius (measured: mean 0.11 %,
    # max 0.23 %; 0.4 % / 0.9 % before the final robust bundle adjustment).
    assert np.median(res["center_errors"]) < 0.003 * r
    assert np.max(res["center_errors"]) < 0.006 * r
    # Rotations: the principal point (18 px off centre) is refined in the final adjustment,
    # 12 deg half field of view (measured mean 0.12, max 0.21 deg; 0.4-1.4 with it fixed).
    assert info["principal_point_refined"]
    assert np.median(res["rotation_errors_deg"]) < 0.3
    assert np.max(res["rotation_errors_deg"]) < 0.5
    # Self-calibrated focal length within 2 % of the truth (1520-1526 px; measured 1532). A
    # 24 deg field of view leaves focal length and distance nearly interchangeable, and
    # COLMAP's multi-threaded mapper is not bit-repeatable.
    f_true = truth[names[0]][0][0, 0]
    f_est = rec.cameras[next(iter(rec.cameras))].params[0]
    assert abs(f_est - f_true) / f_true < 0.02
    assert (tmp_path / "colmap.log").stat().st_size > 0


@pytest.mark.slow
def test_dino_textureless_is_a_clear_error(middlebury_dino, tmp_path):
    folder = middlebury_dino
    names, _ = load_middlebury(folder)
    images = [SfmImage(n, "cam", i) for i, n in enumerate(names)]
    # The dark, nearly textureless dino yields ~300 SIFT features an image at COLMAP's
    # threshold: SfM cannot chain the 16 views even after every recovery step (it keeps 5,
    # plain pycolmap 4) and, requiring all, must say so and what it tried.
    with pytest.raises(StageError, match="not registered.*after trying.*relaxed"):
        run_sfm(folder, images, tmp_path / "sfm", SfmOptions(), ordered=False, log_path=tmp_path / "colmap.log")
