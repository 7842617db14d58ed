"""``espi3d check`` and ``espi3d convert``: validate an experiment folder, convert frames to stacks."""

from __future__ import annotations

import json
from pathlib import Path


def _check(args) -> int:
    from .experiment import load_experiment

    exp = load_experiment(args.experiment)
    s = exp.summary()
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    print(f"experiment {s['root']}" + (f"  ({s['name']})" if s["name"] else ""))
    print(
        f"  ESPI: {s['wavelength_nm']:g} nm, {s['phase_steps']} steps of {s['phase_step_rad']:+.4f} rad, "
        f"phase_sign {s['phase_sign']:+d}"
    )
    print(f"  states: {s['n_states']} over {s['duration_s']:.2f} s, IOP {s['iop_mmhg_range'][0]:g}..{s['iop_mmhg_range'][1]:g} mmHg")
    for c in s["cameras"]:
        w, h = c["image_size_px"]
        print(
            f"  camera {c['name']}: {w}x{h} px, {c['pixel_size_um']:g} um, {c['multiview_images']} multi-view images, "
            f"frames as {c['espi_form']} ({c['espi_dtype']})"
        )
    print(f"  markers: {', '.join(s['markers']) or 'none'}")
    print(f"  ground truth: {'yes' if s['has_truth'] else 'no'}")
    return 0


def _convert(args) -> int:
    from .experiment import convert_to_stacks, load_experiment

    exp = load_experiment(args.experiment)
    from .progress import Progress

    with Progress(quiet=args.quiet) as prog:
        written = convert_to_stacks(exp, progress=prog.stage("convert"))
    if args.json:
        print(json.dumps([str(p) for p in written]))
        return 0
    if not written:
        print("nothing to convert: every camera is already a stack")
    for p in written:
        print(f"wrote {p}")
    return 0


def register(sub, common) -> None:
    p = sub.add_parser("check", parents=[common], help="validate an experiment folder and print a summary")
    p.add_argument("experiment", type=Path, help="experiment folder")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_check)
    p = sub.add_parser("convert", parents=[common],
                       help="convert per-frame ESPI images into one HDF5 stack per camera (inside the experiment)")
    p.add_argument("experiment", type=Path, help="experiment folder")
    p.add_argument("--json", action="store_true", help="print the written files as JSON")
    p.set_defaults(func=_convert)
