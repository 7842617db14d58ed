"""The ``espi3d`` command: a thin layer over the stage runners.

Each stage's command module (``<package>/cli.py``, or ``<module>_cli.py`` beside a one-module
stage) exposes ``register(subparsers, common)``, which adds its subcommands with ``common`` as a
parent parser (``-v``/``-q`` after the subcommand too) and sets ``func(args) -> int`` on each.
Expected faults (:class:`espi3d.errors.Espi3dError`) are printed as one red line, exit 2, no
traceback; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import logging
import sys

# cv2 before pycolmap (imported by the shape stage): pycolmap's wheels export zlib symbols that
# make cv2's PNG writer abort when pycolmap comes first.
import cv2  # noqa: F401, I001

from . import __version__, batch_cli, experiment_cli, displacement_cli, pipeline_cli
from .errors import Espi3dError
from .export import cli as export_cli
from .faults import Terminated, disk_full_message, install_sigterm_handler
from .phase import cli as phase_cli
from .report import cli as report_cli
from .rig import cli as rig_cli
from .shape import cli as shape_cli
from .shape import reconstruct_cli
from .strain import cli as strain_cli

# In the order of the pipeline.
COMMAND_MODULES = (experiment_cli, rig_cli, phase_cli, shape_cli, reconstruct_cli, displacement_cli, strain_cli, export_cli, report_cli,
                   pipeline_cli, batch_cli)


def _common() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    g = common.add_argument_group("output")
    g.add_argument("-v", "--verbose", action="store_true", default=argparse.SUPPRESS, help="log more detail")
    g.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                   help="print only warnings, errors and the final result")
    g.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                   help="show tracebacks of expected errors")
    return common


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="espi3d",
        description="Multi-camera ESPI + multi-view 3D shape: full-field 3D displacement of inflated shells.",
    )
    parser.add_argument("--version", action="version", version=f"espi3d {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks of expected errors")
    parser.add_argument("-v", "--verbose", action="store_true", help="log more detail")
    parser.add_argument("-q", "--quiet", action="store_true", help="print only warnings, errors and the result")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    common = _common()
    for mod in COMMAND_MODULES:
        mod.register(sub, common)
    return parser


def _error(msg: str) -> None:
    if sys.stderr.isatty():
        sys.stderr.write(f"\033[31merror:\033[0m {msg}\n")
    else:
        sys.stderr.write(f"error: {msg}\n")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    install_sigterm_handler()  # after the imports: it replaces native libraries' handlers (glog's)
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO,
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
    except Terminated:
        _error("terminated (SIGTERM); finished outputs are kept, temporary data removed, rerun to resume")
        return 143
    except (OSError, RuntimeError) as exc:
        msg = disk_full_message(exc)
        if msg is None or args.debug:
            raise
        _error(msg)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
