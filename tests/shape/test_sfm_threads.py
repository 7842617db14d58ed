"""The final bundle adjustment runs on the SfM options' threads (repeatable results)."""

import cv2  # noqa: F401  (before pycolmap)
import pycolmap
import pytest

from espi3d.shape import sfm


@pytest.mark.parametrize("threads", [1, 3])
def test_final_adjustment_uses_the_options_threads(monkeypatch, threads):
    # Ceres' default is every core, whose reduction order varies from run to run: the poses then
    # differ in their last bits (measured on the full-size sclera), so the option must reach it.
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera(model="SIMPLE_RADIAL", width=640, height=480, params=[800.0, 320.0, 240.0, 0.0])
    cam.camera_id = 1
    rec.add_camera(cam)
    seen = []
    monkeypatch.setattr(sfm.pycolmap, "bundle_adjustment", lambda r, ba: seen.append(ba.ceres.solver_options.num_threads))
    sfm._finish(rec, sfm.SfmOptions(num_threads=threads))
    assert seen == [threads]
