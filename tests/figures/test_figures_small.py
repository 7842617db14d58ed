"""Every figure function drawn from a --small run: not empty, and showing the numbers of results/."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from espi3d import figures as F
from espi3d.figures.fields import component_values
from espi3d.regions import standard_regions
from espi3d.report.data import phase_quality
from espi3d.report.payload import collect
from espi3d.results import load_results


@pytest.fixture(scope="module")
def drawn(small_run):
    r = load_results(small_run.results_dir)
    regions = standard_regions(r.points_mm, r.faces, r.normals, r.tuple_size >= 3)
    # two regions keep the curve checks short; the report draws them all
    regions = dict(list(regions.items())[:2])
    data = collect(r, regions, display_vertices=6000)
    state = int(np.argmax(r.iop_mmhg))
    yield r, data, state, regions
    r.close()


def pixels(fig) -> np.ndarray:
    """The figure rendered as an (H, W, 3) float array in 0..1."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3] / 255.0


def assert_drawn(fig, min_ink=0.03, min_colour=0.0):
    """Not empty: a share of the pixels is not white, and (for colour maps) some are coloured."""
    img = pixels(fig)
    ink = (img < 0.95).any(-1).mean()
    assert ink > min_ink, f"only {ink:.3f} of the figure has ink"
    colour = (img.max(-1) - img.min(-1) > 0.15).mean()
    assert colour >= min_colour, f"only {colour:.3f} of the figure is coloured"
    return img


def labels(fig) -> list[str]:
    out = []
    for ax in fig.axes:
        out += [ax.get_xlabel(), ax.get_ylabel(), ax.get_title()]
    return out


def test_shape_view_paints_the_texture(drawn):
    r, data, _, _ = drawn
    m = data.mesh
    # the truth mesh has no texture: a stand-in grey (height) checks that faces carry the vertices' grey
    grey = (m.points_mm[:, 2] - m.points_mm[:, 2].min()) / np.ptp(m.points_mm[:, 2])
    fig = F.shape_view(m.points_mm, m.faces, m.normals, grey, view=(90.0, -90.0))
    img = assert_drawn(fig, 0.1)
    assert img.std() > 0.05
    coll = fig.axes[0].collections[0]
    shade = coll.get_facecolors()[:, 0]
    # shading only darkens (factor 0.55..1): every face is at most its vertices' mean grey
    assert shade.max() <= 1.0 and np.corrcoef(np.sort(shade), np.sort(grey[m.faces].mean(1))[-len(shade):])[0, 1] > 0.9
    assert "screen x (mm)" in labels(fig)


def test_shape_error_shows_the_distance(drawn, small_run):
    from espi3d.io import read_ply

    r, data, _, _ = drawn
    t = read_ply(small_run.truth_dir / "shape.ply")
    # this run's mesh is the truth mesh: moved 10 um along the truth normals, it must read +10 um
    n = t["normals"] / np.linalg.norm(t["normals"], axis=1, keepdims=True)
    d = F.distance_to_truth(r.points_mm + 0.010 * n, t["vertices"], n)
    # all but the few vertices on the truth's sharp edges (the optic-nerve-head step), whose
    # moved copy lies nearer a sample of the other face
    assert np.mean(np.abs(d - 0.010) < 1e-6) > 0.995
    m = data.mesh
    dd = m.sample(d)
    fig = F.shape_error(m.points_mm, m.faces, m.normals, dd, weights=m.sample(r.vertex_area_mm2))
    assert_drawn(fig, 0.1, 0.02)
    w = m.sample(r.vertex_area_mm2)
    assert fig.e_mu_um == pytest.approx(1e3 * np.average(dd, weights=w), rel=1e-9)
    assert f"e_mu = {fig.e_mu_um:.1f} um" in fig.axes[1].get_title() and 9.5 < fig.e_mu_um <= 10.0
    assert any("(um)" in s for s in labels(fig))


