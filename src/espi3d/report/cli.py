"""``espi3d report EXPERIMENT`` (the HTML report) and ``espi3d figures EXPERIMENT`` (figure files)."""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["register"]


def register(subparsers, common=None) -> None:
    """Add ``espi3d report`` and ``espi3d figures`` to an argparse subparsers object."""
    from ..options import add_arguments
    from .stage import ReportConfig

    parents = [common] if common is not None else []
    p = subparsers.add_parser(
        "report", parents=parents,
        help="results/report/index.html: one self-contained page (3D model with a state slider, curves, figures)",
        description="Writes RESULTS/report/index.html, a single file that opens from disk in a browser with no "
        "server or network, and the static figures as files beside it. See docs/report.md.")
    p.add_argument("experiment", type=Path, help="experiment folder")
    p.add_argument("--out", type=Path, default=None, help="results folder (default EXPERIMENT/results)")
    p.add_argument("--overwrite", action="store_true", help="rewrite the report even when it is newer than the results")
    p.add_argument("--json", action="store_true", help="print the report's summary (path, size, figures) as JSON")
    add_arguments(p, ReportConfig)
    p.set_defaults(func=_report_cli)

    p = subparsers.add_parser(
        "figures", parents=parents, help="the static figures of one state as PNG (300 dpi), SVG or PDF files",
        description="Draws the figures of the report for one state into RESULTS/figures/ (or --dir).")
    p.add_argument("experiment", type=Path, help="experiment folder")
    p.add_argument("--out", type=Path, default=None, help="results folder (default EXPERIMENT/results)")
    p.add_argument("--state", type=int, default=None, help="state of the per-state figures (default: highest IOP; negative from the end)")
    p.add_argument("--format", dest="formats", default="png", help="comma-separated formats: png, svg, pdf (default png)")
    p.add_argument("--dpi", type=int, default=300, help="PNG resolution (default 300)")
    p.add_argument("--camera", default=None, help="camera of Fig. 7a and of the field over an image (default the first)")
    p.add_argument("--dir", type=Path, default=None, help="folder for the figures (default RESULTS/figures)")
    p.add_argument("--display-vertices", type=int, default=30000,
                   help="vertices of the simplified mesh the maps are drawn on (default 30000)")
    p.add_argument("--only", default=None, help="comma-separated figure names (default all; see docs/report.md)")
    p.add_argument("--json", action="store_true", help="print the written files as JSON")
    p.set_defaults(func=_figures_cli)


def _config(args, **changes):
    import dataclasses

    from ..errors import Espi3dError
    from ..options import from_args
    from .stage import ReportConfig

    cfg = from_args(ReportConfig, args)
    try:
        return dataclasses.replace(cfg, **changes)
    except ValueError as exc:
        raise Espi3dError(str(exc)) from None


def _report_cli(args) -> int:
    from ..experiment import load_experiment
    from ..progress import Progress
    from .stage import run_report

    cfg = _config(args)
    exp = load_experiment(args.experiment, results_dir=args.out)
    with Progress(quiet=getattr(args, "quiet", False)) as prog:
        path = run_report(exp, exp.results_dir, cfg, overwrite=args.overwrite, progress=prog.stage("report"))
    summary = json.loads((path.parent / "report.json").read_text()) if (path.parent / "report.json").is_file() else {}
    if args.json:
        print(json.dumps({"path": str(path), **summary}, indent=1))
    else:
        print(f"report ({path.stat().st_size / 1e6:.1f} MB): {path}")
    return 0


def _figures_cli(args) -> int:
    from ..errors import StageError
    from ..experiment import load_experiment
    from ..figures import save_figure
    from ..results import load_results
    from .figureset import make_figures
    from .payload import collect
    from .stage import ReportConfig, report_regions

    try:
        cfg = ReportConfig(formats=args.formats, display_vertices=args.display_vertices)
    except ValueError as exc:
        raise StageError(str(exc), args.experiment) from None
    exp = load_experiment(args.experiment, results_dir=args.out)
    out_dir = args.dir or Path(exp.results_dir) / "figures"
    written = []
    with load_results(exp.results_dir) as r:
        state = args.state if args.state is not None else int(r.iop_mmhg.argmax())
        if not -r.n_states <= state < r.n_states:
            raise StageError(f"state {state} out of range 0..{r.n_states - 1}", r.paths["displacement"])
        regions = report_regions(r, cfg)
        data = collect(r, regions, display_vertices=cfg.display_vertices)
        only = [n.strip() for n in args.only.split(",") if n.strip()] if args.only else None
        figs = make_figures(r, data, state=state % r.n_states, camera=args.camera, view=cfg.view_deg,
                            truth_dir=exp.truth_dir, only=only)
        for name, (fig, _caption) in figs.items():
            written += save_figure(fig, out_dir / name, cfg.format_list, dpi=args.dpi)
    if args.json:
        print(json.dumps([str(p) for p in written], indent=1))
    else:
        for p in written:
            print(p)
    return 0
