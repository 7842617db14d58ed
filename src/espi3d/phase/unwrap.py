"""Phase unwrapping: temporal (along the states) and spatial (single maps).

Temporal unwrapping adds up the wrapped increments of each pixel between consecutive states;
it follows a dynamic test past lambda/2 of displacement without ever comparing neighbouring
pixels, so a bad pixel cannot spread its error (the streaming form is
:func:`espi3d.phase.kernels.unwrap_accumulate`).

Spatial unwrapping, for tests with few states:

- ``'quality'``: quality-guided flood fill (Ghiglia & Pritt 1998, ch. 4) with a bucket queue,
  O(number of pixels); quality = modulation weight x phase-derivative-variance quality x
  second-difference reliability. Masked pixels are never entered, so they cannot carry a 2-pi
  error across the map; disconnected regions are unwrapped separately, each from its best
  pixel. Each pixel's wrap counts of its edges are taken once, before the fill, so the fill
  moves integers only and the result is exactly the wrapped phase plus 2 pi k.
- ``'wls'``: weighted least squares (Ghiglia & Romero 1994): preconditioned conjugate
  gradients on the weighted Poisson equation with a DCT (Neumann) preconditioner, weights
  from the modulation (0 on masked pixels), then made congruent with the wrapped map along
  the quality-guided paths (see :func:`unwrap_spatial`'s notes: per-pixel rounding is wrong on
  residue-rich maps); the least-squares solution sets each region's 2-pi multiple.

Quality (:func:`phase_quality`): the phase derivative variance times the second-difference
reliability of Herraez et al. (2002); on residue-rich real maps the product was at least as
correct as scikit-image's unwrapper (which sorts by the latter).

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
    local standard deviation of the wrapped row and column differences in a ``size`` window
    (edges mirrored), rad; ``D`` is the wrapped second difference of the pixel along rows,
    columns and both diagonals (the reliability of Herraez et al. 2002, the one scikit-image's
    unwrapper sorts by), rad. The first measures noise over a window, the second the curvature
    at the pixel: on residue-rich maps their product puts fewer pixels on the wrong side of a
    residue than either alone (see docs/real-data.md). 0 on invalid pixels.

    Parameters
    ----------
    wrapped : (H, W) array
        Wrapped phase, rad (NaN = invalid).
    weights : (H, W) array, optional
        Reliability of each pixel (e.g. the modulation).
    mask : (H, W) bool, optional
        Valid pixels.
    size : int
        Side of the phase-derivative-variance window, pixels.

    Returns
    -------
    (H, W) float32
    """
    p = np.ascontiguousarray(wrapped, dtype=np.float32)
    valid = _valid_pixels(p, mask, None)
    return _quality(p, valid, weights, size)


def _valid_pixels(p, mask, weights) -> np.ndarray:
    """(H, W) uint8: finite, inside ``mask`` and of positive weight."""
    valid = np.isfinite(p)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    if weights is not None:
        valid &= np.asarray(weights) > 0
    return valid.view(np.uint8)


def _quality(p, valid, weights, size):
    """:func:`phase_quality` of a contiguous float32 map and its uint8 valid pixels."""
    if size < 1:
        raise ValueError(f"quality window size must be at least 1, got {size}")
    if weights is None:
        wts, inv_scale = np.ones((1, 1), np.float32), 0.0
    else:
        wts = np.ascontiguousarray(weights, dtype=np.float32)
        sub = wts[::4, ::4][valid[::4, ::4] != 0]  # a percentile needs no million samples
        inv_scale = 1.0 / max(float(np.percentile(sub, 99)) if sub.size else 1.0, 1e-12)
    return _quality_kernel(p, valid, wts, np.float32(inv_scale), weights is not None, int(size))


@nb.njit(cache=True)
def _wrap1(d):
    pi = np.float32(np.pi)
    tp = np.float32(2 * np.pi)
    d = d - tp if d > pi else d
    return d + tp if d < -pi else d