def test_fig7a_vertices_on_the_phase_map(drawn):
    r, _, state, _ = drawn
    with h5py.File(r.paths["displacement"], "r") as f:
        px, seen = f["pixels_xy"][0], f["matched"][0].astype(bool)
    with h5py.File(r.results_dir / "phase" / f"{r.camera_names[0]}.h5", "r") as f:
        phase = f["phase_rad"][state]
    fig = F.vertices_on_phase(phase, px, seen, camera=r.camera_names[0], state=state, max_points=3000)
    assert_drawn(fig, 0.2, 0.02)
    ax = fig.axes[0]
    np.testing.assert_array_equal(np.asarray(ax.images[0].get_array()), phase)
    dots = ax.collections[0].get_offsets()
    ok = seen & np.isfinite(px).all(1)
    assert 1000 <= len(dots) <= 3100
    # every dot is a seen vertex's pixel
    from scipy.spatial import cKDTree

    assert cKDTree(px[ok]).query(dots)[0].max() < 1e-4  # px
    assert "column (px)" in labels(fig) and any("rad" in c.ax.get_ylabel() for c in [ax.images[0].colorbar])


def test_fig7b_coverage_shows_the_stage_percentages(drawn):
    r, data, _, _ = drawn
    m = data.mesh
    pct = F.coverage_percentages(r.tuple_size, r.vertex_area_mm2)
    cov = r.attrs["coverage_json"]["with_tuple"]["area"]  # Fig. 7b: the tuples, as the matching found them
    assert pct["coverage"] == pytest.approx(cov["coverage_pct"], abs=1e-6)
    assert pct["tuple_4"] == pytest.approx(cov["coverage_4_pct"], abs=1e-6)
    fig = F.coverage_model(m.points_mm, m.faces, m.normals, m.sample(r.tuple_size), percentages=pct)
    assert_drawn(fig, 0.1, 0.05)
    legend = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert legend[0] == f"4 cameras: {cov['coverage_4_pct']:.1f} %"
    assert legend[1] == f"3 cameras: {cov['coverage_3_pct']:.1f} %"
    assert f"{cov['coverage_pct']:.1f} %" in fig.axes[0].get_title()


def test_fig8_maps_show_each_component(drawn):
    r, data, state, _ = drawn
    m = data.mesh
    st = r.state(state)
    u = m.sample(st.u_nm)
    fig = F.displacement_maps(m.points_mm, m.faces, m.normals, u, state=state, time_s=st.time_s, iop_mmhg=st.iop_mmhg)
    assert_drawn(fig, 0.1, 0.05)
    assert f"IOP = {st.iop_mmhg:.1f} mmHg" in fig._suptitle.get_text()
    maps = [ax for ax in fig.axes if ax.collections and ax.get_label() != "<colorbar>"]
    assert len(maps) == 6
    for ax, comp in zip(maps, F.COMPONENTS):
        art = ax.collections[0]
        want = component_values(u, m.normals, comp)
        ok = np.isfinite(want)
        np.testing.assert_allclose(np.asarray(art.get_array())[ok], want[ok], rtol=1e-6)
        assert art.colorbar.ax.get_ylabel().endswith("(nm)")
        if comp in ("normal", "x", "y", "z"):  # diverging, centred on zero
            assert art.norm.vmin == pytest.approx(-art.norm.vmax)
    # |u| of the sampled vertices is the results' own |u|
    np.testing.assert_allclose(component_values(u, m.normals, "abs"), m.sample(st.abs_nm), rtol=1e-5, equal_nan=True)


