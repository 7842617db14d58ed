"""The rig family (issue 18): each member simulated at a tiny size writes the geometry it was asked for."""

from __future__ import annotations

import math
import tomllib

import cv2  # noqa: F401  (before anything that may import pycolmap)
import h5py
import numpy as np
import pytest

from espi3d.camera import load_cameras
from espi3d.cli import build_parser
from espi3d.experiment import load_experiment
from espi3d.io import read_ply
from espi3d.rig import RIGS, RigConfig, rig_preset, simulate, true_regions
from espi3d.rig.cli import config_from_args
from espi3d.rig.render import principal_offsets_px
from espi3d.rig.specimens import MATERIAL_MOUNT, MATERIAL_PAINT, build_specimen, cast_rays

# Tiny frames, few views and states: the geometry is the same as at --small size (same field of
# view: 160x128 pixels of twice the pitch), only the data are fewer.
TINY = dict(width_px=160, height_px=128, pixel_size_um=38.4, positions=3, states=2, supersampling=1,
            truth_spacing_mm=0.3)


@pytest.fixture(scope="module")
def family(tmp_path_factory):
    """Every member of the family (but the default, tested in tests/rig) simulated once at tiny size."""
    root = tmp_path_factory.mktemp("family")
    out = {}
    for name in RIGS:
        if name == "default":
            continue
        cfg = rig_preset(name, small=True, seed=5, **TINY)
        simulate(root / name, cfg)
        out[name] = (root / name, cfg)
    return out


def _axis_angles(cams) -> tuple[np.ndarray, np.ndarray]:
    """Each camera's tilt from the vertical (deg) and the azimuth of its centre (deg, 0..360)."""
    tilt, az = [], []
    for cam in cams.values():
        view = cam.rotation.T @ [0.0, 0.0, 1.0]  # optical axis in the world frame (looks down)
        tilt.append(math.degrees(math.acos(-view[2])))
        c = cam.center_mm
        az.append(math.degrees(math.atan2(c[1], c[0])) % 360.0)
    return np.array(tilt), np.array(az)


@pytest.mark.parametrize("name", [n for n in RIGS if n != "default"])
def test_cameras_as_asked(family, name):
    """Camera count, names, tilt and azimuths in the written experiment and its truth cameras."""
    root, cfg = family[name]
    exp = load_experiment(root)
    n = RIGS[name].get("n_cameras", 4)
    assert exp.camera_names == [f"cam{k + 1}" for k in range(n)]
    toml = tomllib.loads((root / "experiment.toml").read_text())
    assert len(toml["cameras"]) == n
    assert len(exp.multiview_images(f"cam{n}")) == cfg.positions
    with exp.espi_stack(f"cam{n}") as st:
        assert st.shape == (cfg.states, cfg.phase_steps, cfg.height_px, cfg.width_px)
    cams = load_cameras(root / "truth" / "cameras.json")
    tilt, az = _axis_angles(cams)
    # the cameras aim at a point on the Z axis: the optical axis's tilt is the configured angle
    assert np.allclose(tilt, RIGS[name].get("camera_angle_deg", 30.0), atol=1e-6)
    # evenly spread from 45 deg
    assert np.allclose(az, (45.0 + 360.0 * np.arange(n) / n) % 360.0, atol=1e-6)
    assert toml["espi"]["wavelength_nm"] == RIGS[name].get("wavelength_nm", 532.0)


def test_principal_points_drawn_within_the_bound(family):
    root, cfg = family["five_cam_25deg_633nm_offsets"]
    cams = load_cameras(root / "truth" / "cameras.json")
    off = np.array([[c.params[2] - c.width / 2, c.params[3] - c.height / 2] for c in cams.values()])
    assert np.allclose(off, principal_offsets_px(cfg), atol=1e-9)
    assert np.all(np.abs(off) <= 6.0)
    # drawn, not the fixed table: ten uniform draws in +-6 px spread over several px
    assert np.ptp(off) > 3.0
    # a different seed draws other offsets; the same seed the same
    assert not np.allclose(principal_offsets_px(cfg.replace(seed=6)), off)
    assert np.array_equal(principal_offsets_px(cfg.replace()), principal_offsets_px(cfg))


