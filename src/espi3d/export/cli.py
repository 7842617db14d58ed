"""The ``espi3d export`` command: the results in ParaView, MATLAB, CSV, FE-mesh and PLY form."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from .stage import FORMATS, ExportConfig, main_lines, read_manifest, run_export

__all__ = ["register"]


def register(subparsers) -> None:
    """Add ``espi3d export`` to an argparse subparsers object."""
    d = ExportConfig()
    p = subparsers.add_parser(
        "export",
        help="write the results for ParaView, MATLAB, spreadsheets, FE programs and mesh viewers",
        description="Writes EXPERIMENT/results/exports/ (or RESULTS/exports/): an XDMF time series for ParaView, "
        "a MATLAB .mat, per-state CSV tables and the per-state means, the measured shell as Abaqus .inp and "
        "Gmsh .msh with nodal displacement tables, and a PLY with one state's scalars; prints what it wrote. "
        "See docs/exports.md.",
    )
    p.add_argument("experiment", type=Path, help="experiment folder (or a results folder)")
    p.add_argument("--out", type=Path, help="results folder (default: EXPERIMENT/results)")
    p.add_argument("--format", dest="formats", help=f"comma-separated formats out of {','.join(FORMATS)} (default: all)")
    p.add_argument("--states", help=f"states of the per-state CSV and FE tables: last, all or 0,5,11 (default {d.states})")
    p.add_argument("--state", type=int, dest="ply_state", help=f"state of the PLY's scalars, negative from the end (default {d.ply_state})")
    p.add_argument("--min-tuple", type=int, dest="fe_min_tuple", help=f"cameras a vertex needs to be in the FE mesh (default {d.fe_min_tuple})")
    p.add_argument("--overwrite", action="store_true", help="write again even when the exports are up to date")
    p.add_argument("--json", action="store_true", help="print the manifest as JSON instead of a list of files")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from ..errors import Espi3dError

    changes = {}
    if args.formats:
        changes["formats"] = tuple(f.strip().lower() for f in args.formats.split(",") if f.strip())
    for key in ("states", "ply_state", "fe_min_tuple"):
        if getattr(args, key) is not None:
            changes[key] = getattr(args, key)
    try:
        config = dataclasses.replace(ExportConfig(), **changes)
    except ValueError as exc:
        raise Espi3dError(str(exc)) from None
    source = args.out if args.out is not None else args.experiment
    out = run_export(None, source, config, overwrite=args.overwrite)
    m = read_manifest(out)
    if args.json:
        print(json.dumps({**m, "files": {k: [str(p) for p in v] for k, v in m["files"].items()},
                          "main": {k: str(p) for k, p in m["main"].items()}, "exports_dir": str(out)}, indent=2))
        return 0
    for fmt, paths in m["files"].items():
        for path in paths:
            print(f"{fmt:9s} {path}")
    for line in main_lines(out):
        print(line)
    return 0
