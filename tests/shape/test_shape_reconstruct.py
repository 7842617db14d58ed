"""``espi3d reconstruct``: a plain folder of photographs, no experiment and no markers."""

import argparse
import json
import shutil

import numpy as np
import pytest

from espi3d.errors import StageError
from espi3d.options import from_args
from espi3d.shape import reconstruct_cli
from espi3d.shape.reconstruct import ReconstructConfig, find_images, run_reconstruct
from espi3d.shape.validate import load_middlebury


def _parser():
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--quiet", action="store_true")
    ap = argparse.ArgumentParser()
    reconstruct_cli.register(ap.add_subparsers(), common)
    return ap


def test_cli_flags_come_from_the_config():
    args = _parser().parse_args(["reconstruct", "imgs", "--out", "o", "--scale-images", "a.png,b.png",
                                 "--scale-distance-mm", "12.5", "--sfm.matching", "exhaustive", "--dense.voxel-px", "1.5"])
    cfg = from_args(ReconstructConfig, args)
    assert cfg.scale_images == ("a.png", "b.png") and cfg.scale_distance_mm == 12.5
    assert cfg.sfm.matching == "exhaustive" and cfg.dense.voxel_px == 1.5
    assert ReconstructConfig().sfm.require_all is False  # keep the largest model of a hard set


def test_too_few_images_and_existing_output_are_one_line_errors(tmp_path, middlebury_temple):
    with pytest.raises(StageError, match="need at least 3"):
        find_images(tmp_path)
    (tmp_path / "out").mkdir()
    with pytest.raises(StageError, match="overwrite"):
        run_reconstruct(middlebury_temple, tmp_path / "out")


def test_sub_folders_are_cameras(tmp_path, middlebury_temple):
    names, _ = load_middlebury(middlebury_temple)
    for k, n in enumerate(names[:6]):
        d = tmp_path / ("left" if k % 2 else "right")
        d.mkdir(exist_ok=True)
        shutil.copy(middlebury_temple / n, d / n)
    ims = find_images(tmp_path)
    assert len(ims) == 6 and {im.camera for im in ims} == {"left", "right"}
    assert all(im.name.startswith(im.camera + "/") for im in ims)


@pytest.mark.slow
def test_reconstruct_a_folder_scaled_by_a_known_distance(tmp_path, middlebury_temple):
    names, truth = load_middlebury(middlebury_temple)
    c = {n: -R.T @ t for n, (K, R, t) in truth.items()}
    a, b = names[0], names[5]
    d_mm = 1000 * float(np.linalg.norm(c[a] - c[b]))  # the par files are in metres
    cfg = ReconstructConfig(scale_images=(a, b), scale_distance_mm=d_mm)
    out = run_reconstruct(middlebury_temple, tmp_path / "rec", cfg)
    s = json.loads((out / "summary.json").read_text())
    assert s["registered_images"] == 16 and s["scale_factor"] > 0
    for f in ("cameras.json", "points.ply", "mesh.ply", "colmap"):
        assert (out / f).exists()
    from espi3d.camera import load_cameras

    cams = load_cameras(out / "cameras.json")
    assert abs(np.linalg.norm(cams[a].center_mm - cams[b].center_mm) - d_mm) < 1e-6 * d_mm
    # The temple ring's radius in mm, from the scaled model (truth 0.15 m + a few %).
    est_c = np.array([cams[n].center_mm for n in names])
    true_c = 1000 * np.array([c[n] for n in names])
    r_est = np.mean(np.linalg.norm(est_c - est_c.mean(0), axis=1))
    r_true = np.mean(np.linalg.norm(true_c - true_c.mean(0), axis=1))
    assert abs(r_est / r_true - 1) < 0.02  # scale from one distance: 2 % (centre errors ~0.5 %)
