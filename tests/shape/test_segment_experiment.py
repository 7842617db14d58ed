"""The specimen region through an experiment: truth/scene.ply, [shell] in experiment.toml, shell_mask, evaluate."""

import numpy as np
import pytest

from espi3d.errors import ExperimentError, StageError


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    from espi3d.rig import RigConfig, simulate

    root = tmp_path_factory.mktemp("seg") / "exp"
    simulate(root, RigConfig.preset("sclera", small=True, states=2, positions=3, truth_spacing_mm=0.2))
    return root


@pytest.fixture(scope="module")
def with_mesh(sim):
    """results/shape/mesh.ply made from the truth scene (what the shape stage keeps), cut by detect_shell."""
    from espi3d.experiment import load_experiment
    from espi3d.io import read_ply, write_ply
    from espi3d.rig import RigConfig
    from espi3d.rig.render import shade, surface_albedo
    from espi3d.rig.specimens import build_specimen
    from espi3d.shape.mesh import trim_mesh
    from espi3d.shape.segment import detect_shell, plate_plane

    exp = load_experiment(sim)
    scene = read_ply(sim / "truth" / "scene.ply")
    spec = build_specimen("sclera")
    v, f = scene["vertices"], scene["faces"]
    keep = (v[:, 2] > spec.plate_z_mm + 0.5) & (np.hypot(v[:, 0], v[:, 1]) < 18.0)
    V, F, idx = trim_mesh(v, f, keep)
    normals = np.zeros_like(V)
    normals[:, 2] = 1.0
    # the scene's normals are not stored: take them from the faces (outward by the rig's winding)
    from espi3d.visibility import vertex_normals

    normals = vertex_normals(V, F)
    grey = np.clip(255 * surface_albedo(RigConfig.preset("sclera", small=True), spec, V, scene["material"][idx])
                   * shade(normals), 0, 255)
    point, up = plate_plane(exp.gcp_mm, exp.table_axis)
    region = detect_shell(V, F, grey, point, up)
    (sim / "results" / "shape").mkdir(parents=True, exist_ok=True)
    write_ply(sim / "results" / "shape" / "mesh.ply", V, F, normals=normals, grey=grey.astype(np.uint8),
              extra={"shell": region.vertex.astype(np.uint8)})
    return sim, region


def test_simulate_writes_labelled_scene(sim):
    from espi3d.io import read_ply

    s = read_ply(sim / "truth" / "scene.ply")
    assert set(np.unique(s["material"])) == {0, 1, 2}  # paint, mount, plate
    assert np.array_equal(s["specimen"] > 0, s["material"] == 0)


def test_evaluate_region_against_the_labels(with_mesh):
    from espi3d.experiment import load_experiment
    from espi3d.shape.segment_eval import evaluate_region

    root, region = with_mesh
    out = evaluate_region(load_experiment(root), tuple_size=np.where(region.vertex, 4, 0))
    assert out["precision_pct"] >= 98.0 and out["recall_pct"] >= 98.0, out
    assert "scene.ply" in out["labels"]
    assert out["coverage_region_pct"] == pytest.approx(100.0)
    # labels computed once by the caller (evaluate) give the same scores; labels of another mesh are refused
    from espi3d.io import read_ply
    from espi3d.shape.segment_eval import true_specimen

    exp = load_experiment(root)
    V = read_ply(exp.results_dir / "shape" / "mesh.ply")["vertices"]
    again = evaluate_region(exp, tuple_size=np.where(region.vertex, 4, 0), specimen=true_specimen(exp.truth_dir, V))
    assert again == out
    with pytest.raises(StageError, match="labels have"):
        evaluate_region(exp, specimen=true_specimen(exp.truth_dir, V[:-1]))


def _set_shell(root, text: str) -> None:
    toml = (root / "experiment.toml").read_text()
    toml = toml.split("\n[shell]")[0]
    (root / "experiment.toml").write_text(toml + ("\n[shell]\n" + text if text else ""))


def test_shell_mask_honours_the_users_statement(with_mesh):
    from espi3d.experiment import load_experiment
    from espi3d.io import read_ply
    from espi3d.shape.segment import shell_mask, user_region

    root, region = with_mesh
    try:
        _set_shell(root, "")
        exp = load_experiment(root)
        assert user_region(exp) is None
        assert np.array_equal(shell_mask(exp), region.vertex)
        _set_shell(root, "max_radius_mm = 6.03\n")
        V = read_ply(root / "results" / "shape" / "mesh.ply")["vertices"]
        got = shell_mask(load_experiment(root))
        assert np.array_equal(got, region.vertex & (np.hypot(V[:, 0], V[:, 1]) <= 6.03))
        _set_shell(root, "detect = false\nmin_height_mm = 5.0\n")
        exp = load_experiment(root)
        h = V[:, 2] - np.mean([p[2] for p in exp.gcp_mm.values()])
        assert np.array_equal(shell_mask(exp), h >= 5.0)
    finally:
        _set_shell(root, "")


@pytest.mark.parametrize("text, match", [
    ("max_radius = 3.0\n", "unknown key 'shell.max_radius'"),
    ("max_radius_mm = -1.0\n", "expected > 0"),
    ("detect = 1\n", "expected true or false"),
    ("polygon_camera = \"cam1\"\npolygon_px = [[0, 0], [1, 1]]\n", "polygon_px"),
    ("polygon_camera = \"cam9\"\npolygon_px = [[0, 0], [1, 1], [1, 0]]\n", "cam9"),
    ("polygon_px = [[0, 0], [1, 1], [1, 0]]\n", "go together"),
])
def test_bad_shell_keys_are_one_line_errors(sim, text, match):
    from espi3d.experiment import load_experiment

    try:
        _set_shell(sim, text)
        with pytest.raises(ExperimentError, match=match) as err:
            load_experiment(sim)
        assert "\n" not in str(err.value)
    finally:
        _set_shell(sim, "")


@pytest.mark.slow
@pytest.mark.parametrize("specimen", ["sclera", "cornea"])
def test_shape_stage_writes_the_region(tmp_path, specimen):
    # the whole chain of the shape stage on the small rig: its mesh, its grey, its cut (4 min each here)
    from espi3d.experiment import load_experiment
    from espi3d.rig import RigConfig, simulate
    from espi3d.shape import run_shape
    from espi3d.shape.segment_eval import evaluate_region

    root = simulate(tmp_path / "exp", RigConfig.preset(specimen, small=True, states=2))
    exp = load_experiment(root)
    out = run_shape(exp, exp.results_dir)
    assert (out / "region.json").is_file()
    s = evaluate_region(exp)
    assert s["precision_pct"] >= 98.0 and s["recall_pct"] >= 98.0, s
