"""``espi3d reconstruct``: a plain folder of photographs, no experiment; optional markers' frame."""

import argparse
import dataclasses
import json
import re
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import cv2  # noqa: F401  (before pycolmap, see espi3d.shape.sfm)
import numpy as np
import pycolmap
import pytest

from espi3d.camera import load_cameras
from espi3d.errors import StageError
from espi3d.options import from_args
from espi3d.shape import reconstruct_cli
from espi3d.shape.gcp import MarkerOptions
from espi3d.shape.reconstruct import (ReconstructConfig, find_images, read_markers, run_reconstruct,
                                      transform_to_markers)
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


# --- markers: the small virtual rig's multi-view images as a plain folder -------------------------

def _markers_toml(path: Path, markers: dict) -> Path:
    path.write_text("[markers_mm]\n" + "".join(f"{k} = [{', '.join(repr(float(x)) for x in v)}]\n"
                                               for k, v in markers.items()))
    return path


@pytest.fixture(scope="module")
def rig_images(tmp_path_factory):
    """The small ball rig: its multi-view images copied to a plain folder, its markers in their own file."""
    from espi3d.rig import RigConfig, simulate

    base = tmp_path_factory.mktemp("rig_images")
    exp = simulate(base / "exp", RigConfig.preset("ball", small=True, states=2))
    shutil.copytree(exp / "multiview", base / "images")  # images only: no experiment.toml beside them
    layout = tomllib.loads((exp / "experiment.toml").read_text())["gcp"]["markers_mm"]
    return {"exp": exp, "images": base / "images", "layout": layout,
            "markers": _markers_toml(base / "markers.toml", layout), "base": base}


@pytest.fixture(scope="module")
def rig_reconstruction(rig_images):
    """Cameras only (no dense stage, to keep the default tests quick), in the markers' frame."""
    t0 = time.perf_counter()
    out = run_reconstruct(rig_images["images"], rig_images["base"] / "rec", ReconstructConfig(dense_mesh=False),
                          markers=rig_images["markers"])
    return {"out": out, "seconds": time.perf_counter() - t0}


def _true_centres(exp: Path) -> dict[str, np.ndarray]:
    """Every multi-view image's true camera centre (world = markers' frame, mm), from truth/rig.json."""
    rig = json.loads((exp / "truth" / "rig.json").read_text())
    out = {}
    for cam, poses in rig["multiview_cam_from_world"].items():
        for j, p in enumerate(poses):  # position j is multiview/<cam>/<j:04d>.png
            out[f"{cam}/{j:04d}.png"] = -np.array(p["rotation"]).T @ np.array(p["translation_mm"])
    return out


def test_markers_put_the_cameras_in_the_world_frame_in_mm(rig_images, rig_reconstruction):
    out = rig_reconstruction["out"]
    s = json.loads((out / "summary.json").read_text())
    assert s["registered_images"] == s["images"] == 32
    assert "markers' frame" in s["frame"] and s["markers_file"] == str(rig_images["markers"])
    g = s["gcp"]
    assert sorted(g["residuals_mm"]) == sorted(rig_images["layout"]) and g["missing_markers"] == []
    # 4 markers fitted by 7 parameters; measured 0.003 mm RMS and 0.08 px (the shape stage's bounds on
    # this rig are 0.05 mm and 0.3 px: a tenth of its 0.16 mm pixel at the plate).
    assert g["rms_residual_mm"] < 0.05 and max(g["residuals_mm"].values()) < 0.1
    assert g["reprojection_px"] < 0.3
    assert s["scale_factor"] == g["scale"] > 0
    cams = load_cameras(out / "cameras.json")
    truth = _true_centres(rig_images["exp"])
    err = np.array([np.linalg.norm(cams[n].center_mm - c) for n, c in truth.items()])
    # The cameras are 241 mm from the plate with a 14 deg field: focal length and distance are
    # nearly interchangeable, so the error lies along the optical axis (a 0.37 % focal error is
    # 0.9 mm). Measured 0.84 mm mean, 1.21 mm max; bound 1.5 mm = 0.6 % of the working distance,
    # the shape stage's on the same rig.
    assert err.max() < 1.5, err
    measuring = load_cameras(rig_images["exp"] / "truth" / "cameras.json")
    for cam, t in measuring.items():  # the measuring pose is the last position
        assert np.linalg.norm(cams[f"{cam}/0007.png"].center_mm - t.center_mm) < 1.5
    # The sparse model written is in the same frame: its points lie in the rig's scene box (the
    # plate at z = -19.0 mm, 41 mm wide; the ball's top at z = 0), not in COLMAP's units.
    xyz = np.array([p.xyz for p in pycolmap.Reconstruction(str(out / "colmap")).points3D.values()])
    lo, hi = np.percentile(xyz, [5, 95], axis=0)
    assert lo[2] > -20.5 and hi[2] < 1.0 and np.all(np.abs(lo[:2]) < 21.5) and np.all(np.abs(hi[:2]) < 21.5)


