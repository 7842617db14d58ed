"""espi3d evaluate: figures against a synthetic truth, and the command line."""

import json

import h5py
import numpy as np
import pytest
from matching_scene import CENTER, R_MM, THETA_MAX, displacement_field, write_stage_inputs

from espi3d.cli import main
from espi3d.displacement import run_displacement
from espi3d.evaluate import evaluate, interpolate_truth


def _truth_samples(spacing_mm=0.1):
    """Points on the analytic cap at about ``spacing_mm`` (the rig's truth density), the rim ring included."""
    pts = []
    for th in np.linspace(0.0, THETA_MAX, int(np.ceil(THETA_MAX * R_MM / spacing_mm)) + 1):
        n_phi = max(1, int(np.ceil(2 * np.pi * R_MM * np.sin(th) / spacing_mm)))
        ph = np.arange(n_phi) * 2 * np.pi / n_phi
        pts.append(np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.full(n_phi, np.cos(th))], 1))
    n = np.concatenate(pts)
    return CENTER + R_MM * n, n


def test_interpolate_truth_is_second_order():
    tp, tn = _truth_samples(0.1)
    tu = displacement_field(tp)[None]
    rng = np.random.default_rng(0)
    idx = rng.integers(0, len(tp), 500)
    # query points between the samples, on the sphere
    q = tp[idx] + rng.normal(0, 0.04, (500, 3))
    q = CENTER + R_MM * (q - CENTER) / np.linalg.norm(q - CENTER, axis=1, keepdims=True)
    u, n, dist = interpolate_truth(tp, tn, tu, q)
    err = np.linalg.norm(u[0] - displacement_field(q), axis=1)
    # the field changes by ~60 nm/mm; nearest-point would be off by ~3 nm, the local linear fit by < 0.3
    assert np.percentile(err, 99) < 0.3
    far = interpolate_truth(tp, tn, tu, np.array([[0.0, 0.0, 30.0]]))[0]
    assert np.isnan(far).all()


@pytest.fixture(scope="module")
def evaluated(scene, tmp_path_factory):
    root = tmp_path_factory.mktemp("eval")
    exp = write_stage_inputs(scene, root)
    run_displacement(exp, exp.results_dir)
    tp, tn = _truth_samples(0.1)
    truth = root / "truth"
    truth.mkdir()
    with h5py.File(truth / "displacement.h5", "w") as f:
        f["points_mm"] = tp
        f["normals"] = tn
        f["u_nm"] = (scene.scales[:, None, None] * displacement_field(tp, scene.amplitude_nm)[None]).astype(np.float32)
    exp.truth_dir = truth
    return scene, exp, evaluate(exp, exp.results_dir)


def test_figures_match_a_direct_computation(evaluated):
    sc, exp, ev = evaluated
    with h5py.File(exp.results_dir / "displacement.h5", "r") as f:
        u = f["u_nm"][1:]
        sg = f["sigma_nm"][1:]
        tsize = f["tuple_size"][...]
        area = f["vertex_area_mm2"][...]
    err = u - sc.u_true(sc.verts)[1:]
    en = np.einsum("sni,ni->sn", err, sc.normals)
    ok = np.isfinite(en)
    # the figures are surface integrals: area-weighted (the scene's vertex areas differ enough for
    # a vertex mean to be distinguishable)
    assert np.std(area) / np.mean(area) > 0.05
    W = np.broadcast_to(area[None], ok.shape)

    def wrms(x):
        return np.sqrt(np.sum(W[ok] * x[ok] ** 2) / np.sum(W[ok]))

    assert ev["error_weighting"] == "area"
    assert ev["rms_normal_nm"] == pytest.approx(wrms(en), rel=0.02)
    et = np.linalg.norm(err - en[..., None] * sc.normals, axis=2)
    assert ev["rms_inplane_nm"] == pytest.approx(wrms(et), rel=0.02)
    mag = np.linalg.norm(u, axis=2) - np.linalg.norm(sc.u_true(sc.verts)[1:], axis=2)
    assert ev["rms_abs_nm"] == pytest.approx(wrms(mag), rel=0.05)
    s_last = ev["states"][-1]
    m = ok[-1]
    ut_last = np.linalg.norm(sc.u_true(sc.verts)[-1], axis=1)
    assert s_last["mean_abs_true_nm"] == pytest.approx(np.average(ut_last[m], weights=area[m]), rel=1e-3)
    measured = np.isfinite(u).all(axis=2).any(axis=0)  # covered: a tuple and a displacement in some state
    assert ev["coverage_pct"] == pytest.approx(100 * area[(tsize >= 3) & measured].sum() / area.sum())
    assert (tsize >= 3).sum() > ((tsize >= 3) & measured).sum()  # the scene has tuples whose phase is never valid
    assert ev["coverage_pct"] == pytest.approx(ev["coverage_3_pct"] + ev["coverage_4_pct"])
    okc = np.isfinite(err) & np.isfinite(sg)
    Wc = np.broadcast_to(area[None, :, None], err.shape)
    assert ev["sigma_coverage_pct"] == pytest.approx(100 * np.average(np.abs(err[okc]) <= sg[okc], weights=Wc[okc]), abs=0.5)
    assert 64 < ev["sigma_coverage_pct"] < 73 and 93 < ev["sigma2_coverage_pct"] < 97.5
    assert ev["truth_method"].startswith("local linear")
    assert ev["n_vertices_off_truth"] == 0


