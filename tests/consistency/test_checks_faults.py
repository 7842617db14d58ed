"""Fault injection on one synthetic experiment: correct runs raise no flag, each injected fault is flagged."""

import json

import h5py
import numpy as np
import pytest
from matching_scene import write_stage_inputs

from espi3d.camera import Camera, save_cameras
from espi3d.displacement import DisplacementConfig, run_displacement
from espi3d.io import write_ply


def _consistency(exp, config=DisplacementConfig()):
    path = run_displacement(exp, exp.results_dir, config, overwrite=True)
    with h5py.File(path, "r") as f:
        return json.loads(f.attrs["consistency_json"]), int(f.attrs["consistency_ok"])


def _kinds(cons):
    return {"systematic" if "spatially coherent" in fl else fl.split(":", 1)[0] for fl in cons["flags"]}


@pytest.fixture(scope="module")
def correct(cap_scene, tmp_path_factory):
    exp = write_stage_inputs(cap_scene, tmp_path_factory.mktemp("correct"))
    return _consistency(exp)


def test_correct_run_is_not_flagged_and_reports_limits(correct):
    cons, ok = correct
    assert ok == 1 and cons["flags"] == []
    n_s = len(cons["noise_scale"])
    for key in ("systematic_nm", "systematic_limit_nm", "systematic_p", "residual_ratio_limit", "residual_ratio_p"):
        assert len(cons[key]) == n_s and cons[key][0] is None  # state 0 is the reference: no test
    # by default only the coherent-residual test flags: 1e-3 shared by the states after the reference
    assert cons["alpha_per_test"] == pytest.approx(1e-3 / (n_s - 1)) and not cons["residual_ratio_flags"]
    lim = np.array(cons["systematic_limit_nm"][1:])
    assert np.all(lim >= np.array(cons["systematic_tolerance_nm"][1:]))  # the limit is the tolerance plus the spread
    # the noise of the scene (0.05 rad = 4.2 nm per camera) leaves a coherent part well below the 3 nm floor
    assert max(cons["systematic_nm"][1:]) < 2.0


def test_mesh_off_the_surface_is_not_flagged(cap_scene, tmp_path):
    # a reconstructed mesh: 5-20 um off the true surface along its normals, varying over millimetres
    exp = write_stage_inputs(cap_scene, tmp_path)
    v, n = cap_scene.verts, cap_scene.normals
    off_mm = 1e-3 * (12.5 + 7.5 * np.sin(2 * np.pi * v[:, 0] / 6.0) * np.cos(2 * np.pi * v[:, 1] / 7.0))
    write_ply(exp.results_dir / "shape" / "mesh.ply", v + off_mm[:, None] * n, cap_scene.faces, normals=n)
    cons, ok = _consistency(exp)
    assert ok == 1, cons["flags"]


@pytest.mark.parametrize("pair", [(0, 1), pytest.param((1, 3), marks=pytest.mark.slow)])
def test_swapped_cameras_are_flagged(cap_scene, tmp_path, pair):
    cons, ok = _consistency(write_stage_inputs(cap_scene, tmp_path, swap_phase=pair))
    assert ok == 0 and "systematic" in _kinds(cons), cons["flags"]
    assert max(cons["systematic_nm"][1:]) > 5 * max(cons["systematic_limit_nm"][1:])


@pytest.mark.slow
def test_swap_is_flagged_when_the_noise_is_overstated(cap_scene, tmp_path):
    # the phase stage overstating its noise 10x hides the swap from the ratio test, not from the
    # coherent-residual test, which measures the noise on the residuals themselves
    cons, ok = _consistency(write_stage_inputs(cap_scene, tmp_path, swap_phase=(0, 2), noise_factor=10.0))
    assert ok == 0 and "systematic" in _kinds(cons), cons["flags"]


@pytest.mark.slow
def test_underestimated_noise_is_flagged_only_where_sigma_rests_on_it(cap_scene, tmp_path):
    # noise_rad 3x too small: with noise_source="phase" sigma would be 3x optimistic (flag); by
    # default the stage measures the noise on the 4-tuples and scales sigma (no flag)
    exp = write_stage_inputs(cap_scene, tmp_path, noise_factor=1 / 3)
    cons, ok = _consistency(exp, DisplacementConfig(noise_source="phase"))
    assert ok == 0 and "systematic" not in _kinds(cons) and cons["residual_ratio_flags"], cons["flags"]
    assert min(cons["residual_ratio_p"][1:]) < cons["alpha_per_test"]
    cons, ok = _consistency(exp)
    assert ok == 1, cons["flags"]
    assert max(cons["residual_ratio"][1:]) > 2.5  # still reported


def test_camera_pose_off_by_half_a_degree_is_flagged(cap_scene, tmp_path):
    exp = write_stage_inputs(cap_scene, tmp_path)
    cams = list(cap_scene.cameras)
    c = cams[1]
    a = np.deg2rad(0.5)
    q = np.array([[1.0, 0.0, 0.0], [0.0, np.cos(a), -np.sin(a)], [0.0, np.sin(a), np.cos(a)]])
    rot = q @ c.rotation  # turned about its own centre
    cams[1] = Camera(c.name, c.model, c.width, c.height, c.params, rot, -rot @ c.center_mm)
    save_cameras(exp.results_dir / "cameras.json", cams)
    cons, ok = _consistency(exp)
    assert ok == 0 and "systematic" in _kinds(cons), cons["flags"]


def test_wrong_phase_sign_is_flagged(cap_scene, tmp_path):
    cons, ok = _consistency(write_stage_inputs(cap_scene, tmp_path, phase_sign=-1))
    assert ok == 0 and "sign" in _kinds(cons), cons["flags"]


@pytest.mark.slow
def test_wrong_wavelength_is_invisible_to_the_residuals(cap_scene, tmp_path, correct):
    # experiment.toml and the phase files agree on a wavelength 7 % off: d, u, the residual and the
    # noise sigma_d all scale by 1.07, so every normalised figure is that of the correct run
    cons_ok, _ = correct
    wl = 532.0 * 1.07
    cons, ok = _consistency(write_stage_inputs(cap_scene, tmp_path, wavelength_nm=wl))
    assert ok == 1
    for key in ("residual_ratio", "residual_ratio_p", "systematic_p"):
        np.testing.assert_allclose(np.array(cons[key][1:], float), np.array(cons_ok[key][1:], float), rtol=1e-6)
    # the coherent residual in nm scales with the wavelength, like the displacement
    np.testing.assert_allclose(np.array(cons["systematic_nm"][1:], float),
                               1.07 * np.array(cons_ok["systematic_nm"][1:], float), rtol=1e-6)
    assert cons["normal_slope_nm_per_mmhg"] == pytest.approx(1.07 * cons_ok["normal_slope_nm_per_mmhg"], rel=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2, 4, 5])
def test_correct_runs_of_other_seeds_are_not_flagged(tmp_path, seed):
    from matching_scene import make_scene

    sc = make_scene(n_states=4, seed=seed)
    for name, mesh_off_um in (("true", 0.0), ("offset", 15.0)):
        exp = write_stage_inputs(sc, tmp_path / name)
        if mesh_off_um:
            write_ply(exp.results_dir / "shape" / "mesh.ply", sc.verts + 1e-3 * mesh_off_um * sc.normals, sc.faces,
                      normals=sc.normals)
        cons, ok = _consistency(exp)
        assert ok == 1, (seed, name, cons["flags"])
