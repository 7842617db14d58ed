"""``[gcp.marker]`` and ``gcp.nearest_first_camera`` of experiment.toml: read, checked, honoured by the shape stage."""

from __future__ import annotations

import pytest

from espi3d.errors import ExperimentError, StageError
from espi3d.experiment import load_experiment
from test_experiment_loader import make_experiment


def _edit(root, old, new):
    p = root / "experiment.toml"
    text = p.read_text()
    assert old in text
    p.write_text(text.replace(old, new, 1))


@pytest.fixture
def exp_dir(tmp_path):
    return make_experiment(tmp_path / "exp")


def test_no_marker_keys_mean_auto(exp_dir):
    from espi3d.shape.stage import marker_design

    exp = load_experiment(exp_dir)
    assert exp.gcp_marker == {} and exp.gcp_nearest_first_camera is None
    d = marker_design(exp)
    assert d.design == "auto" and d.polarities == ("darker", "brighter") and not d.coded


def test_marker_keys_are_read(exp_dir):
    from espi3d.shape.stage import marker_design

    _edit(exp_dir, "[gcp]\n", '[gcp]\nnearest_first_camera = "M3"\n')
    _edit(exp_dir, "[gcp.markers_mm]", '[gcp.marker]\ndesign = "disk_cross"\ncross = "brighter"\n'
          'disk_diameter_mm = 6.0\ncross_width_mm = 0.6\n\n[gcp.markers_mm]')
    exp = load_experiment(exp_dir)
    assert exp.gcp_nearest_first_camera == "M3"
    d = marker_design(exp)
    assert d.polarities == ("brighter",) and d.cross_ratio == pytest.approx(0.2)
    assert "brighter cross (6 mm, arms 0.6 mm)" in d.describe()


def test_coded_markers_are_named_by_their_ids(exp_dir):
    from espi3d.shape.stage import marker_design

    _edit(exp_dir, "M1 =", "11 =")
    _edit(exp_dir, "M2 =", "12 =")
    _edit(exp_dir, "M3 =", "13 =")
    _edit(exp_dir, "M4 =", "49 =")
    _edit(exp_dir, "[gcp.markers_mm]", '[gcp.marker]\ndesign = "aruco"\naruco_dictionary = "DICT_4X4_50"\n\n[gcp.markers_mm]')
    exp = load_experiment(exp_dir)
    assert sorted(exp.gcp_mm) == ["11", "12", "13", "49"] and marker_design(exp).coded
    _edit(exp_dir, "49 =", "50 =")  # DICT_4X4_50 has codes 0..49
    with pytest.raises(ExperimentError, match=r"'gcp.markers_mm.50'.*0..49"):
        load_experiment(exp_dir)


def test_charuco_corners_are_named_by_their_ids(exp_dir):
    from espi3d.shape.stage import marker_design

    for old, new in (("M1 =", "0 ="), ("M2 =", "3 ="), ("M3 =", "8 ="), ("M4 =", "11 =")):
        _edit(exp_dir, old, new)
    _edit(exp_dir, "[gcp.markers_mm]", '[gcp.marker]\ndesign = "charuco"\ncharuco_squares = [5, 4]\n'
          'charuco_square_mm = 10.0\ncharuco_marker_mm = 7.0\n\n[gcp.markers_mm]')
    d = marker_design(load_experiment(exp_dir))
    assert d.coded and d.charuco_squares == (5, 4) and "5x4 ChArUco board" in d.describe()
    _edit(exp_dir, "11 =", "12 =")  # a 5x4 board has 12 inner corners, 0..11
    with pytest.raises(ExperimentError, match=r"'gcp.markers_mm.12'.*0..11"):
        load_experiment(exp_dir)
    _edit(exp_dir, "charuco_marker_mm = 7.0", "charuco_marker_mm = 12.0")
    with pytest.raises(ExperimentError, match="the marker smaller than the square"):
        load_experiment(exp_dir)


@pytest.mark.parametrize("table, match", [
    ('colour = "red"', r"unknown key 'gcp.marker.colour'"),
    ('cross = "black"', r"'gcp.marker.cross' is 'black'; expected one of auto, darker, brighter"),
    ("disk_diameter_mm = -5.0", r"'gcp.marker.disk_diameter_mm' is -5.0; expected > 0"),
    ('design = "aruco"\naruco_dictionary = "DICT_3X3_9"', r"'gcp.marker.aruco_dictionary' is 'DICT_3X3_9'"),
])
def test_bad_marker_keys_are_one_line(exp_dir, table, match):
    _edit(exp_dir, "[gcp.markers_mm]", f"[gcp.marker]\n{table}\n\n[gcp.markers_mm]")
    with pytest.raises(ExperimentError, match=match):
        load_experiment(exp_dir)