def test_fig8_on_the_model_and_on_the_image(drawn):
    r, data, state, _ = drawn
    m = data.mesh
    st = r.state(state)
    v = m.sample(st.abs_nm)
    fig = F.field_on_model(m.points_mm, m.faces, m.normals, v, state=state, time_s=st.time_s, iop_mmhg=st.iop_mmhg)
    assert_drawn(fig, 0.1, 0.05)
    cbar = fig.axes[-1]
    assert cbar.get_ylabel() == "|u| (nm)"
    assert cbar.get_ylim()[1] == pytest.approx(np.nanpercentile(v, 99.5), rel=1e-6)
    with h5py.File(r.paths["displacement"], "r") as f:
        px = f["pixels_xy"][1]
    with h5py.File(r.results_dir / "phase" / f"{r.camera_names[1]}.h5", "r") as f:
        image = f["mean_intensity"][:]
    vn = m.sample(st.normal_nm)
    fig = F.field_on_image(image, m.sample(px), vn, name="normal", camera=r.camera_names[1], state=state,
                           time_s=st.time_s, iop_mmhg=st.iop_mmhg)
    assert_drawn(fig, 0.3, 0.02)
    sc = fig.axes[0].collections[0]
    ok = np.isfinite(vn) & np.isfinite(m.sample(px)).all(1)
    np.testing.assert_allclose(sc.get_array(), vn[ok], rtol=1e-6)
    np.testing.assert_allclose(sc.get_offsets(), m.sample(px)[ok], rtol=1e-6)
    assert sc.norm.vmin == pytest.approx(-sc.norm.vmax)


def _line(fig, gid):
    for ax in fig.axes:
        for ln in ax.get_lines():
            if ln.get_gid() == gid:
                return ln
    raise AssertionError(f"no line {gid}")


def test_fig9_curves_are_the_results_mean_curve(drawn):
    r, data, _, _ = drawn
    want = r.mean_curve()
    got = data.curves["whole surface"]
    for k in ("mean_abs_nm", "std_abs_nm", "mean_normal_nm", "std_normal_nm", "mean_sigma_nm", "covered_area_mm2"):
        np.testing.assert_allclose(got[k], want[k], rtol=1e-9, equal_nan=True, err_msg=k)
    fig = F.mean_curves(want)
    assert_drawn(fig, 0.05)
    idx = np.flatnonzero(want["loading"])
    for q in ("mean_abs_nm", "mean_normal_nm"):
        ln = _line(fig, f"{q}:loading")  # the first of the two panels: against time
        np.testing.assert_allclose(ln.get_ydata(), want[q][idx])
        np.testing.assert_allclose(ln.get_xdata(), want["time_s"][idx])
    assert fig.axes[0].get_ylabel() == "displacement (nm)"
    assert [ax.get_xlabel() for ax in fig.axes] == ["time (s)", "IOP (mmHg)"]
    assert want["mean_abs_nm"][-1] > 10 * want["mean_sigma_nm"][-1]  # the inflation is far above the noise


def test_fig9_region_curves_are_the_results_mean_curve(drawn):
    r, data, _, regions = drawn
    fig = F.region_curves({k: data.curves[k] for k in regions})
    assert_drawn(fig, 0.05)
    for name, mask in regions.items():
        want = r.mean_curve(mask)
        idx = np.flatnonzero(want["loading"])
        np.testing.assert_allclose(_line(fig, f"{name}:loading").get_ydata(), want["mean_normal_nm"][idx], rtol=1e-9)
        np.testing.assert_allclose(_line(fig, f"{name}:loading").get_xdata(), want["iop_mmhg"][idx])
    assert fig.axes[0].get_xlabel() == "IOP (mmHg)"


def test_strain_figures_show_strain_h5(drawn):
    r, data, state, _ = drawn
    if not r.has_strain:
        pytest.skip("no strain stage in this checkout (espi3d.strain)")
    m = data.mesh
    s = r.state(state).strain
    p, a = m.sample(s["principal"]), m.sample(s["area_change"])
    fig = F.strain_maps(m.points_mm, m.faces, m.normals, p, a, state=state)
    assert_drawn(fig, 0.1, 0.03)
    arts = [ax.collections[0] for ax in fig.axes if ax.collections and ax.get_label() != "<colorbar>"]
    for art, want in zip(arts, (p[:, 0], p[:, 1], a)):
        ok = np.isfinite(want)
        np.testing.assert_allclose(np.asarray(art.get_array())[ok], 1e6 * want[ok], rtol=1e-5)
    assert fig.axes[-1].get_ylabel() == "strain (microstrain)"
    fig = F.principal_glyphs(m.points_mm, m.faces, m.normals, m.sample(s["direction_max"]), p)
    assert_drawn(fig, 0.1)
    segs = fig.axes[0].collections[-1].get_segments()
    assert fig.glyph_count > 50 and len(segs) == 2 * fig.glyph_count