@nb.njit(cache=True)
def _reflect(i, n):
    """Index ``i`` mirrored into [0, n) with the edge pixel repeated (OpenCV's BORDER_REFLECT)."""
    while i < 0 or i >= n:
        i = -1 - i if i < 0 else 2 * n - 1 - i
    return i


@nb.njit(cache=True)
def _second_difference_at(p, valid, i, j):
    """Sum of squares of pixel (i, j)'s wrapped second differences, leaving out a direction
    (row, column, diagonals) whose two neighbours are not both valid or inside the map."""
    h, w = p.shape
    c = p[i, j]
    sd = np.float32(0)
    for k in range(4):
        di = 0 if k == 0 else 1
        dj = 1 if k == 0 else (0 if k == 1 else (1 if k == 2 else -1))
        i0, j0, i1, j1 = i - di, j - dj, i + di, j + dj
        if 0 <= i0 < h and 0 <= j0 < w and 0 <= i1 < h and 0 <= j1 < w and valid[i0, j0] and valid[i1, j1]:
            d = _wrap1(p[i0, j0] - c) - _wrap1(c - p[i1, j1])
            sd += d * d
    return sd


@nb.njit(cache=True)
def _quality_kernel(p, valid, wts, inv_scale, use_weights, size):
    """:func:`phase_quality`, row by row after the wrapped gradients.

    The window sums are taken in float64, then scaled and rounded to float32 (as OpenCV's box
    filter does); each float32 step is a separate rounding (no fast-math contraction), so the
    quality, hence the flood's bins, do not depend on the compiler's choices. The loops over a
    row's pixels have no bounds tests (interior second differences, pre-mirrored window sums)
    so that they vectorise.
    """
    h, w = p.shape
    zero = np.float32(0)
    one = np.float32(1)
    dx = np.zeros((h, w), np.float32)
    dy = np.zeros((h, w), np.float32)
    for i in range(h):
        pr, vr, dxr = p[i], valid[i], dx[i]
        for j in range(w - 1):
            d = _wrap1(pr[j + 1] - pr[j])
            dxr[j] = d if (vr[j] & vr[j + 1]) else zero
        if i + 1 < h:
            pn, vn, dyr = p[i + 1], valid[i + 1], dy[i]
            for j in range(w):
                d = _wrap1(pn[j] - pr[j])
                dyr[j] = d if (vr[j] & vn[j]) else zero
    a = size // 2
    vs = np.zeros((4, w + size - 1), np.float64)  # window-row sums of dx, dx^2, dy, dy^2, columns mirrored
    hs = np.zeros((4, w), np.float64)  # window sums
    pdv = np.zeros(w, np.float32)
    sd = np.zeros(w, np.float32)
    inv_n = 1.0 / (size * size)
    q = np.zeros((h, w), np.float32)
    for i in range(h):
        vs[:] = 0
        for t in range(size):
            r = _reflect(i - a + t, h)
            xr, yr = dx[r], dy[r]
            for j in range(w):
                vs[0, a + j] += np.float64(xr[j])
                vs[1, a + j] += np.float64(xr[j] * xr[j])
                vs[2, a + j] += np.float64(yr[j])
                vs[3, a + j] += np.float64(yr[j] * yr[j])
        for k in range(4):
            for j in range(a):
                vs[k, j] = vs[k, a + _reflect(j - a, w)]
            for j in range(w + a, w + size - 1):
                vs[k, j] = vs[k, a + _reflect(j - a, w)]
            for j in range(w):
                hs[k, j] = vs[k, j]
            for t in range(1, size):
                for j in range(w):
                    hs[k, j] += vs[k, j + t]
        for j in range(w):
            mx = np.float32(hs[0, j] * inv_n)
            my = np.float32(hs[2, j] * inv_n)
            pdv[j] = (np.sqrt(max(np.float32(hs[1, j] * inv_n) - mx * mx, zero))
                      + np.sqrt(max(np.float32(hs[3, j] * inv_n) - my * my, zero)))
        if 0 < i < h - 1 and w > 2:
            pu, pr, pd = p[i - 1], p[i], p[i + 1]
            vu, vr, vd = valid[i - 1], valid[i], valid[i + 1]
            for j in range(1, w - 1):
                c = pr[j]
                d0 = _wrap1(pr[j - 1] - c) - _wrap1(c - pr[j + 1])
                d1 = _wrap1(pu[j] - c) - _wrap1(c - pd[j])
                d2 = _wrap1(pu[j - 1] - c) - _wrap1(c - pd[j + 1])
                d3 = _wrap1(pu[j + 1] - c) - _wrap1(c - pd[j - 1])
                s = d0 * d0 if (vr[j - 1] & vr[j + 1]) else zero
                s += d1 * d1 if (vu[j] & vd[j]) else zero
                s += d2 * d2 if (vu[j - 1] & vd[j + 1]) else zero
                s += d3 * d3 if (vu[j + 1] & vd[j - 1]) else zero
                sd[j] = s
            sd[0] = _second_difference_at(p, valid, i, 0)
            sd[w - 1] = _second_difference_at(p, valid, i, w - 1)
        else:
            for j in range(w):
                sd[j] = _second_difference_at(p, valid, i, j)
        qr, vr = q[i], valid[i]
        for j in range(w):
            qq = one / ((one + pdv[j]) * (one + np.sqrt(sd[j])))
            if use_weights:
                qq *= min(max(wts[i, j] * inv_scale, zero), one)
            qr[j] = qq if vr[j] else zero
    return q


