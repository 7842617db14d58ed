"""``espi3d simulate``: write a simulated experiment from the virtual rig."""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

from .config import MARKER_DESIGNS, MARKER_LAYOUTS, RIGS, SPECIMENS, RigConfig, beam_direction, rig_preset

log = logging.getLogger(__name__)


def register(subparsers, common) -> None:
    from . import validate_shape

    p = subparsers.add_parser(
        "simulate", parents=[common],
        help="write a simulated experiment (virtual ESPI-3D rig) with ground truth",
        description="Simulate an inflation test on the virtual ESPI-3D rig (four cameras by default, or a member "
        "of the rig family: --rig) and write a complete experiment folder (docs/experiment-format.md) with its "
        "ground truth in truth/.",
    )
    p.add_argument("--specimen", choices=SPECIMENS, help="specimen (default: sclera)")
    p.add_argument("--rig", choices=tuple(RIGS),
                   help="a member of the rig family (espi3d.rig.RIGS), the options below applied on top")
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
    p.add_argument("--marker-layout", choices=MARKER_LAYOUTS,
                   help="markers near the plate's corners at uneven angles (asymmetric; default) or on a square")
    p.add_argument("--cameras", type=int, help="number of ESPI cameras, 3-6 (default 4)")
    p.add_argument("--camera-azimuths", type=_floats,
                   help="comma-separated azimuth of each camera, deg (default: evenly spread from 45)")
    p.add_argument("--principal-offset-px", type=float, metavar="MAX",
                   help="principal points drawn by the seed within +-MAX px of the image centre per axis "
                   "(default: the rig's fixed lens table)")
    p.add_argument("--beam-tilt-deg", type=float, help="object beam tilted from straight down, deg (default 0)")
    p.add_argument("--beam-azimuth-deg", type=float,
                   help="azimuth the tilted beam comes from, deg from +X towards +Y (default 0)")
    p.add_argument("--rim-angle-deg", type=float,
                   help="polar angle of the shell's lowest visible circle, where the clamp sits, deg (sclera 60): "
                   "80+ gives a rim seen at grazing angles")
    p.add_argument("--field-base-angle-deg", type=float,
                   help="polar angle where the displacement field is clamped, deg (default: the rim)")
    p.add_argument("--stump-height-mm", type=float, help="optic-nerve stump height (sclera 1.2; others none; 0: none)")
    p.add_argument("--stump-radius-mm", type=float, help="stump radius where its axis meets the shell (1.5)")
    p.add_argument("--stump-tilt-deg", type=float, help="tilt of the stump's axis from the vertical, deg (0)")
    p.add_argument("--stump-tilt-azimuth-deg", type=float, help="azimuth the stump leans towards, deg (0)")
    p.add_argument("--stump-flank-deg", type=float,
                   help="flank angle to the stump axis, deg (0: a cylinder; larger: a frustum narrowing upwards)")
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
    "marker_layout": "marker_layout",
    "cameras": "n_cameras",
    "camera_azimuths": "camera_azimuths_deg",
    "principal_offset_px": "principal_offset_max_px",
    "rim_angle_deg": "rim_angle_deg",
    "field_base_angle_deg": "field_base_angle_deg",
    "stump_height_mm": "stump_height_mm",
    "stump_radius_mm": "stump_radius_mm",
    "stump_tilt_deg": "stump_tilt_deg",
    "stump_tilt_azimuth_deg": "stump_tilt_azimuth_deg",
    "stump_flank_deg": "stump_flank_deg",
}


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def config_from_args(args: argparse.Namespace) -> RigConfig:
    changes = {field: getattr(args, opt) for opt, field in _OPTION_FIELDS.items() if getattr(args, opt) is not None}
    changes.update(seed=args.seed, full_rate=args.full_rate, unload=args.unload)
    if args.beam_tilt_deg is not None or args.beam_azimuth_deg is not None:
        changes["illumination_direction"] = beam_direction(args.beam_tilt_deg or 0.0, args.beam_azimuth_deg or 0.0)
    try:
        if args.rig is not None:
            return rig_preset(args.rig, args.specimen, small=args.small, **changes)
        return RigConfig.preset(args.specimen or "sclera", small=args.small, **changes)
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
        print(json.dumps({"experiment": str(out), "specimen": cfg.specimen, "rig": cfg.family or "default",
                          "cameras": cfg.n_cameras, "states": cfg.n_states, "positions": cfg.positions,
                          "seconds": seconds}, indent=1))
    else:
        log.info("wrote %s (%s, %d states, %d positions) in %.1f s", out, cfg.specimen, cfg.n_states,
                 cfg.positions, seconds)
    return 0
