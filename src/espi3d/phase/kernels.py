"""Numba kernels of the phase stage: one pass over the frames of a state per kernel.

The stage is memory-bound (a 1280x1024 four-step state is 5 MB of 8-bit frames), so each
kernel reads its inputs once and does everything that can be done per pixel while the data
is in registers. ``math.atan2`` does not vectorise in Numba (12-20 ms per 1280x1024 map); the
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

__all__ = [
    "atan2_poly",
    "atan2_map",
    "state_phasor",
    "phasor_difference",
    "unwrap_accumulate",
    "noise_samples",
    "speckle_signature",
    "fused_box_map",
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


@nb.njit(cache=True, nogil=True, fastmath=_FM)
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
def _diff_row4(f0, f1, f2, f3, c, s, xr_, yr_, ok_, sat, dark, wmode, cr, ci, bd, wr, srow):
    """One row of the four-step difference (steps unrolled) into the rows ``cr, ci, bd, wr``
    of ``Cre, Cim, bad, Wt`` (:func:`phasor_difference`) and ``srow`` (the frame sum); returns
    the row's sum of weights (float32)."""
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
        cr[j], ci[j], bd[j], wt = _diff_pixel(x, y, sm, mx, xr_[j], yr_[j], ok_[j], sat, dark, wmode)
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


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _unwrap_row(fre, fim, fw, bd, al, pv, ac, op, om, thr, cmin):
    """One row of :func:`unwrap_accumulate`; returns its valid count.

    A function of its own (not inlined): inside the fused kernel's loop nest LLVM did not
    vectorise this loop (5x slower).
    """
    nan = np.float32(np.nan)
    cnt = np.int32(0)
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
        op[j] = u if ok else nan
        om[j] = np.uint8(1) if ok else np.uint8(0)
        cnt += np.int32(1) if ok else np.int32(0)
    return cnt


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def unwrap_accumulate(Fre, Fim, bad, alive, prev, accum, out_phase, out_mask, min_amp2, Fw, min_coherence):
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

    Returns
    -------
    n_valid : int
    """
    h, w = Fre.shape
    thr = np.float32(min_amp2)
    cmin = np.float32(min_coherence)
    n_valid = 0
    for i in range(h):
        n_valid += _unwrap_row(Fre[i], Fim[i], Fw[i], bad[i], alive[i], prev[i], accum[i], out_phase[i], out_mask[i],
                               thr, cmin)
    return n_valid


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def noise_samples(Cre, Cim, Fre, Fim, valid, big, stride):
    """Squared wrapped difference between the filtered phase and a ``big`` x ``big`` box filter of
    the unfiltered field, on every ``stride``-th row and column (the noise estimate of
    :func:`espi3d.phase.filtering.estimate_noise` without filtering the whole map again).

    Returns
    -------
    sum_d2 : float
        Sum of the squared differences, rad^2.
    n : int
        Number of valid samples.
    """
    h, w = Cre.shape
    r = big // 2
    vre = np.empty(w, np.float32)
    vim = np.empty(w, np.float32)
    acc = 0.0
    n = 0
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
            acc += d * d
            n += 1
    return acc, n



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


# --------------------------------------------------------------------------- fused box map


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _box_row(ring, t0, win, v, f, o):
    """Unnormalised ``win`` x ``win`` box sum of one row from a ring of zero-padded rows.

    ``v`` (padded width) gets the vertical sum of ring rows ``t0 .. t0 + win - 1`` (row ``t``
    in slot ``t % len(ring)``), ``f`` (image width) its horizontal sums ``v[o + j .. o + j +
    win - 1]``. One plane per call keeps each loop's aliasing checks few enough for LLVM to
    vectorise them; the default 5 px window sums in one pass per direction (twice as fast as
    a pass per row).
    """
    nring, wp = ring.shape
    w = f.shape[0]
    if win == 5:
        a0 = ring[t0 % nring]
        a1 = ring[(t0 + 1) % nring]
        a2 = ring[(t0 + 2) % nring]
        a3 = ring[(t0 + 3) % nring]
        a4 = ring[(t0 + 4) % nring]
        for j in range(wp):
            v[j] = ((a0[j] + a1[j]) + (a2[j] + a3[j])) + a4[j]
        b0 = v[o:]
        b1 = v[o + 1:]
        b2 = v[o + 2:]
        b3 = v[o + 3:]
        b4 = v[o + 4:]
        for j in range(w):
            f[j] = ((b0[j] + b1[j]) + (b2[j] + b3[j])) + b4[j]
        return
    a = ring[t0 % nring]
    for j in range(wp):
        v[j] = a[j]
    for q in range(1, win):
        a = ring[(t0 + q) % nring]
        for j in range(wp):
            v[j] += a[j]
    a = v[o:]
    for j in range(w):
        f[j] = a[j]
    for q in range(1, win):
        a = v[o + q:]
        for j in range(w):
            f[j] += a[j]


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _fused_box(frames, cos_d, msin_d, Xr, Yr, ref_ok, sat_level, dark_level, wmode, sig_ref, sig_mask, win,
               alive, prev, accum, out_phase, out_mask, min_amp2, min_coherence, stride):
    n, h, w = frames.shape
    r = win // 2
    R = r + 1  # half side of the noise estimate's box (win + 2)
    nring = 2 * R + 1
    pad = R
    wp = w + 2 * pad
    # Ring of the difference rows t - R .. t + R, zero-padded by R columns on both sides
    # (BORDER_CONSTANT: no data outside the image).
    ring_re = np.zeros((nring, wp), np.float32)
    ring_im = np.zeros((nring, wp), np.float32)
    ring_w = np.zeros((nring, wp), np.float32)
    vre = np.empty(wp, np.float32)
    vim = np.empty(wp, np.float32)
    vw = np.empty(wp, np.float32)
    fre = np.empty(w, np.float32)
    fim = np.empty(w, np.float32)
    fw = np.empty(w, np.float32)
    srow = np.empty(w, np.float32)
    xs = np.empty(w, np.float32)
    ys = np.empty(w, np.float32)
    mxs = np.empty(w, np.float32)
    bdrow = np.empty(w, np.uint8)  # unused: filtered maps are valid by their window
    nobad = np.zeros(w, np.uint8)
    sat = np.float32(sat_level)
    dark = np.float32(dark_level) * np.float32(n)
    thr = np.float32(min_amp2)
    cmin = np.float32(min_coherence)
    sig = np.zeros(3)
    acc = 0.0
    n_valid = 0
    s2 = 0.0
    n_noise = 0
    # Rows -R .. -1 are the zero rows of the ring as allocated; rows 0 .. R - 1 come first.
    for t in range(0, R + h):
        # difference row t (zero past the last row) into its ring slot
        if t < h:
            sl = t % nring
            # slices, not offsets: a non-negative loop index keeps the loops vectorised
            cr = ring_re[sl, pad:]
            ci = ring_im[sl, pad:]
            wr = ring_w[sl, pad:]
            if n == 4:
                row = _diff_row4(frames[0, t], frames[1, t], frames[2, t], frames[3, t], cos_d, msin_d, Xr[t], Yr[t],
                                 ref_ok[t], sat, dark, wmode, cr, ci, bdrow, wr, srow)
            else:
                row = _diff_row_n(frames, t, cos_d, msin_d, Xr[t], Yr[t], ref_ok[t], sat, dark, wmode, cr, ci,
                                  bdrow, wr, xs, ys, srow, mxs)
            acc += row
            if t % 4 == 0:
                _signature_row(srow, sig_ref[t // 4], sig_mask[t // 4], sig)
        else:
            sl = t % nring
            for j in range(wp):
                ring_re[sl, j] = np.float32(0.0)
                ring_im[sl, j] = np.float32(0.0)
                ring_w[sl, j] = np.float32(0.0)
        i = t - R  # the output row: rows i - R .. i + R are in the ring
        if i < 0:
            continue
        # box sums of the window rows i - r .. i + r (direct sums: no running-sum drift)
        _box_row(ring_re, i - r, win, vre, fre, pad - r)
        _box_row(ring_im, i - r, win, vim, fim, pad - r)
        _box_row(ring_w, i - r, win, vw, fw, pad - r)
        # unwrap_accumulate with no bad pixels (filtered maps are valid by their window)
        om = out_mask[i]
        cnt = _unwrap_row(fre, fim, fw, nobad, alive[i], prev[i], accum[i], out_phase[i], om, thr, cmin)
        n_valid += cnt
        # noise_samples: (win + 2)^2 box of the unfiltered field against the filtered phasor
        if i >= R and i < h - R and (i - R) % stride == 0:
            lo = (i - R) % nring
            hi = (i + R) % nring
            for j in range(R, w - R, stride):
                if om[j] == 0:
                    continue
                br = np.float32(0.0)
                bi = np.float32(0.0)
                for q in range(pad + j - R, pad + j + R + 1):
                    br += vre[q] + ring_re[lo, q] + ring_re[hi, q]
                    bi += vim[q] + ring_im[lo, q] + ring_im[hi, q]
                fr = fre[j]
                fi = fim[j]
                dn = atan2_poly(fi * br - fr * bi, fr * br + fi * bi)
                s2 += dn * dn
                n_noise += 1
    return acc, sig[0], sig[1], sig[2], n_valid, s2, n_noise


def fused_box_map(frames, cos_d, msin_d, Xr, Yr, ref_ok, sat_level, dark_level, weight_power, signature, window,
                  alive, prev, accum, out_phase, out_mask, min_amp2, min_coherence, noise_stride):
    """One classic box-filtered map in one pass: difference, box filter, temporal unwrapping,
    speckle correlation and noise sums.

    The same result as :func:`phasor_difference`, three unnormalised ``window`` x ``window``
    ``cv2.boxFilter`` calls (``BORDER_CONSTANT``) of ``Cre``, ``Cim`` and the weights,
    :func:`unwrap_accumulate` without bad pixels (filtered maps are valid by their window) and
    :func:`noise_samples` with the ``window + 2`` box, to float32 rounding of the sums.

    Why fused: the chain is memory-bound. At 1280x1024 it moves about 120 MB of (H, W) planes
    per map (the difference writes four planes, each box filter reads one and writes one,
    the unwrapping reads four and updates four, the noise pass reads four again), of which
    about 47 MB are essential (the 5 MB of 8-bit frames, the reference phasor and validity,
    alive/prev/accum read and written, the phase and mask written). Here the complex
    difference and the weights live only in a ring of ``window + 2`` rows and their vertical
    sums (about 0.1 MB at 1280 px, in L2 cache); the box sums are direct (not running) sums,
    so they do not drift. Measured at 1280x1024 on the two-core development machine: about
    6 ms per map against about 8-9 ms for the chain.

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
    return _fused_box(frames, cos_d, msin_d, Xr, Yr, ref_ok, sat_level, dark_level, modes[wp], signature[0],
                      signature[1], window, alive, prev, accum, out_phase, out_mask, min_amp2, min_coherence, stride)
