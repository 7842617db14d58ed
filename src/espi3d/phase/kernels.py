"""Numba kernels of the phase stage: one pass over the frames of a state per kernel.

Each kernel reads its inputs once (a 1280x1024 four-step state is 5 MB of 8-bit frames) and
does everything that can be done per pixel while the data is in registers. Fused so, the map
is bound by its arithmetic, not by memory: it takes the same time per pixel on 16 rows held
in cache as on the whole frame streamed from memory. ``math.atan2`` does not vectorise in Numba (12-20 ms per 1280x1024 map); the
polynomial :func:`atan2_poly` does (about 1 ms, error <= 3e-7 rad, see ``tests/phase``).

Conventions (docs/experiment-format.md): frame ``h`` of a state is
``I_h = A + B cos(phi + d_h)``, ``d_h = (h - 1) * phase_step_rad``; the phasor of a state is
``z = X + iY`` with ``X = sum_h I_h cos d_h`` and ``Y = -sum_h I_h sin d_h``, so that
``z = (N/2) B exp(i phi)`` for equally spaced steps over a full period and ``phi = atan2(Y, X)``.
The phase change of the current state against a reference is the argument of
``c = z_cur * conj(z_ref)`` (one arctangent per pixel, Eq. (1) of the paper applied to both
states at once).

All kernels are single-threaded (``nogil``): the stage runs one process per camera, which
beats thread pools on a two-core machine.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .mapstore import KEY_EMPTY, key_range_row

__all__ = [
    "atan2_poly",
    "atan2_map",
    "state_phasor",
    "phasor_difference",
    "unwrap_accumulate",
    "noise_samples",
    "speckle_signature",
    "fused_box_map",
    "select_window",
]

# No 'nnan'/'ninf': NaN is written for invalid pixels and must survive.
_FM = {"nsz", "arcp", "contract", "afn", "reassoc"}

# atan(a) = a * P(a^2) on [0, 1], near-minimax (Lawson iterations on Chebyshev nodes),
# max error 3.7e-8 in double; float32 evaluation adds rounding, <= 3e-7 rad overall.
_C0 = np.float32(0.9999993355768155)
_C1 = np.float32(-0.33329860774962106)
_C2 = np.float32(0.19946565521190499)
_C3 = np.float32(-0.13908628812279755)
_C4 = np.float32(0.09642195259948907)
_C5 = np.float32(-0.05591229641140348)
_C6 = np.float32(0.021862935524121427)
_C7 = np.float32(-0.004054560704058499)
_PI = np.float32(math.pi)
_HALF_PI = np.float32(math.pi / 2)
_TWO_PI = np.float32(2 * math.pi)


@nb.njit(inline="always", fastmath=_FM)
def atan2_poly(y, x):
    """Branch-free float32 ``atan2(y, x)`` in (-pi, pi]; 0 for ``x = y = 0``."""
    ax = abs(x)
    ay = abs(y)
    mx = max(ax, ay)
    mn = min(ax, ay)
    a = mn / mx if mx > 0 else np.float32(0.0)
    s = a * a
    p = _C7
    p = p * s + _C6
    p = p * s + _C5
    p = p * s + _C4
    p = p * s + _C3
    p = p * s + _C2
    p = p * s + _C1
    p = p * s + _C0
    r = a * p
    r = _HALF_PI - r if ay > ax else r
    r = _PI - r if x < 0 else r
    return -r if y < 0 else r


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def atan2_map(y, x, out):
    """``out[i, j] = atan2(y[i, j], x[i, j])`` with :func:`atan2_poly`; float32 (H, W) arrays."""
    h, w = y.shape
    for i in range(h):
        for j in range(w):
            out[i, j] = atan2_poly(y[i, j], x[i, j])
    return out


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def state_phasor(frames, cos_d, msin_d, w_mean, sat_level, dark_level, X, Y, mean, flags):
    """Phasor, mean intensity and exposure flags of one state.

    Parameters
    ----------
    frames : (N, H, W) uint8 or uint16
        The N phase-stepped frames of the state.
    cos_d, msin_d : (N,) float32
        Weights of the phasor's real and imaginary part (``cos d_h`` and ``-sin d_h`` up to a
        factor, or the least-squares weights of :func:`espi3d.phase.retrieval.step_weights`).
    w_mean : (N,) float32
        Weights of the mean intensity ``A`` (``1/N`` for steps over full periods).
    sat_level, dark_level : float
        A pixel is saturated if any frame reaches ``sat_level``; under-exposed if ``A`` is
        below ``dark_level``.
    X, Y, mean : (H, W) float32, out
        Real and imaginary part of the phasor, and the mean intensity ``A``.
    flags : (H, W) uint8, out
        Bit 0 saturated, bit 1 under-exposed.
    """
    n, h, w = frames.shape
    sat = np.float32(sat_level)
    dark = np.float32(dark_level)
    mx = np.empty(w, np.float32)
    for i in range(h):
        xr = X[i]
        yr = Y[i]
        sr = mean[i]
        fr = flags[i]
        for j in range(w):
            xr[j] = np.float32(0.0)
            yr[j] = np.float32(0.0)
            sr[j] = np.float32(0.0)
            mx[j] = np.float32(0.0)
        # Row-wise accumulation over the steps keeps the inner loop contiguous (vectorised).
        for k in range(n):
            a = frames[k, i]
            c = cos_d[k]
            sn = msin_d[k]
            wm = w_mean[k]
            for j in range(w):
                v = np.float32(a[j])
                xr[j] += v * c
                yr[j] += v * sn
                sr[j] += v * wm
                mx[j] = max(mx[j], v)
        for j in range(w):
            m = sr[j]
            f = np.uint8(1) if mx[j] >= sat else np.uint8(0)
            f |= np.uint8(2) if m < dark else np.uint8(0)
            fr[j] = f


@nb.njit(inline="always", fastmath=_FM)
def _weight(t, wmode):
    """Scale ``t ** (p - 1)`` that turns ``|c| = t`` into the filter weight ``t ** p``.

    ``wmode`` 0: p = 1 (amplitude-weighted), 1: p = 0 (unit phasor), 2: p = 0.25, 3: p = 0.5.
    Square roots and selects only, so that the loop vectorises.
    """
    inv = np.float32(1.0) / max(t, np.float32(1e-30))
    q1 = math.sqrt(t)
    q2 = math.sqrt(q1)
    sc = np.float32(1.0) if wmode == 0 else inv
    sc = q2 * inv if wmode == 2 else sc
    sc = q1 * inv if wmode == 3 else sc
    return sc


@nb.njit(cache=True, nogil=True, fastmath=_FM, _nrt=False)
def _signature_row(srow, sr, sm, sig):
    """Speckle-correlation sums of one row: adjacent-column differences of the frame sum
    against the reference's (``sig`` += dot, current norm^2, reference norm^2)."""
    w = srow.shape[0]
    dd = np.float32(0.0)
    cc = np.float32(0.0)
    rr = np.float32(0.0)
    for j in range(w - 1):
        dc = srow[j + 1] - srow[j]
        m = sm[j] != 0
        dr = sr[j]
        dd += dc * dr if m else np.float32(0.0)
        cc += dc * dc if m else np.float32(0.0)
        rr += dr * dr if m else np.float32(0.0)
    sig[0] += dd
    sig[1] += cc
    sig[2] += rr


