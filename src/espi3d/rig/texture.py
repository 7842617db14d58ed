"""Procedural 3D paint texture: the same albedo at a surface point from every view.

The texture is gradient (Perlin) noise on a hashed integer lattice, summed over three octaves
whose lattices are rotated against each other (so no axis-aligned structure survives), and
pushed through a contrast curve, so it looks like a sprayed speckle paint: dark and bright blobs
about ``feature_mm`` across with coarser variations on top, which gives SIFT features at several
scales. It is a pure function of the 3D point and the seed, hence identical in every image of
every camera.
"""

from __future__ import annotations

import numpy as np

from ._kernels import _OFFSET, _ROT, _fbm_many, _paint_many, paint1  # noqa: F401

__all__ = ["gradient_noise", "paint_albedo", "paint1"]










def gradient_noise(points_mm: np.ndarray, feature_mm: float, seed: int, weights=(1.0,)) -> np.ndarray:
    """Octave gradient noise at 3D points (mean 0, std about 0.27 per octave).

    Parameters
    ----------
    points_mm : (N, 3) ndarray
        Points, mm (any frame that moves with the painted surface).
    feature_mm : float
        Lattice spacing of the finest octave; each further octave doubles it (up to three).
    seed : int
        Selects the random lattice.
    weights : sequence of float
        Weight of each octave, finest first.
    """
    pts = np.ascontiguousarray(points_mm, dtype=np.float64).reshape(-1, 3)
    w = np.asarray(weights, dtype=np.float64)
    if len(w) > len(_ROT):
        raise ValueError(f"at most {len(_ROT)} octaves, got {len(w)}")
    return _fbm_many(pts, 1.0 / float(feature_mm), int(seed) & 0x7FFFFFFF, _ROT, _OFFSET, w)






def paint_albedo(points_mm: np.ndarray, feature_mm: float, seed: int, *, low: float = 0.12,
                 high: float = 0.92, contrast: float = 1.6) -> np.ndarray:
    """Albedo (0..1) of a speckle-like paint at surface points.

    Parameters
    ----------
    points_mm : (N, 3) ndarray
        Surface points in the frame of the painted body, mm.
    feature_mm : float
        Size of the finest paint blobs (lattice spacing of the finest of three octaves).
    seed : int
        Paint pattern.
    low, high : float
        Albedo of the darkest and brightest paint.
    contrast : float
        Slope of the contrast curve (tanh of the normalised noise).

    Returns
    -------
    (N,) ndarray
    """
    pts = np.ascontiguousarray(points_mm, dtype=np.float64).reshape(-1, 3)
    return _paint_many(pts, float(feature_mm), int(seed) & 0x7FFFFFFF, float(low), float(high), float(contrast))
