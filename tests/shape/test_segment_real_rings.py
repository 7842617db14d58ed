"""The shell rule on real photographs: Middlebury's plaster temple stands on nothing (no clamp, no
plate in view), so the whole reconstructed object is the specimen and the rule must not cut it.

The rings have no markers; the plane the rule starts from is put under the object along the ring's
axis (the normal of the plane through the camera centres: a turntable's axis)."""

import numpy as np
import pytest

from espi3d.shape.reconstruct import reconstruct
from espi3d.shape.segment import detect_shell
from espi3d.shape.validate import reconstruction_poses
from espi3d.visibility import vertex_areas


@pytest.mark.slow
def test_a_real_object_without_a_mount_is_kept_whole(middlebury_temple, tmp_path):
    res = reconstruct(middlebury_temple, tmp_path)
    V, F, G = res["mesh"]["vertices"], res["mesh"]["faces"], res["mesh"]["grey"]
    C = np.array([-R.T @ t for R, t in reconstruction_poses(res["reconstruction"]).values()])
    axis = np.linalg.svd(C - C.mean(0))[2][2]
    if np.dot(C.mean(0) - V.mean(0), axis) < 0:  # towards the cameras' side: up
        axis = -axis
    h = (V - V.mean(0)) @ axis
    region = detect_shell(V, F, G, V.mean(0) + axis * (h.min() - 1e-3 * np.ptp(h)), axis)
    a = vertex_areas(V, F)
    # measured 99.0 % (the rest is the plate margin the rule always leaves out)
    assert a[region.vertex].sum() / a.sum() > 0.97
    assert "no visible mount" in region.info["cut"]
