"""Synthetic ESPI speckle frames from a known phase change (tests, benchmarks, examples).

The object beam is a fully developed speckle field (circular complex Gaussian, low-passed to
the speckle size); the smooth reference beam adds to it, so frame ``h`` of state ``s`` is

    I = I_r + I_o + 2 sqrt(I_r I_o) cos(theta + dphi_s + d_h)

with ``theta`` the random speckle phase, ``dphi_s`` the phase change of the state (the truth)
and ``d_h = (h - 1) * phase_step_rad`` (docs/experiment-format.md), plus Gaussian camera noise
and 8-bit quantisation with saturation. Decorrelation mixes a fresh speckle field into the
object field, state by state.
"""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["SpeckleSimulator", "speckle_field"]


def speckle_field(shape, speckle_px: float, rng: np.random.Generator) -> np.ndarray:
    """Complex speckle field (H, W) complex64 with unit mean intensity and ``speckle_px`` grain."""
    h, w = shape
    re = rng.standard_normal((h, w), dtype=np.float32)
    im = rng.standard_normal((h, w), dtype=np.float32)
    if speckle_px > 0:
        k = int(2 * round(3 * speckle_px) + 1)
        re = cv2.GaussianBlur(re, (k, k), speckle_px / 2)
        im = cv2.GaussianBlur(im, (k, k), speckle_px / 2)
    z = re + 1j * im
    z /= np.sqrt(np.mean(np.abs(z) ** 2))
    return z.astype(np.complex64)


class SpeckleSimulator:
    """Generate the frames of one camera state by state.

    Parameters
    ----------
    shape : (H, W)
    n_steps : int
        Frames per state.
    phase_step_rad : float
    speckle_px : float
        Speckle grain, px.
    reference_grey, object_grey : float
        Mean intensity of the reference beam and of the object speckle, grey levels.
    noise_grey : float
        Camera noise standard deviation, grey levels.
    object_mask : (H, W) bool, optional
        Where the object is; outside it there is no object light (no fringes).
    seed : int
    """

    def __init__(
        self,
        shape=(256, 320),
        *,
        n_steps: int = 4,
        phase_step_rad: float = -np.pi / 2,
        speckle_px: float = 2.0,
        reference_grey: float = 40.0,
        object_grey: float = 25.0,
        noise_grey: float = 1.5,
        object_mask: np.ndarray | None = None,
        dtype=np.uint8,
        seed: int = 0,
    ):
        self.shape = tuple(shape)
        self.n_steps = int(n_steps)
        self.phase_step_rad = float(phase_step_rad)
        self.noise_grey = float(noise_grey)
        self.reference_grey = float(reference_grey)
        self.object_grey = float(object_grey)
        self.rng = np.random.default_rng(seed)
        self.speckle_px = float(speckle_px)
        self.field = speckle_field(self.shape, speckle_px, self.rng)
        self.object_mask = None if object_mask is None else np.asarray(object_mask, bool)
        self.dtype = np.dtype(dtype)

    def decorrelate(self, rho: float) -> None:
        """Replace the object speckle by ``sqrt(rho) old + sqrt(1 - rho) new`` (correlation rho)."""
        new = speckle_field(self.shape, self.speckle_px, self.rng)
        self.field = (np.sqrt(rho) * self.field + np.sqrt(1 - rho) * new).astype(np.complex64)

    def frames(self, dphi: np.ndarray, *, phase_offsets=None) -> np.ndarray:
        """Frames (N, H, W) of a state with phase change ``dphi`` (H, W), rad.

        ``phase_offsets`` (N,) optionally adds a different phase change to each frame
        (deformation during the state: the phase at the time of each frame).
        """
        io = self.object_grey * np.abs(self.field) ** 2
        if self.object_mask is not None:
            io = np.where(self.object_mask, io, 0)
        ir = self.reference_grey
        a = (ir + io).astype(np.float32)
        b = (2 * np.sqrt(ir * io)).astype(np.float32)
        theta = np.angle(self.field).astype(np.float32)
        base = theta + np.asarray(dphi, np.float32)
        maxv = np.iinfo(self.dtype).max if self.dtype.kind in "ui" else np.inf
        out = np.empty((self.n_steps,) + self.shape, self.dtype)
        for h in range(self.n_steps):
            ph = base + np.float32(h * self.phase_step_rad)
            if phase_offsets is not None:
                ph = ph + np.float32(phase_offsets[h])
            i = a + b * np.cos(ph)
            if self.noise_grey > 0:
                i += self.rng.standard_normal(self.shape, dtype=np.float32) * np.float32(self.noise_grey)
            out[h] = np.clip(np.rint(i), 0, maxv)
        return out

    def stack(self, dphi_states: np.ndarray, *, decorrelation=None) -> np.ndarray:
        """Frames (S, N, H, W) for the phase changes (S, H, W); ``decorrelation[s]`` = rho before state s."""
        s_n = len(dphi_states)
        out = np.empty((s_n, self.n_steps) + self.shape, self.dtype)
        for s in range(s_n):
            if decorrelation is not None and s > 0 and decorrelation[s] < 1:
                self.decorrelate(float(decorrelation[s]))
            out[s] = self.frames(dphi_states[s])
        return out
