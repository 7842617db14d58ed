"""The ``espi3d export`` command: the results in ParaView, MATLAB, CSV, FE-mesh and PLY form."""

from __future__ import annotations

import json
from pathlib import Path

from ..options import add_arguments, from_args
from .stage import ExportConfig, main_lines, read_manifest, run_export

__all__ = ["register"]


def register(subparsers, common) -> None:
    """Add ``espi3d export`` to an argparse subparsers object."""
    p = subparsers.add_parser(
        "export", parents=[common],
        help="write the results for ParaView, MATLAB, spreadsheets, FE programs and mesh viewers",
        description="Writes EXPERIMENT/results/exports/ (or RESULTS/exports/): an XDMF time series for ParaView, "
        "a MATLAB .mat, per-state CSV tables and the per-state means, the measured shell as Abaqus .inp and "
        "Gmsh .msh with nodal displacement tables, and a PLY with one state's scalars; prints what it wrote. "
        "See docs/exports.md.",
    )
    p.add_argument("experiment", type=Path, help="experiment folder (or a results folder)")
    p.add_argument("--out", type=Path, help="results folder (default: EXPERIMENT/results)")
    p.add_argument("--overwrite", action="store_true", help="write again even when the exports are up to date")
    p.add_argument("--json", action="store_true", help="print the manifest as JSON instead of a list of files")
    add_arguments(p, ExportConfig, aliases={"formats": ("--format",), "ply_state": ("--state",),
                                            "fe_min_tuple": ("--min-tuple",)})
    p.set_defaults(func=_run)


def _run(args) -> int:
    from ..progress import Progress

    config = from_args(ExportConfig, args)
    source = args.out if args.out is not None else args.experiment
    with Progress(quiet=args.quiet) as prog:
        out = run_export(None, source, config, overwrite=args.overwrite, progress=prog.stage("export"))
    m = read_manifest(out)
    if args.json:
        print(json.dumps({**m, "files": {k: [str(p) for p in v] for k, v in m["files"].items()},
                          "main": {k: str(p) for k, p in m["main"].items()}, "exports_dir": str(out)}, indent=2))
        return 0
    if not args.quiet:
        for fmt, paths in m["files"].items():
            for path in paths:
                print(f"{fmt:9s} {path}")
    for line in main_lines(out):
        print(line)
    return 0