def test_beam_marker_and_layout_recorded(family):
    toml = tomllib.loads((family["five_cam_25deg_633nm_offsets"][0] / "experiment.toml").read_text())
    d = np.asarray(toml["illumination"]["direction"])
    assert math.degrees(math.acos(-d[2] / np.linalg.norm(d))) == pytest.approx(8.0, abs=1e-9)
    assert toml["gcp"]["marker"]["cross"] == "brighter"
    sq = tomllib.loads((family["aruco_square"][0] / "experiment.toml").read_text())
    assert sq["gcp"]["marker"]["design"] == "aruco"
    xy = np.array([v[:2] for v in sq["gcp"]["markers_mm"].values()])
    ang = np.sort(np.degrees(np.arctan2(xy[:, 1], xy[:, 0])) % 360.0)
    assert np.allclose(np.diff(ang), 90.0, atol=1e-9)  # a square: no asymmetry to tell them apart


def test_every_option_recorded_in_truth(family):
    """truth/rig.json rebuilds the same config, and the truth field is that of its geometry."""
    import json

    for name, (root, cfg) in family.items():
        rig = json.loads((root / "truth" / "rig.json").read_text())
        assert RigConfig.from_dict(rig["config"]) == cfg, name
        assert rig["config"]["family"] == name
        with h5py.File(root / "truth" / "displacement.h5") as f:
            assert json.loads(f.attrs["config_json"]) == rig["config"]


def _stump_vertices(root, onh):
    """truth/shape.ply vertices on the stump's flank (normal at the flank's angle to the axis)."""
    mesh = read_ply(root / "truth" / "shape.ply")
    v, n = np.asarray(mesh["vertices"], float), np.asarray(mesh["normals"], float)
    a = np.asarray(onh["axis"])
    k = math.tan(math.radians(onh["flank_deg"]))
    # PLY normals are float32: 1e-6 tells the flank (n . a = sin(flank)) from the shell (~cos(tilt))
    on_flank = np.abs(n @ a - k / math.sqrt(1 + k * k)) < 1e-6
    # (the shell vertex facing along the axis lies millimetres off it)
    w = v - np.asarray(onh["top_mm"])
    near_axis = np.linalg.norm(w - np.outer(w @ a, a), axis=1) < onh["radius_mm"] + 0.1
    on_top = (np.abs(n @ a - 1.0) < 1e-6) & near_axis
    return v, on_flank, on_top, a


@pytest.mark.parametrize("name", ["five_cam_25deg_633nm_offsets", "six_cam_steep_stump"])
def test_tilted_stump_in_truth(family, name):
    """The stump in truth/scene.ply and truth/shape.ply: its height, tilt and flank as asked."""
    root, cfg = family[name]
    onh = build_specimen(cfg).features["onh"]
    v, on_flank, on_top, a = _stump_vertices(root, onh)
    assert math.degrees(math.acos(a[2])) == pytest.approx(cfg.stump_tilt_deg, abs=1e-9)
    top = np.asarray(onh["top_mm"])
    base = top - cfg.stump_height_mm * a
    # the base is on the shell sphere: the stump stands the asked height above it
    assert np.linalg.norm(base - [0.0, 0.0, -12.0]) == pytest.approx(12.0, abs=1e-9)
    assert on_top.sum() > 20 and on_flank.sum() > 50
    # the top disk is perpendicular to the axis at the stump's height, of its top radius
    # (PLY coordinates are float32 at worst: 1e-5 mm)
    s_top = (v[on_top] - base) @ a
    assert np.allclose(s_top, cfg.stump_height_mm, atol=1e-5)
    w = v[on_top] - top
    assert np.max(np.linalg.norm(w - np.outer(w @ a, a), axis=1)) == pytest.approx(onh["top_radius_mm"], abs=1e-5)
    # the flank: the radius about the axis grows by tan(flank) per mm down from the top
    w = v[on_flank] - top
    s = -(w @ a)
    r = np.linalg.norm(w + np.outer(s, a), axis=1)
    assert np.allclose(r, onh["top_radius_mm"] + math.tan(math.radians(cfg.stump_flank_deg)) * s, atol=1e-5)
    # only what stands out of the shell is kept (the buried part is hidden)
    assert np.all(np.linalg.norm(v[on_flank] - [0.0, 0.0, -12.0], axis=1) >= 12.0 - 1e-5)
    # the strain truth's nearest-surface projection knows the cone and the tilted top
    from espi3d.rig.strain_truth import true_surface

    mesh_n = np.asarray(read_ply(root / "truth" / "shape.ply")["normals"], float)
    off_crease = np.abs(np.linalg.norm(v - [0.0, 0.0, -12.0], axis=1) - 12.0) > 0.1  # the shell is nearer there
    w = v - top
    inside_top = np.linalg.norm(w - np.outer(w @ a, a), axis=1) < onh["top_radius_mm"] - 1e-3  # not the edge
    for sel in (on_flank & off_crease, on_top & inside_top):
        lifted = v[sel] + 0.05 * mesh_n[sel]  # 50 um off the surface, along its normal
        surf, nrm, dist = true_surface(build_specimen(cfg), lifted)
        assert np.allclose(surf, v[sel], atol=1e-5) and np.allclose(nrm, mesh_n[sel], atol=1e-5)
        assert np.allclose(dist, 0.05, atol=1e-5)
    # scene.ply holds the same stump, labelled as specimen
    scene = read_ply(root / "truth" / "scene.ply")
    sv, mat = np.asarray(scene["vertices"], float), np.asarray(scene["material"])
    high = (sv - base) @ a
    assert high[mat == MATERIAL_PAINT].max() == pytest.approx(cfg.stump_height_mm, abs=1e-5)