def test_per_state_figures(evaluated):
    sc, exp, ev = evaluated
    st = ev["states"]
    assert len(st) == len(sc.scales) and st[0]["reference"]
    for s in st[1:]:
        assert s["limit_nm"] == pytest.approx(max(0.02 * s["mean_abs_true_nm"], 3.0))
        assert s["rel_err_pct"] == pytest.approx(100 * s["rms_abs_nm"] / s["mean_abs_true_nm"])
    assert ev["worst_state_rel_err_pct"] == pytest.approx(max(s["rel_err_pct"] for s in st[1:]))
    # noise does not grow with the state, so the relative error falls as |u| grows
    assert st[-1]["rel_err_pct"] < st[1]["rel_err_pct"]
    json.dumps(ev)  # serialisable for --json


def test_evaluate_without_truth_is_a_clear_error(scene, tmp_path):
    from espi3d.errors import StageError

    exp = write_stage_inputs(scene, tmp_path)
    with pytest.raises(StageError, match="displacement.h5"):
        evaluate(exp, exp.results_dir)
    run_displacement(exp, exp.results_dir)
    with pytest.raises(StageError, match="simulated experiment"):
        evaluate(exp, exp.results_dir)


def test_cli_commands_are_registered(capsys, tmp_path):
    from espi3d.cli import build_parser

    p = build_parser()
    a = p.parse_args(["displacement", "EXP", "--shape-from", "truth", "--out", "R"])
    assert a.shape_from == "truth" and str(a.out) == "R"
    assert p.parse_args(["displacement", "EXP", "--no-strict", "--max-chi2-per-dof", "20"]).func is a.func
    m = p.parse_args(["match", "EXP", "--max-view-angle-deg", "80", "--shape-from", "truth"])
    assert m.func is not a.func and m.shape_from == "truth"
    assert p.parse_args(["evaluate", "EXP", "--json"]).json
    # an expected fault is one line on stderr, exit 2
    assert main(["evaluate", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and err.count("\n") == 1


def test_mesh_past_the_specimen_edge_is_not_specimen_surface():
    from espi3d.evaluate import _over_surface

    tp, tn = _truth_samples(0.1)
    rng = np.random.default_rng(3)
    # points on the cap between the samples, up to one spacing from the rim, and points on the
    # last sampled ring between its samples: over the surface
    th = rng.uniform(0.0, THETA_MAX - 0.1 / R_MM, 3000)
    ph = rng.uniform(0.0, 2 * np.pi, 3000)
    dirs = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], 1)
    inside = CENTER + R_MM * dirs
    th_rim = np.arccos(np.min(tn[:, 2]))  # the last sampled ring
    rim = CENTER + R_MM * np.stack([np.sin(th_rim) * np.cos(ph), np.sin(th_rim) * np.sin(ph),
                                    np.full(3000, np.cos(th_rim))], 1)
    assert _over_surface(tp, tn, inside).all()
    assert _over_surface(tp, tn, rim).mean() > 0.99
    # a flange in the rim's plane, 0.15-0.5 mm outside it (a clamp touching the specimen): within
    # 0.5 mm of the truth, but no part of the specimen. The cap meets it at 60 deg, so its offset in
    # the cap's tangent plane is half its distance past the rim: past ~1 spacing (0.1 mm) it is out
    ring = np.sin(th_rim) * R_MM + rng.uniform(0.15, 0.5, 3000)
    flange = np.stack([ring * np.cos(ph), ring * np.sin(ph), np.full(3000, R_MM * np.cos(th_rim))], 1) + CENTER
    assert not _over_surface(tp, tn, flange).any()
