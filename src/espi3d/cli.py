"""The ``espi3d`` command: a thin layer over the stage functions.

Each stage module that has commands exposes ``register(subparsers)``, which adds its
subcommands and sets ``func`` on each; ``func(args) -> int`` returns the exit status.
Expected faults (:class:`espi3d.errors.Espi3dError`) are printed as one red line, exit 2,
no traceback; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from . import __version__
from .errors import Espi3dError

# Modules that contribute subcommands, in the order of the pipeline.
COMMAND_MODULES = (
    "espi3d.experiment_cli",
    "espi3d.rig.cli",
    "espi3d.phase.cli",
    "espi3d.shape.cli",
    "espi3d.matching_cli",
    "espi3d.pipeline",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="espi3d",
        description="Multi-camera ESPI + multi-view 3D shape: full-field 3D displacement of inflated shells.",
    )
    parser.add_argument("--version", action="version", version=f"espi3d {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of expected errors")
    parser.add_argument("-v", "--verbose", action="store_true", help="log more detail")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name or (exc.name and name.startswith(exc.name + ".")):
                continue  # stage not built yet
            raise
        mod.register(sub)
    return parser


def _error(msg: str) -> None:
    if sys.stderr.isatty():
        sys.stderr.write(f"\033[31merror:\033[0m {msg}\n")
    else:
        sys.stderr.write(f"error: {msg}\n")


def main(argv: list[str] | None = None) -> int:
    # cv2 must be imported before pycolmap: pycolmap's wheels export zlib symbols that
    # make cv2's PNG writer abort when pycolmap comes first.
    import cv2  # noqa: F401

    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(message)s",
    )
    if not getattr(args, "func", None):
        parser.print_help()
        return 1
    try:
        return int(args.func(args) or 0)
    except Espi3dError as exc:
        if args.debug:
            raise
        _error(str(exc))
        return 2
    except KeyboardInterrupt:
        _error("interrupted; finished outputs are kept, rerun to resume")
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
