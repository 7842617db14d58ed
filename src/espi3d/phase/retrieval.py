"""Phase retrieval: Eq. (1) of the paper and its N-step least-squares generalisation.

Frame ``h`` (1-based) of a state is ``I_h = A + B cos(phi + d_h)`` with
``d_h = (h - 1) * phase_step_rad`` (docs/experiment-format.md). Writing
``I_h = A + a cos d_h + b sin d_h`` with ``a = B cos phi`` and ``b = -B sin phi``, the least
squares fit of ``(A, a, b)`` to the N frames is linear in the frames, so the phasor
``z = a - i b = B exp(i phi)`` is a weighted sum of the frames with fixed weights
(:func:`step_weights`). For equally spaced steps over a full period the weights reduce to
``(2/N) cos d_h`` and ``-(2/N) sin d_h`` and ``phi = atan2(-sum I_h sin d_h, sum I_h cos d_h)``;
for N = 4 and ``phase_step_rad = -pi/2`` that is the paper's ``phi = -atan((I4 - I2)/(I1 - I3))``.

The phase *change* of a state against the reference is the argument of
``z_cur conj(z_ref)``: one arctangent per pixel instead of two, and no re-wrapping.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import kernels

__all__ = [
    "Retrieval",
    "step_weights",
    "retrieve",
    "retrieve_phase",
    "phase_difference",
    "complex_difference",
    "saturation_level",
]


@dataclass(frozen=True)
class Retrieval:
    """Result of :func:`retrieve` for one state; all arrays (H, W)."""

    phase_rad: np.ndarray  #: wrapped phase phi in (-pi, pi], float32
    amplitude: np.ndarray  #: fringe amplitude B, grey levels, float32
    mean_intensity: np.ndarray  #: mean intensity A, grey levels, float32
    modulation: np.ndarray  #: fringe contrast B / A (0 where A = 0), float32
    saturated: np.ndarray  #: any frame at the saturation level, bool
    underexposed: np.ndarray  #: mean intensity below the dark level, bool
    phasor_re: np.ndarray  #: B cos phi, float32
    phasor_im: np.ndarray  #: B sin phi, float32


def step_weights(n_steps: int, phase_step_rad: float, *, with_mean: bool = False):
    """Least-squares weights that turn N phase-stepped frames into the phasor ``B exp(i phi)``.

    Parameters
    ----------
    n_steps : int
        Frames per state, N >= 3.
    phase_step_rad : float
        Phase step between frames, rad (sign as in the experiment).

    Returns
    -------
    w_re, w_im : (N,) float32
        ``B cos phi = sum_h w_re[h] I_h`` and ``B sin phi = sum_h w_im[h] I_h``.
    w_mean : (N,) float32
        Only if ``with_mean``: ``A = sum_h w_mean[h] I_h``.

    Raises
    ------
    ValueError
        If N < 3 or the steps do not determine the phase (e.g. a step of 0 or pi).
    """
    n = int(n_steps)
    if n < 3:
        raise ValueError(f"phase retrieval needs at least 3 steps, got n_steps={n_steps}")
    d = np.arange(n) * float(phase_step_rad)
    basis = np.stack([np.ones(n), np.cos(d), np.sin(d)], axis=1)  # (N, 3)
    normal = basis.T @ basis
    if np.linalg.cond(normal) > 1e8:
        raise ValueError(
            f"phase_step_rad={phase_step_rad} with {n} steps does not determine the phase "
            "(the steps must not be multiples of pi)"
        )
    coef = np.linalg.solve(normal, basis.T)  # (3, N): rows give A, a, b
    w_re = coef[1]  # a = B cos phi
    w_im = -coef[2]  # -b = B sin phi
    # Exact zeros keep the integer arithmetic of the four-step case exact in float32.
    w_re = np.where(np.abs(w_re) < 1e-12, 0.0, w_re)
    w_im = np.where(np.abs(w_im) < 1e-12, 0.0, w_im)
    if with_mean:
        return w_re.astype(np.float32), w_im.astype(np.float32), coef[0].astype(np.float32)
    return w_re.astype(np.float32), w_im.astype(np.float32)


def saturation_level(dtype) -> float:
    """Grey level at which a frame of this dtype is saturated (max of the integer type)."""
    dt = np.dtype(dtype)
    if dt.kind in "ui":
        return float(np.iinfo(dt).max)
    return float("inf")


def _frames(frames: np.ndarray) -> np.ndarray:
    f = np.asarray(frames)
    if f.ndim != 3:
        raise ValueError(f"frames must have shape (N, H, W), got {f.shape}")
    if f.dtype not in (np.uint8, np.uint16, np.float32):
        f = f.astype(np.float32)
    return np.ascontiguousarray(f)


def retrieve(
    frames: np.ndarray,
    phase_step_rad: float,
    *,
    saturation: float | None = None,
    dark_level: float = 2.0,
) -> Retrieval:
    """Wrapped phase, modulation, mean intensity and exposure flags of one state.

    Parameters
    ----------
    frames : (N, H, W) array
        Phase-stepped frames, step ``h`` at index ``h - 1``.
    phase_step_rad : float
        Phase step between frames, rad.
    saturation : float, optional
        Saturation level; default the maximum of the integer dtype (no check for floats).
    dark_level : float
        Mean grey level below which a pixel is under-exposed.

    Returns
    -------
    Retrieval

    Examples
    --------
    >>> import numpy as np
    >>> phi = np.full((2, 3), 0.5)
    >>> d = -np.pi / 2 * np.arange(4)[:, None, None]
    >>> frames = (100 + 50 * np.cos(phi + d)).round().astype(np.uint8)
    >>> r = retrieve(frames, -np.pi / 2)
    >>> bool(np.allclose(r.phase_rad, 0.5, atol=0.02)), bool(np.allclose(r.modulation, 0.5, atol=0.02))
    (True, True)
    """
    f = _frames(frames)
    n, h, w = f.shape
    w_re, w_im, w_a = step_weights(n, phase_step_rad, with_mean=True)
    sat = saturation_level(f.dtype) if saturation is None else float(saturation)
    X = np.empty((h, w), np.float32)
    Y = np.empty((h, w), np.float32)
    A = np.empty((h, w), np.float32)
    flags = np.empty((h, w), np.uint8)
    kernels.state_phasor(f, w_re, w_im, w_a, sat, float(dark_level), X, Y, A, flags)
    phase = kernels.atan2_map(Y, X, np.empty((h, w), np.float32))
    amp = np.hypot(X, Y)
    with np.errstate(divide="ignore", invalid="ignore"):
        mod = np.where(A > 0, amp / A, 0.0).astype(np.float32)
    return Retrieval(
        phase_rad=phase,
        amplitude=amp,
        mean_intensity=A,
        modulation=np.clip(mod, 0.0, None, out=mod),
        saturated=(flags & 1).astype(bool),
        underexposed=(flags & 2).astype(bool),
        phasor_re=X,
        phasor_im=Y,
    )


def retrieve_phase(frames: np.ndarray, phase_step_rad: float) -> np.ndarray:
    """Wrapped phase (H, W) float32 in (-pi, pi] of one state (see :func:`retrieve`)."""
    return retrieve(frames, phase_step_rad).phase_rad


def complex_difference(
    frames: np.ndarray,
    reference: Retrieval,
    phase_step_rad: float,
    *,
    ref_valid: np.ndarray | None = None,
    saturation: float | None = None,
    dark_level: float = 2.0,
    weight_power: float = 1.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``c = z_cur conj(z_ref)``: the complex phase change of a state against a reference.

    Parameters
    ----------
    frames : (N, H, W) array
        Frames of the current state.
    reference : Retrieval
        The reference state (from :func:`retrieve`).
    phase_step_rad : float
    ref_valid : (H, W) bool, optional
        Pixels of the reference to use; default all that are neither saturated nor
        under-exposed.
    weight_power : float
        Return ``c`` rescaled to the amplitude ``|c| ** weight_power`` (the filter weight;
        1 = unchanged, 0 = unit phasor).

    Returns
    -------
    re, im : (H, W) float32
        ``|c| = B_cur B_ref`` (to the power ``weight_power``), ``arg c`` = wrapped phase change;
        0 where invalid.
    bad : (H, W) bool
        Invalid in the reference or saturated / under-exposed in the current state.
    """
    f = _frames(frames)
    n, h, w = f.shape
    w_re, w_im = step_weights(n, phase_step_rad)
    if ref_valid is None:
        ref_valid = ~(reference.saturated | reference.underexposed)
    sat = saturation_level(f.dtype) if saturation is None else float(saturation)
    re = np.empty((h, w), np.float32)
    im = np.empty((h, w), np.float32)
    bad = np.empty((h, w), np.uint8)
    kernels.phasor_difference(
        f, w_re, w_im, reference.phasor_re, reference.phasor_im,
        np.ascontiguousarray(ref_valid, dtype=np.uint8), sat, float(dark_level), re, im, bad, weight_power,
    )
    return re, im, bad.astype(bool)


def phase_difference(frames: np.ndarray, ref_frames: np.ndarray, phase_step_rad: float) -> np.ndarray:
    """Wrapped phase change (H, W) float32 of a state against a reference state, unfiltered.

    One arctangent per pixel: ``arg(z_cur conj(z_ref))``; NaN where either state is
    saturated or under-exposed.
    """
    ref = retrieve(ref_frames, phase_step_rad)
    re, im, bad = complex_difference(frames, ref, phase_step_rad)
    out = kernels.atan2_map(im, re, np.empty(re.shape, np.float32))
    out[bad] = np.nan
    return out
