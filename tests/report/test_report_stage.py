"""The report stage on a --small run: a self-contained page whose data are those of results/."""

from __future__ import annotations

import argparse
import json
import re

import numpy as np
import pytest

from espi3d.errors import Espi3dError
from espi3d.report.payload import NO_VALUE, dequantise, quantise


def _page_json(path) -> dict:
    text = path.read_text()
    m = re.search(r'<script id="espi3d-data" type="application/json">(.*?)</script>', text, re.S)
    return json.loads(m.group(1).replace("<\\/", "</"))


def test_page_is_one_self_contained_file(small_report):
    text = small_report.read_text()
    # nothing fetched: no external scripts, styles or images (plotly's bundle is inlined)
    assert not re.search(r'<script[^>]+src=', text)
    assert not re.search(r'<link[^>]+href=', text)
    assert not re.search(r'<img[^>]+src="(?!data:)', text)
    assert "plotly.js v" in text  # the bundle's own header
    size_mb = small_report.stat().st_size / 1e6
    assert 4.0 < size_mb < 50.0  # the plotly bundle alone is ~4.8 MB; the budget of the default run is 50
    for name in ("fig8_maps", "fig9_curves", "fig7b_coverage", "quality_cameras", "consistency"):
        assert f'id="fig-{name}"' in text
        assert (small_report.parent / f"{name}.png").is_file()
    # the tables: coverage, flags, intrinsics and, for this simulated run, the accuracy table
    for heading in ("Coverage", "Consistency flags", "Camera intrinsics", "Accuracy against the simulation"):
        assert heading in text


def test_page_data_are_the_results(small_report, small_run):
    from espi3d.results import load_results

    d = _page_json(small_report)
    n = d["mesh"]["n_vertices"]
    S = len(d["states"]["time_s"])
    with load_results(small_run.results_dir) as r:
        assert S == r.n_states
        np.testing.assert_allclose(d["states"]["iop_mmhg"], r.iop_mmhg, rtol=1e-5)  # 6 significant digits
        assert abs(n - 12000) < 1200  # the display mesh of the fixture's ReportConfig
        pts = np.frombuffer(__import__("base64").b64decode(d["mesh"]["points"]), "<f4").reshape(n, 3)
        from espi3d.figures import decimate

        mesh = decimate(r.points_mm, r.faces, r.normals, 12000)  # the simplification is deterministic
        np.testing.assert_array_equal(pts, mesh.points_mm.astype("<f4"))
        idx = mesh.index  # each display vertex samples its nearest vertex of the full mesh
        shown = d["states"]["display"]  # the fixture's 8 of 12 states, the first, last and peak among them
        assert 7 <= len(shown) <= 8 and shown[0] == 0 and shown[-1] == S - 1 and int(np.argmax(r.iop_mmhg)) in shown
        state = S - 1
        u = dequantise(d["arrays"]["u_z"], (len(shown), n))[shown.index(state)]
        want = r.state(state).u_nm[idx, 2]
        step = d["arrays"]["u_z"]["scale"]
        np.testing.assert_array_equal(np.isnan(u), np.isnan(want))
        assert np.nanmax(np.abs(u - want)) <= 0.51 * step + 1e-3  # uint16 quantisation (+ float32 positions)
        whole = d["curves"]["whole surface"]
        mc = r.mean_curve()
        np.testing.assert_allclose(whole["mean_normal_nm"], mc["mean_normal_nm"], rtol=1e-5)
        np.testing.assert_allclose(whole["std_abs_nm"], mc["std_abs_nm"], rtol=1e-5)
        assert [k for k in d["curves"]][:2] == ["whole surface", "apex / ONH"]
        # the user's polygons: the square of the fixture in world x, y (the map axis is z here)
        from espi3d.regions import polygon_world

        inside = polygon_world(r.points_mm, [(-3, -3), (3, -3), (3, 3), (-3, 3)], normals=r.normals) & (r.tuple_size >= 3)
        assert inside.sum() > 100
        np.testing.assert_allclose(d["curves"]["polygon (world)"]["mean_abs_nm"], r.mean_curve(inside)["mean_abs_nm"],
                                   rtol=1e-5, equal_nan=True)
        assert "polygon (cam1)" in d["curves"]
    assert d["fields"]["normal"]["cmin"] == -d["fields"]["normal"]["cmax"]
    assert d["fields"]["abs"]["cmin"] == 0
    assert "strain_max" in d["fields"] or not (small_run.results_dir / "strain.h5").exists()


def test_quantise_round_trip():
    rng = np.random.default_rng(0)
    v = rng.normal(0, 300, (3, 50)).astype(np.float32)
    v[0, :5] = np.nan
    q = quantise(v)
    back = dequantise(q, v.shape)
    step = (np.nanmax(v) - np.nanmin(v)) / (NO_VALUE - 1)
    assert np.isnan(back[0, :5]).all() and np.isfinite(back[:, 5:]).all()
    assert np.nanmax(np.abs(back - v)) <= 0.5 * step * (1 + 1e-6)