def test_quality_figures_show_the_phase_files(drawn):
    r, data, state, _ = drawn
    q = phase_quality(r.results_dir)
    assert sorted(q) == sorted(r.camera_names)
    fig = F.camera_quality(q)
    assert_drawn(fig, 0.05)
    cam = r.camera_names[0]
    with h5py.File(r.results_dir / "phase" / f"{cam}.h5", "r") as f:
        np.testing.assert_allclose(_line(fig, f"{cam}:valid_fraction").get_ydata(), 1 - f["lost_fraction"][:], rtol=1e-6)
        np.testing.assert_allclose(_line(fig, f"{cam}:correlation").get_ydata(), f["correlation"][:], rtol=1e-6)
        np.testing.assert_allclose(_line(fig, f"{cam}:noise_rad").get_ydata(), 1e3 * f["noise_rad"][:], rtol=1e-6)
    m = data.mesh
    sig = m.sample(r.state(state).sigma_nm)
    fig = F.vertex_quality(m.points_mm, m.faces, m.normals, sig, m.sample(r.tuple_size), state=state)
    assert_drawn(fig, 0.1, 0.05)
    s_abs = np.linalg.norm(sig.astype(float), axis=1)
    ok = np.isfinite(s_abs)
    np.testing.assert_allclose(np.asarray(fig.axes[0].collections[0].get_array())[ok], s_abs[ok], rtol=1e-6)
    cons = json.loads(h5py.File(r.paths["displacement"], "r").attrs["consistency_json"])
    fig = F.consistency_summary(cons)
    assert_drawn(fig, 0.03)
    heights = [b.get_height() for b in fig.axes[0].patches]
    np.testing.assert_allclose(heights, cons["noise_scale"])
    assert ("consistent" if cons["ok"] else "INCONSISTENT") in fig.axes[0].get_title()


def test_save_figure_writes_png_svg_pdf(drawn, tmp_path):
    r, data, _, _ = drawn
    fig = F.mean_curves(data.curves["whole surface"])
    paths = F.save_figure(fig, tmp_path / "fig9", ("png", "svg", "pdf"))
    assert [p.suffix for p in paths] == [".png", ".svg", ".pdf"]
    from PIL import Image

    with Image.open(paths[0]) as im:
        assert round(im.info["dpi"][0]) == 300
        assert im.width == round(F.PAGE_IN * 300)  # journal double-column width at 300 dpi
    assert paths[1].read_text().lstrip().startswith("<?xml") and paths[2].read_bytes()[:4] == b"%PDF"
    with pytest.raises(ValueError, match="png, svg or pdf"):
        F.save_figure(fig, tmp_path / "x", ("jpg",))


def test_fig9_unloading_is_its_own_dashed_branch():
    # a load-unload cycle: IOP up over states 0..4, down over 5..8 (the turning state 4 is in both)
    iop = np.array([5, 10, 15, 20, 25, 20, 15, 10, 5], float)
    curve = {"time_s": np.arange(9.0), "iop_mmhg": iop, "loading": np.r_[True, np.diff(iop) > 0],
             "mean_abs_nm": 4 * (iop - 5), "std_abs_nm": np.ones(9), "mean_normal_nm": 3 * (iop - 5),
             "std_normal_nm": np.ones(9), "mean_sigma_nm": np.full(9, 0.5)}
    fig = F.mean_curves(curve)
    up, down = _line(fig, "mean_abs_nm:loading"), _line(fig, "mean_abs_nm:unloading")
    np.testing.assert_array_equal(up.get_xdata(), [0, 1, 2, 3, 4])
    np.testing.assert_array_equal(down.get_xdata(), [4, 5, 6, 7, 8])
    assert up.get_linestyle() == "-" and down.get_linestyle() == "--"
    fig = F.region_curves({"a": curve})
    np.testing.assert_array_equal(_line(fig, "a:unloading").get_xdata(), iop[4:])
