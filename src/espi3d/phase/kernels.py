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


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _difference4(frames, cos_d, msin_d, Xr, Yr, ref_ok, sat_level, dark_level, Cre, Cim, bad, wmode, Wt, sig_ref, sig_mask):
    f0 = frames[0]
    f1 = frames[1]
    f2 = frames[2]
    f3 = frames[3]
    c0, c1, c2, c3 = cos_d[0], cos_d[1], cos_d[2], cos_d[3]
    s0, s1, s2, s3 = msin_d[0], msin_d[1], msin_d[2], msin_d[3]
    sat = np.float32(sat_level)
    dark = np.float32(dark_level) * np.float32(4)
    h, w = Xr.shape
    acc = 0.0
    srow = np.empty(w, np.float32)
    sig = np.zeros(3)
    for i in range(h):
        row = np.float32(0.0)
        a0 = f0[i]
        a1 = f1[i]
        a2 = f2[i]
        a3 = f3[i]
        xr_ = Xr[i]
        yr_ = Yr[i]
        ok_ = ref_ok[i]
        cr = Cre[i]
        ci = Cim[i]
        bd = bad[i]
        wr = Wt[i]
        for j in range(w):
            v0 = np.float32(a0[j])
            v1 = np.float32(a1[j])
            v2 = np.float32(a2[j])
            v3 = np.float32(a3[j])
            x = v0 * c0 + v1 * c1 + v2 * c2 + v3 * c3
            y = v0 * s0 + v1 * s1 + v2 * s2 + v3 * s3
            s = v0 + v1 + v2 + v3
            srow[j] = s
            mx = max(max(v0, v1), max(v2, v3))
            xr = xr_[j]
            yr = yr_[j]
            re = x * xr + y * yr
            im = y * xr - x * yr
            ok = (ok_[j] != 0) & (mx < sat) & (s >= dark)
            t = math.sqrt(re * re + im * im)
            sc = _weight(t, wmode)
            cr[j] = re * sc if ok else np.float32(0.0)
            ci[j] = im * sc if ok else np.float32(0.0)
            bd[j] = np.uint8(0) if ok else np.uint8(1)
            wt = t * sc if ok else np.float32(0.0)
            wr[j] = wt
            row += wt
        acc += row
        if i % 4 == 0:
            _signature_row(srow, sig_ref[i // 4], sig_mask[i // 4], sig)
    return acc, sig[0], sig[1], sig[2]


@nb.njit(cache=True, nogil=True, fastmath=_FM)
def _difference_n(frames, cos_d, msin_d, Xr, Yr, ref_ok, sat_level, dark_level, Cre, Cim, bad, wmode, Wt, sig_ref, sig_mask):
    n, h, w = frames.shape
    sat = np.float32(sat_level)
    dark = np.float32(dark_level) * np.float32(n)
    x = np.empty(w, np.float32)
    y = np.empty(w, np.float32)
    s = np.empty(w, np.float32)
    mx = np.empty(w, np.float32)
    sig = np.zeros(3)
    acc = 0.0
    for i in range(h):
        for j in range(w):
            x[j] = np.float32(0.0)
            y[j] = np.float32(0.0)
            s[j] = np.float32(0.0)
            mx[j] = np.float32(0.0)
        for k in range(n):
            a = frames[k, i]
            c = cos_d[k]
            sn = msin_d[k]
            for j in range(w):
                v = np.float32(a[j])
                x[j] += v * c
                y[j] += v * sn
                s[j] += v
                mx[j] = max(mx[j], v)
        row = np.float32(0.0)
        xr_ = Xr[i]
        yr_ = Yr[i]
        ok_ = ref_ok[i]
        cr = Cre[i]
        ci = Cim[i]
        bd = bad[i]
        wr = Wt[i]
        for j in range(w):
            xr = xr_[j]
            yr = yr_[j]
            re = x[j] * xr + y[j] * yr
            im = y[j] * xr - x[j] * yr
            ok = (ok_[j] != 0) & (mx[j] < sat) & (s[j] >= dark)
            t = math.sqrt(re * re + im * im)
            sc = _weight(t, wmode)
            cr[j] = re * sc if ok else np.float32(0.0)
            ci[j] = im * sc if ok else np.float32(0.0)
            bd[j] = np.uint8(0) if ok else np.uint8(1)
            wt = t * sc if ok else np.float32(0.0)
            wr[j] = wt
            row += wt
        acc += row
        if i % 4 == 0:
            _signature_row(s, sig_ref[i // 4], sig_mask[i // 4], sig)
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
    if frames.shape[0] == 4:
        return _difference4(*args)
    return _difference_n(*args)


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
    nan = np.float32(np.nan)
    thr = np.float32(min_amp2)
    cmin = np.float32(min_coherence)
    n_valid = 0
    for i in range(h):
        cnt = 0
        fre = Fre[i]
        fim = Fim[i]
        bd = bad[i]
        al = alive[i]
        pv = prev[i]
        ac = accum[i]
        op = out_phase[i]
        om = out_mask[i]
        fw = Fw[i]
        for j in range(w):
            re = fre[j]
            im = fim[j]
            a2 = re * re + im * im
            coh_ok = a2 >= (cmin * fw[j]) * (cmin * fw[j])
            live = (al[j] != 0) & coh_ok
            al[j] = np.uint8(1) if live else np.uint8(0)
            ok = live & (bd[j] == 0) & (a2 > thr)
            d = atan2_poly(im, re)
            p = pv[j]
            inc = d - p
            inc = inc - _TWO_PI if inc > _PI else inc
            inc = inc + _TWO_PI if inc < -_PI else inc
            a = ac[j]
            u = a + inc
            ac[j] = u if ok else a
            pv[j] = d if ok else p
            op[j] = u if ok else nan
            om[j] = np.uint8(1) if ok else np.uint8(0)
            cnt += 1 if ok else 0
        n_valid += cnt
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