# Flood-fill state of a pixel (int16, on a one-pixel padded grid): bits 0-9 its quality bin,
# bits 10-11 and 12-13 one plus the 2-pi wrap count of its right and lower edge
# (round((phase[right] - phase) / 2 pi), in -1..1 for a map wrapped into [-pi, pi]), bit 15
# (the sign) set once the pixel has joined the adjoin list, and on the padding.
_NBINS = 1024
_REACHED = -32768


@nb.njit(cache=True)
def _flood_setup(wrapped, quality, valid):
    """The flood's state grid, one stack per quality bin, the best valid pixel and a flag.

    Every pixel joins the adjoin list once, so bin ``b``'s stack gets exactly the pixels of bin
    ``b``: the stacks are slices of two arrays (pixel, 2-pi multiple), sized by a histogram of
    the bins (no linked list; only their tops are in use). Returns ``ok = False`` if an edge
    wraps more than once (the map is not wrapped into [-pi, pi]).
    """
    h, w = wrapped.shape
    wp = w + 2
    st = np.full((h + 2) * wp, _REACHED, np.int16)
    scale = np.float32(_NBINS - 1)
    inv = np.float32(1 / (2 * np.pi))
    half = np.float32(0.5)
    count = np.zeros(_NBINS, np.int64)
    best, best_q, n_valid, ok = -1, np.float32(-1), 0, True
    for i in range(h):
        for j in range(w):
            if not valid[i, j]:
                continue
            c = wrapped[i, j]
            ex = 1
            if j + 1 < w and valid[i, j + 1]:
                ex = np.int32(np.floor((wrapped[i, j + 1] - c) * inv + half)) + 1
            ey = 1
            if i + 1 < h and valid[i + 1, j]:
                ey = np.int32(np.floor((wrapped[i + 1, j] - c) * inv + half)) + 1
            ok &= (0 <= ex <= 2) & (0 <= ey <= 2)
            qq = quality[i, j]
            b = min(np.int32(qq * scale), _NBINS - 1)
            st[(i + 1) * wp + j + 1] = b | ((ex & 3) << 10) | ((ey & 3) << 12)
            count[b] += 1
            n_valid += 1
            if qq > best_q:
                best_q, best = qq, i * w + j
    base = np.zeros(_NBINS, np.int32)
    for b in range(1, _NBINS):
        base[b] = base[b - 1] + count[b - 1]
    m = max(n_valid, 1)
    return st, base, np.empty(m, np.int32), np.empty(m, np.int32), best, n_valid, ok


