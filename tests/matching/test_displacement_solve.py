"""Eq. (2) on the synthetic rig: accuracy, honest sigma, consistency checks, output schema, bad input."""

import json
import logging
import os

import h5py
import numpy as np
import pytest
from matching_scene import make_scene, write_stage_inputs

from espi3d.displacement import DisplacementConfig, prepare_solver, residual_ratio, run_displacement, solve_states
from espi3d.matching import MatchingConfig, run_matching
from espi3d.errors import StageError

WL = 532.0


def _finite_share(err, sg):
    ok = np.isfinite(err) & np.isfinite(sg)
    return np.mean(np.abs(err[ok]) <= sg[ok])


def test_operators_equal_per_vertex_weighted_lstsq():
    rng = np.random.default_rng(0)
    K, N = 4, 200
    E = rng.normal(0, 1, (K, N, 3))
    matched = rng.random((K, N)) > 0.15
    w = rng.uniform(0.5, 2.0, (K, N))
    sol = prepare_solver(E, matched, w, max_condition=1e6)
    d = rng.normal(0, 50, (1, K, N))
    u, _, _, _ = solve_states(sol, np.where(matched, d, np.nan), np.ones((1, K, N)))
    for v in range(N):
        m = matched[:, v]
        if m.sum() < 3:
            assert np.isnan(u[0, v]).all()
            continue
        sw = np.sqrt(w[m, v])
        ref = np.linalg.lstsq(E[m, v] * sw[:, None], d[0, m, v] * sw, rcond=None)[0]
        np.testing.assert_allclose(u[0, v], ref, rtol=1e-9, atol=1e-9)


def test_three_tuples_are_exact_and_degenerate_ones_rejected():
    rng = np.random.default_rng(1)
    E = rng.normal(0, 1, (3, 50, 3))
    E[:, 0] = [0.0, 0.0, 2.0]  # vertex 0: all three cameras see along the same line -> singular
    u_true = rng.normal(0, 100, (50, 3))
    d = np.einsum("kni,ni->kn", E, u_true)[None]
    sol = prepare_solver(E, np.ones((3, 50), bool), max_condition=1e4)
    u, sg, chi2, dof = solve_states(sol, d, np.ones_like(d))
    assert np.isnan(u[0, 0]).all() and not sol.solvable[0]
    good = sol.solvable
    np.testing.assert_allclose(u[0, good], u_true[good], rtol=1e-6, atol=1e-6)
    assert np.isnan(chi2[0, good]).all() and (dof[0, good] == 0).all()  # no redundancy: no residual


def test_residual_ratio_is_one_for_pure_noise():
    rng = np.random.default_rng(2)
    chi2 = rng.normal(0, 1, 20000) ** 2
    assert residual_ratio(chi2, np.ones(20000, int)) == pytest.approx(1.0, abs=0.03)
    assert residual_ratio(9 * chi2, np.ones(20000, int)) == pytest.approx(3.0, abs=0.1)