@nb.njit(inline="always", fastmath=_FM)
def _diff_pixel(x, y, sm, mx, xr, yr, okr, sat, dark, wmode):
    """``c = z_cur conj(z_ref)`` of one pixel scaled to its weight: (re, im, bad, weight).

    ``x, y``: current phasor; ``sm``, ``mx``: sum and maximum of its frames; ``xr, yr, okr``:
    the reference phasor and validity.
    """
    re = x * xr + y * yr
    im = y * xr - x * yr
    ok = (okr != 0) & (mx < sat) & (sm >= dark)
    t = math.sqrt(re * re + im * im)
    sc = _weight(t, wmode)
    cre = re * sc if ok else np.float32(0.0)
    cim = im * sc if ok else np.float32(0.0)
    bad = np.uint8(0) if ok else np.uint8(1)
    wt = t * sc if ok else np.float32(0.0)
    return cre, cim, bad, wt


@nb.njit(inline="always", fastmath=_FM)
def _diff_row4(f0, f1, f2, f3, c, s, xr_, yr_, ok_, sat, dark, wmode, cr, ci, bd, wr, srow, keep_bad=True):
    """One row of the four-step difference (steps unrolled) into the rows ``cr, ci, bd, wr``
    of ``Cre, Cim, bad, Wt`` (:func:`phasor_difference`) and ``srow`` (the frame sum); returns
    the row's sum of weights (float32). ``keep_bad=False`` (a constant at the call) leaves
    ``bd`` unwritten: packing the flags to bytes costs the fused kernel 2-3 %."""
    w = xr_.shape[0]
    c0, c1, c2, c3 = c[0], c[1], c[2], c[3]
    s0, s1, s2, s3 = s[0], s[1], s[2], s[3]
    row = np.float32(0.0)
    for j in range(w):
        v0 = np.float32(f0[j])
        v1 = np.float32(f1[j])
        v2 = np.float32(f2[j])
        v3 = np.float32(f3[j])
        x = v0 * c0 + v1 * c1 + v2 * c2 + v3 * c3
        y = v0 * s0 + v1 * s1 + v2 * s2 + v3 * s3
        sm = v0 + v1 + v2 + v3
        srow[j] = sm
        mx = max(max(v0, v1), max(v2, v3))
        cr[j], ci[j], b, wt = _diff_pixel(x, y, sm, mx, xr_[j], yr_[j], ok_[j], sat, dark, wmode)
        if keep_bad:
            bd[j] = b
        wr[j] = wt
        row += wt
    return row


