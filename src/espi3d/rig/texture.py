"""Procedural 3D paint texture: the same albedo at a surface point from every view.

The texture is value noise on a hashed integer lattice (quintic interpolation), summed over
three octaves and pushed through a contrast curve, so it looks like a sprayed speckle paint:
dark and bright blobs about ``feature_mm`` across with coarser variations on top, which gives
SIFT features at several scales. It is a pure function of the 3D point and the seed, hence
identical in every image of every camera.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["value_noise", "paint_albedo"]

_M1 = np.uint64(0x9E3779B97F4A7C15)


@numba.njit(cache=True, inline="always")
def _hash01(ix, iy, iz, seed):
    h = np.uint64(ix) * np.uint64(0x9E3779B185EBCA87)
    h ^= np.uint64(iy) * np.uint64(0xC2B2AE3D27D4EB4F)
    h ^= np.uint64(iz) * np.uint64(0x165667B19E3779F9)
    h ^= np.uint64(seed) * np.uint64(0x27D4EB2F165667C5)
    h ^= h >> np.uint64(33)
    h *= np.uint64(0xFF51AFD7ED558CCD)
    h ^= h >> np.uint64(33)
    h *= np.uint64(0xC4CEB9FE1A85EC53)
    h ^= h >> np.uint64(33)
    return (h >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@numba.njit(cache=True, inline="always")
def _fade(t):
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0)


@numba.njit(cache=True, inline="always")
def _noise1(x, y, z, seed):
    fx = np.floor(x)
    fy = np.floor(y)
    fz = np.floor(z)
    ix = np.int64(fx)
    iy = np.int64(fy)
    iz = np.int64(fz)
    u = _fade(x - fx)
    v = _fade(y - fy)
    w = _fade(z - fz)
    c000 = _hash01(ix, iy, iz, seed)
    c100 = _hash01(ix + 1, iy, iz, seed)
    c010 = _hash01(ix, iy + 1, iz, seed)
    c110 = _hash01(ix + 1, iy + 1, iz, seed)
    c001 = _hash01(ix, iy, iz + 1, seed)
    c101 = _hash01(ix + 1, iy, iz + 1, seed)
    c011 = _hash01(ix, iy + 1, iz + 1, seed)
    c111 = _hash01(ix + 1, iy + 1, iz + 1, seed)
    x00 = c000 + u * (c100 - c000)
    x10 = c010 + u * (c110 - c010)
    x01 = c001 + u * (c101 - c001)
    x11 = c011 + u * (c111 - c011)
    y0 = x00 + v * (x10 - x00)
    y1 = x01 + v * (x11 - x01)
    return y0 + w * (y1 - y0)


@numba.njit(cache=True, parallel=True)
def _octaves(points, scale, seed, weights):
    n = points.shape[0]
    out = np.empty(n, dtype=np.float64)
    for i in numba.prange(n):
        acc = 0.0
        s = 1.0 / scale
        for o in range(weights.shape[0]):
            # Offsets per octave so that the lattices of different octaves do not line up.
            acc += weights[o] * _noise1(points[i, 0] * s + 17.31 * o, points[i, 1] * s - 5.17 * o,
                                        points[i, 2] * s + 11.9 * o, seed + 7919 * o)
            s *= 0.5
        out[i] = acc
    return out


def value_noise(points_mm: np.ndarray, feature_mm: float, seed: int, weights=(1.0,)) -> np.ndarray:
    """Octave value noise at 3D points.

    Parameters
    ----------
    points_mm : (N, 3) ndarray
        Points, mm (any frame that moves with the painted surface).
    feature_mm : float
        Lattice spacing of the finest octave; each further octave doubles it.
    seed : int
        Selects the random lattice.
    weights : sequence of float
        Weight of each octave, finest first.

    Returns
    -------
    (N,) ndarray
        Noise values; a single octave lies in [0, 1] with mean 0.5.
    """
    pts = np.ascontiguousarray(points_mm, dtype=np.float64).reshape(-1, 3)
    w = np.asarray(weights, dtype=np.float64)
    return _octaves(pts, float(feature_mm), int(seed) & 0x7FFFFFFF, w)


# Octave weights of the paint (finest first) and their combined standard deviation: one
# octave of quintic value noise has std ~0.16 around its mean 0.5.
_PAINT_WEIGHTS = (0.6, 0.3, 0.1)
_PAINT_STD = 0.16 * float(np.sqrt(np.sum(np.square(_PAINT_WEIGHTS))))
_W0, _W1, _W2 = _PAINT_WEIGHTS


@numba.njit(cache=True, inline="always")
def paint1(x, y, z, feature_mm, seed, low, high, contrast):
    """Paint albedo at one point (see :func:`paint_albedo`)."""
    s = 1.0 / feature_mm
    n = _W0 * _noise1(x * s, y * s, z * s, seed)
    s *= 0.5
    n += _W1 * _noise1(x * s + 17.31, y * s - 5.17, z * s + 11.9, seed + 7919)
    s *= 0.5
    n += _W2 * _noise1(x * s + 34.62, y * s - 10.34, z * s + 23.8, seed + 2 * 7919)
    v = (n - 0.5 * (_W0 + _W1 + _W2)) / _PAINT_STD
    return low + (high - low) * (0.5 + 0.5 * np.tanh(contrast * v))


@numba.njit(cache=True, parallel=True)
def _paint_many(points, feature_mm, seed, low, high, contrast):
    out = np.empty(points.shape[0])
    for i in numba.prange(points.shape[0]):
        out[i] = paint1(points[i, 0], points[i, 1], points[i, 2], feature_mm, seed, low, high, contrast)
    return out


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