def _one_camera(out: Path, camera: str = "cam1") -> pycolmap.Reconstruction:
    """The written model with only ``camera``'s 8 images registered (marker detection on 8 images, not 32)."""
    rec = pycolmap.Reconstruction(str(out / "colmap"))
    keep = {im.frame_id for im in rec.images.values() if im.name.startswith(camera + "/")}
    for fid in list(rec.reg_frame_ids()):
        if fid not in keep:
            rec.deregister_frame(fid)
    return rec


def _paint_out(images: Path, dst: Path, cams: dict, points_mm: list[np.ndarray], radius_mm: float) -> Path:
    """Copy of ``images`` with black disks over the given markers (projected by ``cams``)."""
    for name, cam in cams.items():
        img = cv2.imread(str(images / name), cv2.IMREAD_GRAYSCALE)
        for X in points_mm:
            xy, _ = cam.project(X[None])
            depth = (cam.rotation @ X + cam.translation_mm)[2]
            r = 1.5 * radius_mm * cam.intrinsics["fx"] / depth
            cv2.circle(img, (int(round(xy[0, 0])), int(round(xy[0, 1]))), int(np.ceil(r)), 0, -1)
        (dst / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(dst / name), img)
    return dst


def test_two_markers_give_a_known_distance_between_two_points(rig_images, rig_reconstruction, tmp_path):
    out = rig_reconstruction["out"]
    rec = _one_camera(out)  # already in mm: two markers must scale it by 1
    cams = {n: c for n, c in load_cameras(out / "cameras.json").items() if n.startswith("cam1/")}
    layout = {k: np.array(v) for k, v in rig_images["layout"].items()}
    two = {k: layout[k] for k in ("M1", "M3")}
    # The disks are 2.5 mm in radius (the rig's); paint M2 and M4 out so that only the two listed are seen.
    images = _paint_out(rig_images["images"], tmp_path / "images", cams, [layout["M2"], layout["M4"]], 2.5)
    centres = {n: c.center_mm for n, c in cams.items()}
    g = transform_to_markers(rec, images, two, ReconstructConfig(), source="two.toml")
    # 44 mm apart, each triangulated to about 0.003 mm: the scale is 1 to 1e-4; bound 1e-3.
    assert abs(g["scale"] - 1) < 1e-3 and g["residuals_mm"] is None and g["located_views"] == [8, 8]
    assert g["reprojection_px"] < 0.3
    moved = {im.name: np.asarray(im.projection_center()) for im in rec.images.values() if im.has_pose}
    assert max(np.linalg.norm(moved[n] - g["scale"] * c) for n, c in centres.items()) < 1e-6  # scaled about the origin


def test_markers_not_found_say_what_was_seen(rig_images, rig_reconstruction):
    out = rig_reconstruction["out"]
    rec = _one_camera(out)
    markers = str(rig_images["markers"])
    layout = read_markers(rig_images["markers"])
    exp_dir = str(rig_images["base"])  # docs/errors.md's EXP: the folder of images/ and markers.toml
    # A detector that sees no uniform disk (brighter than 255 DN): nothing is detected at all.
    blind = dataclasses.replace(ReconstructConfig(), marker_detection=MarkerOptions(min_level_dn=255.0))
    with pytest.raises(StageError) as e:
        transform_to_markers(rec, rig_images["images"], layout, blind, source=markers)
    assert _catalogue_line("markers-not-found", EXP=exp_dir).fullmatch(f"error: {e.value}"), str(e.value)
    assert "any of the 8 registered images" in str(e.value)
    # Markers seen, but in fewer images than required: what was seen is listed (detections, images, views).
    few = dataclasses.replace(ReconstructConfig(), min_marker_views=9)
    with pytest.raises(StageError, match=r"found 0 of the 4 markers .*: 32 detections in 8 of 8 registered images "
                       r"\(cam1/0000.png 4, .*\); markers located in >= 9 images: 0 \(views: none\)"):
        transform_to_markers(rec, rig_images["images"], layout, few, source=markers)
    # Four markers in view, two listed: any two would give a scale, so it is refused.
    two = {k: layout[k] for k in ("M1", "M3")}
    with pytest.raises(StageError) as e:
        transform_to_markers(rec, rig_images["images"], two, ReconstructConfig(), source=markers)
    assert _catalogue_line("markers-two-of-more", EXP=exp_dir).fullmatch(f"error: {e.value}"), str(e.value)


ERRORS_MD = Path(__file__).resolve().parents[2] / "docs" / "errors.md"