@nb.njit(inline="always", fastmath=_FM)
def _diff_row_n(frames, i, c, s, xr_, yr_, ok_, sat, dark, wmode, cr, ci, bd, wr, x, y, srow, mx):
    """Row ``i`` of the difference for any number of steps, as :func:`_diff_row4`
    (``x, y, mx``: scratch rows)."""
    n = frames.shape[0]
    w = xr_.shape[0]
    for j in range(w):
        x[j] = np.float32(0.0)
        y[j] = np.float32(0.0)
        srow[j] = np.float32(0.0)
        mx[j] = np.float32(0.0)
    for k in range(n):
        a = frames[k, i]
        ck = c[k]
        sk = s[k]
        for j in range(w):
            v = np.float32(a[j])
            x[j] += v * ck
            y[j] += v * sk
            srow[j] += v
            mx[j] = max(mx[j], v)
    row = np.float32(0.0)
    for j in range(w):
        cr[j], ci[j], bd[j], wt = _diff_pixel(x[j], y[j], srow[j], mx[j], xr_[j], yr_[j], ok_[j], sat, dark, wmode)
        wr[j] = wt
        row += wt
    return row


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _difference(frames, cos_d, msin_d, Xr, Yr, ref_ok, sat_level, dark_level, Cre, Cim, bad, wmode, Wt, sig_ref, sig_mask):
    n, h, w = frames.shape
    sat = np.float32(sat_level)
    dark = np.float32(dark_level) * np.float32(n)
    x = np.empty(w, np.float32)
    y = np.empty(w, np.float32)
    mx = np.empty(w, np.float32)
    srow = np.empty(w, np.float32)
    sig = np.zeros(3)
    acc = 0.0
    for i in range(h):
        if n == 4:
            acc += _diff_row4(frames[0, i], frames[1, i], frames[2, i], frames[3, i], cos_d, msin_d, Xr[i], Yr[i],
                              ref_ok[i], sat, dark, wmode, Cre[i], Cim[i], bad[i], Wt[i], srow)
        else:
            acc += _diff_row_n(frames, i, cos_d, msin_d, Xr[i], Yr[i], ref_ok[i], sat, dark, wmode, Cre[i], Cim[i],
                               bad[i], Wt[i], x, y, srow, mx)
        if i % 4 == 0:
            _signature_row(srow, sig_ref[i // 4], sig_mask[i // 4], sig)
    return acc, sig[0], sig[1], sig[2]


def phasor_difference(frames, cos_d, msin_d, Xr, Yr, ref_ok, sat_level, dark_level, Cre, Cim, bad, weight_power=1.0,
                      weights=None, signature=None):
    """Complex phase difference ``c = z_cur conj(z_ref)`` of a state against the reference.

    Fused: the current phasor is formed from the frames in registers and never stored
    (a four-step fast path unrolls the steps). Pixels that are invalid in the reference
    (``ref_ok == 0``) or saturated / under-exposed in the current state get ``c = 0`` (zero
    weight in the filter) and ``bad = 1``.

    Parameters
    ----------
    frames : (N, H, W) uint8 or uint16
        Frames of the current state (or the current sliding window), C-contiguous rows.
    cos_d, msin_d : (N,) float32
        ``cos d_h`` and ``-sin d_h`` of the frames, in the order given.
    Xr, Yr : (H, W) float32
        Reference phasor.
    ref_ok : (H, W) uint8
        1 where the reference pixel is valid.
    sat_level, dark_level : float
        Saturation level (any frame) and under-exposure level (mean of the frames).
    Cre, Cim : (H, W) float32, out
        Real and imaginary part of ``c``, rescaled to the amplitude ``|c| ** weight_power``.
    bad : (H, W) uint8, out
    weights : (H, W) float32, out, optional
        The weight ``|c| ** weight_power`` of each pixel (0 where bad): its box filter over the
        box filter's amplitude is the local fringe coherence.
    signature : tuple of (ceil(H/4), W-1) float32 and uint8 arrays, optional
        The reference speckle signature (:func:`speckle_signature`) and its mask: the speckle
        correlation sums of the state are formed in the same pass.
    weight_power : {1, 0.5, 0.25, 0}
        Filter weight of a pixel as a power of ``|c| = B_cur B_ref``: 1 = amplitude-weighted,
        0 = unit phasor (the sin/cos filter).

    Returns
    -------
    sum_w : float
        Sum of the weights over the pixels kept.
    sig_dot, sig_cc, sig_rr : float
        Speckle correlation sums (0 without ``signature``): the correlation coefficient with
        the reference is ``sig_dot / sqrt(sig_cc * sig_rr)``.
    """
    wp = float(weight_power)
    modes = {1.0: 0, 0.0: 1, 0.25: 2, 0.5: 3}
    if wp not in modes:
        raise ValueError(f"weight_power must be one of {sorted(modes)}, got {weight_power}")
    if weights is None:
        weights = np.empty(Cre.shape, np.float32)
    if signature is None:
        h4 = (Cre.shape[0] + 3) // 4
        signature = (np.zeros((h4, Cre.shape[1] - 1), np.float32), np.zeros((h4, Cre.shape[1] - 1), np.uint8))
    args = (frames, cos_d, msin_d, Xr, Yr, ref_ok, sat_level, dark_level, Cre, Cim, bad, modes[wp], weights,
            signature[0], signature[1])
    return _difference(*args)


@nb.njit(cache=True, nogil=True, fastmath=_FM, _nrt=False)
def _unwrap_row(fre, fim, fw, cr, bd, al, pv, ac, op, om, thr, cmin):
    """One row of :func:`unwrap_accumulate`; returns its valid count (``cr``: the row of
    ``corr``).

    A function of its own (not inlined): inside the fused kernel's loop nest LLVM did not
    vectorise this loop (5x slower).
    """
    nan = np.float32(np.nan)
    # a float32 count (exact below 2**24): Numba's integer sum is int64, which made LLVM
    # vectorise the whole loop 4 lanes wide instead of 8 (the fused map took 1.14x as long)
    cnt = np.float32(0.0)
    for j in range(fre.shape[0]):
        re = fre[j]
        im = fim[j]
        a2 = re * re + im * im
        cf = cmin * fw[j]
        live = (al[j] != 0) & (a2 >= cf * cf)
        al[j] = np.uint8(1) if live else np.uint8(0)
        ok = live & (bd[j] == 0) & (a2 > thr)
        d = atan2_poly(im, re)
        p = pv[j]
        inc = d - p
        inc = inc - _TWO_PI if inc > _PI else inc
        inc = inc + _TWO_PI if inc < -_PI else inc
        u0 = ac[j]
        u = u0 + inc
        ac[j] = u if ok else u0
        pv[j] = d if ok else p
        op[j] = u + cr[j] if ok else nan
        om[j] = np.uint8(1) if ok else np.uint8(0)
        cnt += np.float32(1.0) if ok else np.float32(0.0)
    return int(cnt)


def unwrap_accumulate(Fre, Fim, bad, alive, prev, accum, out_phase, out_mask, min_amp2, Fw, min_coherence,
                      corr=None):
    """Wrapped phase change of a state, temporal unwrapping, mask and NaN fill in one pass.

    The wrapped phase change against the current reference is ``atan2(Fim, Fre)`` of the
    filtered complex difference; its wrapped increment over the last valid state of the pixel
    is added to the running unwrapped phase (temporal unwrapping: correct while the phase
    changes by less than pi between two valid states of a pixel).

    Parameters
    ----------
    Fre, Fim : (H, W) float32
        Filtered complex difference.
    bad : (H, W) uint8
        1 where the current state is saturated / under-exposed / invalid in the reference.
    alive : (H, W) uint8
        1 for pixels still followed (valid reference, continuity not lost).
    prev : (H, W) float32, in/out
        Last valid wrapped phase change of each pixel against the current reference.
    accum : (H, W) float32, in/out
        Running unwrapped phase change against state 0, rad.
    out_phase : (H, W) float32, out
        Unwrapped phase change, NaN where invalid.
    out_mask : (H, W) uint8, out
    min_amp2 : float
        Squared amplitude of the filtered phasor below which a pixel is invalid (no fringe).
    Fw : (H, W) float32
        The same filter applied to the weights ``|c|``: ``|F| / Fw`` is the local fringe
        coherence (1 = all phases in the window agree; low for fringes denser than the window
        resolves, decorrelated speckle or noise).
    min_coherence : float
        Below it a pixel is dropped for good (``alive = 0``): skipping it and coming back later
        could slip by 2 pi.
    corr : (H, W) float32, optional
        Added to ``out_phase`` only, rad (:func:`select_window`,
        :func:`espi3d.phase.filtering.spin_correction`): the unwrapping follows ``F``; default
        none.

    Returns
    -------
    n_valid : int
    """
    if corr is None:
        corr = np.zeros(Fre.shape[1], np.float32)[None, :]  # broadcast row
        return _unwrap_accumulate(Fre, Fim, bad, alive, prev, accum, out_phase, out_mask, min_amp2, Fw,
                                  min_coherence, corr, 0)
    return _unwrap_accumulate(Fre, Fim, bad, alive, prev, accum, out_phase, out_mask, min_amp2, Fw, min_coherence,
                              corr, 1)


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _unwrap_accumulate(Fre, Fim, bad, alive, prev, accum, out_phase, out_mask, min_amp2, Fw, min_coherence, corr,
                       per_row):
    h, w = Fre.shape
    thr = np.float32(min_amp2)
    cmin = np.float32(min_coherence)
    n_valid = 0
    for i in range(h):
        n_valid += _unwrap_row(Fre[i], Fim[i], Fw[i], corr[i * per_row], bad[i], alive[i], prev[i], accum[i],
                               out_phase[i], out_mask[i], thr, cmin)
    return n_valid


def noise_samples(Cre, Cim, Fre, Fim, valid, big, stride, var_scale=None):
    """Squared wrapped difference between the filtered phase and a ``big`` x ``big`` box filter of
    the unfiltered field, on every ``stride``-th row and column (the noise estimate of
    :func:`espi3d.phase.filtering.estimate_noise` without filtering the whole map again).

    Parameters
    ----------
    var_scale : (H, W) float32, optional
        Noise variance of each pixel over that of the window (:func:`select_window`; default
        1): only pixels at 1 give samples, the others count with their factor.

    Returns
    -------
    sum_d2 : float
        Sum of the squared differences, rad^2.
    n : int
        Number of valid samples.
    """
    if var_scale is None:
        return _noise_samples(Cre, Cim, Fre, Fim, valid, big, stride, np.ones((1, Cre.shape[1]), np.float32), 0)
    return _noise_samples(Cre, Cim, Fre, Fim, valid, big, stride, var_scale, 1)


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _noise_samples(Cre, Cim, Fre, Fim, valid, big, stride, var_scale, per_row):
    h, w = Cre.shape
    r = big // 2
    vre = np.empty(w, np.float32)
    vim = np.empty(w, np.float32)
    acc = 0.0
    n = 0
    n_kept = 0
    svs = 0.0
    s_all = 0.0
    for i in range(r, h - r, stride):
        for j in range(w):
            vre[j] = np.float32(0.0)
            vim[j] = np.float32(0.0)
        for k in range(i - r, i + r + 1):
            a = Cre[k]
            b = Cim[k]
            for j in range(w):
                vre[j] += a[j]
                vim[j] += b[j]
        for j in range(r, w - r, stride):
            if valid[i, j] == 0:
                continue
            br = np.float32(0.0)
            bi = np.float32(0.0)
            for q in range(j - r, j + r + 1):
                br += vre[q]
                bi += vim[q]
            fr = Fre[i, j]
            fi = Fim[i, j]
            d = atan2_poly(fi * br - fr * bi, fr * br + fi * bi)
            v = var_scale[i * per_row, j]
            if v == np.float32(1.0):
                acc += d * d
                n_kept += 1
            svs += v
            s_all += d * d * v
            n += 1
    return _scaled_sum(acc, n_kept, svs, s_all, n), n


@nb.njit(inline="always")
def _scaled_sum(s2_kept, n_kept, sum_scale, s2_all, n):
    """Sum of squared noise samples for the whole map from those of the pixels that kept the
    window: their mean times the sum of the variance factors of all samples (a pixel that took
    a smaller box has that box's noise; its own sample would mostly measure the fringe
    curvature that made it choose). With too few such pixels (under a tenth, or 50), every
    sample with its factor (``s2_all``)."""
    if n_kept < 50 or 10 * n_kept < n:
        return s2_all
    return s2_kept / n_kept * sum_scale



def speckle_signature(frames, valid):
    """Reference speckle signature for :func:`phasor_difference`.

    Adjacent-column differences of the sum of the frames on every 4th row: the smooth
    reference beam drops out, the object speckle stays, and the correlation coefficient of two
    states' signatures is their speckle intensity correlation.

    Returns
    -------
    sig : (ceil(H/4), W-1) float32
    mask : (ceil(H/4), W-1) uint8
        Both pixels of the difference valid in ``valid``.
    """
    srows = np.asarray(frames)[:, ::4, :].sum(axis=0, dtype=np.float32)
    sig = np.ascontiguousarray(srows[:, 1:] - srows[:, :-1])
    v = np.asarray(valid)[::4].astype(bool)
    return sig, np.ascontiguousarray((v[:, 1:] & v[:, :-1]).astype(np.uint8))


# --------------------------------------------------------------------------- window choice

CHOICE_SIDE = 9
"""Side of the box over which the window-choice statistic is averaged, px (see
:func:`select_window`; the fused kernel's running sums are written for 9)."""


@nb.njit(cache=True)
def choice_variance_factors(window):
    """Noise variance of the ``window - 2`` and ``window - 4`` boxes over that of ``window``
    (box noise variance goes as one over the area; 1 for a box that does not exist)."""
    w = float(window)
    fa = np.float32((w / (w - 2.0)) ** 2) if window > 2 else np.float32(1.0)
    fb = np.float32((w / (w - 4.0)) ** 2) if window > 4 else np.float32(1.0)
    return fa, fb


def mask_bounds(mask):
    """Bounding box ``(r0, r1, c0, c1)`` (ends exclusive) of the nonzero pixels of ``mask``;
    ``(0, 0, 0, 0)`` when there are none."""
    m = np.asarray(mask) != 0
    rows = np.flatnonzero(m.any(axis=1))
    if rows.size == 0:
        return 0, 0, 0, 0
    cols = np.flatnonzero(m[rows[0]:rows[-1] + 1].any(axis=0))
    return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1


@nb.njit(cache=True, nogil=True, fastmath=_FM, _nrt=False)
def _ratio_row(fre, fim, are, aim, bre, bim, d1r, d1i, d2r, d2i):
    """Unit phasors of ``F conj(A)`` and ``A conj(B)`` of one row (0 where a sum is 0)."""
    for j in range(fre.shape[0]):
        fr = fre[j]
        fi = fim[j]
        ar = are[j]
        ai = aim[j]
        br = bre[j]
        bi = bim[j]
        xr = fr * ar + fi * ai
        xi = fi * ar - fr * ai
        yr = ar * br + ai * bi
        yi = ai * br - ar * bi
        nx = xr * xr + xi * xi
        ny = yr * yr + yi * yi
        sx = np.float32(1.0) / math.sqrt(nx) if nx > np.float32(0.0) else np.float32(0.0)
        sy = np.float32(1.0) / math.sqrt(ny) if ny > np.float32(0.0) else np.float32(0.0)
        d1r[j] = xr * sx
        d1i[j] = xi * sx
        d2r[j] = yr * sy
        d2i[j] = yi * sy


@nb.njit(cache=True, nogil=True, fastmath=_FM, _nrt=False)
def _select_row(fre, fim, are, aim, bre, bim, s1r, s1i, s2r, s2i, ca, cb, fa, fb, corr, vs):
    """One row of :func:`select_window` (a function of its own so that LLVM vectorises it)."""
    for j in range(fre.shape[0]):
        fr = fre[j]
        fi = fim[j]
        # |arg S| > limit  <=>  Re S < cos(limit) |S|; for a cosine c >= 0 (limit <= pi/2)
        # that is Re S < 0 or (Re S)^2 < c^2 |S|^2 (no square root); never true for c <= -1
        x1 = s1r[j]
        y1 = s1i[j]
        x2 = s2r[j]
        y2 = s2i[j]
        n1 = x1 * x1 + y1 * y1
        n2 = x2 * x2 + y2 * y2
        use_a = (x1 < np.float32(0.0)) | (x1 * x1 < ca * ca * n1) if ca >= np.float32(0.0) else (
            (x1 < np.float32(0.0)) & (x1 * x1 > ca * ca * n1))
        use_b = use_a & ((x2 < np.float32(0.0)) | (x2 * x2 < cb * cb * n2) if cb >= np.float32(0.0) else (
            (x2 < np.float32(0.0)) & (x2 * x2 > cb * cb * n2)))
        pr = bre[j] if use_b else are[j]
        pi = bim[j] if use_b else aim[j]
        c = atan2_poly(fr * pi - fi * pr, fr * pr + fi * pi)
        corr[j] = c if use_a else np.float32(0.0)
        vs[j] = fb if use_b else (fa if use_a else np.float32(1.0))


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _ratio_map(Fre, Fim, Are, Aim, Bre, Bim, D1r, D1i, D2r, D2i):
    for i in range(Fre.shape[0]):
        _ratio_row(Fre[i], Fim[i], Are[i], Aim[i], Bre[i], Bim[i], D1r[i], D1i[i], D2r[i], D2i[i])


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _select_map(Fre, Fim, Are, Aim, Bre, Bim, S1r, S1i, S2r, S2i, ca, cb, fa, fb, corr, vs):
    for i in range(Fre.shape[0]):
        _select_row(Fre[i], Fim[i], Are[i], Aim[i], Bre[i], Bim[i], S1r[i], S1i[i], S2r[i], S2i[i], ca, cb, fa, fb,
                    corr[i], vs[i])


def select_window(Fre, Fim, Are, Aim, Bre, Bim, cos_a, cos_b, corr, var_scale=None, window=None):
    """Per pixel, the phase of the largest box that agrees with the next smaller one, as a
    correction to the phase of the stage's box.

    ``F`` is the map filtered with the stage's box ``w``, ``A`` with ``w - 2`` and ``B`` with
    ``w - 4`` (unnormalised sums: only their directions count). The statistic is the phase of
    the unit phasor of ``F conj(A)`` averaged over a :data:`CHOICE_SIDE` box
    (``BORDER_CONSTANT``): the bias of a box on a curved fringe is smooth over the fringe,
    the noise-only difference of two nested boxes is not, so the average tells them apart
    where a single pixel's difference cannot (with the pixel's own difference, noisy maps got
    worse). Where its magnitude exceeds ``arccos(cos_a)`` the box ``w`` smooths the fringe
    itself and ``A`` is taken; where also the same statistic of ``A conj(B)`` exceeds
    ``arccos(cos_b)``, ``B`` (limits: :func:`espi3d.phase.filtering.window_choice_cosines`).

    The result is a correction (wrapped, added to the unwrapped phase of ``F`` by
    :func:`unwrap_accumulate`), not a replacement: the temporal unwrapping follows the phase of
    ``F``, so a noisy small-box estimate changes its own map only and can never slip the
    unwrapping of later maps by 2 pi. :func:`fused_box_map` computes the same in its pass.

    Parameters
    ----------
    Fre, Fim, Are, Aim, Bre, Bim : (H, W) float32
    cos_a, cos_b : float
        Cosines of the limits; -2 switches a level off.
    corr : (H, W) float32, out
        Phase of the chosen phasor minus that of ``F``, wrapped, rad; 0 where ``F`` is kept.
    var_scale : (H, W) float32, out, optional
        Noise variance of the chosen box over that of ``F``: 1, ``(w / (w - 2))^2`` or
        ``(w / (w - 4))^2`` (the noise estimate weights its samples by it; needs ``window``).
    window : int, optional
        ``w``, px.
    """
    import cv2

    fa, fb = choice_variance_factors(1 if window is None else int(window))
    if var_scale is None:
        var_scale = np.empty_like(Fre)

    d = [np.empty_like(Fre) for _ in range(4)]
    _ratio_map(Fre, Fim, Are, Aim, Bre, Bim, *d)
    k = (CHOICE_SIDE, CHOICE_SIDE)
    sm = [cv2.boxFilter(x, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT) for x in d]
    _select_map(Fre, Fim, Are, Aim, Bre, Bim, *sm, np.float32(cos_a), np.float32(cos_b), fa, fb, corr, var_scale)
    return corr


# --------------------------------------------------------------------------- fused box map


@nb.njit(inline="always", fastmath=_FM)
def _hsum_row(v, f, o, win):
    """``f[j]`` = sum of ``v[o + j .. o + j + win - 1]`` (the horizontal pass of a box sum); the
    windows the stage uses (7, 5 and 3 px) with their taps written out: 0.61 against 1.61 ms
    per 1280x1024 plane at 7 px for the whole box, with a general loop for other sides."""
    w = f.shape[0]
    if win == 7:
        b0 = v[o:]
        b1 = v[o + 1:]
        b2 = v[o + 2:]
        b3 = v[o + 3:]
        b4 = v[o + 4:]
        b5 = v[o + 5:]
        b6 = v[o + 6:]
        for j in range(w):
            f[j] = (((b0[j] + b1[j]) + (b2[j] + b3[j])) + ((b4[j] + b5[j]) + b6[j]))
        return
    if win == 5:
        b0 = v[o:]
        b1 = v[o + 1:]
        b2 = v[o + 2:]
        b3 = v[o + 3:]
        b4 = v[o + 4:]
        for j in range(w):
            f[j] = ((b0[j] + b1[j]) + (b2[j] + b3[j])) + b4[j]
        return
    if win == 3:
        b0 = v[o:]
        b1 = v[o + 1:]
        b2 = v[o + 2:]
        for j in range(w):
            f[j] = (b0[j] + b1[j]) + b2[j]
        return
    a = v[o:]
    for j in range(w):
        f[j] = a[j]
    for q in range(1, win):
        a = v[o + q:]
        for j in range(w):
            f[j] += a[j]


@nb.njit(cache=True, nogil=True, fastmath=_FM, _nrt=False)
def _box_row(ring, t0, win, v, f, o):
    """Unnormalised ``win`` x ``win`` box sum of one row from a ring of zero-padded rows.

    ``v`` (padded width) gets the vertical sum of ring rows ``t0 .. t0 + win - 1`` (row ``t``
    in slot ``t % len(ring)``), ``f`` (image width) its horizontal sums ``v[o + j .. o + j +
    win - 1]``. One plane per call keeps each loop's aliasing checks few enough for LLVM to
    vectorise them; the vertical sums of 7, 5 and 3 rows have their taps written out.
    """
    nring, wp = ring.shape
    if win == 7:
        a0 = ring[t0 % nring]
        a1 = ring[(t0 + 1) % nring]
        a2 = ring[(t0 + 2) % nring]
        a3 = ring[(t0 + 3) % nring]
        a4 = ring[(t0 + 4) % nring]
        a5 = ring[(t0 + 5) % nring]
        a6 = ring[(t0 + 6) % nring]
        for j in range(wp):
            v[j] = (((a0[j] + a1[j]) + (a2[j] + a3[j])) + ((a4[j] + a5[j]) + a6[j]))
    elif win == 5:
        a0 = ring[t0 % nring]
        a1 = ring[(t0 + 1) % nring]
        a2 = ring[(t0 + 2) % nring]
        a3 = ring[(t0 + 3) % nring]
        a4 = ring[(t0 + 4) % nring]
        for j in range(wp):
            v[j] = ((a0[j] + a1[j]) + (a2[j] + a3[j])) + a4[j]
    elif win == 3:
        a0 = ring[t0 % nring]
        a1 = ring[(t0 + 1) % nring]
        a2 = ring[(t0 + 2) % nring]
        for j in range(wp):
            v[j] = (a0[j] + a1[j]) + a2[j]
    else:
        a = ring[t0 % nring]
        for j in range(wp):
            v[j] = a[j]
        for q in range(1, win):
            a = ring[(t0 + q) % nring]
            for j in range(wp):
                v[j] += a[j]
    _hsum_row(v, f, o, win)


@nb.njit(cache=True, nogil=True, fastmath=_FM, _nrt=False)
def _running_add(ring, t_in, t_out, v):
    """Running vertical sum ``v`` (kept between rows): gains ring row ``t_in``, loses ``t_out``.
    For the window choice's unit phasors (|value| <= 1) the float32 drift over a map is ~1e-5,
    far under any of its limits; the window's own sums restart (:func:`_box_row_running`)."""
    nring = ring.shape[0]
    a = ring[t_in % nring]
    b = ring[t_out % nring]
    for j in range(v.shape[0]):
        v[j] += a[j] - b[j]


# Rows between restarts of the running vertical sums of the window (:func:`_box_row_running`).
RUNNING_RESTART = 16


@nb.njit(cache=True, nogil=True, fastmath=_FM, _nrt=False)
def _box_row_running(ring, t0, win, v, f, o, restart):
    """:func:`_box_row` for consecutive rows with ``v`` kept between calls: the vertical sum
    gains row ``t0 + win - 1`` and loses row ``t0 - 1`` (2 operations per pixel instead of
    ``win``), and is summed afresh when ``restart`` is true, every :data:`RUNNING_RESTART` rows,
    so that its float32 rounding stays that of a few additions (1-2e-7 of the sum). 0.27
    against 0.36 ns/px per plane at 7 px."""
    if restart:
        _box_row(ring, t0, win, v, f, o)
        return
    _running_add(ring, t0 + win - 1, t0 - 1, v)
    _hsum_row(v, f, o, win)


@nb.njit(cache=True, nogil=True, fastmath=_FM, _nrt=False)
def _hsum9(v, f):
    """``f[j]`` = sum of ``v[j .. j + 8]``."""
    b0 = v[0:]
    b1 = v[1:]
    b2 = v[2:]
    b3 = v[3:]
    b4 = v[4:]
    b5 = v[5:]
    b6 = v[6:]
    b7 = v[7:]
    b8 = v[8:]
    for j in range(f.shape[0]):
        f[j] = (((b0[j] + b1[j]) + (b2[j] + b3[j])) + ((b4[j] + b5[j]) + (b6[j] + b7[j]))) + b8[j]


@nb.njit(inline="always")
def _fused_layout(h, w, win, cos_a, cos_b, sr0, sr1, sc0, sc1, stride):
    """Geometry of :func:`_fused_box`'s rings and row buffers."""
    r = win // 2
    R = r + 1  # half side of the noise estimate's box (win + 2)
    ca = np.float32(cos_a)
    cb = np.float32(cos_b)
    use_a = ca > np.float32(-1.5) and win >= 5
    use_b = use_a and cb > np.float32(-1.5) and win >= 7
    if not use_b:
        cb = np.float32(-2.0)
    # With the window choice a row is finished CHOICE_SIDE // 2 rows after its box sums (its
    # statistic averages the rows around it): stage 1 (box sums of row i1 = t - R) runs ahead
    # of stage 2 (choice, unwrapping, noise samples of row i2 = i1 - hs).
    hs = CHOICE_SIDE // 2 if use_a else 0
    # The choice is made in rows sr0 .. sr1 - 1 and columns sc0 .. sc1 - 1 (the box around the
    # pixels still followed; elsewhere nothing is written), its statistic from hs more on
    # every side, so that it is the same as over the whole map.
    qr0 = max(sr0 - hs, 0)
    qr1 = min(sr1 + hs, h)
    qc0 = max(sc0 - hs, 0)
    qc1 = min(sc1 + hs, w)
    nring = 2 * R + 1 + hs
    pad = R
    wp = w + 2 * pad
    nd = hs + 1
    # ring of the statistic's unit phasors: one slot more than the box (the running vertical
    # sums drop the row that leaves), zero-padded by hs columns
    ns = 2 * hs + 2
    wq = w + 2 * hs
    n_cols = max((w - 2 * R + stride - 1) // stride, 1)
    return r, R, ca, cb, use_a, use_b, hs, qr0, qr1, qc0, qc1, nring, pad, wp, nd, ns, wq, n_cols


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _fused_box(frames, cos_d, msin_d, Xr, Yr, ref_ok, sat_level, dark_level, wmode, sig_ref, sig_mask, win,
               alive, prev, accum, out_phase, out_mask, min_amp2, min_coherence, stride, cos_a, cos_b,
               sr0, sr1, sc0, sc1, out_bits, key_row0, key_range, alive_before):
    n, h, w = frames.shape
    r, R, ca, cb, use_a, use_b, hs, qr0, qr1, qc0, qc1, nring, pad, wp, nd, ns, wq, n_cols = _fused_layout(
        h, w, win, cos_a, cos_b, sr0, sr1, sc0, sc1, stride)
    # Ring of the difference rows t - 2R - hs .. t, zero-padded by R columns on both sides
    # (BORDER_CONSTANT: no data outside the image).
    ring_re = np.zeros((nring, wp), np.float32)
    ring_im = np.zeros((nring, wp), np.float32)
    ring_w = np.zeros((nring, wp), np.float32)
    vsc = np.empty(wp, np.float32)
    # the window's vertical sums (kept from row to row; those of the real and imaginary rows
    # also serve the noise samples)
    vf_re = np.empty(wp, np.float32)
    vf_im = np.empty(wp, np.float32)
    vf_w = np.empty(wp, np.float32)
    nre = np.empty(wp, np.float32)
    nim = np.empty(wp, np.float32)
    # the noise samples of one row, gathered so that their arctangents vectorise
    g_y = np.empty(n_cols, np.float32)
    g_x = np.empty(n_cols, np.float32)
    g_m = np.empty(n_cols, np.float32)
    g_v = np.empty(n_cols, np.float32)
    # box sums of the rows i2 .. i1 (F: the window; A, B: the two smaller boxes)
    kf_re = np.zeros((nd, w), np.float32)
    kf_im = np.zeros((nd, w), np.float32)
    kf_w = np.zeros((nd, w), np.float32)
    na = nd if use_a else 1
    ka_re = np.zeros((na, w), np.float32)
    ka_im = np.zeros((na, w), np.float32)
    nb_ = nd if use_b else 1
    kb_re = np.zeros((nb_, w), np.float32)
    kb_im = np.zeros((nb_, w), np.float32)
    q1r = np.zeros((ns, wq), np.float32)
    q1i = np.zeros((ns, wq), np.float32)
    q2r = np.zeros((ns, wq), np.float32)
    q2i = np.zeros((ns, wq), np.float32)
    v1r = np.zeros(wq, np.float32)
    v1i = np.zeros(wq, np.float32)
    v2r = np.zeros(wq, np.float32)
    v2i = np.zeros(wq, np.float32)
    s1r = np.zeros(w, np.float32)
    s1i = np.zeros(w, np.float32)
    s2r = np.zeros(w, np.float32)
    s2i = np.zeros(w, np.float32)
    corr = np.zeros(w, np.float32)
    vs = np.ones(w, np.float32)
    srow = np.empty(w, np.float32)
    xs = np.empty(w, np.float32)
    ys = np.empty(w, np.float32)
    mxs = np.empty(w, np.float32)
    bdrow = np.empty(w, np.uint8)  # unused: filtered maps are valid by their window
    nobad = np.zeros(w, np.uint8)
    sig = np.zeros(3)
    ws = (ring_re, ring_im, ring_w, vsc, vf_re, vf_im, vf_w, nre, nim, g_y, g_x, g_m, g_v, kf_re, kf_im, kf_w,
          ka_re, ka_im, kb_re, kb_im, q1r, q1i, q2r, q2i, v1r, v1i, v2r, v2i, s1r, s1i, s2r, s2i, corr, vs, srow,
          xs, ys, mxs, bdrow, nobad, sig)
    return _fused_rows(frames, cos_d, msin_d, Xr, Yr, ref_ok, sat_level, dark_level, wmode, sig_ref, sig_mask, win,
                       alive, prev, accum, out_phase, out_mask, min_amp2, min_coherence, stride, cos_a, cos_b,
                       sr0, sr1, sc0, sc1, out_bits, key_row0, key_range, alive_before, ws)


# Without reference counting (``_nrt=False``): the row loop takes some thirty row views per
# row, each an atomic increment and decrement of its array's count through a call (13 % of
# the map's time); the arrays are allocated, and kept alive, by :func:`_fused_box`.
@nb.njit(cache=True, nogil=True, fastmath=_FM, _nrt=False)
def _fused_rows(frames, cos_d, msin_d, Xr, Yr, ref_ok, sat_level, dark_level, wmode, sig_ref, sig_mask, win,
               alive, prev, accum, out_phase, out_mask, min_amp2, min_coherence, stride, cos_a, cos_b,
               sr0, sr1, sc0, sc1, out_bits, key_row0, key_range, alive_before, ws):
    n, h, w = frames.shape
    r, R, ca, cb, use_a, use_b, hs, qr0, qr1, qc0, qc1, nring, pad, wp, nd, ns, wq, n_cols = _fused_layout(
        h, w, win, cos_a, cos_b, sr0, sr1, sc0, sc1, stride)
    (ring_re, ring_im, ring_w, vsc, vf_re, vf_im, vf_w, nre, nim, g_y, g_x, g_m, g_v, kf_re, kf_im, kf_w,
     ka_re, ka_im, kb_re, kb_im, q1r, q1i, q2r, q2i, v1r, v1i, v2r, v2i, s1r, s1i, s2r, s2i, corr, vs, srow,
     xs, ys, mxs, bdrow, nobad, sig) = ws
    fa, fb = choice_variance_factors(win)
    sat = np.float32(sat_level)
    dark = np.float32(dark_level) * np.float32(n)
    thr = np.float32(min_amp2)
    cmin = np.float32(min_coherence)
    acc = 0.0
    n_valid = 0
    s2 = 0.0
    n_noise = 0
    n_kept = 0
    svs = 0.0
    s_all = 0.0
    want_keys = key_range.shape[0] == 4
    keep_alive = alive_before.shape[0] == h
    mask_plane = out_mask.shape[0] == h
    lo4, hi4 = np.int32(KEY_EMPTY[0]), np.int32(KEY_EMPTY[1])
    lo1, hi1 = lo4, hi4
    # Rows before the first are the zero rows of the rings as allocated.
    for t in range(0, R + hs + h):
        # difference row t (zero past the last row) into its ring slot
        sl = t % nring
        if t < h:
            # slices, not offsets: a non-negative loop index keeps the loops vectorised
            cr = ring_re[sl, pad:]
            ci = ring_im[sl, pad:]
            wr = ring_w[sl, pad:]
            if n == 4:
                row = _diff_row4(frames[0, t], frames[1, t], frames[2, t], frames[3, t], cos_d, msin_d, Xr[t], Yr[t],
                                 ref_ok[t], sat, dark, wmode, cr, ci, bdrow, wr, srow, False)
            else:
                row = _diff_row_n(frames, t, cos_d, msin_d, Xr[t], Yr[t], ref_ok[t], sat, dark, wmode, cr, ci,
                                  bdrow, wr, xs, ys, srow, mxs)
            acc += row
            if t % 4 == 0:
                _signature_row(srow, sig_ref[t // 4], sig_mask[t // 4], sig)
        else:
            for j in range(wp):
                ring_re[sl, j] = np.float32(0.0)
                ring_im[sl, j] = np.float32(0.0)
                ring_w[sl, j] = np.float32(0.0)
        # ---- stage 1: box sums of row i1 (window rows i1 - r .. i1 + r)
        i1 = t - R
        if i1 >= 0 and i1 < h:
            d = i1 % nd
            # the window's vertical sums run from row to row (restarted every RUNNING_RESTART rows)
            rs = i1 % RUNNING_RESTART == 0
            _box_row_running(ring_re, i1 - r, win, vf_re, kf_re[d], pad - r, rs)
            _box_row_running(ring_im, i1 - r, win, vf_im, kf_im[d], pad - r, rs)
            _box_row_running(ring_w, i1 - r, win, vf_w, kf_w[d], pad - r, rs)
        if use_a and i1 >= qr0 and i1 < qr1:
            d = i1 % nd
            _box_row(ring_re, i1 - r + 1, win - 2, vsc, ka_re[d, qc0:qc1], pad - r + 1 + qc0)
            _box_row(ring_im, i1 - r + 1, win - 2, vsc, ka_im[d, qc0:qc1], pad - r + 1 + qc0)
            db = d if use_b else 0
            if use_b:
                _box_row(ring_re, i1 - r + 2, win - 4, vsc, kb_re[d, qc0:qc1], pad - r + 2 + qc0)
                _box_row(ring_im, i1 - r + 2, win - 4, vsc, kb_im[d, qc0:qc1], pad - r + 2 + qc0)
            qs = i1 % ns
            _ratio_row(kf_re[d, qc0:qc1], kf_im[d, qc0:qc1], ka_re[d, qc0:qc1], ka_im[d, qc0:qc1],
                       kb_re[db, qc0:qc1], kb_im[db, qc0:qc1], q1r[qs, hs + qc0:hs + qc1], q1i[qs, hs + qc0:hs + qc1],
                       q2r[qs, hs + qc0:hs + qc1], q2i[qs, hs + qc0:hs + qc1])
        elif use_a and i1 >= 0:
            qs = i1 % ns
            for j in range(wq):
                q1r[qs, j] = np.float32(0.0)
                q1i[qs, j] = np.float32(0.0)
                q2r[qs, j] = np.float32(0.0)
                q2i[qs, j] = np.float32(0.0)
        if use_a and i1 >= 0:
            # the statistic's vertical sums: rows i1 - 8 .. i1, i.e. i2 - 4 .. i2 + 4
            _running_add(q1r, i1, i1 - CHOICE_SIDE, v1r)
            _running_add(q1i, i1, i1 - CHOICE_SIDE, v1i)
            if use_b:
                _running_add(q2r, i1, i1 - CHOICE_SIDE, v2r)
                _running_add(q2i, i1, i1 - CHOICE_SIDE, v2i)
        # ---- stage 2: row i2 (its statistic's rows i2 - hs .. i2 + hs are in the ring)
        i = i1 - hs
        if i < 0:
            continue
        d = i % nd
        fre = kf_re[d]
        fim = kf_im[d]
        if use_a and i >= sr0 and i < sr1:
            _hsum9(v1r[sc0:], s1r[sc0:sc1])
            _hsum9(v1i[sc0:], s1i[sc0:sc1])
            db = d if use_b else 0
            if use_b:
                _hsum9(v2r[sc0:], s2r[sc0:sc1])
                _hsum9(v2i[sc0:], s2i[sc0:sc1])
            _select_row(fre[sc0:sc1], fim[sc0:sc1], ka_re[d, sc0:sc1], ka_im[d, sc0:sc1], kb_re[db, sc0:sc1],
                        kb_im[db, sc0:sc1], s1r[sc0:sc1], s1i[sc0:sc1], s2r[sc0:sc1], s2i[sc0:sc1], ca, cb, fa, fb,
                        corr[sc0:sc1], vs[sc0:sc1])
        elif use_a and i == sr1:
            for j in range(w):
                corr[j] = np.float32(0.0)
                vs[j] = np.float32(1.0)
        # unwrap_accumulate with no bad pixels (filtered maps are valid by their window)
        om = out_mask[i if mask_plane else 0]
        if keep_alive:
            ab = alive_before[i]
            al = alive[i]
            for j in range(w):
                ab[j] = al[j]
        cnt = _unwrap_row(fre, fim, kf_w[d], corr, nobad, alive[i], prev[i], accum[i], out_phase[i], om, thr, cmin)
        n_valid += cnt
        if want_keys:
            # the range of the stored code (mapstore.quantise_map) while the row is in cache
            rlo, rhi = key_range_row(out_bits[i], np.int32(KEY_EMPTY[0]), np.int32(KEY_EMPTY[1]))
            lo1 = min(lo1, rlo)
            hi1 = max(hi1, rhi)
            if i >= key_row0 and (i - key_row0) % 4 == 0:
                lo4 = min(lo4, rlo)
                hi4 = max(hi4, rhi)
        # noise_samples: (win + 2)^2 box of the unfiltered field against the filtered phasor
        if i >= R and i < h - R and (i - R) % stride == 0:
            # vertical sums of the rows i - R .. i + R (only on the sampled rows)
            if hs == 0:
                # row i's window sums (rows i - r .. i + r) are still in vf_*: add the two outer rows
                a = ring_re[(i - R) % nring]
                a2 = ring_re[(i + R) % nring]
                b = ring_im[(i - R) % nring]
                b2 = ring_im[(i + R) % nring]
                for q in range(wp):
                    nre[q] = vf_re[q] + (a[q] + a2[q])
                    nim[q] = vf_im[q] + (b[q] + b2[q])
            else:
                a = ring_re[(i - R) % nring]
                b = ring_im[(i - R) % nring]
                for q in range(wp):
                    nre[q] = a[q]
                    nim[q] = b[q]
                for k in range(i - R + 1, i + R + 1):
                    a = ring_re[k % nring]
                    b = ring_im[k % nring]
                    for q in range(wp):
                        nre[q] += a[q]
                        nim[q] += b[q]
            # gather the samples' phasor products, then their arctangents in one vectorised loop
            g = 0
            for j in range(R, w - R, stride):
                br = np.float32(0.0)
                bi = np.float32(0.0)
                for q in range(pad + j - R, pad + j + R + 1):
                    br += nre[q]
                    bi += nim[q]
                fr = fre[j]
                fi = fim[j]
                g_y[g] = fi * br - fr * bi
                g_x[g] = fr * br + fi * bi
                g_m[g] = np.float32(1.0) if om[j] != 0 else np.float32(0.0)
                g_v[g] = vs[j]
                g += 1
            r_s2 = np.float32(0.0)
            r_kept = np.float32(0.0)
            r_svs = np.float32(0.0)
            r_all = np.float32(0.0)
            r_n = np.float32(0.0)
            for k in range(g):
                dn = atan2_poly(g_y[k], g_x[k])
                m = g_m[k]
                v = g_v[k]
                e = dn * dn * m
                one = m if v == np.float32(1.0) else np.float32(0.0)
                r_s2 += e * one
                r_kept += one
                r_svs += v * m
                r_all += e * v
                r_n += m
            s2 += r_s2
            n_kept += int(r_kept)
            svs += r_svs
            s_all += r_all
            n_noise += int(r_n)
    if want_keys:
        key_range[0] = lo4
        key_range[1] = hi4
        key_range[2] = lo1
        key_range[3] = hi1
    return acc, sig[0], sig[1], sig[2], n_valid, _scaled_sum(s2, n_kept, svs, s_all, n_noise), n_noise


def fused_box_map(frames, cos_d, msin_d, Xr, Yr, ref_ok, sat_level, dark_level, weight_power, signature, window,
                  alive, prev, accum, out_phase, out_mask, min_amp2, min_coherence, noise_stride,
                  window_cosines=(-2.0, -2.0), key_range=None, key_row0=0, alive_before=None):
    """One classic box-filtered map in one pass: difference, box filter, window choice, temporal
    unwrapping, speckle correlation and noise sums.

    The same result as :func:`phasor_difference`, three unnormalised ``window`` x ``window``
    ``cv2.boxFilter`` calls (``BORDER_CONSTANT``) of ``Cre``, ``Cim`` and the weights (and,
    with ``window_cosines``, two more of ``Cre``, ``Cim`` per smaller window and
    :func:`select_window`), :func:`unwrap_accumulate` without bad pixels (filtered maps are valid by their window) and
    :func:`noise_samples` with the ``window + 2`` box, to float32 rounding of the sums.

    Why fused: the chain is memory-bound. At 1280x1024 it moves about 120 MB of (H, W) planes
    per map (the difference writes four planes, each box filter reads one and writes one,
    the unwrapping reads four and updates four, the noise pass reads four again), of which
    about 47 MB are essential (the 5 MB of 8-bit frames, the reference phasor and validity,
    alive/prev/accum read and written, the phase and mask written). Here the complex
    difference and the weights live only in a ring of ``window + 2`` rows and their vertical
    sums (about 0.1 MB at 1280 px, in L2 cache). The window's vertical sums run from row to
    row and are summed afresh every :data:`RUNNING_RESTART` rows (so their rounding does not
    grow down the map); the smaller boxes of the window choice are direct sums. The noise
    samples reuse the window's vertical sums and take their arctangents in one vectorised loop
    per sampled row. Measured at 1280x1024 on the two-core development machine: 5.3-5.4 ms per
    map (4.1 ns/px) against about 8-9 ms for the chain. The time is spent in the difference
    (about 0.86 ns/px, its three square roots and one division included), the three box sums
    (0.27 ns/px each), the unwrapping (1.45 ns/px, half of it the arctangent) and the noise
    samples (0.2 ns/px).

    Parameters
    ----------
    frames : (N, H, W) uint8 or uint16
        Frames of the current state (or window), C-contiguous rows; a four-step fast path
        unrolls the steps, other N use the general form.
    cos_d, msin_d : (N,) float32
        ``cos d_h`` and ``-sin d_h`` of the frames, in the order given.
    Xr, Yr : (H, W) float32
        Reference phasor.
    ref_ok : (H, W) uint8
        1 where the reference pixel is valid.
    sat_level, dark_level : float
        Saturation level (any frame) and under-exposure level (mean of the frames), grey levels.
    weight_power : {1, 0.5, 0.25, 0}
        Filter weight ``|c| ** weight_power`` (see :func:`phasor_difference`).
    signature : tuple of (ceil(H/4), W-1) float32 and uint8 arrays
        Reference speckle signature and its mask (:func:`speckle_signature`).
    window : int
        Box side, px (odd, >= 1).
    alive, prev, accum, out_phase, out_mask
        As in :func:`unwrap_accumulate` (``alive``, ``prev`` and ``accum`` updated in place;
        ``out_phase`` in rad, NaN where invalid).
    min_amp2 : float
        Squared filtered amplitude below which a pixel is invalid.
    min_coherence : float
        Local fringe coherence below which a pixel is dropped for good (0 = no test).
    noise_stride : int
        Row/column stride of the noise samples, px.
    window_cosines : (float, float)
        ``cos_a, cos_b`` of :func:`select_window` for the windows ``window - 2`` and
        ``window - 4`` (their box sums come from the same ring of rows); -2 = no choice. The
        amplitude and coherence tests and the noise samples stay those of ``window``. The
        choice is made over the bounding box of the ``alive`` pixels only (the rig's
        specimen covers an eighth of the frame), with the same result as over the whole map.
    key_range : (4,) int32, out, optional
        Receives the range of the finite values of ``out_phase`` as order keys
        (:func:`espi3d.phase.mapstore.key_range_row`): ``lo, hi`` on the rows ``key_row0,
        key_row0 + 4, ...`` and ``lo, hi`` on every row, for
        :func:`espi3d.phase.mapstore.quantise_map` (which then reads the map only to code it).
    key_row0 : int
        First of those rows (the top of the coded block).
    out_mask : (H, W) or (1, W) uint8, out
        The mask, or one row that each row's mask passes through (a caller that stores no
        mask, e.g. the int16 format: 1.3 MB less written per 1280x1024 map).
    alive_before : (H, W) uint8, out, optional
        Receives ``alive`` as it was before this map (to undo its drops), row by row as the
        kernel reads it: no separate copy of the plane.

    Returns
    -------
    sum_w : float
        Sum of the weights over the pixels kept.
    sig_dot, sig_cc, sig_rr : float
        Speckle correlation sums (as :func:`phasor_difference`).
    n_valid : int
        Valid pixels of the map.
    sum_d2 : float
        Sum of the squared noise-sample differences, rad^2 (as :func:`noise_samples`).
    n_noise : int
        Number of noise samples.
    """
    wp = float(weight_power)
    modes = {1.0: 0, 0.0: 1, 0.25: 2, 0.5: 3}
    if wp not in modes:
        raise ValueError(f"weight_power must be one of {sorted(modes)}, got {weight_power}")
    window = int(window)
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window must be odd and >= 1, got {window}")
    stride = int(noise_stride)
    if stride < 1:
        raise ValueError(f"noise_stride must be >= 1, got {noise_stride}")
    h, w = Xr.shape
    if frames.shape[1:] != (h, w):
        raise ValueError(f"frames {frames.shape} do not match the reference's shape {(h, w)}")
    ca, cb = (float(c) for c in window_cosines)
    sr0, sr1, sc0, sc1 = mask_bounds(alive) if ca > -1.5 else (0, 0, 0, 0)
    if key_range is None:
        key_range = np.empty(0, np.int32)
    elif key_range.shape != (4,) or key_range.dtype != np.int32:
        raise ValueError(f"key_range must be a (4,) int32 array, got {key_range.shape} {key_range.dtype}")
    if out_mask.shape not in ((h, w), (1, w)):
        raise ValueError(f"out_mask {out_mask.shape} is neither {(h, w)} nor {(1, w)}")
    if alive_before is None:
        alive_before = np.empty((0, w), np.uint8)
    elif alive_before.shape != (h, w):
        raise ValueError(f"alive_before {alive_before.shape} does not match the reference's shape {(h, w)}")
    return _fused_box(frames, cos_d, msin_d, Xr, Yr, ref_ok, sat_level, dark_level, modes[wp], signature[0],
                      signature[1], window, alive, prev, accum, out_phase, out_mask, min_amp2, min_coherence, stride,
                      ca, cb, sr0, sr1, sc0, sc1, out_phase.view(np.int32), int(key_row0), key_range, alive_before)
