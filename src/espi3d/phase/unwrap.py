"""Phase unwrapping: temporal (along the states) and spatial (single maps).

Temporal unwrapping adds up the wrapped increments of each pixel between consecutive states;
it follows a dynamic test past lambda/2 of displacement without ever comparing neighbouring
pixels, so a bad pixel cannot spread its error (the streaming form is
:func:`espi3d.phase.kernels.unwrap_accumulate`).

Spatial unwrapping, for tests with few states:

- ``'quality'``: quality-guided flood fill (Ghiglia & Pritt 1998, ch. 4) with a bucket queue,
  O(number of pixels); quality = modulation weight x phase-derivative-variance quality.
  Masked pixels are never entered, so they cannot carry a 2-pi error across the map;
  disconnected regions are unwrapped separately, each from its best pixel.
- ``'wls'``: weighted least squares (Ghiglia & Romero 1994): preconditioned conjugate
  gradients on the weighted Poisson equation with a DCT (Neumann) preconditioner, weights
  from the modulation (0 on masked pixels), then made congruent with the wrapped map along
  the quality-guided paths (see :func:`unwrap_spatial`'s notes: per-pixel rounding is wrong on
  residue-rich maps); the least-squares solution sets each region's 2-pi multiple.

Quality (:func:`phase_quality`): the phase derivative variance times the second-difference
reliability of Herraez et al. (2002); on residue-rich real maps the product was at least as
correct as scikit-image's unwrapper (which sorts by the latter) and 4-5x faster.

References
----------
.. [1] D. C. Ghiglia, M. D. Pritt, *Two-Dimensional Phase Unwrapping*, Wiley (1998).
.. [2] D. C. Ghiglia, L. A. Romero, "Robust two-dimensional weighted and unweighted phase
   unwrapping that uses fast transforms and iterative methods", JOSA A 11, 107-117 (1994).
.. [3] M. A. Herraez, D. R. Burton, M. J. Lalor, M. A. Gdeisat, "Fast two-dimensional phase
   unwrapping algorithm based on sorting by reliability following a noncontinuous path",
   Applied Optics 41, 7437-7444 (2002).
"""

from __future__ import annotations

import math

import cv2
import numba as nb
import numpy as np
import scipy.fft

__all__ = [
    "wrap",
    "residues",
    "unwrap_temporal",
    "unwrap_spatial",
    "phase_quality",
    "SPATIAL_METHODS",
]

SPATIAL_METHODS = ("quality", "wls")
_TWO_PI = 2 * math.pi


def wrap(phase: np.ndarray) -> np.ndarray:
    """Wrap a phase (rad) into [-pi, pi)."""
    p = np.asarray(phase)
    return (p + np.pi) % _TWO_PI - np.pi


