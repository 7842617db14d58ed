"""The shape stage end to end on the small virtual rig, and its errors on bad input."""

import json
import subprocess
import sys

import numpy as np
import pytest

from espi3d.errors import StageError
from espi3d.shape.sfm import SfmImage, SfmOptions, ring_pairs, run_sfm


def test_cv2_png_writer_survives_pycolmap(tmp_path):
    # pycolmap's wheel exports zlib symbols; cv2 must be imported first (our modules do).
    code = (
        "import espi3d.shape.stage, cv2, numpy as np, sys;"
        f"ok = cv2.imwrite(r'{tmp_path / 'x.png'}', np.zeros((8, 8), np.uint8)); sys.exit(0 if ok else 1)"
    )
    assert subprocess.run([sys.executable, "-c", code], timeout=120).returncode == 0
    assert (tmp_path / "x.png").stat().st_size > 0


def test_ring_pairs_follow_the_table_order():
    ims = [SfmImage(f"{c}/{p:04d}.png", c, p) for c in ("a", "b") for p in range(6)]
    pairs = ring_pairs(ims, overlap=2, closed=True)
    assert ("a/0000.png", "a/0005.png") in pairs  # the ring closes
    assert ("a/0000.png", "a/0003.png") not in pairs
    assert not any(x[0] == "a" and y[0] == "b" for x, y in pairs)
    assert len(pairs) == 2 * 6 * 2
    cross = ring_pairs(ims, overlap=0, closed=True, cross_offsets={("a", "b"): 2}, cross_window=1)
    assert ("a/0000.png", "b/0002.png") in cross and ("a/0000.png", "b/0001.png") in cross
    assert len(cross) == 6 * 3


def test_textureless_images_are_a_clear_error(tmp_path):
    import cv2

    rng = np.random.default_rng(0)
    for k in range(4):
        img = np.full((120, 160), 128, np.uint8) + rng.integers(0, 2, (120, 160), dtype=np.uint8)
        (tmp_path / "img" / "cam").mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(tmp_path / "img" / "cam" / f"{k:04d}.png"), img)
    ims = [SfmImage(f"cam/{k:04d}.png", "cam", k) for k in range(4)]
    with pytest.raises(StageError, match="no model|not registered"):
        run_sfm(tmp_path / "img", ims, tmp_path / "sfm", SfmOptions(), log_path=tmp_path / "log")


def test_too_few_images_is_a_clear_error(tmp_path):
    with pytest.raises(StageError, match="at least 3"):
        run_sfm(tmp_path, [SfmImage("a.png", "c", 0)], tmp_path / "sfm")


@pytest.fixture(scope="module")
def small_ball(tmp_path_factory):
    from espi3d.rig import RigConfig, simulate

    root = tmp_path_factory.mktemp("ball") / "exp"
    simulate(root, RigConfig.preset("ball", small=True, states=2))
    return root


@pytest.mark.slow
def test_shape_end_to_end_small_ball(small_ball, tmp_path):
    from espi3d.camera import load_cameras
    from espi3d.experiment import load_experiment
    from espi3d.shape import ShapeConfig, run_shape
    from espi3d.shape.validate import validate_experiment

    exp = load_experiment(small_ball)
    cfg = ShapeConfig()  # the rig's asymmetric marker layout identifies the markers
    out = run_shape(exp, tmp_path / "results", cfg)
    for name in ("points.ply", "mesh.ply", "summary.json", "colmap.log"):
        assert (out / name).exists()
    assert (out / "colmap" / "cameras.bin").exists()
    cams = load_cameras(tmp_path / "results" / "cameras.json")
    assert sorted(cams) == exp.camera_names
    # The same options and images again: current, kept as it is; other options: refused unless overwrite.
    made = (out / "mesh.ply").stat().st_mtime_ns
    assert run_shape(exp, tmp_path / "results", cfg) == out
    assert (out / "mesh.ply").stat().st_mtime_ns == made
    import dataclasses

    with pytest.raises(StageError, match="exist"):
        run_shape(exp, tmp_path / "results", dataclasses.replace(cfg, plate_margin_mm=0.6))
    r = validate_experiment(small_ball, tmp_path / "results")
    assert r["registered_images"] == r["total_images"] == 32
    # Small rig (0.16 mm pixels, 45 deg table steps): measured 0.09 px, 0.6 mm, 82 um.
    assert r["gcp_reprojection_px"] < 0.3
    assert r["camera_center_error_mm"] < 1.5
    assert r["mu_abs_um"] < 150
    assert r["n_points"] > 50000
    s = json.loads((out / "summary.json").read_text())
    assert "config" in s and s["gcp"]["rms_residual_mm"] < 0.05


@pytest.mark.slow
def test_missing_markers_is_a_clear_error(small_ball, tmp_path):
    import dataclasses

    from espi3d.experiment import load_experiment
    from espi3d.shape import ShapeConfig, run_shape
    from espi3d.shape.gcp import MarkerOptions

    exp = load_experiment(small_ball)
    # A detector that cannot see the marker disks (too large a minimum radius) must fail
    # clearly, and leave no results behind.
    cfg = dataclasses.replace(ShapeConfig(), markers=MarkerOptions(min_radius_px=200.0))
    with pytest.raises(StageError, match="markers"):
        run_shape(exp, tmp_path / "results", cfg)
    assert not (tmp_path / "results" / "shape").exists()
    assert not (tmp_path / "results" / "cameras.json").exists()
