"""What the figures and the report read from a results folder besides :mod:`espi3d.results`:
the phase stage's per-camera quality and the texture as 0..1 grey.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["phase_quality", "grey01"]


def grey01(results):
    """The mesh texture as 0..1 grey (N,), or None."""
    g = results.grey
    return None if g is None else np.asarray(g, np.float64) / 255.0


def phase_quality(results_dir) -> dict:
    """Per camera: valid-pixel fraction, correlation, noise and reference refreshes per state.

    Returns ``{camera: {"valid_fraction": (S,) share of the reference's valid pixels still valid,
    "reference_valid_fraction": share of the frame valid in the reference, "correlation": (S,),
    "noise_rad": (S,), "refresh_states": (R,)}}`` read from ``phase/<camera>.h5``; cameras without a file are left out.
    """
    import h5py

    out = {}
    for p in sorted((Path(results_dir) / "phase").glob("*.h5")):
        with h5py.File(p, "r") as f:
            if "lost_fraction" not in f:
                continue
            n = f["lost_fraction"].shape[0]
            out[p.stem] = {
                # share of the reference state's valid pixels still valid in each state
                "valid_fraction": 1.0 - f["lost_fraction"][:].astype(np.float64),
                "reference_valid_fraction": float(f.attrs.get("valid_reference_fraction", np.nan)),
                "correlation": f["correlation"][:] if "correlation" in f else np.full(n, np.nan),
                "noise_rad": f["noise_rad"][:] if "noise_rad" in f else np.full(n, np.nan),
                "refresh_states": f["refresh_states"][:] if "refresh_states" in f else np.zeros(0, int),
            }
    return out