def residues(wrapped: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
    """Phase residues: the wrapped differences summed around each 2x2 loop, in cycles.

    Parameters
    ----------
    wrapped : (H, W) array
        Wrapped phase, rad (NaN = invalid).
    mask : (H, W) bool, optional
        Valid pixels; loops touching an invalid pixel count 0.

    Returns
    -------
    (H-1, W-1) int8
        +1 / -1 at positive / negative residues, 0 elsewhere. A continuous phase sampled
        without aliasing has none; each residue is a point where unwrapping must not cross.
    """
    p = np.asarray(wrapped, dtype=np.float64)
    valid = np.isfinite(p)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    p = np.where(valid, p, 0.0)
    d1 = wrap(p[:-1, 1:] - p[:-1, :-1])
    d2 = wrap(p[1:, 1:] - p[:-1, 1:])
    d3 = wrap(p[1:, :-1] - p[1:, 1:])
    d4 = wrap(p[:-1, :-1] - p[1:, :-1])
    r = np.rint((d1 + d2 + d3 + d4) / _TWO_PI).astype(np.int8)
    loop_ok = valid[:-1, :-1] & valid[:-1, 1:] & valid[1:, :-1] & valid[1:, 1:]
    r[~loop_ok] = 0
    return r


def unwrap_temporal(wrapped: np.ndarray, *, mask: np.ndarray | None = None, axis: int = 0) -> np.ndarray:
    """Unwrap a stack of wrapped phase changes along the states.

    Parameters
    ----------
    wrapped : (S, H, W) array
        Wrapped phase change of each state against the same reference, rad.
    mask : (S, H, W) bool, optional
        Valid samples; an invalid sample is skipped (the next valid one is unwrapped against
        the last valid one) and comes out NaN.
    axis : int
        The state axis.

    Returns
    -------
    (S, H, W) float32
        Unwrapped phase change: ``phi[0] = wrapped[0]`` and each later sample differs from the
        previous valid one by less than pi.
    """
    w = np.moveaxis(np.asarray(wrapped, dtype=np.float32), axis, 0)
    valid = np.isfinite(w)
    if mask is not None:
        valid &= np.moveaxis(np.asarray(mask, dtype=bool), axis, 0)
    out = np.empty_like(w)
    prev = np.zeros(w.shape[1:], np.float32)
    acc = np.zeros(w.shape[1:], np.float32)
    seen = np.zeros(w.shape[1:], bool)
    for s in range(w.shape[0]):
        v = valid[s]
        cur = np.where(v, w[s], 0.0)
        inc = wrap(cur - prev)
        inc = np.where(seen, inc, cur)  # the first valid sample starts the pixel
        acc = np.where(v, acc + inc, acc)
        prev = np.where(v, cur, prev)
        seen |= v
        out[s] = np.where(v, acc, np.nan)
    return np.moveaxis(out, 0, axis)


def phase_quality(
    wrapped: np.ndarray, *, weights: np.ndarray | None = None, mask: np.ndarray | None = None, size: int = 3
) -> np.ndarray:
    """Pixel quality in [0, 1] for quality-guided unwrapping.

    ``weights`` (normalised to its 99th percentile) times ``1 / (1 + pdv)`` times
    ``1 / (1 + D)``: ``pdv`` is the phase derivative variance (Ghiglia & Pritt, sec. 3.4), the
    local standard deviation of the wrapped row and column differences in a ``size`` window,
    rad; ``D`` is the wrapped second difference of the pixel along rows, columns and both
    diagonals (the reliability of Herraez et al. 2002, the one scikit-image's unwrapper sorts
    by), rad. The first measures noise over a window, the second the curvature at the pixel:
    on residue-rich maps their product puts fewer pixels on the wrong side of a residue than
    either alone (see docs/real-data.md). 0 on invalid pixels.
    """
    p = np.asarray(wrapped, dtype=np.float32)
    valid = np.isfinite(p)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    pc = np.ascontiguousarray(np.where(valid, p, 0).astype(np.float32))
    dx, dy = _wrapped_gradients(pc, valid.view(np.uint8))
    k = (size, size)
    pdv = np.zeros_like(dx)
    for d in (dx, dy):
        m = cv2.blur(d, k, borderType=cv2.BORDER_REFLECT)
        m2 = cv2.blur(d * d, k, borderType=cv2.BORDER_REFLECT)
        pdv += np.sqrt(np.maximum(m2 - m * m, 0))
    q = 1.0 / ((1.0 + pdv) * (1.0 + _second_differences(pc, valid.view(np.uint8))))
    if weights is not None:
        wts = np.asarray(weights, dtype=np.float32)
        sub = wts[::4, ::4][valid[::4, ::4]]  # a percentile needs no million samples
        scale = float(np.percentile(sub, 99)) if sub.size else 1.0
        q *= np.clip(wts * (1.0 / max(scale, 1e-12)), 0, 1)
    q[~valid] = 0
    return q.astype(np.float32, copy=False)


@nb.njit(cache=True, fastmath=True)
def _wrap1(d):
    pi = np.float32(np.pi)
    tp = np.float32(2 * np.pi)
    d = d - tp if d > pi else d
    return d + tp if d < -pi else d


@nb.njit(cache=True, fastmath=True)
def _second_differences(p, valid):
    """Root sum of squares of the wrapped second differences (rows, columns, diagonals), rad.

    A direction whose two neighbours are not both valid is left out of the sum.
    """
    h, w = p.shape
    out = np.zeros((h, w), np.float32)
    di = (0, 1, 1, 1)
    dj = (1, 0, 1, -1)
    for i in range(h):
        for j in range(w):
            if not valid[i, j]:
                continue
            c = p[i, j]
            s = np.float32(0)
            for k in range(4):
                i0, j0, i1, j1 = i - di[k], j - dj[k], i + di[k], j + dj[k]
                if 0 <= i0 < h and 0 <= j0 < w and 0 <= i1 < h and 0 <= j1 < w and valid[i0, j0] and valid[i1, j1]:
                    d = _wrap1(p[i0, j0] - c) - _wrap1(c - p[i1, j1])
                    s += d * d
            out[i, j] = np.sqrt(s)
    return out


@nb.njit(cache=True, fastmath=True)
def _wrapped_gradients(p, valid):
    h, w = p.shape
    dx = np.zeros((h, w), np.float32)
    dy = np.zeros((h, w), np.float32)
    pi = np.float32(np.pi)
    tp = np.float32(2 * np.pi)
    for i in range(h):
        for j in range(w - 1):
            d = p[i, j + 1] - p[i, j]
            d = d - tp if d > pi else d
            d = d + tp if d < -pi else d
            dx[i, j] = d if (valid[i, j] & valid[i, j + 1]) else np.float32(0)
    for i in range(h - 1):
        for j in range(w):
            d = p[i + 1, j] - p[i, j]
            d = d - tp if d > pi else d
            d = d + tp if d < -pi else d
            dy[i, j] = d if (valid[i, j] & valid[i + 1, j]) else np.float32(0)
    return dx, dy


@nb.njit(cache=True)
def _quality_guided(wrapped, quality, valid, seeds, nbins):
    """Bucket-queue flood fill (Ghiglia & Pritt, sec. 4.3).

    A pixel is unwrapped when it joins the adjoin list, against the pixel being processed
    (the best one of the list); then the list's best pixel is processed next. Works on a
    one-pixel padded copy so that neighbours need no bounds checks; each pixel's quality bin
    (int16, -1 once taken or invalid) doubles as its state, one array read per neighbour.
    """
    h, w = wrapped.shape
    wp = w + 2
    n = (h + 2) * wp
    ph = np.zeros(n, np.float32)
    b_of = np.full(n, -1, np.int16)  # padding and invalid pixels start 'done'
    scale = np.float32(nbins - 1)
    for i in range(h):
        for j in range(w):
            k = (i + 1) * wp + j + 1
            ph[k] = wrapped[i, j]
            if valid[i, j]:
                b_of[k] = min(np.int32(quality[i, j] * scale), nbins - 1)
    out = np.zeros(n, np.float32)
    nxt = np.empty(n, np.int32)
    head = np.full(nbins, -1, np.int32)
    two_pi = np.float32(2 * np.pi)
    inv = np.float32(1 / (2 * np.pi))
    offs = np.array([1, -1, wp, -wp], np.int32)
    for si in range(seeds.shape[0]):
        r0 = seeds[si] // w
        s = np.int32((r0 + 1) * wp + seeds[si] - r0 * w + 1)
        if b_of[s] < 0:
            continue
        out[s] = ph[s]
        b_of[s] = -1
        top = -1
        cur = s
        while True:
            pc = ph[cur]
            oc = out[cur]
            for k in range(4):
                m = cur + offs[k]
                b = b_of[m]
                if b >= 0:
                    b_of[m] = -1
                    d = ph[m] - pc
                    out[m] = oc + d - two_pi * np.floor(d * inv + np.float32(0.5))
                    nxt[m] = head[b]
                    head[b] = m
                    if b > top:
                        top = b
            while top >= 0 and head[top] < 0:
                top -= 1
            if top < 0:
                break
            cur = head[top]
            head[top] = nxt[cur]
    res = np.full((h, w), np.nan, np.float32)
    for i in range(h):
        for j in range(w):
            if valid[i, j]:
                res[i, j] = out[(i + 1) * wp + j + 1]
    return res


@nb.njit(cache=True)
def _region_seeds(labels, quality, keep, n_labels):
    best = np.full(n_labels, -1, np.int64)
    bq = np.full(n_labels, -1.0, np.float32)
    lab = labels.ravel()
    q = quality.ravel()
    k = keep.ravel()
    for i in range(lab.shape[0]):
        if k[i] and q[i] > bq[lab[i]]:
            bq[lab[i]] = q[i]
            best[lab[i]] = i
    return best


def _dct_poisson(rhs: np.ndarray) -> np.ndarray:
    """Solve the Neumann Laplacian ``L phi = rhs`` (5-point, unit weights) by DCT-II."""
    h, w = rhs.shape
    d = scipy.fft.dctn(rhs, type=2, norm="ortho", workers=1)
    ci = np.cos(np.pi * np.arange(h) / h)[:, None]
    cj = np.cos(np.pi * np.arange(w) / w)[None, :]
    den = 2 * ci + 2 * cj - 4
    den[0, 0] = 1.0
    d /= den
    d[0, 0] = 0.0
    return scipy.fft.idctn(d, type=2, norm="ortho", workers=1)


def _wls(wrapped, weights, valid, tol, max_iter):
    p = np.where(valid, wrapped, 0).astype(np.float64)
    wv = np.where(valid, weights, 0).astype(np.float64)
    wx = np.minimum(wv[:, 1:], wv[:, :-1]) ** 2  # edge weights, 0 if either end is masked
    wy = np.minimum(wv[1:, :], wv[:-1, :]) ** 2
    gx = wrap(p[:, 1:] - p[:, :-1])
    gy = wrap(p[1:, :] - p[:-1, :])

    def div(fx, fy):
        out = np.zeros_like(p)
        out[:, :-1] -= fx
        out[:, 1:] += fx
        out[:-1, :] -= fy
        out[1:, :] += fy
        return out  # D^T f, so that A = D^T W D is positive semidefinite

    def apply(x):
        return div(wx * (x[:, 1:] - x[:, :-1]), wy * (x[1:, :] - x[:-1, :]))

    b = div(wx * gx, wy * gy)
    x = np.zeros_like(p)
    r = b.copy()
    bn = np.linalg.norm(b) or 1.0
    z = -_dct_poisson(r)  # the DCT Laplacian is negative semidefinite
    d = z.copy()
    rz = np.vdot(r, z)
    for _ in range(max_iter):
        ad = apply(d)
        alpha = rz / max(np.vdot(d, ad), 1e-300)
        x += alpha * d
        r -= alpha * ad
        if np.linalg.norm(r) < tol * bn:
            break
        z = -_dct_poisson(r)
        rz_new = np.vdot(r, z)
        d = z + (rz_new / rz) * d
        rz = rz_new
    return x


def unwrap_spatial(
    wrapped: np.ndarray,
    *,
    weights: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    method: str = "quality",
    min_region_px: int = 0,
    tol: float = 1e-4,
    max_iter: int = 50,
) -> np.ndarray:
    """Unwrap one wrapped phase map.

    Parameters
    ----------
    wrapped : (H, W) array
        Wrapped phase, rad; NaN = invalid.
    weights : (H, W) array, optional
        Reliability of each pixel (e.g. the modulation); default 1.
    mask : (H, W) bool, optional
        Valid pixels.
    method : {'quality', 'wls'}
        Quality-guided flood fill (fast, default) or weighted least squares (PCG + DCT) made
        congruent along the same quality-guided paths.
    min_region_px : int
        Connected valid regions smaller than this are left NaN (0, the default: every region
        is unwrapped, each from its own best pixel).
    tol, max_iter : float, int
        PCG stopping rule ('wls').

    Returns
    -------
    (H, W) float32
        Unwrapped phase, rad, congruent with ``wrapped`` (differs by multiples of 2 pi) on valid
        pixels; NaN on invalid ones. Each connected region keeps the wrapped value of its seed
        (its best pixel) for 'quality'; for 'wls' each region's 2-pi multiple is the one nearest
        to the least-squares solution.

    Notes
    -----
    The congruence step of 'wls' (Ghiglia & Pritt, sec. 5.3: the least-squares solution ``x``
    brought to the nearest value congruent with the wrapped phase, ``x + wrap(psi - x)``) is
    wrong wherever ``x`` is more than pi from the true phase, which the least-squares fit is
    near residues (it spreads their rotational part over the map, flattening the slopes): on
    residue-rich maps that per-pixel rounding left 52-88 % of the pixels right where
    scikit-image had 95-99 %, at any iteration count. Here the integer field is instead built
    along quality-guided paths (neighbour to neighbour, so it cannot jump where the wrapped
    gradients do not) and the least-squares solution fixes each region's 2-pi multiple.

    Examples
    --------
    >>> import numpy as np
    >>> yy, xx = np.mgrid[:64, :64]
    >>> truth = 0.004 * ((xx - 20.0) ** 2 + (yy - 30.0) ** 2)
    >>> u = unwrap_spatial(np.angle(np.exp(1j * truth)))
    >>> bool(np.allclose(u - u[0, 0], truth - truth[0, 0], atol=1e-4))
    True
    """
    if method not in SPATIAL_METHODS:
        raise ValueError(f"spatial unwrapping method {method!r} is not one of {SPATIAL_METHODS}")
    p = np.asarray(wrapped, dtype=np.float32)
    if p.ndim != 2:
        raise ValueError(f"wrapped must be a 2-D map, got shape {p.shape}")
    valid = np.isfinite(p)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    if weights is not None:
        valid &= np.asarray(weights) > 0
    n_lab, labels, stats, _ = cv2.connectedComponentsWithStats(valid.astype(np.uint8), connectivity=4)
    small = stats[:, cv2.CC_STAT_AREA] < min_region_px
    small[0] = True  # background label
    keep = ~small[labels]
    q = phase_quality(p, weights=weights, mask=keep)
    # One seed per region: its best pixel; regions in order of their seed's quality.
    seeds = _region_seeds(labels.astype(np.int32), q, keep.astype(np.uint8), n_lab)
    seeds = seeds[seeds >= 0]
    seeds = seeds[np.argsort(-q.ravel()[seeds], kind="stable")].astype(np.int64)
    out = _quality_guided(np.where(keep, p, 0).astype(np.float32), q, keep, seeds, 1024)
    if method == "wls":
        wts = np.ones_like(p) if weights is None else np.asarray(weights, np.float32)
        x = _wls(p, wts, keep, tol, max_iter)
        lab = labels[keep]
        k = np.bincount(lab, ((x - out)[keep]) / _TWO_PI, n_lab) / np.maximum(np.bincount(lab, minlength=n_lab), 1)
        out[keep] += (_TWO_PI * np.rint(k))[lab].astype(np.float32)
    return out
