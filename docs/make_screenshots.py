"""Regenerate the README's screenshots (docs/img/) with the project's own commands.

Usage::

    python docs/make_screenshots.py EXPERIMENT [--results RESULTS] [--out docs/img]

EXPERIMENT is a finished run (``espi3d demo --small --out DIR`` or ``espi3d run DIR``). The
script writes its report (``espi3d report``), opens it in headless chromium (Playwright) and
takes a screenshot of the 3D model and of the curves, and draws three main figures (Fig. 7b,
8 and 9) with :mod:`espi3d.figures`. Every PNG is kept under 300 KB (palette PNG, reduced width).
"""

from __future__ import annotations

import argparse
import io
import shutil
import sys
import tempfile
from pathlib import Path

MAX_BYTES = 300_000
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def small_png(png: bytes, path: Path, width: int = 1100) -> Path:
    """Write ``png`` reduced to ``width`` px and a 256-colour palette until it is < 300 KB."""
    from PIL import Image

    im = Image.open(io.BytesIO(png)).convert("RGB")
    while True:
        if im.width > width:
            im = im.resize((width, round(im.height * width / im.width)), Image.LANCZOS)
        buf = io.BytesIO()
        im.quantize(256, dither=Image.Dither.NONE).save(buf, format="PNG", optimize=True)
        if buf.tell() < MAX_BYTES or width < 400:
            break
        width = int(width * 0.8)
    path.write_bytes(buf.getvalue())
    return path


def screenshots(report: Path, out: Path) -> list[Path]:
    """The report's 3D view (two fields) and its curves, from headless chromium."""
    from playwright.sync_api import sync_playwright

    chromium = shutil.which("chromium") or "/usr/bin/chromium"
    written = []
    with sync_playwright() as pw, tempfile.TemporaryDirectory() as profile:
        ctx = pw.chromium.launch_persistent_context(profile, executable_path=chromium, args=ARGS, headless=True,
                                                    viewport={"width": 1200, "height": 900}, offline=True)
        page = ctx.new_page()
        page.goto(report.as_uri(), wait_until="load")
        page.wait_for_function("document.body.dataset.ready === '1'", timeout=120_000)
        page.select_option("#field", "normal")
        page.wait_for_timeout(300)
        written.append(small_png(page.locator("#viewer").screenshot(), out / "report-3d.png"))
        page.locator("#curves").scroll_into_view_if_needed()
        written.append(small_png(page.locator("#curves").screenshot(), out / "report-curves.png"))
        ctx.close()
    return written


def figures(exp, out: Path) -> list[Path]:
    """Fig. 7b (coverage), Fig. 8 (the maps) and Fig. 9 (the curves) of the state of highest IOP."""
    from espi3d.regions import standard_regions
    from espi3d.report.figureset import make_figures
    from espi3d.report.payload import collect
    from espi3d.results import load_results

    written = []
    with load_results(exp.results_dir) as r:
        regions = standard_regions(r.points_mm, r.faces, r.normals, r.tuple_size >= 3)
        data = collect(r, regions, display_vertices=20000)
        figs = make_figures(r, data, state=int(r.iop_mmhg.argmax()), truth_dir=exp.truth_dir)
        for name in ("fig7b_coverage", "fig8_maps", "fig9_curves"):
            buf = io.BytesIO()
            figs[name][0].savefig(buf, format="png", dpi=150)
            written.append(small_png(buf.getvalue(), out / f"{name}.png", width=1000))
    return written


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("experiment", type=Path, help="a finished experiment (espi3d demo --small --out DIR)")
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "img", help="folder of the PNGs (default docs/img)")
    ap.add_argument("--results", type=Path, default=None, help="results folder (default EXPERIMENT/results)")
    args = ap.parse_args(argv)
    from espi3d.experiment import load_experiment
    from espi3d.report import ReportConfig, run_report

    exp = load_experiment(args.experiment, results_dir=args.results)
    args.out.mkdir(parents=True, exist_ok=True)
    report = run_report(exp, exp.results_dir, ReportConfig(figure_dpi=110), overwrite=True)
    for p in screenshots(report, args.out) + figures(exp, args.out):
        print(f"{p} ({p.stat().st_size / 1e3:.0f} KB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
