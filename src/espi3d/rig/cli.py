"""``espi3d simulate``: write a simulated experiment from the virtual rig."""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from .config import MARKER_DESIGNS, SPECIMENS, RigConfig

log = logging.getLogger(__name__)


def register(subparsers, common) -> None:
    from . import validate_shape

    p = subparsers.add_parser(
        "simulate", parents=[common],
        help="write a simulated experiment (virtual ESPI-3D rig) with ground truth",
        description="Simulate an inflation test on the virtual four-camera ESPI-3D rig and write a complete "
        "experiment folder (docs/experiment-format.md) with its ground truth in truth/.",
    )
    p.add_argument("--specimen", choices=SPECIMENS, default="sclera", help="specimen (default: sclera)")
    p.add_argument("--out", type=Path, required=True,
                   help="the experiment folder to create (simulate writes an experiment, not results)")
    p.add_argument("--force", action="store_true", help="write into a non-empty folder")
    p.add_argument("--seed", type=int, default=0, help="random seed (same seed -> same files)")
    p.add_argument("--small", action="store_true", help="small fast variant for tests (320x256, 8 positions, 12 states)")
    p.add_argument("--states", type=int, help="number of ESPI states sampled from the ramp")
    p.add_argument("--full-rate", action="store_true", help="one state per phase-step cycle (90 fps / 4 frames)")
    p.add_argument("--unload", action="store_true", help="ramp the IOP back down after the peak")
    p.add_argument("--positions", type=int, help="rotary-table positions of the multi-view sequence")
    p.add_argument("--camera-angle", type=float, help="camera tilt from the vertical axis, deg (default 30)")
    p.add_argument("--wavelength-nm", type=float, help="laser wavelength, nm (default 532)")
    p.add_argument("--intensity-noise", type=float, help="ESPI frame noise, DN (default 2)")
    p.add_argument("--image-noise", type=float, help="multi-view read noise, DN (default 1)")
    p.add_argument("--decorrelation", type=float, help="speckle renewed per um of displacement (default 0.5; 0: none)")
    p.add_argument("--speckle-size", type=float, help="mean speckle diameter, px (default 2.5)")
    p.add_argument("--peak-displacement-nm", type=float, help="largest |u| at the peak IOP, nm")
    p.add_argument("--rigid-body-nm", type=float, help="rigid-body translation at the peak IOP, nm (default 0)")
    p.add_argument("--espi-format", choices=("h5", "png"), help="ESPI frames as espi/<cam>.h5 (default) or PNGs")
    p.add_argument("--marker-design", choices=MARKER_DESIGNS,
                   help="markers on the plate: disk_cross (red disk, black cross; default), dark_disk_bright_cross, "
                   "or aruco (coded DICT_4X4_50 squares, ids 1..4)")
    p.add_argument("--json", action="store_true", help="print what was written as JSON")
    p.set_defaults(func=run)
    validate_shape.register(subparsers, common)


_OPTION_FIELDS = {
    "states": "states",
    "positions": "positions",
    "camera_angle": "camera_angle_deg",
    "wavelength_nm": "wavelength_nm",
    "intensity_noise": "intensity_noise_dn",
    "image_noise": "image_read_noise_dn",
    "decorrelation": "decorrelation_per_um",
    "speckle_size": "speckle_size_px",
    "peak_displacement_nm": "peak_displacement_nm",
    "rigid_body_nm": "rigid_body_nm",
    "espi_format": "espi_format",
    "marker_design": "marker_design",
}


def config_from_args(args: argparse.Namespace) -> RigConfig:
    changes = {field: getattr(args, opt) for opt, field in _OPTION_FIELDS.items() if getattr(args, opt) is not None}
    changes.update(seed=args.seed, full_rate=args.full_rate, unload=args.unload)
    try:
        return RigConfig.preset(args.specimen, small=args.small, **changes)
    except ValueError as exc:
        from ..errors import Espi3dError

        raise Espi3dError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    from .writer import simulate

    cfg = config_from_args(args)
    from ..progress import Progress

    t0 = time.perf_counter()
    with Progress(quiet=args.quiet) as prog:
        out = simulate(args.out, cfg, force=args.force, progress=prog.stage("simulate"))
    seconds = time.perf_counter() - t0
    if args.json:
        print(json.dumps({"experiment": str(out), "specimen": cfg.specimen, "states": cfg.n_states,
                          "positions": cfg.positions, "seconds": seconds}, indent=1))
    else:
        log.info("wrote %s (%s, %d states, %d positions) in %.1f s", out, cfg.specimen, cfg.n_states,
                 cfg.positions, seconds)
    return 0
