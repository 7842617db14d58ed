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