@pytest.fixture(scope="module")
def stage_run(scene, tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    exp = write_stage_inputs(scene, root)
    path = run_displacement(exp, exp.results_dir)
    return scene, exp, path


def test_accuracy_and_honest_sigma(stage_run):
    sc, exp, path = stage_run
    with h5py.File(path, "r") as f:
        u = f["u_nm"][...]
        sg = f["sigma_nm"][...]
        ratio = f["residual_ratio"][...]
        cons = json.loads(f.attrs["consistency_json"])
    err = (u - sc.u_true(sc.verts))[1:]
    sg = sg[1:]
    n = sc.normals
    en = np.einsum("sni,ni->sn", err, n)
    et = np.linalg.norm(err - en[..., None] * n, axis=2)
    ok = np.isfinite(en)
    assert ok[-1].mean() > 0.93  # vertices at the cap rim lose a camera where its pixel misses the cap
    # phase noise 0.05 rad -> path noise 4.2 nm per camera; the 30 deg layout amplifies it
    # about 1.1x along z and 1.5-2.5x in-plane (condition ~5 for 4-tuples, ~8 for 3-tuples)
    assert np.sqrt(np.mean(en[ok] ** 2)) < 6.0
    assert np.sqrt(np.mean(et[ok] ** 2)) < 12.0
    # honest sigma: the RMS error matches the propagated sigma, and ~68 % fall within 1 sigma
    for c in range(3):
        e = err[..., c][ok]
        s = sg[..., c][ok]
        assert np.sqrt(np.mean(e**2)) == pytest.approx(np.sqrt(np.mean(s**2)), rel=0.1)
    assert 0.64 < _finite_share(err, sg) < 0.73  # 0.721 with views down to 82 deg from the normal
    # 4-tuple residuals are explained by the noise
    assert np.all(np.abs(ratio[1:] - 1) < 0.15)
    assert cons["ok"], cons


def test_white_noise_interpolation_factor(scene_white, tmp_path):
    sc = scene_white
    exp = write_stage_inputs(sc, tmp_path)
    p = run_displacement(exp, exp.results_dir, DisplacementConfig(interp_noise="white", noise_source="phase"))
    with h5py.File(p, "r") as f:
        err = f["u_nm"][1:] - sc.u_true(sc.verts)[1:]
        share_white = _finite_share(err, f["sigma_nm"][1:])
    p = run_displacement(exp, exp.results_dir, DisplacementConfig(noise_source="phase"), overwrite=True)
    with h5py.File(p, "r") as f:
        share_corr = _finite_share(err, f["sigma_nm"][1:])
    # bilinear interpolation averages white noise down; "correlated" (filtered maps) would overstate sigma
    assert 0.63 < share_white < 0.74
    assert share_corr > share_white + 0.05


def test_output_schema_and_resume(stage_run):
    sc, exp, path = stage_run
    n_s, n_p = len(sc.scales), len(sc.verts)
    with h5py.File(path, "r") as f:
        assert f["points_mm"].shape == (n_p, 3) and f["points_mm"].dtype == np.float64
        assert f["u_nm"].shape == (n_s, n_p, 3) and f["u_nm"].dtype == np.float32
        assert f["sigma_nm"].shape == (n_s, n_p, 3)
        assert f["tuple_size"].dtype == np.uint8 and f["tuple_size"].shape == (n_p,)
        assert f["faces"].shape == sc.faces.shape
        assert f["time_s"].shape == (n_s,) and f["iop_mmhg"].shape == (n_s,)
        assert f["u_nm"].chunks is not None
        no_tuple = f["tuple_size"][...] < 3
        assert np.isnan(f["u_nm"][-1][no_tuple]).all()
        u0 = f["u_nm"][0][~no_tuple]
        assert np.all(u0[np.isfinite(u0)] == 0)  # state 0 is the reference
        assert f.attrs["wavelength_nm"] == WL and f.attrs["complete"] == 1
        assert json.loads(f.attrs["config_json"]) == json.loads(json.dumps(DisplacementConfig().__dict__))
        assert json.loads(f.attrs["units_json"])["u_nm"] == "nm"
    mtime = os.path.getmtime(path)
    assert run_displacement(exp, exp.results_dir) == path  # complete output: skipped
    assert os.path.getmtime(path) == mtime


@pytest.mark.parametrize(
    "kind, kwargs, expect",
    [
        ("swapped camera", {"swap_phase": (0, 1)}, "residuals"),
        ("other swap", {"swap_phase": (1, 3)}, "residuals"),
        # the phase stage overstating its noise 10x blinds the chi2 test, not the coherence test
        ("swap, noise overstated", {"swap_phase": (0, 2), "noise_factor": 10.0}, "residuals: 4 of 5 states have spatially"),
        ("wrong phase_sign", {"phase_sign": -1}, "sign"),
        ("illumination reversed", {"illumination": [0.0, 0.0, 1.0]}, "sign"),
        ("wrong wavelength", {"wavelength_nm": 633.0, "attrs_wavelength": 532.0}, "wavelength"),
    ],
)
def test_consistency_checks_catch_wrong_experiments(scene, tmp_path, kind, kwargs, expect, caplog):
    exp = write_stage_inputs(scene, tmp_path, **kwargs)
    with caplog.at_level(logging.WARNING, logger="espi3d.displacement"):
        p = run_displacement(exp, exp.results_dir)
    with h5py.File(p, "r") as f:
        cons = json.loads(f.attrs["consistency_json"])
        assert f.attrs["consistency_ok"] == 0
    assert not cons["ok"] and any(fl.startswith(expect) for fl in cons["flags"]), (kind, cons)
    assert "consistency check failed" in caplog.text
    with pytest.raises(StageError, match="consistency check failed"):
        run_displacement(exp, exp.results_dir, DisplacementConfig(strict=True), overwrite=True)


def test_fewer_than_three_cameras(scene, tmp_path):
    exp = write_stage_inputs(scene, tmp_path, camera_names=["cam1", "cam2"])
    with pytest.raises(StageError, match="at least 3"):
        run_displacement(exp, exp.results_dir)


def test_camera_that_sees_nothing(tmp_path):
    from matching_scene import rig_cameras

    from espi3d.camera import Camera, look_at

    cams = rig_cameras()
    R, t = look_at(cams[2].center_mm, cams[2].center_mm + [0.0, 0.0, 100.0])  # looks at the sky
    cams[2] = Camera("cam3", "OPENCV", 320, 256, cams[2].params, R, t)
    sc = make_scene(n_states=2, cameras=cams)
    exp = write_stage_inputs(sc, tmp_path)
    with pytest.raises(StageError, match="cam3 sees none"):
        run_displacement(exp, exp.results_dir)


def test_partial_coverage_warns_with_fraction(scene, tmp_path, caplog):
    exp = write_stage_inputs(scene, tmp_path)
    with caplog.at_level(logging.WARNING, logger="espi3d.matching"):
        run_matching(exp, exp.results_dir, MatchingConfig(min_coverage_pct=100.0))  # the scene is covered all but a sliver
    assert "% of the surface" in caplog.text


def test_degenerate_sensitivity(scene, tmp_path):
    same = [np.array([0.0, 0.0, 2.0])] * 4  # calibrated vectors all alike: rank 1
    exp = write_stage_inputs(scene, tmp_path, sensitivity=same)
    with pytest.raises(StageError, match="degenerate"):
        run_displacement(exp, exp.results_dir)


def test_phase_size_mismatch(scene, tmp_path):
    exp = write_stage_inputs(scene, tmp_path)
    p = exp.results_dir / "phase" / "cam2.h5"
    with h5py.File(p, "a") as f:
        del f["phase_rad"]
        f["phase_rad"] = np.zeros((len(scene.scales), 100, 120), np.float32)
    with pytest.raises(StageError, match="100x120"):
        run_displacement(exp, exp.results_dir)


def test_missing_or_incomplete_phase_file(scene, tmp_path):
    exp = write_stage_inputs(scene, tmp_path)
    with h5py.File(exp.results_dir / "phase" / "cam1.h5", "a") as f:
        f.attrs["complete"] = 0
    with pytest.raises(StageError, match="incomplete"):
        run_displacement(exp, exp.results_dir)
    (exp.results_dir / "phase" / "cam1.h5").unlink()
    with pytest.raises(StageError, match="not found"):
        run_displacement(exp, exp.results_dir)


def test_camera_size_disagrees_with_experiment(scene, tmp_path):
    exp = write_stage_inputs(scene, tmp_path)
    exp.cameras[0].width_px = 640
    with pytest.raises(StageError, match="experiment.toml"):
        run_displacement(exp, exp.results_dir)


def test_auto_noise_recovers_a_misestimated_phase_noise(scene, tmp_path):
    # noise_rad 10x too large: "phase" reports a 10x sigma, "auto" measures the noise from the 4-tuples
    exp = write_stage_inputs(scene, tmp_path, noise_factor=10.0)
    shares = {}
    for src in ("phase", "auto"):
        p = run_displacement(exp, exp.results_dir, DisplacementConfig(noise_source=src), overwrite=True)
        with h5py.File(p, "r") as f:
            err = f["u_nm"][1:] - scene.u_true(scene.verts)[1:]
            shares[src] = _finite_share(err, f["sigma_nm"][1:])
            scale = f["noise_scale"][1:]
    assert shares["phase"] > 0.99
    assert 0.64 < shares["auto"] < 0.73
    np.testing.assert_allclose(scale, 0.1, rtol=0.1)


def test_modulation_noise_model_scales_sigma(scene, tmp_path):
    import dataclasses

    sc = dataclasses.replace(scene, modulation=[m.copy() for m in scene.modulation])
    for m, hit in zip(sc.modulation, sc.hits):
        m[hit[..., 0] < 0] *= 0.5  # the half x < 0 of the cap: half the fringe contrast in every camera
    exp = write_stage_inputs(sc, tmp_path)
    cfg = DisplacementConfig(noise_model="modulation", noise_source="phase")
    p = run_displacement(exp, exp.results_dir, cfg)
    with h5py.File(p, "r") as f:
        sg = f["sigma_nm"][-1, :, 2]
        x = f["points_mm"][:, 0]
    left = x < -1.0  # clear of the contrast edge
    right = x > 1.0
    ok = np.isfinite(sg)
    assert left.any() and right.any()
    # phase noise ~ 1 / modulation
    assert np.median(sg[left & ok]) / np.median(sg[right & ok]) == pytest.approx(2.0, rel=0.15)
    with pytest.raises(ValueError, match="noise_model"):
        DisplacementConfig(noise_model="bogus")


def test_grossly_inconsistent_4_tuples_get_no_displacement(scene, tmp_path):
    """One camera's phase off by 2.5 rad in a patch (a phase error at a feature): those vertices are
    rejected in that state instead of given a displacement ~100 nm wrong; elsewhere nothing is."""
    import dataclasses

    import h5py
    from matching_scene import write_stage_inputs

    from espi3d.displacement import run_displacement

    phase = [p.copy() for p in scene.phase]
    h, w = phase[0].shape[1:]
    r0, c0 = h // 2 - 15, w // 2 - 15
    phase[0][-1, r0:r0 + 30, c0:c0 + 30] += 2.5
    sc = dataclasses.replace(scene, phase=phase)
    exp = write_stage_inputs(sc, tmp_path)
    run_displacement(exp, exp.results_dir)
    with h5py.File(exp.results_dir / "displacement.h5", "r") as f:
        u = f["u_nm"][-1]
        u_prev = f["u_nm"][-2]
        xy = f["pixels_xy"][0]
        tsize = f["tuple_size"][...]
        rejected = f["rejected_inconsistent"][...]
        matched = f["matched"][...].astype(bool)
    # vertices of 4-tuples sampling the patch well inside its border (bilinear support inside)
    inpatch = ((xy[:, 0] > c0 + 2) & (xy[:, 0] < c0 + 28) & (xy[:, 1] > r0 + 2) & (xy[:, 1] < r0 + 28)
               & matched[0] & (tsize == 4))
    assert inpatch.sum() >= 5
    assert np.isnan(u[inpatch]).all()
    assert rejected[-1] >= inpatch.sum()
    # pure noise (0.05 rad) is never that inconsistent: no rejection in the other states
    assert rejected[:-1].sum() == 0
    # outside the patch's support the state loses (almost) no vertex more than the previous one
    near = ((xy[:, 0] > c0 - 3) & (xy[:, 0] < c0 + 33) & (xy[:, 1] > r0 - 3) & (xy[:, 1] < r0 + 33))
    out = (tsize >= 3) & ~near
    assert np.isnan(u[out, 0]).sum() <= np.isnan(u_prev[out, 0]).sum() + 2
