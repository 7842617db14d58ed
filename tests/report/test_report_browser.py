"""The report of a --small run in a real browser: Debian's chromium driven by Playwright.

Skipped, with the reason in the test summary, only where chromium or Playwright truly is not
installed (.ci/run installs chromium); on a machine that has them it runs in the default suite.
"""

from __future__ import annotations

import io
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        # WebGL without a GPU: ANGLE on SwiftShader, the CPU renderer shipped with chromium
        "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def _why_not() -> str | None:
    if CHROMIUM is None:
        return "chromium is not installed (apt-get install chromium; .ci/run does it)"
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "the playwright Python package is not installed (pip install playwright)"
    return None


pytestmark = pytest.mark.skipif(_why_not() is not None, reason=_why_not() or "")


@pytest.fixture(scope="module")
def page(small_report, tmp_path_factory):
    """The small report opened in a fresh headless chromium; console errors are collected."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(
            str(tmp_path_factory.mktemp("chromium-profile")), executable_path=CHROMIUM, args=ARGS,
            headless=True, viewport={"width": 1280, "height": 1000}, offline=True)
        pg = ctx.new_page()
        errors = []
        pg.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
        pg.on("pageerror", lambda e: errors.append(str(e)))
        t0 = time.perf_counter()
        pg.goto(small_report.as_uri(), wait_until="load")
        pg.wait_for_function("document.body.dataset.ready === '1'", timeout=60_000)
        pg.load_seconds = time.perf_counter() - t0
        pg.errors = errors
        yield pg
        ctx.close()


def _shot(page) -> np.ndarray:
    from PIL import Image

    png = page.locator("#model3d").screenshot()
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), float) / 255.0


def _settle(page):
    page.evaluate("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")


def test_loads_without_console_errors(page):
    assert page.errors == []
    assert page.evaluate("typeof Plotly") == "object"
    # the page's own clock: the first 3D frame after navigation (load time is bounded on the
    # full-size report, see docs/report.md; here only that it is drawn at all, on a loaded machine)
    assert page.evaluate("window.espi3dFirstFrameMs") > 0


def test_the_3d_model_is_drawn_and_the_slider_changes_it(page):
    page.evaluate("window.espi3dReport.setState(window.espi3dReport.nStates - 1)")
    _settle(page)
    last = _shot(page)
    # a drawn model: the canvas holds many colours, far from a blank white or black frame
    assert last.std() > 0.08
    assert (np.abs(last - last.mean((0, 1))).sum(-1) > 0.3).mean() > 0.05
    # move the slider as a user does (an input event on the range element)
    shown = page.evaluate("window.espi3dReport.shownStates")
    assert shown[0] == 0 and shown[-1] == page.evaluate("window.espi3dReport.nStates") - 1
    page.locator("#state").fill("1")  # the slider steps through the displayed states
    _settle(page)
    assert page.evaluate("window.espi3dReport.get().state") == shown[1]
    first = _shot(page)
    assert np.abs(first - last).mean() > 0.01, "the picture did not change with the state"
    assert f"state {shown[1]}:" in page.locator("#state-label").text_content()


def test_the_field_selector_changes_the_colour_bar(page):
    page.select_option("#field", "abs")
    _settle(page)
    before = page.locator("#model3d .cbtitle").text_content()
    page.select_option("#field", "normal")
    _settle(page)
    after = page.locator("#model3d .cbtitle").text_content()
    assert before == "|u| (nm)" and after == "u normal (nm)"
    assert page.evaluate("window.espi3dReport.colorbarTitle()") == after
    # a signed field's colour scale is centred on zero
    cmin, cmax = page.evaluate("[document.getElementById('model3d').data[1].cmin, document.getElementById('model3d').data[1].cmax]")
    assert cmin == pytest.approx(-cmax)


def test_the_curves_are_the_results_mean_curve(page, small_run):
    from espi3d.results import load_results

    with load_results(small_run.results_dir) as r:
        want = r.mean_curve()
    traces = page.evaluate("""Array.from(document.getElementById('curves').data)
        .filter(t => t.meta).map(t => ({meta: t.meta, x: Array.from(t.x), y: Array.from(t.y), axis: t.xaxis}))""")
    idx = np.flatnonzero(want["loading"])
    got = {(t["meta"], t["axis"]): t for t in traces}
    for q in ("mean_abs_nm", "mean_normal_nm"):
        t = got[(f"{q}:loading", "x2")]  # against IOP
        np.testing.assert_allclose(t["y"], want[q][idx], rtol=1e-5)  # 6 significant digits in the page
        np.testing.assert_allclose(t["x"], want["iop_mmhg"][idx], rtol=1e-5)
    assert page.locator("#regions .scatterlayer .trace").count() >= 2


def test_clicking_a_curve_point_moves_the_slider(page):
    page.evaluate("window.espi3dReport.setState(0)")
    # plotly's hover/click events: emit one on the IOP curve's fourth point
    page.evaluate("""() => { const gd = document.getElementById('curves');
        const n = gd.data.findIndex(t => t.meta === 'mean_abs_nm:loading' && t.xaxis === 'x2');
        gd.emit('plotly_click', {points: [{curveNumber: n, pointNumber: 3, customdata: gd.data[n].customdata[3]}]}); }""")
    _settle(page)
    shown = np.asarray(page.evaluate("window.espi3dReport.shownStates"))
    want = int(shown[np.argmin(np.abs(shown - 3))])  # the nearest state the page carries fields of
    assert page.evaluate("window.espi3dReport.get().state") == want
    assert page.locator("#state").input_value() == str(int(np.flatnonzero(shown == want)[0]))
