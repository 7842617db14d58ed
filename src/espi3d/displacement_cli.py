"""Commands of the matching and displacement stage: ``espi3d displacement`` (alias ``match``), ``espi3d evaluate``."""

from __future__ import annotations

import json
import logging
from pathlib import Path

from .errors import StageError

log = logging.getLogger(__name__)


def _shape_inputs(exp, out: Path, shape_from: str) -> tuple[Path, Path]:
    if shape_from == "truth":
        if exp.truth_dir is None:
            raise StageError("--shape-from truth needs a simulated experiment with truth/", exp.root)
        return Path(exp.truth_dir) / "cameras.json", Path(exp.truth_dir) / "shape.ply"
    return out / "cameras.json", out / "shape" / "mesh.ply"


def _displacement_cli(args) -> int:
    import dataclasses

    from .displacement import DisplacementConfig, run_displacement
    from .experiment import load_experiment

    exp = load_experiment(args.experiment, results_dir=args.out)
    out = Path(exp.results_dir)
    cams, mesh = _shape_inputs(exp, out, args.shape_from)
    cfg = dataclasses.replace(DisplacementConfig(), strict=args.strict)
    path = run_displacement(exp, out, cfg, cameras_json=cams, mesh_ply=mesh, overwrite=args.overwrite)
    import h5py

    with h5py.File(path, "r") as f:
        cov = json.loads(f.attrs["coverage_json"])["area"]
        cons = json.loads(f.attrs["consistency_json"])
    print(f"{path}: coverage {cov['coverage_pct']:.1f}% of the surface "
          f"({cov['coverage_4_pct']:.1f}% 4-tuples, {cov['coverage_3_pct']:.1f}% 3-tuples)")
    if cons.get("residual_ratio_median") is not None:
        print(f"4-tuple residuals / the phase stage's noise_rad: median {cons['residual_ratio_median']:.2f}, "
              f"max {cons['residual_ratio_max']:.2f} (about 1 when both are right)")
    scale = [x for x in cons.get("noise_scale", [])[1:] if x != 1.0]
    if scale:
        print(f"noise used for sigma: {min(scale):.3g}-{max(scale):.3g} x noise_rad (measured by the 4-tuples)")
    if cons.get("residual_coherence_max") is not None:
        print(f"residual spatial coherence: max {cons['residual_coherence_max']:.2f} "
              "(about 0 for noise, near 1 for a systematic camera inconsistency)")
    for msg in cons.get("flags", []):
        print(f"WARNING: consistency check failed: {msg}")
    return 0


def _evaluate_cli(args) -> int:
    from .evaluate import evaluate
    from .experiment import load_experiment

    exp = load_experiment(args.experiment, results_dir=args.results)
    res = evaluate(exp, exp.results_dir)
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
    return 0


def register(sub) -> None:
    p = sub.add_parser(
        "displacement", aliases=["match"],
        help="matching (Eq. 5) and 3D displacement (Eq. 2) of every mesh vertex -> results/displacement.h5",
    )
    p.add_argument("experiment", type=Path)
    p.add_argument("--out", type=Path, default=None, help="results folder (default EXPERIMENT/results)")
    p.add_argument("--shape-from", choices=("results", "truth"), default="results",
                   help="cameras and mesh from the shape stage (results) or from the rig's truth/")
    p.add_argument("--overwrite", action="store_true", help="recompute even if displacement.h5 is complete")
    p.add_argument("--strict", action="store_true", help="fail when a consistency check fails")
    p.set_defaults(func=_displacement_cli)

    p = sub.add_parser("evaluate", help="accuracy of results/ against a simulated experiment's truth/")
    p.add_argument("experiment", type=Path)
    p.add_argument("--results", type=Path, default=None, help="results folder (default EXPERIMENT/results)")
    p.add_argument("--json", action="store_true", help="print all figures as JSON")
    p.set_defaults(func=_evaluate_cli)