def test_stump_is_ray_cast_where_it_is_sampled(family):
    """Rays from a truth camera towards the stump's truth points hit them where they are visible."""
    root, cfg = family["six_cam_steep_stump"]
    spec = build_specimen(cfg)
    onh = spec.features["onh"]
    mesh = read_ply(root / "truth" / "shape.ply")
    v, n = np.asarray(mesh["vertices"], float), np.asarray(mesh["normals"], float)
    stump = true_regions(cfg, v)["stump"] & ((v - np.asarray(onh["top_mm"])) @ np.asarray(onh["axis"]) > -0.5)
    seen_any = 0
    for cam in load_cameras(root / "truth" / "cameras.json").values():
        o = cam.center_mm
        d = v[stump] - o
        dist = np.linalg.norm(d, axis=1)
        t, k, nh = cast_rays(spec, o, d / dist[:, None])
        assert np.all(t <= dist + 1e-6)  # nothing is hit behind the surface
        facing = np.einsum("ij,ij->i", n[stump], d) < -1e-3 * dist
        # hit where sampled and facing the camera (a back-facing point on an edge is hit through
        # the surface it shares, with that surface's normal)
        seen = (np.abs(t - dist) < 1e-6) & facing
        w = v[stump] - np.asarray(onh["top_mm"])
        radial = np.linalg.norm(w - np.outer(w @ np.asarray(onh["axis"]), onh["axis"]), axis=1)
        top_edge = (np.abs(w @ np.asarray(onh["axis"])) < 1e-5) & (np.abs(radial - onh["top_radius_mm"]) < 1e-5)
        inner = seen & ~top_edge  # the top edge belongs to the flank and the top disk: either normal
        assert np.allclose(nh[inner], n[stump][inner], atol=1e-5)  # the caster's normals are the sample's
        seen_any += int(seen.sum())
    # six cameras around it: each stump point facing up or sideways is seen by one at least
    assert seen_any > 0.5 * stump.sum()


def test_grazing_rim_in_truth(family):
    """The shell goes down to 82 deg from its pole; its lowest mm faces sideways (grazing views)."""
    root, cfg = family["grazing_rim"]
    scene = read_ply(root / "truth" / "scene.ply")
    sv, mat = np.asarray(scene["vertices"], float), np.asarray(scene["material"])
    z_rim = -12.0 + 12.0 * math.cos(math.radians(82.0))
    assert sv[mat == MATERIAL_PAINT][:, 2].min() == pytest.approx(z_rim, abs=1e-5)
    # the clamp ring sits at the rim
    assert np.any(np.isclose(sv[mat == MATERIAL_MOUNT][:, 2], z_rim, atol=1e-5))
    mesh = read_ply(root / "truth" / "shape.ply")
    v, n = np.asarray(mesh["vertices"], float), np.asarray(mesh["normals"], float)
    low = true_regions(cfg, v)["rim"]
    assert low.sum() > 100
    polar = np.degrees(np.arccos(np.clip(n[low, 2], -1, 1)))
    assert polar.min() > 74.0  # the lowest mm of a 12 mm sphere down to 82 deg: 74.8..82 deg from +Z
    # every camera at 30 deg sees such a surface at >= 44 deg incidence (normal 74 deg from +Z)
    cams = load_cameras(root / "truth" / "cameras.json")
    inc = []
    for cam in cams.values():
        to_cam = cam.center_mm - v[low]
        cos = np.einsum("ij,ij->i", n[low], to_cam) / np.linalg.norm(to_cam, axis=1)
        inc.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    assert np.min(inc) > 44.0
    # and the rim moves: clamped below what is seen (field_base_angle_deg = 100)
    with h5py.File(root / "truth" / "displacement.h5") as f:
        p, u = f["points_mm"][...], f["u_nm"][-1]
    rim_u = np.linalg.norm(u[true_regions(cfg, p)["rim"]], axis=1)
    assert rim_u.mean() > 0.1 * np.linalg.norm(u, axis=1).max()