@nb.njit(cache=True)
def _msb(x):
    """Index of the highest set bit of a nonzero uint64."""
    n = 0
    for s in (32, 16, 8, 4, 2, 1):
        if x >> np.uint64(s):
            x >>= np.uint64(s)
            n += s
    return n


@nb.njit(cache=True)
def _flood(st, kk, base, stack_px, stack_k, seeds, w):
    """Bucket-queue flood fill from each seed (Ghiglia & Pritt, sec. 4.3); pixels it reached.

    A pixel is unwrapped when it joins the adjoin list, against the pixel being processed
    (the best one of the list, last in first out within a bin); then the list's best pixel
    is processed next. The grid is padded so that neighbours need no bounds checks; a
    neighbour costs one int16 read, as its bin and the wrap count of the edge to it are in
    its state (or the current pixel's); each pixel's integer 2-pi multiple goes to ``kk``
    and with it onto the stack. A bitmap of the non-empty bins finds the next best bin.
    """
    wp = w + 2
    top_of = base.copy()
    words = np.zeros(_NBINS // 64, np.uint64)
    one = np.uint64(1)
    reached = 0
    for si in range(seeds.shape[0]):
        r0 = seeds[si] // w
        s = np.int32((r0 + 1) * wp + seeds[si] - r0 * w + 1)
        if st[s] < 0:
            continue
        st[s] |= np.int16(_REACHED)
        kk[s] = 0
        reached += 1
        top = -1
        cur = s
        kc = np.int32(0)
        while True:
            sc = np.int32(st[cur])
            for d in range(4):
                if d == 0:
                    m = cur + 1
                elif d == 1:
                    m = cur - 1
                elif d == 2:
                    m = cur + wp
                else:
                    m = cur - wp
                sm = np.int32(st[m])
                if sm >= 0:
                    st[m] = np.int16(sm | _REACHED)
                    # k_m = k_cur - round((phase_m - phase_cur) / 2 pi), from the edge's count
                    if d == 0:
                        km = kc - (((sc >> 10) & 3) - 1)
                    elif d == 1:
                        km = kc + (((sm >> 10) & 3) - 1)
                    elif d == 2:
                        km = kc - (((sc >> 12) & 3) - 1)
                    else:
                        km = kc + (((sm >> 12) & 3) - 1)
                    kk[m] = km
                    b = sm & (_NBINS - 1)
                    t = top_of[b]
                    if t == base[b]:
                        words[b >> 6] |= one << np.uint64(b & 63)
                    stack_px[t] = m
                    stack_k[t] = km
                    top_of[b] = t + 1
                    reached += 1
                    if b > top:
                        top = b
            if top < 0:
                break
            if top_of[top] == base[top]:
                wi = top >> 6
                x = words[wi]
                while x == 0 and wi > 0:
                    wi -= 1
                    x = words[wi]
                if x == 0:
                    break
                top = wi * 64 + _msb(x)
            t = top_of[top] - 1
            top_of[top] = t
            if t == base[top]:
                words[top >> 6] &= ~(one << np.uint64(top & 63))
            cur = stack_px[t]
            kc = stack_k[t]
    return reached


@nb.njit(cache=True)
def _flood_unreached(st, valid):
    """(H, W) uint8: valid pixels that no seed has reached yet."""
    h, w = valid.shape
    out = np.zeros((h, w), np.uint8)
    for i in range(h):
        for j in range(w):
            out[i, j] = valid[i, j] and st[(i + 1) * (w + 2) + j + 1] >= 0
    return out


@nb.njit(cache=True)
def _flood_result(wrapped, st, kk, valid):
    """(H, W) float32: wrapped phase + 2 pi k on the reached pixels, NaN elsewhere."""
    h, w = valid.shape
    res = np.full((h, w), np.nan, np.float32)
    two_pi = np.float32(2 * np.pi)
    for i in range(h):
        for j in range(w):
            k = (i + 1) * (w + 2) + j + 1
            if valid[i, j] and st[k] < 0:
                res[i, j] = wrapped[i, j] + two_pi * np.float32(kk[k])
    return res


@nb.njit(cache=True)
def _region_seeds(labels, quality, keep, n_labels):
    """Each label's best pixel (the first in raster order at the label's highest quality), or -1."""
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


def _quality_guided(p, keep, weights):
    """Unwrap every connected region of ``keep`` (uint8) from its best pixel (:func:`phase_quality`).

    The first seed is the best pixel of the map; only if its region leaves valid pixels
    unreached are the regions labelled, and each of the others flooded from its own best pixel.
    Regions are 4-connected like the flood, so the order they are flooded in changes nothing.
    A map not wrapped into [-pi, pi] is wrapped first (the result stays congruent with it).
    """
    q = _quality(p, keep, weights, 3)
    st, base, stack_px, stack_k, best, n_valid, ok = _flood_setup(p, q, keep)
    if not ok:
        p = np.where(keep != 0, wrap(p), 0).astype(np.float32)
        q = _quality(p, keep, weights, 3)
        st, base, stack_px, stack_k, best, n_valid, ok = _flood_setup(p, q, keep)
    w = p.shape[1]
    kk = np.empty(st.shape, np.int32)
    reached = _flood(st, kk, base, stack_px, stack_k, np.array([best], np.int64), w) if n_valid else 0
    if reached < n_valid:
        rest = _flood_unreached(st, keep)
        n_lab, labels = cv2.connectedComponents(rest, connectivity=4, ltype=cv2.CV_32S)
        seeds = _region_seeds(labels, q, rest, n_lab)
        _flood(st, kk, base, stack_px, stack_k, seeds[seeds >= 0], w)
    return _flood_result(p, st, kk, keep)


def _dct_poisson(rhs: np.ndarray, den: np.ndarray) -> np.ndarray:
    """Solve the Neumann Laplacian ``L phi = rhs`` (5-point, unit weights) by DCT-II;
    ``den`` from :func:`_dct_laplacian`."""
    d = scipy.fft.dctn(rhs, type=2, norm="ortho", workers=1)
    d /= den
    d[0, 0] = 0.0
    return scipy.fft.idctn(d, type=2, norm="ortho", workers=1)


def _dct_laplacian(h: int, w: int) -> np.ndarray:
    """(H, W) eigenvalues of the Neumann 5-point Laplacian in the DCT-II basis (1 at the
    constant mode, which :func:`_dct_poisson` sets to 0)."""
    ci = np.cos(np.pi * np.arange(h) / h)[:, None]
    cj = np.cos(np.pi * np.arange(w) / w)[None, :]
    den = 2 * ci + 2 * cj - 4
    den[0, 0] = 1.0
    return den


@nb.njit(cache=True)
def _wrap64(d):
    """:func:`wrap` of a float64, bit for bit: ``(d + pi) % 2 pi - pi``, the modulo done by one
    exact subtraction or the same addition where ``d + pi`` is within (-2 pi, 4 pi)."""
    tp = 2 * np.pi
    y = d + np.pi
    if 0 <= y < tp:
        pass
    elif -tp < y < 0:
        y += tp
    elif tp <= y < 2 * tp:
        y -= tp
    else:
        y %= tp
    return y - np.pi


@nb.njit(cache=True)
def _wrapped_differences(p):
    """Wrapped row and column differences of a float64 map, (H, W-1) and (H-1, W)."""
    h, w = p.shape
    gx = np.empty((h, w - 1))
    gy = np.empty((max(h - 1, 0), w))
    for i in range(h):
        for j in range(w - 1):
            gx[i, j] = _wrap64(p[i, j + 1] - p[i, j])
    for i in range(h - 1):
        for j in range(w):
            gy[i, j] = _wrap64(p[i + 1, j] - p[i, j])
    return gx, gy


@nb.njit(cache=True)
def _divergence(fx, fy, out):
    """``out = D^T f`` for edge fluxes ``fx`` (H, W-1), ``fy`` (H-1, W): minus the flux out of
    each pixel plus the flux into it, in this order at every pixel (row terms, then column
    terms) whatever the pixel's place, so that the sum is rounded the same everywhere."""
    h, w = out.shape
    for i in range(h):
        o = out[i]
        if w == 1:
            o[0] = 0.0
        else:
            o[0] = -fx[i, 0]
            for j in range(1, w - 1):
                o[j] = fx[i, j - 1] - fx[i, j]
            o[w - 1] = fx[i, w - 2]
        if i < h - 1:
            for j in range(w):
                o[j] -= fy[i, j]
        if i > 0:
            for j in range(w):
                o[j] += fy[i - 1, j]
    return out


def _wls(wrapped, weights, valid, tol, max_iter):
    p = np.where(valid, wrapped, 0).astype(np.float64)
    wv = np.where(valid, weights, 0).astype(np.float64)
    wx = np.minimum(wv[:, 1:], wv[:, :-1]) ** 2  # edge weights, 0 if either end is masked
    wy = np.minimum(wv[1:, :], wv[:-1, :]) ** 2
    gx, gy = _wrapped_differences(p)
    fx, fy = gx * wx, gy * wy  # edge fluxes, reused by apply
    den = _dct_laplacian(*p.shape)
    b = _divergence(fx, fy, np.empty_like(p))

    def apply(x, out):  # A x = D^T W D x, positive semidefinite
        np.multiply(np.subtract(x[:, 1:], x[:, :-1], out=fx), wx, out=fx)
        np.multiply(np.subtract(x[1:, :], x[:-1, :], out=fy), wy, out=fy)
        return _divergence(fx, fy, out)

    ad = np.empty_like(p)
    x = np.zeros_like(p)
    r = b.copy()
    bn = np.linalg.norm(b) or 1.0
    z = -_dct_poisson(r, den)  # the DCT Laplacian is negative semidefinite
    d = z.copy()
    rz = np.vdot(r, z)
    for _ in range(max_iter):
        apply(d, ad)
        alpha = rz / max(np.vdot(d, ad), 1e-300)
        x += alpha * d
        r -= alpha * ad
        if np.linalg.norm(r) < tol * bn:
            break
        z = -_dct_poisson(r, den)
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
        Wrapped phase, rad, in [-pi, pi] (a map with values outside is wrapped first); NaN =
        invalid.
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
    p = np.ascontiguousarray(wrapped, dtype=np.float32)
    if p.ndim != 2:
        raise ValueError(f"wrapped must be a 2-D map, got shape {p.shape}")
    keep = _valid_pixels(p, mask, weights)
    if min_region_px > 1 or method == "wls":
        n_lab, labels, stats, _ = cv2.connectedComponentsWithStats(keep, connectivity=4, ltype=cv2.CV_32S)
        if min_region_px > 1:
            small = stats[:, cv2.CC_STAT_AREA] < min_region_px
            small[0] = True  # background label
            keep = (~small)[labels].view(np.uint8)
    out = _quality_guided(p, keep, weights)
    if method == "wls":
        kb = keep.view(bool)
        wts = np.ones_like(p) if weights is None else np.asarray(weights, np.float32)
        x = _wls(p, wts, kb, tol, max_iter)
        lab = labels[kb]
        k = np.bincount(lab, ((x - out)[kb]) / _TWO_PI, n_lab) / np.maximum(np.bincount(lab, minlength=n_lab), 1)
        out[kb] += (_TWO_PI * np.rint(k))[lab].astype(np.float32)
    return out