def _square_step(exp_dir, image_shape=(400, 480)):
    """A square layout seen by three cameras; the detector faked from the true projections.

    Returns (cameras, images, grey images, world layout, fake detector factory)."""
    import numpy as np

    from espi3d.camera import Camera, look_at
    from espi3d.shape.sfm import SfmImage

    square = {"M1": [-15.0, -15.0, 0.0], "M2": [15.0, -15.0, 0.0], "M3": [15.0, 15.0, 0.0], "M4": [-15.0, 15.0, 0.0]}
    text = (exp_dir / "experiment.toml").read_text()
    head, tail = text.split("[gcp.markers_mm]\n", 1)
    rest = tail[tail.index("\n\n"):] if "\n\n" in tail else "\n"
    (exp_dir / "experiment.toml").write_text(
        head + "[gcp.markers_mm]\n" + "".join(f"{k} = {v}\n" for k, v in square.items()) + rest)
    centres = {"cam1": [60.0, 55.0, 120.0], "cam2": [-70.0, 40.0, 115.0], "cam3": [10.0, -75.0, 125.0]}
    cams = {}
    for c, ctr in centres.items():
        R, t = look_at(ctr, [0.0, 0.0, 0.0])
        cams[f"{c}/0000.png"] = Camera(c, "PINHOLE", 480, 400, (1600.0, 1600.0, 240.0, 200.0), R, t)
    images = [SfmImage(n, n.split("/")[0], 0) for n in cams]
    grey = {n: np.zeros(image_shape, np.uint8) for n in cams}
    world = np.array(list(square.values()))
    calls = []

    def fake(min_search_px=0):
        """The detector's output: every marker's projection, when searched at >= min_search_px."""
        def detect(img, options, *a, **k):
            name = next(n for n, g in grey.items() if g is img)
            calls.append((name, options.search_size_px))
            if options.search_size_px < min_search_px:
                return []
            return [{"xy": xy} for xy in cams[name].project(world)[0]]
        return detect

    return cams, images, grey, square, fake, calls


def test_the_shape_stage_takes_the_hint_from_the_experiment(exp_dir, monkeypatch):
    """A square layout: the marker step fails without the hint, and names the markers with the
    hint of experiment.toml (what `espi3d run`, which passes no option, relies on)."""
    import numpy as np

    from espi3d.shape import ShapeConfig, stage

    cams, images, grey, square, fake, calls = _square_step(exp_dir)
    monkeypatch.setattr(stage, "detect_markers", fake())
    exp = load_experiment(exp_dir)
    with pytest.raises(StageError, match="symmetric"):
        stage.find_gcps(exp, cams, images, grey, ShapeConfig(), exp_dir / "multiview")
    # cam1 (the first camera) is nearest to M3 at (15, 15, 0).
    _edit(exp_dir, "[gcp]\n", '[gcp]\nnearest_first_camera = "M3"\n')
    gcp = stage.find_gcps(load_experiment(exp_dir), cams, images, grey, ShapeConfig(), exp_dir / "multiview")
    assert gcp.rms_mm < 1e-6
    for k, i in gcp.assignment.items():
        np.testing.assert_allclose(gcp.S.apply(gcp.markers[i]["point"][None])[0], square[k], atol=1e-6)


def test_markers_too_small_for_the_coarse_search_are_searched_at_full_resolution(exp_dir, monkeypatch):
    from espi3d.shape import ShapeConfig, stage

    cams, images, grey, square, fake, calls = _square_step(exp_dir, image_shape=(1000, 1200))
    _edit(exp_dir, "[gcp]\n", '[gcp]\nnearest_first_camera = "M3"\n')
    monkeypatch.setattr(stage, "detect_markers", fake(min_search_px=1200))
    gcp = stage.find_gcps(load_experiment(exp_dir), cams, images, grey, ShapeConfig(), exp_dir / "multiview")
    assert len(gcp.assignment) == 4 and gcp.cross == "darker"
    # Coarse: both polarities on the 3 images; then the measuring images probe, then all images.
    assert [s for _, s in calls] == [480] * 6 + [1200] * 6
    # Found at the coarse size: no full-resolution search.
    calls.clear()
    monkeypatch.setattr(stage, "detect_markers", fake())
    stage.find_gcps(load_experiment(exp_dir), cams, images, grey, ShapeConfig(), exp_dir / "multiview")
    assert {s for _, s in calls} == {480}