def test_cli_options_build_the_asked_config():
    parser = build_parser()
    args = parser.parse_args(["simulate", "--rig", "three_cam", "--out", "x", "--small", "--cameras", "5",
                              "--principal-offset-px", "4", "--beam-tilt-deg", "12", "--beam-azimuth-deg", "90",
                              "--stump-height-mm", "0.8", "--stump-tilt-deg", "10", "--stump-flank-deg", "20",
                              "--rim-angle-deg", "80", "--marker-layout", "square", "--camera-angle", "25"])
    cfg = config_from_args(args)
    assert cfg.family == "three_cam" and cfg.n_cameras == 5 and len(cfg.camera_azimuths_deg) == 5
    assert cfg.principal_offset_max_px == 4.0 and cfg.rim_angle_deg == 80.0 and cfg.marker_layout == "square"
    assert cfg.stump_height_mm == 0.8 and cfg.stump_tilt_deg == 10.0 and cfg.stump_flank_deg == 20.0
    assert np.allclose(cfg.illumination_direction, (0.0, -math.sin(math.radians(12)), -math.cos(math.radians(12))),
                       atol=1e-12)
    plain = config_from_args(parser.parse_args(["simulate", "--out", "x", "--small"]))
    assert plain == RigConfig.preset("sclera", small=True) == rig_preset("default", small=True)


def test_default_config_records_no_family_fields():
    """The family's fields are left out of truth at their defaults (default experiments keep their bytes)."""
    d = RigConfig.preset("sclera", small=True).to_dict()
    assert not {"principal_offset_max_px", "rim_angle_deg", "stump_tilt_deg", "family", "marker_layout"} & set(d)
    assert d["camera_azimuths_deg"] == (45.0, 135.0, 225.0, 315.0)
    assert RigConfig.from_dict(d) == RigConfig.preset("sclera", small=True)
    # the default scene is built as before the family: a vertical cylinder and a flat disk
    kinds = [p.kind for p in build_specimen(RigConfig()).primitives]
    assert kinds == [p.kind for p in build_specimen("sclera").primitives]
    assert "cone" not in kinds


@pytest.mark.parametrize("changes", [dict(n_cameras=7), dict(n_cameras=2), dict(principal_offset_max_px=-1.0),
                                     dict(marker_layout="round"), dict(rim_angle_deg=150.0)])
def test_bad_options_refused(changes):
    with pytest.raises(ValueError):
        RigConfig(**changes)


def test_square_layout_of_identical_markers_names_the_nearest():
    """Identical markers on a square: the experiment states the one nearest the first camera."""
    from espi3d.rig.render import make_cameras
    from espi3d.rig.writer import experiment_spec

    for az1 in (45.0, 140.0):
        cfg = RigConfig.preset("sclera", small=True, marker_layout="square",
                               camera_azimuths_deg=(az1, az1 + 90.0, az1 + 180.0, az1 + 270.0))
        spec = build_specimen(cfg)
        gcp = experiment_spec(cfg, spec, make_cameras(cfg, spec))["gcp"]
        xy = np.asarray(gcp["markers_mm"][gcp["nearest_first_camera"]][:2])
        # the marker whose azimuth is closest to the first camera's (markers at 45 + 90 k deg)
        marker_az = math.degrees(math.atan2(xy[1], xy[0])) % 360.0
        assert abs((marker_az - az1 + 180.0) % 360.0 - 180.0) <= 45.0
    coded = RigConfig.preset("sclera", small=True, marker_layout="square", marker_design="aruco")
    spec = build_specimen(coded)
    assert "nearest_first_camera" not in experiment_spec(coded, spec, make_cameras(coded, spec))["gcp"]


def test_shape_validation_measures_the_tilted_stump(family):
    """validate-shape's CAD distance knows the stump's cone and disk: the true surface is at distance ~0."""
    import json

    from espi3d.shape.validate import cad_distance

    root, _ = family["six_cam_steep_stump"]
    rig = json.loads((root / "truth" / "rig.json").read_text())
    pts = read_ply(root / "truth" / "shape.ply")["vertices"]
    d = cad_distance(pts, rig)
    assert np.percentile(d, 99) < 0.01  # mm; the truth mesh samples the analytic surface
