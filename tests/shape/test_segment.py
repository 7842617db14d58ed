"""The shell/mount cut (espi3d.shape.segment) against the rig's material labels, and the user's [shell]."""

import numpy as np
import pytest

from espi3d.shape.segment import (SegmentOptions, UserRegion, apply_user_region, detect_shell, face_mask,
                                  plate_plane, shell_coverage)
from espi3d.shape.segment_eval import region_scores


def _rig_mesh(name: str):
    """The rig's own scene as a 'reconstruction': vertices, faces, grey (albedo x shading), labels, areas.

    What the shape stage keeps (above the plate's margin, inside the markers' radius), grey as the
    renderer sees each point plus sensor noise; the labels are the scene's materials.
    """
    from espi3d.rig import RigConfig
    from espi3d.rig.render import shade, surface_albedo
    from espi3d.rig.specimens import MATERIAL_PAINT, build_specimen, scene_mesh
    from espi3d.shape.mesh import trim_mesh
    from espi3d.visibility import vertex_areas

    cfg = RigConfig.preset(name, small=True)
    spec = build_specimen(name)
    v, n, f, mat = scene_mesh(spec, 0.1)
    r_markers = max(np.hypot(*p[:2]) for p in spec.markers_mm.values())
    keep = (v[:, 2] > spec.plate_z_mm + 0.5) & (np.hypot(v[:, 0], v[:, 1]) < r_markers)
    V, F, idx = trim_mesh(v, f, keep)
    rng = np.random.default_rng(0)
    grey = 255 * surface_albedo(cfg, spec, V, mat[idx]) * shade(n[idx]) + rng.normal(0, 2.0, len(V))
    return V, F, np.clip(grey, 0, 255), mat[idx] == MATERIAL_PAINT, vertex_areas(V, F), spec


@pytest.fixture(scope="module", params=["sclera", "cornea", "ball", "pyramid"])
def rig_cut(request):
    V, F, grey, truth, areas, spec = _rig_mesh(request.param)
    point, normal = plate_plane(spec.markers_mm)
    region = detect_shell(V, F, grey, point, normal)
    return request.param, region, truth, areas, F


def test_shell_precision_recall_on_the_rig(rig_cut):
    name, region, truth, areas, faces = rig_cut
    s = region_scores(region.vertex, truth, areas)
    # issue 19: >= 98 % by area; the sclera's and cornea's mount is 43-49 % of this mesh, the ball's cup 12 %
    assert s["precision_pct"] >= 98.0 and s["recall_pct"] >= 98.0, (name, s, region.info["cut"])
    assert region.face.shape == (len(faces),)
    assert np.array_equal(region.face, face_mask(region.vertex, faces))
    if name == "pyramid":  # no mount in view: the spread never falls
        assert region.info["cut_t_mm"] is None


def test_inverted_or_empty_labels_fail_the_scores(rig_cut):
    name, region, truth, areas, _ = rig_cut
    inv = region_scores(~region.vertex, truth, areas)  # the pyramid has no mount: its inversion is empty
    assert not inv["precision_pct"] >= 98.0 and inv["recall_pct"] < 98.0
    empty = region_scores(np.zeros_like(region.vertex), truth, areas)
    assert empty["recall_pct"] == 0.0 and not empty["precision_pct"] >= 98.0


def test_a_plainer_mount_is_not_taken_for_paint():
    # the contrast threshold is relative: the same cut holds on a brighter rig (all grey x 1.5)
    V, F, grey, truth, areas, spec = _rig_mesh("sclera")
    point, normal = plate_plane(spec.markers_mm)
    a = detect_shell(V, F, grey, point, normal).vertex
    b = detect_shell(V, F, 1.5 * grey, point, normal).vertex
    assert np.array_equal(a, b)
    # a contrast threshold so strict that the mount passes is all-shell: precision falls below 98 %
    loose = detect_shell(V, F, grey, point, normal, SegmentOptions(contrast_drop=0.1)).vertex
    assert region_scores(loose, truth, areas)["precision_pct"] < 98.0


def test_user_statement_restricts_or_replaces():
    V = np.array([[0.0, 0.0, 5.0], [4.0, 0.0, 3.0], [8.0, 0.0, 1.0], [0.0, 9.0, 0.2], [0.0, 0.0, -1.0]])
    det = np.array([True, True, False, False, False])
    plate, up = np.zeros(3), np.array([0.0, 0.0, 1.0])
    assert np.array_equal(apply_user_region(V, det, None, plate, up), det)
    r = UserRegion(max_radius_mm=5.0)
    assert apply_user_region(V, det, r, plate, up).tolist() == [True, True, False, False, False]
    r = UserRegion(detect=False, max_radius_mm=8.5)
    assert apply_user_region(V, det, r, plate, up).tolist() == [True, True, True, False, False]
    r = UserRegion(detect=False, min_height_mm=2.0)
    assert apply_user_region(V, det, r, plate, up).tolist() == [True, True, False, False, False]
    r = UserRegion(detect=True, min_height_mm=4.0)
    assert apply_user_region(V, det, r, plate, up).tolist() == [True, False, False, False, False]


def test_user_polygon_on_a_camera_image():
    from espi3d.camera import Camera, look_at

    R, t = look_at(np.array([0.0, 0.0, 100.0]), np.zeros(3))
    cam = Camera("cam1", "PINHOLE", 200, 200, (1000.0, 1000.0, 100.0, 100.0), R, t)
    V = np.array([[0.0, 0.0, 1.0], [5.0, 5.0, 1.0], [0.5, -0.5, 1.0]])
    normals = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]])  # the last faces away
    xy, _ = cam.project(V[:1])
    square = [(xy[0, 0] - 20, xy[0, 1] - 20), (xy[0, 0] + 20, xy[0, 1] - 20), (xy[0, 0] + 20, xy[0, 1] + 20),
              (xy[0, 0] - 20, xy[0, 1] + 20)]
    r = UserRegion(detect=False, polygon_camera="cam1", polygon_px=tuple(square))
    got = apply_user_region(V, np.ones(3, bool), r, np.zeros(3), [0, 0, 1], normals=normals, cameras={"cam1": cam})
    assert got.tolist() == [True, False, False]


def test_shell_coverage_is_over_the_shell():
    ts = np.array([4, 4, 3, 0, 0, 0])
    a = np.array([1.0, 1.0, 1.0, 1.0, 3.0, 3.0])
    shell = np.array([True, True, True, True, False, False])
    c = shell_coverage(ts, a, shell)
    assert c["coverage_pct"] == pytest.approx(75.0) and c["coverage_4_pct"] == pytest.approx(50.0)
    assert c["shell_area_mm2"] == pytest.approx(4.0) and c["shell_area_pct"] == pytest.approx(40.0)
