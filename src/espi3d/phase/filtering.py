"""Speckle-noise filtering that respects the wrap, and the residual phase noise it leaves.

The phase is never filtered directly (averaging across a 2-pi jump destroys the fringe).
The complex phase difference ``c = z_cur conj(z_ref)`` (or the phasor ``exp(i phi)`` of a
wrapped map, the sin/cos filter) is filtered instead and the phase is its argument. Filtering
``c`` with its amplitude ``B_cur B_ref`` weights every speckle by its fringe amplitude, which
is the maximum-likelihood average of speckle phases; dark speckles, whose phase is noise,
count little, and masked pixels (``c = 0``) not at all.

Options: a box window (``cv2.boxFilter``, cost independent of the window), a Gaussian window,
repeated passes (a box applied twice is a triangle, three times near-Gaussian), and windowed
Fourier filtering (WFF, Kemao 2004/2007) for heavy noise or dense fringes.

References
----------
.. [1] Q. Kemao, "Windowed Fourier transform for fringe pattern analysis", Appl. Opt. 43,
   2695-2702 (2004); "Two-dimensional windowed Fourier transform for fringe pattern
   analysis: principles, applications and implementations", Opt. Lasers Eng. 45, 304-317 (2007).
.. [2] H. A. Aebischer, S. Waldner, "A simple and effective method for filtering speckle-
   interferometric phase fringe patterns", Opt. Commun. 162, 205-210 (1999).
.. [3] Q. Yu, X. Sun, X. Liu, Z. Qiu, "Spin filtering with curve windows for interferometric
   fringe patterns", Appl. Opt. 41, 2650-2654 (2002).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

__all__ = [
    "FILTER_METHODS",
    "filter_phasor",
    "filter_phase",
    "wff_filter",
    "estimate_noise",
    "noise_from_sums",
    "window_choice_cosines",
    "spin_correction",
]

FILTER_METHODS = ("none", "box", "gauss", "wff")


def _check_method(method: str) -> None:
    if method not in FILTER_METHODS:
        raise ValueError(f"filter method {method!r} is not one of {FILTER_METHODS}")


def filter_phasor(
    re: np.ndarray,
    im: np.ndarray,
    *,
    method: str = "box",
    window: int = 5,
    passes: int = 1,
    wff_threshold: float = 3.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Filter a complex field given as real and imaginary parts.

    Parameters
    ----------
    re, im : (H, W) float32
        The field (0 at masked pixels, so they carry no weight).
    method : {'none', 'box', 'gauss', 'wff'}
        Window shape; 'wff' is windowed Fourier filtering (``window`` = block size, >= 8).
    window : int
        Window side, px (odd for box/gauss).
    passes : int
        Number of times the filter is applied (box/gauss).
    wff_threshold : float
        WFF coefficient threshold in units of the block's noise level (Kemao's 3-sigma rule).

    Returns
    -------
    re, im : (H, W) float32
        Filtered field; only its argument and relative amplitude matter (box sums are not
        normalised).
    """
    _check_method(method)
    if window < 1 or passes < 1:
        raise ValueError(f"window and passes must be >= 1, got window={window}, passes={passes}")
    if method == "none" or (window == 1 and method in ("box", "gauss")):
        return re, im
    if method == "wff":
        return wff_filter(re, im, block=max(int(window), 8), threshold=wff_threshold)
    k = (int(window), int(window))
    for _ in range(int(passes)):
        if method == "box":
            # Zero border = no data outside the image, consistent with zero-weight masked pixels.
            re = cv2.boxFilter(re, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
            im = cv2.boxFilter(im, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
        else:
            sigma = window / 4.0  # +-2 sigma inside the window
            re = cv2.GaussianBlur(re, k, sigma, borderType=cv2.BORDER_CONSTANT)
            im = cv2.GaussianBlur(im, k, sigma, borderType=cv2.BORDER_CONSTANT)
    return re, im


def filter_phase(
    wrapped: np.ndarray,
    *,
    weights: np.ndarray | None = None,
    mask: np.ndarray | None = None,
    method: str = "box",
    window: int = 5,
    passes: int = 1,
) -> np.ndarray:
    """Sin/cos filter of a wrapped phase map.

    Parameters
    ----------
    wrapped : (H, W) array
        Wrapped phase, rad (NaN = invalid).
    weights : (H, W) array, optional
        Per-pixel weight (e.g. the modulation); default 1.
    mask : (H, W) bool, optional
        Valid pixels; invalid ones get no weight and come out NaN.
    method, window, passes
        As in :func:`filter_phasor`.

    Returns
    -------
    (H, W) float32
        Filtered wrapped phase in (-pi, pi], NaN where invalid.

    Examples
    --------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> truth = np.linspace(-12, 12, 64)[None, :] * np.ones((64, 1))
    >>> noisy = np.angle(np.exp(1j * (truth + rng.normal(0, 0.5, truth.shape))))
    >>> out = filter_phase(noisy, window=5)
    >>> err = np.angle(np.exp(1j * (out - truth)))[4:-4, 4:-4]
    >>> bool(err.std() < 0.2)
    True
    """
    w = np.asarray(wrapped, dtype=np.float32)
    valid = np.isfinite(w)
    if mask is not None:
        valid &= np.asarray(mask, dtype=bool)
    amp = np.ones_like(w) if weights is None else np.asarray(weights, dtype=np.float32)
    amp = np.where(valid, amp, 0.0).astype(np.float32)
    ws = np.where(valid, w, 0.0)
    re = (amp * np.cos(ws)).astype(np.float32)
    im = (amp * np.sin(ws)).astype(np.float32)
    fr, fi = filter_phasor(re, im, method=method, window=window, passes=passes)
    out = np.arctan2(fi, fr).astype(np.float32)
    out[~valid] = np.nan
    return out


def wff_filter(
    re: np.ndarray,
    im: np.ndarray,
    *,
    block: int = 32,
    step: int | None = None,
    threshold: float = 3.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Windowed Fourier filtering (WFF) of a complex fringe field.

    The field ``f = c`` (amplitude-weighted, 0 where masked) is cut into overlapping Gaussian-
    windowed blocks; in each block's spectrum the coefficients below ``threshold`` times the
    block's worst-case noise level ``sqrt(sum g^2 |f|^2)`` are set to zero (a fringe of the
    block concentrates ``sum g`` into a few coefficients, noise spreads evenly), and the blocks
    are overlap-added with the window (a discrete form of Kemao's WFF).

    Parameters
    ----------
    re, im : (H, W) float32
        Complex field.
    block : int
        Block side, px.
    step : int, optional
        Block spacing, px (default ``block // 4``).
    threshold : float
        Threshold in units of the noise level.

    Returns
    -------
    re, im : (H, W) float32
        Filtered field.
    """
    block = int(block)
    step = int(step or max(block // 4, 1))
    c = np.asarray(re, np.float64) + 1j * np.asarray(im, np.float64)
    mag = np.abs(c)
    # Amplitude-weighted like the box filter (dark speckles, whose phase is noise, count
    # little), scaled to unit RMS.
    f = c / max(float(np.sqrt(np.mean(mag**2))), 1e-30)
    h, w = f.shape
    # Pad so that every pixel is covered by the same number of blocks.
    pad = block
    ph = (h + 2 * pad - block) // step * step + block
    pw = (w + 2 * pad - block) // step * step + block
    fp = np.zeros((ph, pw), complex)
    fp[pad:pad + h, pad:pad + w] = f
    t = (np.arange(block) - (block - 1) / 2) / (block / 4.0)
    g1 = np.exp(-0.5 * t * t)
    g = np.outer(g1, g1)
    out = np.zeros((ph, pw), complex)
    norm = np.zeros((ph, pw))
    cols = np.arange(0, pw - block + 1, step)
    for r0 in range(0, ph - block + 1, step):
        strip = fp[r0:r0 + block]
        blocks = np.stack([strip[:, c0:c0 + block] for c0 in cols])  # (B, block, block)
        spec = np.fft.fft2(blocks * g)
        level = np.sqrt(np.sum((g * g)[None] * np.abs(blocks) ** 2, axis=(1, 2)))
        spec[np.abs(spec) < threshold * level[:, None, None]] = 0
        back = np.fft.ifft2(spec) * g
        for b, c0 in enumerate(cols):
            out[r0:r0 + block, c0:c0 + block] += back[b]
            norm[r0:r0 + block, c0:c0 + block] += g * g
    res = out[pad:pad + h, pad:pad + w] / np.maximum(norm[pad:pad + h, pad:pad + w], 1e-12)
    return res.real.astype(np.float32), res.imag.astype(np.float32)


def estimate_noise(
    re: np.ndarray,
    im: np.ndarray,
    filtered_re: np.ndarray,
    filtered_im: np.ndarray,
    valid: np.ndarray,
    *,
    window: int,
    method: str = "box",
    stride: int = 4,
    big: int | None = None,
    var_scale: np.ndarray | None = None,
) -> float:
    """Residual phase-noise standard deviation of a filtered phase map, rad.

    The filtered phase ``phi_w`` (window ``w``) is compared with the same field filtered by a
    larger box ``W = w + 2`` (``phi_W``). For noise that is uncorrelated beyond the speckle size
    and windows larger than a speckle, the error of ``phi_W`` is the projection of that of
    ``phi_w``: ``var(phi_w - phi_W) = var(phi_w) - var(phi_W) = var(phi_w) (1 - w^2 / W^2)``,
    which gives ``var(phi_w)`` from the data alone. Unfiltered maps (``w = 1``) use ``W = 7``
    and neglect ``var(phi_W)`` (the speckle area over 49; an underestimate of a few percent for
    2-3 px speckles). Dense fringes bias it upwards: a larger ``W`` smooths the fringe itself,
    which is why ``W`` is only ``w + 2`` (on speckle frames within 20 % of the true error up to
    fringes of 10 px period, ``tests/phase``).

    Parameters
    ----------
    re, im : (H, W) float32
        Unfiltered complex difference (0 at masked pixels).
    filtered_re, filtered_im : (H, W) float32
        The field filtered with the stage's filter.
    valid : (H, W) bool or uint8
        Pixels to evaluate.
    window : int
        The stage's filter window, px (1 = unfiltered).
    stride : int
        Evaluate every ``stride``-th row and column (the estimate needs ~1e4 pixels, not 1e6).
    var_scale : (H, W) float32, optional
        Per-pixel noise variance over that of the window (pixels that took a smaller box,
        :func:`espi3d.phase.kernels.select_window`); default 1.

    Returns
    -------
    float
        Estimated standard deviation of the filtered phase, rad (NaN if no valid pixel).
    """
    big = _noise_box(window, method, big)
    from .kernels import noise_samples

    s2, n = noise_samples(
        np.ascontiguousarray(re, np.float32), np.ascontiguousarray(im, np.float32),
        np.ascontiguousarray(filtered_re, np.float32), np.ascontiguousarray(filtered_im, np.float32),
        np.ascontiguousarray(valid, np.uint8), big, int(stride),
        None if var_scale is None else np.ascontiguousarray(var_scale, np.float32),
    )
    return noise_from_sums(s2, n, window=window, method=method, big=big)


def _noise_box(window: int, method: str, big: int | None = None) -> int:
    """Side of the larger box of the noise estimate, px."""
    w_eff = 1 if method == "none" else int(window)
    return int(big) if big else (w_eff + 2 if w_eff > 1 else 7)


def noise_from_sums(sum_d2: float, n: int, *, window: int, method: str = "box", big: int | None = None) -> float:
    """Finish :func:`estimate_noise` from its sample sums.

    Parameters
    ----------
    sum_d2 : float
        Sum of the squared wrapped differences ``phi_w - phi_W`` over the samples, rad^2
        (:func:`espi3d.phase.kernels.noise_samples`, or the fused kernel
        :func:`espi3d.phase.kernels.fused_box_map`).
    n : int
        Number of samples.
    window, method, big
        As in :func:`estimate_noise`.

    Returns
    -------
    float
        Estimated standard deviation of the filtered phase, rad (NaN if ``n == 0``).
    """
    if n == 0:
        return float("nan")
    w_eff = 1 if method == "none" else int(window)
    big = _noise_box(window, method, big)
    var = sum_d2 / n
    if w_eff > 1:
        if method == "gauss":
            # Gaussian with sigma = w/4 has the noise-equivalent area of a box of side w*sqrt(pi)/2.
            ratio = (w_eff * math.sqrt(math.pi) / 2) ** 2 / big**2
        else:
            ratio = w_eff**2 / big**2
        var /= 1.0 - ratio
    return math.sqrt(var)


def window_choice_cosines(window: int, sigma_rad: float, limit: float) -> tuple[float, float]:
    """Limits of the per-pixel window choice (:func:`espi3d.phase.kernels.select_window`).

    A box of side ``w`` averages the fringe as well as the noise: on a phase with curvature
    ``phi''`` its estimate is biased by about ``phi'' (w^2 - 1) / 24`` per axis, which on the
    rig's limbal ring (a displacement ridge 0.3 mm wide) reaches 0.2 rad against 0.045 rad of
    noise. The choice compares nested boxes, ``w`` with ``w - 2`` and ``w - 2`` with
    ``w - 4``, through the phase of their difference averaged over
    :data:`~espi3d.phase.kernels.CHOICE_SIDE` px. The first limit is ``limit * sigma_w``;
    the second is scaled by the ratio of the two differences' noise-only standard deviations,
    ``sigma_w sqrt((w / (w - 2))^2 - 1)`` and ``sigma_{w-2} sqrt(((w - 2) / (w - 4))^2 - 1)``
    with ``sigma_{w-2} = sigma_w w / (w - 2)`` (the projection argument of
    :func:`estimate_noise`; 1.9 for ``w = 7``).

    Measured with the default 7 px box, ``limit = 0.5``, RMS error against the rig's truth
    phase on valid pixels (``/tmp`` runs of 2026-12-14): default cornea, camera 1, states
    10/30/50: 0.042/0.069/0.083 rad with the box alone, 0.030/0.052/0.065 with the choice;
    a noisy synthetic test (``tests/phase``, speckle decorrelating 5 % a state), states 3/6/8:
    0.0135/0.117/0.160 alone, 0.0128/0.118/0.162 with it. Without the averaging (each pixel's
    own difference) the noisy test got 30 % worse.

    Parameters
    ----------
    window : int
        The stage's box side ``w``, px (odd).
    sigma_rad : float
        Phase noise of the ``w`` map, rad (the stage passes the previous map's estimate).
    limit : float
        First limit in units of ``sigma_rad``; <= 0 switches the choice off.

    Returns
    -------
    (cos_a, cos_b) : floats
        Cosines of the two limits; -2 where a level is off (no noise estimate yet,
        ``limit <= 0``, a box under 3 px, or a limit of pi or more).
    """
    w = int(window)
    off = (-2.0, -2.0)
    if limit <= 0 or not (sigma_rad > 0) or not math.isfinite(sigma_rad) or w < 5:
        return off
    lim_a = limit * sigma_rad
    if lim_a >= math.pi:
        return off
    ca = math.cos(lim_a)
    cb = -2.0
    if w >= 7:
        d_a = math.sqrt((w / (w - 2)) ** 2 - 1.0)
        d_b = (w / (w - 2)) * math.sqrt(((w - 2) / (w - 4)) ** 2 - 1.0)
        lim_b = lim_a * d_b / d_a
        cb = math.cos(lim_b) if lim_b < math.pi else -2.0
    return (ca, cb)


SPIN_LENGTH = 11
"""Length of the oriented window along the fringe, px (:func:`spin_correction`)."""
SPIN_WIDTH = 3
"""Width of the oriented window across the fringe, px."""
SPIN_ORIENTATIONS = 8
"""Orientations of the window (22.5 deg apart)."""
SPIN_MIN_GRADIENT = 0.05
"""Fringe density (rad/px of the smoothed phase gradient) above which the oriented window is
used; below it the fringe has no reliable direction and the box is kept."""


def _line_window(length: int, width: int, angle: float) -> np.ndarray:
    """0/1 kernel: the pixels within ``length`` along ``angle`` and ``width`` across, px."""
    n = length + 2
    n += 1 - n % 2
    c = (n - 1) / 2
    yy, xx = np.mgrid[:n, :n] - c
    along = xx * math.cos(angle) + yy * math.sin(angle)
    across = -xx * math.sin(angle) + yy * math.cos(angle)
    return ((np.abs(along) <= length / 2) & (np.abs(across) <= width / 2)).astype(np.float32)


def spin_correction(
    re: np.ndarray,
    im: np.ndarray,
    filtered_re: np.ndarray,
    filtered_im: np.ndarray,
    valid: np.ndarray,
    *,
    window: int,
    corr: np.ndarray | None = None,
    var_scale: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Phase of a window oriented along the local fringe, as a correction to the box's phase.

    Spin filtering (after Yu et al. [3]_): the phase is constant along a fringe, so a window
    long along the fringe and narrow across it averages as many speckles as the box without
    averaging across the fringe, where the box's bias on a curved fringe comes from. The local
    fringe direction is the direction of the box-filtered phase gradient (wrapped central
    differences, doubled-angle averaged over the box so that opposite gradients agree); the
    window (:data:`SPIN_LENGTH` x :data:`SPIN_WIDTH` px, :data:`SPIN_ORIENTATIONS`
    orientations) is used where that gradient exceeds :data:`SPIN_MIN_GRADIENT`. Measured on
    the default cornea (camera 3, state 45, against the rig's truth phase): RMS 0.086 rad with
    the 7 px box, 0.065 with the window choice (:func:`espi3d.phase.kernels.select_window`),
    0.054 with this; on the limbal ring 0.31 -> 0.18 -> 0.12 rad.

    Computed with ``cv2.filter2D`` (one pass per orientation and part) over the box around the
    ``valid`` pixels, which is why it is an option of the stage and not part of its fused
    kernel (about 10x the cost of the box over that region).

    Parameters
    ----------
    re, im : (H, W) float32
        Unfiltered complex difference (0 at masked pixels).
    filtered_re, filtered_im : (H, W) float32
        The box-filtered field (side ``window``).
    valid : (H, W) bool or uint8
        Pixels to correct (others get 0).
    window : int
        Side of the box, px.
    corr, var_scale : (H, W) float32, out, optional

    Returns
    -------
    corr : (H, W) float32
        Phase of the oriented sum minus that of the box, wrapped, rad (0 where not used).
    var_scale : (H, W) float32
        Noise variance of the oriented window over the box's (``window^2`` over its pixel
        count), 1 where not used (:func:`estimate_noise`).
    """
    h, w = re.shape
    corr = np.zeros((h, w), np.float32) if corr is None else corr
    var_scale = np.ones((h, w), np.float32) if var_scale is None else var_scale
    corr[...] = 0
    var_scale[...] = 1
    from .kernels import mask_bounds

    v = np.asarray(valid) != 0
    r0, r1, c0, c1 = mask_bounds(v)
    if r1 == 0:
        return corr, var_scale
    m = SPIN_LENGTH // 2 + int(window) + 2
    r0, r1 = max(r0 - m, 0), min(r1 + m, h)
    c0, c1 = max(c0 - m, 0), min(c1 + m, w)
    cr = np.ascontiguousarray(re[r0:r1, c0:c1], np.float32)
    ci = np.ascontiguousarray(im[r0:r1, c0:c1], np.float32)
    F = filtered_re[r0:r1, c0:c1].astype(np.complex64) + 1j * filtered_im[r0:r1, c0:c1].astype(np.complex64)
    z = F / np.maximum(np.abs(F), 1e-30)
    gx = np.zeros(z.shape, np.float32)
    gy = np.zeros(z.shape, np.float32)
    gx[:, 1:-1] = np.angle(z[:, 2:] * np.conj(z[:, :-2])) / 2
    gy[1:-1, :] = np.angle(z[2:, :] * np.conj(z[:-2, :])) / 2
    g2 = (gx + 1j * gy) ** 2 / np.maximum(np.hypot(gx, gy), 1e-30)  # |g| exp(2i theta)
    k = (int(window), int(window))
    dre = cv2.boxFilter(g2.real.astype(np.float32), -1, k, borderType=cv2.BORDER_CONSTANT)
    dim = cv2.boxFilter(g2.imag.astype(np.float32), -1, k, borderType=cv2.BORDER_CONSTANT)
    grad = np.hypot(dre, dim)
    theta = np.arctan2(dim, dre) / 2  # gradient direction, mod pi
    q = np.round(np.mod(theta, np.pi) / (np.pi / SPIN_ORIENTATIONS)).astype(np.int64) % SPIN_ORIENTATIONS
    use = (grad > SPIN_MIN_GRADIENT) & v[r0:r1, c0:c1]
    cc = np.zeros(z.shape, np.float32)
    vs = np.ones(z.shape, np.float32)
    for o in range(SPIN_ORIENTATIONS):
        sel = use & (q == o)
        if not sel.any():
            continue
        kern = _line_window(SPIN_LENGTH, SPIN_WIDTH, o * np.pi / SPIN_ORIENTATIONS + np.pi / 2)
        sr = cv2.filter2D(cr, -1, kern, borderType=cv2.BORDER_CONSTANT)
        si = cv2.filter2D(ci, -1, kern, borderType=cv2.BORDER_CONSTANT)
        d = np.angle((sr + 1j * si) * np.conj(F))
        cc[sel] = d[sel]
        vs[sel] = float(window) ** 2 / float(kern.sum())
    corr[r0:r1, c0:c1] = cc
    var_scale[r0:r1, c0:c1] = vs
    return corr, var_scale