def _parser():
    from espi3d.report.cli import register

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    register(sub)
    return parser


def test_evaluation_by_hard_region(small_report):
    # the accuracy table's evaluation, written beside the page: the rig's rim, stump and rest apart
    ev = json.loads((small_report.parent / "evaluation.json").read_text())
    reg = ev["hard_regions"]
    assert {"rest", "stump"} <= set(reg) <= {"rim", "stump", "rest"}
    for r in reg.values():
        assert r["area_mm2"] > 0 and 0 <= r["coverage_pct"] <= 100
        assert 0 < r["sigma_coverage_pct"] <= r["sigma2_coverage_pct"] <= 100
    # the stump's steep flanks are the hardest part of the small sclera (tens of nm against a few)
    assert reg["stump"]["rms_vector_nm"] > 2 * reg["rest"]["rms_vector_nm"]


def test_display_states_spread_over_a_long_test():
    from espi3d.report.payload import display_state_indices

    np.testing.assert_array_equal(display_state_indices(60, 120), np.arange(60))  # a short test: every state
    s = display_state_indices(2250, 120, keep=(1337,))
    assert len(s) <= 120 and s[0] == 0 and s[-1] == 2249 and 1337 in s
    assert np.all(np.diff(s) > 0) and np.diff(s).max() <= 2 * 2249 / 118  # evenly spread, ascending
    assert list(display_state_indices(10, 3, keep=(-1,))) == [0, 9]  # keep counts from the end as indices do


def test_report_cli_keeps_a_current_report(small_report, small_run, capsys):
    from espi3d.report.stage import ReportConfig, _is_current

    # the fixture's options, given as flags: the page is current and kept
    args = _parser().parse_args(["report", str(small_run.root), "--figure-dpi", "60", "--display-vertices", "12000",
                                 "--display-states", "8",
                                 "--polygon-world-mm=-3,-3,3,-3,3,3,-3,3",  # '=' as the list starts with '-' 
                                 "--polygon-image-px", "130,100,190,100,190,150,130,150", "--json"])
    before = small_report.stat().st_mtime_ns
    assert args.func(args) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["path"] == str(small_report) and out["bytes"] == small_report.stat().st_size
    assert small_report.stat().st_mtime_ns == before
    # other options, or results newer than the page, make it stale
    import dataclasses

    from report_small_run import REPORT_CONFIG

    assert _is_current(small_report, small_run.results_dir, REPORT_CONFIG)
    assert not _is_current(small_report, small_run.results_dir, dataclasses.replace(REPORT_CONFIG, field="normal"))
    with pytest.raises(ValueError, match="x, y pairs"):
        ReportConfig(polygon_world_mm=(1, 2, 3))
    with pytest.raises(Espi3dError, match="field must be one of"):
        bad = _parser().parse_args(["report", str(small_run.root), "--field", "speed"])
        bad.func(bad)


def test_figures_cli_writes_the_formats(small_run, tmp_path, capsys):
    args = _parser().parse_args(["figures", str(small_run.root), "--state", "-1", "--format", "png,svg",
                                 "--dpi", "50", "--display-vertices", "3000", "--dir", str(tmp_path), "--json",
                                 "--only", "fig8_maps,fig9_curves,fig7a_vertices_on_phase"])
    assert args.func(args) == 0
    files = json.loads(capsys.readouterr().out)
    names = {p.rsplit("/", 1)[1] for p in files}
    assert names == {f"{n}.{e}" for n in ("fig8_maps", "fig9_curves", "fig7a_vertices_on_phase") for e in ("png", "svg")}
    assert all((tmp_path / n).stat().st_size > 1000 for n in names)
    bad = _parser().parse_args(["figures", str(small_run.root), "--state", "99", "--dir", str(tmp_path)])
    with pytest.raises(Espi3dError, match="state 99 out of range"):
        bad.func(bad)
    bad = _parser().parse_args(["figures", str(small_run.root), "--only", "fig10", "--dir", str(tmp_path)])
    with pytest.raises(Espi3dError, match="no figure 'fig10'"):
        bad.func(bad)
    bad = _parser().parse_args(["figures", str(small_run.root), "--format", "gif", "--dir", str(tmp_path)])
    with pytest.raises(Espi3dError, match="png, svg, pdf"):
        bad.func(bad)


def test_report_of_a_folder_without_results_is_one_line(tmp_path):
    args = _parser().parse_args(["report", str(tmp_path / "missing")])
    with pytest.raises(Espi3dError) as e:
        args.func(args)
    assert "\n" not in str(e.value)