BAD_MARKER_FILES = {
    "markers-missing": None,
    "markers-syntax": "[markers_mm]\nM1 = [1, 2\n",
    "markers-no-table": "[gcp]\nother = 1\n",
    "markers-not-a-table": "markers_mm = 3\n",
    "markers-bad-value": "[markers_mm]\nM1 = [0, 0, 0]\nM2 = [1, 0]\nM3 = [0, 1, 0]\n",
    "markers-one": "[markers_mm]\nM1 = [0, 0, 0]\n",
    "markers-collinear": "[markers_mm]\nA = [0, 0, 0]\nB = [1, 1, 0]\nC = [2, 2, 0]\n",
    "markers-not-utf8": b"[markers_mm]\n# \xe9\n",
}


def _catalogue_line(case: str, **names: str) -> re.Pattern:
    """docs/errors.md's line of ``case`` as a regex (``…``: any text; ``EXP`` etc.: the given paths)."""
    row = re.search(rf"^\| `{re.escape(case)}` \|.*\| `(error: [^`]*)` \| 2 \|", ERRORS_MD.read_text(), re.M)
    assert row, f"no row {case} in {ERRORS_MD}"
    parts = re.split("(…|" + "|".join(names) + ")", row.group(1))
    return re.compile("".join(".*" if p == "…" else re.escape(names[p]) if p in names else re.escape(p) for p in parts))


@pytest.mark.parametrize("case", sorted(BAD_MARKER_FILES))
def test_bad_marker_file(tmp_path, case):
    text = BAD_MARKER_FILES[case]
    path = tmp_path / "markers.toml"
    if isinstance(text, bytes):
        path.write_bytes(text)
    elif text is not None:
        path.write_text(text)
    line = _catalogue_line(case, EXP=str(tmp_path))
    with pytest.raises(StageError) as e:
        read_markers(path)
    assert line.fullmatch(f"error: {e.value}"), str(e.value)
    # Read before any work: nothing is written.
    with pytest.raises(StageError) as e:
        run_reconstruct(tmp_path / "images", tmp_path / "out", markers=path)
    assert line.fullmatch(f"error: {e.value}") and not (tmp_path / "out").exists() and not list(tmp_path.glob(".out.*"))


def test_an_experiment_toml_is_a_markers_file(tmp_path):
    path = tmp_path / "experiment.toml"
    path.write_text('format_version = 1\n[gcp.markers_mm]\nM1 = [-16.0, -16.0, -14.0]\nM2 = [16, -16, -14]\n'
                    'M3 = [16.0, 16.0, -14.0]\n')
    m = read_markers(path)
    assert sorted(m) == ["M1", "M2", "M3"] and m["M2"].dtype == np.float64 and m["M2"][0] == 16.0


def test_cli_bad_markers_file_exits_2_with_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "espi3d.cli", "reconstruct", str(tmp_path), "--out", str(tmp_path / "o"),
                        "--markers", str(tmp_path / "nope.toml")], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert r.stderr.strip() == f"error: {tmp_path / 'nope.toml'}: no such markers file"
    r = subprocess.run([sys.executable, "-m", "espi3d.cli", "reconstruct", str(tmp_path), "--markers", "m.toml",
                        "--scale-images", "a.png,b.png", "--scale-distance-mm", "3"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "exclude each other" in r.stderr and len(r.stderr.strip().splitlines()) == 1


@pytest.mark.slow
def test_reconstruct_with_markers_end_to_end_dense_cloud_on_the_true_surface(rig_images, tmp_path):
    from espi3d.io import read_ply
    from espi3d.shape.validate import cad_distance

    out = tmp_path / "rec"
    r = subprocess.run([sys.executable, "-m", "espi3d.cli", "reconstruct", str(rig_images["images"]), "--out", str(out),
                        "--markers", str(rig_images["markers"]), "--json"], capture_output=True, text=True, timeout=1200)
    assert r.returncode == 0, r.stderr[-2000:]
    brief = json.loads(r.stdout)
    assert brief["registered_images"] == 32 and brief["gcp_rms_residual_mm"] < 0.05 and brief["missing_markers"] == []
    for f in ("cameras.json", "points.ply", "mesh.ply", "colmap", "summary.json"):
        assert (out / f).exists()
    rig = json.loads((rig_images["exp"] / "truth" / "rig.json").read_text())
    pts = read_ply(out / "points.ply")["vertices"]
    d = np.minimum(cad_distance(pts, rig), cad_distance(pts, rig, specimen=False))  # ball, mount and plate
    # In the markers' frame the cloud lies on the true scene: measured median 29 um, 95 % within 0.2 mm
    # (the ground sample is 0.19 mm per pixel). Bounds: median below half a pixel, 90 % within one.
    assert np.median(d) < 0.1 and np.mean(d < 0.2) > 0.9
