"""``espi3d match`` (Eq. 5), ``espi3d displacement`` (Eq. 2) and ``espi3d evaluate``."""

from __future__ import annotations

import json
import logging
from pathlib import Path

from .matching import shape_source
from .options import add_arguments, from_args

log = logging.getLogger(__name__)


def _print_summary(path: Path) -> None:
    import h5py

    from .pipeline_cli import shell_coverage_line

    with h5py.File(path, "r") as f:
        cons = json.loads(f.attrs["consistency_json"])
    print(f"{path}: {shell_coverage_line(Path(path))}")
    if cons.get("residual_ratio_median") is not None:
        print(f"4-tuple residuals / the phase stage's noise_rad: median {cons['residual_ratio_median']:.2f}, "
              f"max {cons['residual_ratio_max']:.2f} (about 1 when both are right)")
    scale = [x for x in cons.get("noise_scale", [])[1:] if x != 1.0]
    if scale:
        print(f"noise used for sigma: {min(scale):.3g}-{max(scale):.3g} x noise_rad (measured by the 4-tuples)")
    if cons.get("systematic_nm_max") is not None:
        lim = [x for x in cons.get("systematic_limit_nm", []) if x is not None]
        if lim:
            print(f"coherent 4-tuple residual: max {cons['systematic_nm_max']:.2f} nm RMS (flagged beyond "
                  f"{min(lim):.2f}-{max(lim):.2f} nm at false-alarm probability {cons['false_alarm_per_run']:g} per run)")
    for msg in cons.get("flags", []):
        print(f"WARNING: consistency check failed: {msg}")


def _displacement_cli(args) -> int:
    from .displacement import DisplacementConfig, run_displacement
    from .experiment import load_experiment
    from .progress import Progress

    cfg = from_args(DisplacementConfig, args)
    exp = load_experiment(args.experiment, results_dir=args.out)
    files = shape_source(exp, args.shape_from)
    with Progress(quiet=args.quiet) as prog:
        path = run_displacement(exp, exp.results_dir, cfg, overwrite=args.overwrite,
                                progress=prog.stage("displacement"), **files)
    if args.json:
        import h5py

        with h5py.File(path, "r") as f:
            print(json.dumps({"path": str(path), "coverage": json.loads(f.attrs["coverage_json"]),
                              "consistency": json.loads(f.attrs["consistency_json"])}, indent=1))
    elif not args.quiet:
        _print_summary(path)
    return 0


def _match_cli(args) -> int:
    from .experiment import load_experiment
    from .matching import MatchingConfig, run_matching
    from .progress import Progress

    cfg = from_args(MatchingConfig, args)
    exp = load_experiment(args.experiment, results_dir=args.out)
    files = shape_source(exp, args.shape_from)
    with Progress(quiet=args.quiet) as prog:
        path = run_matching(exp, exp.results_dir, cfg, overwrite=args.overwrite, progress=prog.stage("matching"),
                            **files)
    import h5py

    with h5py.File(path, "r") as f:
        cov = json.loads(f.attrs["coverage_json"])
    if args.json:
        print(json.dumps({"path": str(path), "coverage": cov}, indent=1))
    elif not args.quiet:
        a = cov["area"]
        print(f"{path}: {a['coverage_pct']:.1f}% of the surface with a tuple ({a['coverage_4_pct']:.1f}% 4-tuples, "
              f"{a['coverage_3_pct']:.1f}% 3-tuples)")
    return 0


def _evaluate_cli(args) -> int:
    from .evaluate import evaluate
    from .experiment import load_experiment

    from .progress import Progress

    exp = load_experiment(args.experiment, results_dir=args.out)
    with Progress(quiet=args.quiet) as prog:
        res = evaluate(exp, exp.results_dir, progress=prog.stage("evaluate"))
    if args.json:
        print(json.dumps(res, indent=1))
        return 0
    keys = ("coverage_pct", "coverage_4_pct", "coverage_3_pct", "rms_normal_nm", "rms_inplane_nm",
            "rms_abs_nm", "rms_vector_nm", "worst_state_rel_err_pct", "sigma_coverage_pct", "sigma2_coverage_pct")
    for k in keys:
        print(f"{k:<26} {res[k]:.3f}")
    print(f"{'all_states_within_limit':<26} {res['all_states_within_limit']}")
    print(f"{'consistency_ok':<26} {res['consistency_ok']}")
    for msg in res["consistency_flags"]:
        print(f"  flag: {msg}")
    strain = res.get("strain")
    if isinstance(strain, dict) and "last_state" in strain:
        for key in ("last_state", "last_state_away_from_creases"):
            row = strain.get(key)
            if not row:
                continue
            print(f"strain.{key}: max {row['rms_max_err_ue']:.1f} ue ({row['max_err_pct_of_rms_true']:.1f} % of "
                  f"{row['rms_true_max_ue']:.1f}), min {row['rms_min_err_ue']:.1f} ue, direction "
                  f"{row['rms_direction_err_3sigma_deg']:.1f} deg, pass {row['pass']}")
    return 0


def _files_args(p) -> None:
    p.add_argument("experiment", type=Path, help="experiment folder")
    p.add_argument("--out", type=Path, default=None, help="results folder (default EXPERIMENT/results)")
    p.add_argument("--shape-from", choices=("results", "truth"), default="results",
                   help="cameras and mesh from the shape stage (results) or from the rig's truth/")
    p.add_argument("--overwrite", action="store_true", help="recompute even if the output is current")


def register(sub, common) -> None:
    from .displacement import DisplacementConfig
    from .matching import MatchingConfig

    p = sub.add_parser("match", parents=[common],
                       help="matching function (Eq. 5): which camera sees each mesh vertex, where -> results/matching.h5")
    _files_args(p)
    p.add_argument("--json", action="store_true", help="print the coverage as JSON")
    add_arguments(p, MatchingConfig)
    p.set_defaults(func=_match_cli)

    p = sub.add_parser(
        "displacement", parents=[common],
        help="matching (Eq. 5) and 3D displacement (Eq. 2) of every mesh vertex -> results/displacement.h5",
    )
    _files_args(p)
    p.add_argument("--json", action="store_true", help="print coverage and consistency as JSON")
    add_arguments(p, DisplacementConfig)
    p.set_defaults(func=_displacement_cli)

    p = sub.add_parser("evaluate", parents=[common], help="accuracy of results/ against a simulated experiment's truth/")
    p.add_argument("experiment", type=Path, help="experiment folder (simulated: with truth/)")
    p.add_argument("--out", "--results", dest="out", type=Path, default=None,
                   help="results folder (default EXPERIMENT/results)")
    p.add_argument("--json", action="store_true", help="print all figures as JSON")
    p.set_defaults(func=_evaluate_cli)
