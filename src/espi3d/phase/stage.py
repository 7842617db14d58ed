"""The phase stage, Eq. (1) and unwrapping: speckle frames of every camera -> ``results/phase/<camera>.h5``.

Per camera (:class:`CameraRun`), the states are streamed in chunks: for each state (or, in
``sliding`` mode, each frame) one pass forms the complex phase change against the reference
(:func:`~espi3d.phase.kernels.phasor_difference`), a wrap-respecting filter smooths it, and one
more pass takes its argument, unwraps it in time and writes the mask
(:func:`~espi3d.phase.kernels.unwrap_accumulate`). With a single box filter and temporal
unwrapping all of it is one pass over the rows (:func:`~espi3d.phase.kernels.fused_box_map`, no
full-size intermediate maps). The maps go to the file from a writer thread, by direct I/O where
the file system allows it (:mod:`~espi3d.phase.mapstore`), while the next maps are computed.
Memory holds one chunk of frames, four maps in the writer's buffers and a few (H, W) maps,
whatever the number of states.

Where the box smooths the fringe itself (a displacement feature narrower than a few windows,
e.g. the limbal ring of a cornea), the phase of a pixel is taken from another window, as a
correction to the box's phase, so the unwrapping still follows the box and the correction can
never slip a later map by 2 pi: ``spin`` (the default, an 11 x 3 px window along the fringe,
:func:`~espi3d.phase.filtering.spin_correction`) or ``window_choice`` (a smaller box,
:func:`~espi3d.phase.kernels.select_window`, inside the fused kernel: the real-time
configuration, ``spin=False``). Their accuracy and cost are in docs/measurements.md.

When the speckle correlation with the reference (``correlation``) drops under
``PhaseConfig.refresh_correlation`` times its value for the first state after the reference,
the reference is refreshed: the previous state becomes the new reference and the increments
are chained from it (the unwrapped phase continues; the state is recorded in
``refresh_states``).

Sliding mode (``mode='sliding'``): map ``j`` is the N-frame window ``j .. j+N-1`` (frames counted
state-major, the phase steps cycling), so a test gives ``S*N - N + 1`` maps, each the phase change
at its window's centre time against the first window. Sliding runs are not checkpointed: an
interrupted one restarts.

The output schema is in docs/results-format.md. A file is written under the partial name
``.<camera>.h5.part`` with a checkpoint ``.<camera>.resume.npz`` every ``checkpoint_states`` maps;
an interrupted run resumes from the last checkpoint, and a finished file is renamed into place
atomically.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from ..errors import StageError
from ..faults import require_space
from ..experiment import toml_before_region
from ..io import ensure_results_dir
from ..records import recorded
from . import kernels, mapstore
from .filtering import (FILTER_METHODS, estimate_noise, filter_phasor, noise_from_sums, spin_correction,
                        window_choice_cosines)
from .retrieval import saturation_level, step_weights
from .unwrap import SPATIAL_METHODS, unwrap_spatial

log = logging.getLogger(__name__)

__all__ = ["PhaseConfig", "run_phase", "phase_camera", "MODES", "UNWRAP_METHODS"]

MODES = ("classic", "sliding")
_RUN_ONLY_OPTIONS = ("workers", "chunk_states", "checkpoint_states")
"""PhaseConfig fields that change how a run goes, not its results (left out of
:meth:`PhaseConfig.result_json`)."""
UNWRAP_METHODS = ("temporal",) + SPATIAL_METHODS
_CORR_WINDOW = 5


@dataclass(frozen=True)
class PhaseConfig:
    """Options of the phase stage (defaults suit the paper's rig: 4 steps, 8-bit, 1280x1024)."""

    mode: str = "classic"
    """'classic': one map per state (N frames); 'sliding': one map per frame (N-frame window)."""
    filter: str = "box"
    """Wrap-respecting filter of the complex phase change: 'none', 'box', 'gauss' or 'wff'."""
    window: int = 7
    """Filter window side, px (WFF: block side); the choice is measured in docs/measurements.md.
    Fringes denser than the window resolves are dropped by the coherence test, not wrapped."""
    passes: int = 1
    """Repetitions of the box/gauss filter (2 = triangle window, 3 ~ Gaussian)."""
    spin: bool = True
    """Single box filter: where the fringes have a direction (smoothed phase gradient above
    0.05 rad/px), take the phase of an 11 x 3 px window oriented along them instead
    (:func:`~espi3d.phase.filtering.spin_correction`, spin filtering): most accurate on sharp
    features, at about 4x the stage's time (not fused; docs/measurements.md). Replaces the window
    choice; ignored for the other filters. False = the real-time configuration."""
    window_choice: float = 0.5
    """Single box filter: where the phase of the ``window`` box and of the ``window - 2`` box,
    their difference averaged over 9 px, differ by more than this many noise standard
    deviations of the map, the window smooths the fringe itself (a sharp displacement
    feature) and the smaller box is used, and so on down to ``window - 4``
    (:func:`~espi3d.phase.kernels.select_window`,
    :func:`~espi3d.phase.filtering.window_choice_cosines`; the noise is the previous map's
    estimate). 0 = always ``window``."""
    wff_threshold: float = 3.0
    """WFF coefficient threshold, in units of the block's noise level."""
    weight_power: float = 0.25
    """Filter weight of a pixel = |c| ** weight_power, |c| = B_cur B_ref (1: amplitude-weighted,
    best against camera noise; 0: unit phasor, unbiased on steep fringes; 0.25 balances both)."""
    unwrap: str = "temporal"
    """'temporal' (along the states, with reference refresh) or spatial per map: 'quality', 'wls'."""
    min_modulation: float = 0.15
    """Reference pixels with fringe contrast B/A below this are invalid (camera noise alone
    gives B/A ~ 0.04 on a reference beam of 40 DN with 2 DN noise; a speckle with 1/100 of the
    reference intensity still has 0.2)."""
    min_coherence: float = 0.5
    """Pixels whose local fringe coherence |sum w exp(i phi)| / sum w in the filter window
    drops below this are dropped for good (fringes denser than the window resolves, or
    decorrelated speckle: where temporal unwrapping could slip by 2 pi). Box/gauss only."""
    min_support: float = 0.75
    """A filtered pixel is valid where at least this fraction of its window is valid in the
    reference (edge pixels, measured from a few speckles only, are noisier)."""
    dark_level: float = 2.0
    """Mean grey level below which a pixel is under-exposed."""
    saturation: float | None = None
    """Grey level of saturation; None = the maximum of the frames' integer dtype."""
    refresh_correlation: float = 0.9
    """Refresh the reference when the correlation with it drops below this fraction of the
    correlation of the first map after it (0 = never refresh)."""
    chunk_states: int = 8
    """States read and written per chunk."""
    checkpoint_states: int = 64
    """Maps between resume checkpoints."""
    noise_stride: int = 8
    """Row/column stride of the pixels used for the noise estimate (2e4 samples at 1280x1024)."""
    workers: int = 1
    """Processes (one camera each); 2 on a two-core machine."""
    map_format: str = "float32"
    """Stored maps: 'float32' (``phase_rad`` and a uint8 ``mask``, 5 bytes per pixel) or 'int16'
    (``phase_q``: fixed point with a per-map offset and step, invalid pixels -32768 and no mask
    dataset, 2 bytes per pixel; :func:`~espi3d.phase.mapstore.read_maps` reads either)."""
    map_quantum_rad: float = 2e-3
    """'int16' maps: the step, rad, or 1/20 of the map's ``noise_rad`` where that is smaller (a
    map spanning more than 65532 steps gets a coarser one). Rounding adds at most half a step."""

    def __post_init__(self):
        for name, value, allowed in (
            ("mode", self.mode, MODES),
            ("filter", self.filter, FILTER_METHODS),
            ("unwrap", self.unwrap, UNWRAP_METHODS),
        ):
            if value not in allowed:
                raise ValueError(f"PhaseConfig.{name}={value!r} is not one of {allowed}")
        if not (self.window_choice >= 0):
            raise ValueError(f"PhaseConfig.window_choice must be >= 0, got {self.window_choice}")
        if self.window < 1 or self.passes < 1 or self.chunk_states < 1 or self.workers < 1:
            raise ValueError("PhaseConfig.window, passes, chunk_states and workers must be >= 1")
        if self.weight_power not in (0.0, 0.25, 0.5, 1.0):
            raise ValueError(f"PhaseConfig.weight_power must be 0, 0.25, 0.5 or 1, got {self.weight_power}")
        if self.filter in ("box", "gauss") and self.window % 2 == 0:
            raise ValueError(f"PhaseConfig.window must be odd for the {self.filter} filter, got {self.window}")
        if self.map_format not in mapstore.MAP_FORMATS:
            raise ValueError(f"PhaseConfig.map_format={self.map_format!r} is not one of {mapstore.MAP_FORMATS}")
        if not (self.map_quantum_rad > 0):
            raise ValueError(f"PhaseConfig.map_quantum_rad must be > 0, got {self.map_quantum_rad}")

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    def result_json(self) -> str:
        """The options that change the results (not workers, chunking, checkpoints): a finished
        file made with the same ones is reused."""
        d = dataclasses.asdict(self)
        for k in _RUN_ONLY_OPTIONS:
            d.pop(k)
        return json.dumps(d, sort_keys=True)


# --------------------------------------------------------------------------- helpers


class _ArrayStack:
    """A FrameStack over an in-memory (S, N, H, W) array (tests, Python users)."""

    def __init__(self, frames: np.ndarray):
        self._a = frames
        self.shape = frames.shape
        self.dtype = frames.dtype

    def read_range(self, s0, s1):
        return np.asarray(self._a[s0:s1])

    def close(self):
        pass


class _MappedStack:
    """Zero-copy reads of an uncompressed contiguous HDF5 stack (``espi/<camera>.h5``).

    The kernels read the frames straight from the page cache (no copy, no allocation). Each
    read maps only its own range, so the resident memory does not grow with the test.
    """

    def __init__(self, path, offset, shape, dtype):
        self.path, self.offset, self.shape, self.dtype = path, offset, tuple(shape), np.dtype(dtype)
        self.frame_bytes = int(np.prod(shape[2:])) * self.dtype.itemsize

    @classmethod
    def open(cls, stack):
        if getattr(stack, "kind", None) != "h5" or getattr(stack, "path", None) is None:
            return None
        import h5py

        try:
            with h5py.File(stack.path, "r") as f:
                d = f["frames"]
                offset = d.id.get_offset()
                if d.chunks is not None or d.compression is not None or offset is None:
                    return None
                shape, dtype = d.shape, d.dtype
        except (OSError, KeyError):
            return None
        if tuple(shape[1:]) != tuple(stack.shape[1:]) or shape[0] < stack.shape[0] or dtype != stack.dtype:
            return None
        return cls(stack.path, offset, shape, dtype)

    def frames(self, f0, f1):
        """Frames ``f0 .. f1-1`` counted state-major, shape (f1 - f0, H, W)."""
        import mmap

        shape = (f1 - f0,) + self.shape[2:]
        start = self.offset + f0 * self.frame_bytes
        length = (f1 - f0) * self.frame_bytes
        populate = getattr(mmap, "MAP_POPULATE", 0)
        if not populate:
            return np.memmap(self.path, dtype=self.dtype, mode="r", offset=start, shape=shape)
        # MAP_POPULATE faults the whole range in with one call (page-cache pages are mapped,
        # not copied), instead of one page fault per 4 KiB as the kernels touch it.
        aligned = start // mmap.ALLOCATIONGRANULARITY * mmap.ALLOCATIONGRANULARITY
        with open(self.path, "rb") as fh:
            mp = mmap.mmap(fh.fileno(), start - aligned + length, flags=mmap.MAP_SHARED | populate,
                           prot=mmap.PROT_READ, offset=aligned)
        return np.frombuffer(mp, self.dtype, count=length // self.dtype.itemsize, offset=start - aligned).reshape(shape)

    def states(self, s0, s1):
        n = self.shape[1]
        return self.frames(s0 * n, s1 * n).reshape((s1 - s0,) + self.shape[1:])

    def prefetch(self, s0, s1):
        """Have the kernel read states ``s0 .. s1 - 1`` ahead, in the background (a hint:
        nothing where ``posix_fadvise`` is missing). Frames not in the page cache then come
        from the disk while the current chunk is computed, not when it is mapped."""
        s1 = min(s1, self.shape[0])
        if s1 <= s0 or not hasattr(os, "posix_fadvise"):
            return
        state_bytes = self.shape[1] * self.frame_bytes
        fd = os.open(self.path, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, self.offset + s0 * state_bytes, (s1 - s0) * state_bytes, os.POSIX_FADV_WILLNEED)
        finally:
            os.close(fd)


def _filter_weights(a, config: PhaseConfig):
    """The stage's box/gauss filter applied to one real map (the weights)."""
    k = (int(config.window),) * 2
    for _ in range(int(config.passes)):
        if config.filter == "box":
            a = cv2.boxFilter(a, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
        else:
            a = cv2.GaussianBlur(a, k, config.window / 4.0, borderType=cv2.BORDER_CONSTANT)
    return a


def _filter(re, im, config: PhaseConfig):
    return filter_phasor(
        re, im, method=config.filter, window=config.window, passes=config.passes,
        wff_threshold=config.wff_threshold,
    )


class _Reference:
    """Phasor and validity of the current reference state."""

    def __init__(self, frames, w_re, w_im, w_a, config: PhaseConfig, sat: float):
        n, h, w = frames.shape
        self.X = np.empty((h, w), np.float32)
        self.Y = np.empty((h, w), np.float32)
        self.A = np.empty((h, w), np.float32)
        flags = np.empty((h, w), np.uint8)
        kernels.state_phasor(np.ascontiguousarray(frames), w_re, w_im, w_a, sat, config.dark_level, self.X, self.Y, self.A, flags)
        amp = np.sqrt(self.X * self.X + self.Y * self.Y)
        with np.errstate(divide="ignore", invalid="ignore"):
            self.modulation = np.where(self.A > 0, amp / self.A, 0).astype(np.float32)
        self.ok = ((flags == 0) & (self.modulation >= config.min_modulation)).astype(np.uint8)
        if config.filter == "none":
            self.support = self.ok.copy()
        else:
            # A filtered pixel is measured by its window, not by its own speckle: it is valid
            # where most of the window carries fringes (saturated or dark speckles in it only
            # lower its weight).
            k = config.window if config.filter in ("box", "gauss") else _CORR_WINDOW
            frac = cv2.blur(self.ok.astype(np.float32), (k, k), borderType=cv2.BORDER_CONSTANT)
            self.support = (frac >= config.min_support - 1e-6).astype(np.uint8)
        self.saturated_fraction = float(np.mean(flags & 1))
        self.dark_fraction = float(np.mean((flags & 2) >> 1))
        # Speckle signature: the correlation of later states with this one is formed in
        # the difference pass (kernels.speckle_signature).
        self.sig, self.sig_mask = kernels.speckle_signature(frames, self.ok)
        # A filtered phasor below 1e-6 of a typical one carries no phase (all-zero window).
        typical = float(np.median(amp[::8, ::8])) if amp.size else 0.0
        self.typical_amp = typical


def _weights_for(offset: int, n: int, w_re, w_im, w_a=None):
    """Weights of the frames of a window starting at frame ``offset`` (steps cycle)."""
    idx = (offset + np.arange(n)) % n
    out = (np.ascontiguousarray(w_re[idx]), np.ascontiguousarray(w_im[idx]))
    return out if w_a is None else out + (np.ascontiguousarray(w_a[idx]),)


# --------------------------------------------------------------------------- one camera


def phase_camera(
    stack,
    out_path: str | Path,
    config: PhaseConfig = PhaseConfig(),
    *,
    camera: str,
    phase_step_rad: float,
    phase_sign: int = 1,
    wavelength_nm: float = float("nan"),
    time_s: np.ndarray | None = None,
    frame_rate_hz: float | None = None,
    progress: Callable[[float, str], None] | None = None,
) -> Path:
    """Process the frames of one camera into ``out_path`` (the schema of the module docstring).

    Parameters
    ----------
    stack : FrameStack or (S, N, H, W) ndarray
        The camera's frames (``exp.espi_stack(camera)``): ``.shape``, ``.dtype``,
        ``.read_range(s0, s1)``.
    out_path : Path
        The output file; resumed from its partial file if one with the same configuration
        exists.
    config : PhaseConfig
    camera, phase_step_rad, phase_sign, wavelength_nm
        Recorded as attributes; ``phase_step_rad`` also defines the retrieval.
    time_s : (S,) array, optional
        State times (recorded; in sliding mode interpolated per frame).
    frame_rate_hz : float, optional
        Frame rate, for the per-frame times of sliding mode.

    Returns
    -------
    Path
    """
    run = CameraRun(stack, out_path, config, camera=camera, phase_step_rad=phase_step_rad, phase_sign=phase_sign,
                    wavelength_nm=wavelength_nm, time_s=time_s, frame_rate_hz=frame_rate_hz)
    return run.run(progress)


def _map_times(t_states: np.ndarray, n_steps: int, n_maps: int, sliding: bool, frame_rate_hz) -> np.ndarray:
    """Time of every map: the state's, or in sliding mode the mean of its window's frame times."""
    if not sliding:
        return t_states
    S, N = len(t_states), n_steps
    if frame_rate_hz:
        t_frames = np.concatenate([t_states[s] + np.arange(N) / frame_rate_hz for s in range(S)])
    else:
        t_next = np.append(t_states[1:], t_states[-1] + (t_states[-1] - t_states[-2] if S > 1 else 1.0))
        t_frames = np.concatenate([t_states[s] + (t_next[s] - t_states[s]) * np.arange(N) / N for s in range(S)])
    return np.array([t_frames[m:m + N].mean() for m in range(n_maps)])


class CameraRun:
    """One camera's maps: retrieval (Eq. 1), filtering and unwrapping, written as they are made.

    The state of the temporal chain (``prev``, ``accum``, ``alive``, the reference and its
    refreshes) lives on the object, so that checkpoints can save it and a resumed run restores it.
    ``fused=False`` forces the unfused kernel chain where the fused one
    (:func:`~espi3d.phase.kernels.fused_box_map`) would run (tests: the results are the same).
    """

    def __init__(self, stack, out_path, config: PhaseConfig, *, camera: str, phase_step_rad: float,
                 phase_sign: int = 1, wavelength_nm: float = float("nan"), time_s=None, frame_rate_hz=None,
                 fused: bool = True):
        if isinstance(stack, np.ndarray):
            stack = _ArrayStack(stack)
        self.stack, self.config, self.camera = stack, config, camera
        self.phase_step_rad, self.phase_sign, self.wavelength_nm = phase_step_rad, phase_sign, wavelength_nm
        self.out_path = Path(out_path)
        self.out_path.parent.mkdir(parents=True, exist_ok=True)
        S, N, H, W = (int(x) for x in stack.shape)
        if S < 1:
            raise StageError(f"camera {camera}: no states", self.out_path)
        self.S, self.N, self.H, self.W = S, N, H, W
        self.w_re, self.w_im, self.w_a = step_weights(N, phase_step_rad, with_mean=True)
        self.sat = saturation_level(stack.dtype) if config.saturation is None else float(config.saturation)
        self.sliding = config.mode == "sliding"
        self.compact = config.map_format == "int16"
        self.n_maps = S * N - N + 1 if self.sliding else S
        self.part = self.out_path.with_name(f".{self.out_path.name}.part")
        self.resume_file = self.out_path.with_name(f".{self.out_path.stem}.resume.npz")
        t_states = np.arange(S, dtype=float) if time_s is None else np.asarray(time_s, float)
        self.t_maps = _map_times(t_states, N, self.n_maps, self.sliding, frame_rate_hz)
        self.mm_frames = _MappedStack.open(stack)
        self.use_coh = config.filter in ("box", "gauss") and config.min_coherence > 0 and config.window > 1
        self.fast_box = config.filter == "box" and config.passes == 1 and config.window > 1
        self.spin = config.spin and self.fast_box
        # One pass per map, no full-size intermediate planes (kernels.fused_box_map).
        self.fused = fused and self.fast_box and config.unwrap == "temporal" and not self.spin
        self.kbox = (int(config.window),) * 2
        # Filtered maps are valid by their window (see _Reference.support): a pixel's own bad
        # frames only remove its weight. Unfiltered maps need the pixel itself.
        self.no_bad = np.zeros((H, W), np.uint8)
        self.alive_before = np.empty((H, W), np.uint8)
        self.buf = {k: np.empty((H, W), np.float32) for k in ("Cre", "Cim", "Wt", "Fre", "Fim", "Fw")}
        self.bad = np.empty((H, W), np.uint8)
        self.spatial_prev = None

    # ---------------------------------------------------------------- frames
    def read_states(self, s0, s1):
        N, H, W = self.N, self.H, self.W
        block = self.stack.read_range(s0, s1) if self.mm_frames is None else self.mm_frames.states(s0, s1)
        if block.shape != (s1 - s0, N, H, W):
            raise StageError(f"camera {self.camera}: states {s0}:{s1} read as shape {block.shape}, expected "
                             f"{(s1 - s0, N, H, W)}", self.out_path)
        return block

    def frames_of_map(self, m, timeline, t0):
        """Frames (N, H, W) of map m from a timeline array starting at frame t0."""
        if self.sliding:
            return timeline[m - t0:m - t0 + self.N]
        return timeline[m - t0]

    def weights(self, m: int, with_mean: bool = False):
        return _weights_for(m if self.sliding else 0, self.N, self.w_re, self.w_im, self.w_a if with_mean else None)

    # ---------------------------------------------------------------- set-up
    def load_resume(self) -> dict | None:
        """The checkpoint of an interrupted run with the same options, or None (and no partial files)."""
        resume = None
        if self.part.exists() and self.resume_file.exists():
            try:
                with np.load(self.resume_file) as z:
                    if (str(z["config_json"]) == self.config.result_json()
                            and tuple(z["shape"]) == (self.S, self.N, self.H, self.W)):
                        resume = {k: z[k] for k in z.files}
            except Exception:  # a torn checkpoint: start again
                resume = None
        if resume is not None and not _maps_contiguous(self.part):
            resume = None  # begun by a version that chunked the maps: begin again
        if resume is None:
            for p in (self.part, self.resume_file):
                p.unlink(missing_ok=True)
        return resume

    def check_reference(self, ref0: "_Reference") -> list[str]:
        """Fail on a reference with no usable fringes; warn on one with few."""
        camera, cfg = self.camera, self.config
        valid = float(ref0.support.mean())
        if ref0.saturated_fraction > 0.99:
            raise StageError(f"camera {camera}: the reference state is saturated ({ref0.saturated_fraction:.0%} of "
                             "pixels)", self.out_path)
        if ref0.dark_fraction > 0.99:
            raise StageError(f"camera {camera}: the reference state is dark ({ref0.dark_fraction:.0%} of pixels "
                             "under-exposed)", self.out_path)
        if valid < 0.01:
            raise StageError(f"camera {camera}: no fringe modulation in the reference state ({valid:.2%} of pixels "
                             f"have B/A >= {cfg.min_modulation})", self.out_path)
        if valid < 0.05:
            msg = f"only {valid:.1%} of the reference pixels are valid (modulation, saturation)"
            log.warning("camera %s: %s", camera, msg)
            return [msg]
        log.info("camera %s: %.1f%% of the reference pixels are valid", camera, 100 * valid)
        return []

    def restore(self, resume: dict, ref0: "_Reference") -> None:
        """The chain's state at the checkpoint, and the partial file reopened."""
        import h5py

        self.start = int(resume["maps_done"])
        self.prev = resume["prev"].astype(np.float32)
        self.accum = resume["accum"].astype(np.float32)
        self.alive = resume["alive"].astype(np.uint8)
        self.ref_index = int(resume["ref_index"])
        self.refresh = [int(x) for x in resume["refresh"]]
        self.warnings = [str(x) for x in resume["warnings"]]
        if self.ref_index == 0:
            self.ref = ref0
        else:
            frames = _map_frames(self.read_states, self.ref_index, self.N, self.sliding)
            self.ref = _Reference(frames, *self.weights(self.ref_index, True), self.config, self.sat)
        self.f = h5py.File(self.part, "r+")
        self.g_first = float(resume["g_first"])
        self.chain_var = float(resume["chain_var"])
        # noise of the last map (its own, not chained): the window choice of the next map
        self.last_sig = float(resume.get("last_sig", float("nan")))
        log.info("camera %s: resuming at map %d of %d", self.camera, self.start, self.n_maps)

    def begin(self, ref0: "_Reference", warnings: list[str]) -> None:
        """A fresh chain and a new partial file with its datasets allocated."""
        import h5py

        H, W, cfg = self.H, self.W, self.config
        self.start, self.ref_index, self.ref, self.refresh, self.warnings = 0, 0, ref0, [], warnings
        self.prev = np.zeros((H, W), np.float32)
        self.accum = np.zeros((H, W), np.float32)
        self.alive = ref0.support.copy()
        self.g_first, self.chain_var, self.last_sig = 1.0, 0.0, float("nan")
        per_px = 2 if self.compact else 5
        require_space(self.part.parent, self.n_maps * H * W * per_px + H * W * 8,
                      f"the phase maps of camera {self.camera}")
        f = self.f = h5py.File(self.part, "w", **mapstore.file_access_kwargs())
        for name, dt in _map_datasets(cfg.map_format):
            mapstore.create_map_dataset(f, name, (self.n_maps, H, W), dt)
        f["modulation"] = ref0.modulation
        f["mean_intensity"] = ref0.A
        for name, dt in _series(cfg.map_format):
            f.create_dataset(name, (self.n_maps,), dt, fillvalue=0)
        f["time_s"] = self.t_maps
        if self.sliding:
            f["frame_index"] = np.arange(self.n_maps, dtype=np.int32)
        f.attrs.update(
            camera=self.camera, wavelength_nm=float(self.wavelength_nm), phase_sign=int(self.phase_sign),
            config_json=cfg.to_json(), complete=0, mode=cfg.mode, phase_step_rad=float(self.phase_step_rad),
            phase_steps=self.N, valid_reference_fraction=float(ref0.support.mean()),
        )

    def setup(self) -> None:
        """Reference, output file and the chain's state: fresh, or from a checkpoint."""
        resume = self.load_resume()
        ref0 = _Reference(self.read_states(0, 1)[0], self.w_re, self.w_im, self.w_a, self.config, self.sat)
        warnings = self.check_reference(ref0)
        if resume is not None:
            self.restore(resume, ref0)
        else:
            self.begin(ref0, warnings)
        self.n_ref_valid = max(int(ref0.support.sum()), 1)
        self.min_amp2 = (1e-6 * max(ref0.typical_amp, 1e-12)) ** 2
        self.series = {name: np.zeros(self.n_maps, dt) for name, dt in _series(self.config.map_format)}
        if resume is not None:
            for name, arr in self.series.items():
                arr[:self.start] = self.f[name][:self.start]
        self.prev_frames = None
        if resume is not None and self.start > 0 and not self.sliding:
            self.prev_frames = self.read_states(self.start - 1, self.start)[0]

    # ---------------------------------------------------------------- one map
    def one_map(self, m, frames, k):
        """Difference, filter, unwrap map m into out_phase[k], out_mask[k]; returns (corr, noise, n_valid)."""
        cfg = self.config
        wr, wi = self.weights(m)
        cosines = window_choice_cosines(cfg.window, self.last_sig, cfg.window_choice if self.fast_box else 0.0)
        if self.fused:
            ref = self.ref
            # int16 maps: the kernel also gathers the range their code needs (one read less)
            keys = self.key_ranges[k] if self.compact else None
            _, sdot, scc, srr, n_valid, s2, n_noise = kernels.fused_box_map(
                frames, wr, wi, ref.X, ref.Y, ref.ok, self.sat, cfg.dark_level, cfg.weight_power,
                (ref.sig, ref.sig_mask), cfg.window, self.alive, self.prev, self.accum, self.out_phase[k],
                self.out_mask[k], self.min_amp2, cfg.min_coherence if self.use_coh else 0.0, cfg.noise_stride, cosines,
                key_range=keys, key_row0=self.bounds[0] if self.compact else 0, alive_before=self.alive_before)
            if keys is not None:
                self.has_keys[k] = True
            sig = noise_from_sums(s2, n_noise, window=cfg.window, method=cfg.filter) if n_valid else float("nan")
        else:
            sdot, scc, srr, Fre, Fim, Fw, corr, vscale = self.filtered_difference(frames, wr, wi, cosines)
            n_valid = self.unwrap(Fre, Fim, Fw, corr, k)
            b = self.buf
            sig = estimate_noise(b["Cre"], b["Cim"], Fre, Fim, self.out_mask[k], window=cfg.window, method=cfg.filter,
                                 stride=cfg.noise_stride, var_scale=vscale) if n_valid else float("nan")
        g = sdot / math.sqrt(scc * srr) if scc * srr > 0 else 0.0
        if math.isfinite(sig) and sig > 0:
            self.last_sig = sig
        return float(g), sig, n_valid

    def filtered_difference(self, frames, wr, wi, cosines):
        """Phasor difference against the reference, filtered; the spin or window-choice correction."""
        cfg, ref, b = self.config, self.ref, self.buf
        Cre, Cim, Wt = b["Cre"], b["Cim"], b["Wt"]
        _, sdot, scc, srr = kernels.phasor_difference(
            frames, wr, wi, ref.X, ref.Y, ref.ok, self.sat, cfg.dark_level, Cre, Cim, self.bad, cfg.weight_power, Wt,
            (ref.sig, ref.sig_mask))
        corr = vscale = None
        if not self.fast_box:
            Fre, Fim = _filter(Cre, Cim, cfg)
            Fw = _filter_weights(Wt, cfg) if self.use_coh else Wt
            return sdot, scc, srr, Fre, Fim, Fw, corr, vscale
        # preallocated outputs: no fresh 5 MB arrays (page faults) per map
        Fre, Fim = b["Fre"], b["Fim"]
        cv2.boxFilter(Cre, -1, self.kbox, dst=Fre, normalize=False, borderType=cv2.BORDER_CONSTANT)
        cv2.boxFilter(Cim, -1, self.kbox, dst=Fim, normalize=False, borderType=cv2.BORDER_CONSTANT)
        if self.use_coh:
            cv2.boxFilter(Wt, -1, self.kbox, dst=b["Fw"], normalize=False, borderType=cv2.BORDER_CONSTANT)
        Fw = b["Fw"] if self.use_coh else Wt
        if self.spin:
            vscale = np.empty_like(Fre)
            corr, _ = spin_correction(Cre, Cim, Fre, Fim, self.alive, window=cfg.window, corr=np.empty_like(Fre),
                                      var_scale=vscale)
        elif cosines[0] > -1.5:
            small = []
            for dw in (2, 4):
                kb = (int(cfg.window) - dw,) * 2
                small += [cv2.boxFilter(Cre, -1, kb, normalize=False, borderType=cv2.BORDER_CONSTANT),
                          cv2.boxFilter(Cim, -1, kb, normalize=False, borderType=cv2.BORDER_CONSTANT)]
            vscale = np.empty_like(Fre)
            corr = kernels.select_window(Fre, Fim, *small, *cosines, np.empty_like(Fre), vscale, cfg.window)
        return sdot, scc, srr, Fre, Fim, Fw, corr, vscale

    def unwrap(self, Fre, Fim, Fw, corr, k) -> int:
        """Temporal (accumulated along the states) or spatial unwrapping of map k; its valid pixels."""
        cfg = self.config
        if cfg.unwrap == "temporal":
            return kernels.unwrap_accumulate(
                Fre, Fim, self.bad if cfg.filter == "none" else self.no_bad, self.alive, self.prev, self.accum,
                self.out_phase[k], self.out_mask[k], self.min_amp2, Fw, cfg.min_coherence if self.use_coh else 0.0,
                corr)
        wrapped = kernels.atan2_map(Fim, Fre, np.empty((self.H, self.W), np.float32))
        if corr is not None:
            wrapped = np.angle(np.exp(1j * (wrapped + corr))).astype(np.float32)
        ok = (self.alive != 0) & ((self.bad == 0) | (cfg.filter != "none")) & (Fre * Fre + Fim * Fim > self.min_amp2)
        u = unwrap_spatial(np.where(ok, wrapped, np.nan), weights=self.ref.modulation, mask=ok, method=cfg.unwrap)
        ok &= np.isfinite(u)
        if self.spatial_prev is not None:
            both = ok & np.isfinite(self.spatial_prev)
            if both.any():
                u -= 2 * np.pi * np.round(np.median(u[both] - self.spatial_prev[both]) / (2 * np.pi))
        self.spatial_prev = np.where(ok, u, np.nan)
        self.out_phase[k] = self.spatial_prev
        self.out_mask[k] = ok
        return int(ok.sum())

    def refresh_reference(self, mm: int, k: int) -> None:
        """Chain from the previous map: it becomes the reference (its phase change against itself is
        zero); the unwrapped phase continues from its value there, and pixels invalid there are dropped."""
        if k > 0:
            last_phase, last_mask = self.out_phase[k - 1], self.out_mask[k - 1]
        else:
            self.writer.wait()
            if self.compact:  # as stored, so that a resumed run does the same (the series is in memory)
                s = self.series
                phases, masks = mapstore.decode_maps(self.f["phase_q"][mm - 1:mm], s["map_offset_rad"][mm - 1:mm],
                                                     s["map_quantum_rad"][mm - 1:mm])
                last_phase, last_mask = phases[0], masks[0]
            else:
                last_phase, last_mask = self.f["phase_rad"][mm - 1], self.f["mask"][mm - 1]
        new_index = mm - 1
        np.copyto(self.alive, self.alive_before)  # undo the drops made against the old reference
        new_ref = _Reference(self.prev_frames, *self.weights(new_index, True), self.config, self.sat)
        self.alive &= new_ref.support & last_mask
        np.copyto(self.accum, np.where(self.alive != 0, last_phase, 0).astype(np.float32))
        self.prev[:] = 0
        self.ref, self.ref_index = new_ref, new_index
        self.refresh.append(new_index)
        # The error of the new base map stays in every later map.
        self.chain_var = float(self.series["noise_rad"][new_index]) ** 2  # already the total at that map

    def process_map(self, mm: int, frames, k: int) -> None:
        """Map mm into slot k of the current buffers, refreshing the reference when the speckle has decorrelated."""
        cfg = self.config
        if self.compact:
            self.has_keys[k] = False
        if mm == 0:
            # in place: a float64 np.where would be 10 MB of fresh memory, slow to first touch
            self.out_phase[k].fill(np.nan)
            np.copyto(self.out_phase[k], 0.0, where=self.alive != 0)
            if self.out_mask.shape[1] == self.H:
                self.out_mask[k] = self.alive
            g, sig, n_valid = 1.0, 0.0, int(self.alive.sum())
        else:
            if not self.fused:  # the fused kernel copies the rows as it reads them
                np.copyto(self.alive_before, self.alive)
            g, sig, n_valid = self.one_map(mm, frames, k)
            if self.ref_index == mm - 1:
                self.g_first = g  # the correlation of a fresh reference's first map
            if (cfg.unwrap == "temporal" and cfg.refresh_correlation > 0
                    and g < cfg.refresh_correlation * self.g_first
                    and self.ref_index != mm - 1 and self.prev_frames is not None):
                self.refresh_reference(mm, k)
                log.info("camera %s: reference refreshed at map %d (correlation %.2f)", self.camera, mm - 1, g)
                g, sig, n_valid = self.one_map(mm, frames, k)
                self.g_first = g
        s = self.series
        s["correlation"][mm] = g
        s["noise_rad"][mm] = math.sqrt(self.chain_var + sig * sig) if math.isfinite(sig) else sig
        s["lost_fraction"][mm] = 1.0 - n_valid / self.n_ref_valid
        s["reference_state"][mm] = self.ref_index
        self.prev_frames = frames  # a view: the block it belongs to stays alive

    # ---------------------------------------------------------------- writing
    def write_block(self, m0, k):
        """Maps m0 .. m0 + k - 1 from the first k of out_phase, out_mask; fresh buffers after."""
        if not self.compact:
            self.writer.submit((self.out_phase, self.out_mask), m0, k)
            self.out_phase, self.out_mask = self.writer.acquire()
            return
        # int16: the float32 maps stay in their own buffers, their code goes to the writer's
        (codes,) = self.writer.acquire()
        if id(codes) not in self.filled:
            codes.fill(mapstore.INVALID_Q)  # once per buffer: only self.bounds is coded after this
            self.filled.add(id(codes))
        for i in range(k):
            noise = float(self.series["noise_rad"][m0 + i])
            target = min(self.config.map_quantum_rad, noise / 20) if math.isfinite(noise) and noise > 0 \
                else self.config.map_quantum_rad
            off, step = mapstore.quantise_map(self.out_phase[i], target, self.bounds, codes[i],
                                              self.key_ranges[i] if self.has_keys[i] else None)
            self.series["map_offset_rad"][m0 + i] = off
            self.series["map_quantum_rad"][m0 + i] = step
        self.writer.submit((codes,), m0, k)

    def write_series(self, maps_done):
        """The per-map series of maps 0 .. maps_done - 1 into the file. Only at checkpoints and at
        the end: a write through h5py waits for the file's lock while the writer thread's direct
        I/O holds it, and h5py holds the GIL meanwhile."""
        for name, arr in self.series.items():
            self.f[name][:maps_done] = arr[:maps_done]

    def checkpoint(self, maps_done):
        self.writer.wait()
        self.write_series(maps_done)
        self.f.flush()
        tmp = self.resume_file.with_name(self.resume_file.name + ".tmp.npz")
        np.savez(tmp, config_json=np.array(self.config.result_json()), shape=np.array((self.S, self.N, self.H, self.W)),
                 maps_done=maps_done, prev=self.prev, accum=self.accum, alive=self.alive, ref_index=self.ref_index,
                 refresh=np.array(self.refresh, np.int32), warnings=np.array(self.warnings, dtype=str),
                 g_first=self.g_first, chain_var=self.chain_var, last_sig=self.last_sig)
        os.replace(tmp, self.resume_file)

    def finish(self) -> None:
        """The series, the refresh states and the warnings; the file marked complete."""
        self.writer.wait()
        self.write_series(self.n_maps)
        lost = self.series["lost_fraction"]
        bad_states = np.flatnonzero(lost > 0.5)
        if bad_states.size:
            self.warnings.append(
                f"{bad_states.size} maps lost more than half of the valid pixels (first: map {int(bad_states[0])}, "
                f"{lost[bad_states[0]]:.0%} lost): dark, saturated or decorrelated frames")
            log.warning("camera %s: %s", self.camera, self.warnings[-1])
        f = self.f
        if "refresh_states" in f:
            del f["refresh_states"]
        f["refresh_states"] = np.array(self.refresh, np.int32)
        f.attrs["warnings"] = json.dumps(self.warnings)
        f.attrs["complete"] = 1
        self.writer.close()
        log.info("camera %s: maps written by %s I/O, %.2f s spent waiting for the writer", self.camera,
                 "direct" if self.writer.direct else "buffered", self.writer.wait_s)
        f.close()

    # ---------------------------------------------------------------- the loop
    def chunk_timeline(self, m: int, s0: int, s1: int, tail):
        """(maps of this chunk, their frames as one timeline, its first frame, the sliding tail)."""
        N, H, W = self.N, self.H, self.W
        if self.sliding and self.mm_frames is not None:
            # zero-copy: the windows of this chunk's maps straight from the mapped stack
            maps = range(m, min(self.n_maps, s1 * N - N + 1))
            return maps, self.mm_frames.frames(m, maps.stop + N - 1), m, tail
        block = self.read_states(s0, s1)
        if not self.sliding:
            return range(m, s1), block, s0, tail
        timeline = block.reshape(-1, H, W)
        t0 = s0 * N
        if tail is not None and tail[0] + len(tail[1]) == t0:
            timeline = np.concatenate([tail[1], timeline])
            t0 = tail[0]
        maps = range(m, min(self.n_maps, s1 * N - N + 1))
        tail = (s1 * N - (N - 1), timeline[-(N - 1):].copy()) if N > 1 else None
        return maps, timeline, t0, tail

    def loop(self, progress) -> None:
        m = self.start
        cs = self.config.chunk_states
        tail = None  # sliding: last N-1 frames of the previous chunk
        s_next = m  # sliding runs are not resumed (no checkpoints), so they start at 0
        last_ckpt = self.start
        while m < self.n_maps:
            s0, s1 = s_next, min(self.S, s_next + cs)
            maps, timeline, t0, tail = self.chunk_timeline(m, s0, s1, tail)
            if self.mm_frames is not None:
                self.mm_frames.prefetch(s1, s1 + cs)  # the next chunk, read while this one is computed
            s_next = s1
            k0 = m
            for mm in maps:
                k = mm - k0
                if k >= self.out_phase.shape[0]:
                    # sliding chunks hold up to chunk_states * N maps: flush as we go
                    self.write_block(k0, k)
                    k0, k = mm, 0
                self.process_map(mm, self.frames_of_map(mm, timeline, t0), k)
            if maps.stop - k0 > 0:
                self.write_block(k0, maps.stop - k0)
            m = maps.stop
            if progress is not None:
                progress(m / self.n_maps, f"{self.camera}: map {m}/{self.n_maps}")
            if m - last_ckpt >= self.config.checkpoint_states and m < self.n_maps and not self.sliding:
                self.checkpoint(m)
                last_ckpt = m

    def run(self, progress=None) -> Path:
        """Process every map (resuming from a checkpoint) and publish the file."""
        self.setup()
        # The maps are written behind the computation, by direct I/O where the file system allows
        # (mapstore.MapWriter): one map per block, four buffers (one filled, three in flight).
        names = [name for name, _ in _map_datasets(self.config.map_format)]
        self.writer = mapstore.MapWriter(self.part, [self.f[n] for n in names], block=1, buffers=4)
        if self.compact:
            self.out_phase = np.empty((1, self.H, self.W), np.float32)
            # no mask is stored: the fused kernel's mask rows pass through one row
            self.out_mask = np.empty((1, 1 if self.fused else self.H, self.W), np.uint8)
            # no valid pixel outside the reference's support, ever: only its bounding box is coded
            self.bounds = kernels.mask_bounds(self.alive)
            self.filled = set()
            # the range of each map's finite values, where the fused kernel gathered it
            self.key_ranges = np.empty((1, 4), np.int32)
            self.has_keys = [False]
        else:
            self.out_phase, self.out_mask = self.writer.acquire()
        try:
            self.loop(progress)
            self.finish()
        except BaseException as exc:
            for close in (self.writer.close, self.f.close):
                try:
                    close()
                except (OSError, RuntimeError):
                    pass  # the first error is the one to report (a full disk fails the close too)
            if isinstance(exc, mapstore.MapWriteError):  # e.g. a full disk: an expected fault
                raise StageError(f"camera {self.camera}: {exc.reason}", self.part) from exc
            raise
        os.replace(self.part, self.out_path)
        self.resume_file.unlink(missing_ok=True)
        return self.out_path


_SERIES = (("noise_rad", np.float32), ("correlation", np.float32), ("lost_fraction", np.float32),
           ("reference_state", np.int32))


def _series(map_format: str) -> tuple:
    """Per-map series of a phase file: (name, dtype)."""
    if map_format == "int16":
        return _SERIES + (("map_offset_rad", np.float64), ("map_quantum_rad", np.float64))
    return _SERIES


def _map_datasets(map_format: str) -> tuple:
    """The (n_maps, H, W) datasets written by the map writer: (name, dtype)."""
    if map_format == "int16":
        return (("phase_q", np.int16),)
    return (("phase_rad", np.float32), ("mask", np.uint8))


def _maps_contiguous(path: Path) -> bool:
    """Whether the partial file's map datasets are what
    :class:`~espi3d.phase.mapstore.MapWriter` writes into."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            names = [n for n, _ in _map_datasets(mapstore.map_format(f))]
            return all(mapstore.is_map_dataset(f[n]) for n in names)
    except (OSError, KeyError):
        return False


def _map_frames(read_states, index, N, sliding):
    if not sliding:
        return read_states(index, index + 1)[0]
    s0 = index // N
    s1 = (index + N - 1) // N + 1
    tl = read_states(s0, s1).reshape((-1,) + read_states(s0, s0 + 1).shape[2:])
    o = index - s0 * N
    return np.ascontiguousarray(tl[o:o + N])


# --------------------------------------------------------------------------- stage


def _is_complete(path: Path, config: PhaseConfig) -> bool:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            if int(f.attrs.get("complete", 0)) != 1:
                return False
            done = json.loads(f.attrs.get("config_json", "{}"))
    except (OSError, TypeError, ValueError):
        return False
    if not isinstance(done, dict):
        return False
    # The options as written, not filled in with today's defaults: a file made before an
    # option existed was made without it, and is redone.
    for k in _RUN_ONLY_OPTIONS:
        done.pop(k, None)
    return json.dumps(done, sort_keys=True) == config.result_json()


def _camera_job(args):
    exp_root, results_dir, camera, out, config = args
    from ..experiment import load_experiment

    # One process per camera: OpenCV's own thread pool would only compete with the others.
    cv2.setNumThreads(1)
    exp = load_experiment(exp_root, results_dir=results_dir)
    with exp.espi_stack(camera) as stack:
        return phase_camera(
            stack, out, config, camera=camera, phase_step_rad=exp.phase_step_rad, phase_sign=exp.phase_sign,
            wavelength_nm=exp.wavelength_nm, time_s=exp.time_s, frame_rate_hz=exp.frame_rate_hz,
        )


def phase_inputs(exp, results_dir: Path) -> list[Path]:
    """The raw data the phase stage reads: experiment.toml (less [shell]), pressure.csv and every camera's frames."""
    paths = [toml_before_region(exp), exp.root / "pressure.csv"]
    for c in exp.camera_names:
        paths += exp.espi_files(c)
    return paths


def phase_outputs(exp, results_dir: Path) -> list[Path]:
    """``results/phase/<camera>.h5`` of every camera."""
    return [Path(results_dir) / "phase" / f"{c}.h5" for c in exp.camera_names]


@recorded("phase", inputs=phase_inputs, outputs=phase_outputs)
def run_phase(
    exp,
    out_dir: str | Path,
    config: PhaseConfig = PhaseConfig(),
    *,
    overwrite: bool = False,
    progress: Callable[[float, str], None] | None = None,
) -> dict[str, Path]:
    """Run the phase stage on every camera of an experiment.

    Parameters
    ----------
    exp : Experiment
        From :func:`espi3d.experiment.load_experiment`.
    out_dir : Path
        The results folder (normally ``exp.results_dir``); files go to ``out_dir/phase/``.
    config : PhaseConfig
    overwrite : bool
        Redo cameras whose file is already complete.
    progress : callable(fraction, message), optional

    Returns
    -------
    dict
        Camera name -> path of its ``<camera>.h5``.
    """
    out_dir = ensure_results_dir(out_dir) / "phase"
    out_dir.mkdir(exist_ok=True)
    outputs = {c: out_dir / f"{c}.h5" for c in exp.camera_names}
    todo = []
    for c, p in outputs.items():
        if p.exists() and not overwrite and _is_complete(p, config):
            log.info("camera %s: %s is complete, skipped", c, p)
            continue
        if overwrite:
            for q in (p, p.with_name(f".{p.name}.part"), p.with_name(f".{p.stem}.resume.npz")):
                q.unlink(missing_ok=True)
        todo.append(c)
    n = len(exp.camera_names)
    done = n - len(todo)
    if progress is not None:
        progress(done / n, f"{done}/{n} cameras done")
    if config.workers > 1 and len(todo) > 1:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        jobs = [(exp.root, Path(out_dir).parent, c, outputs[c], config) for c in todo]
        with ProcessPoolExecutor(max_workers=min(config.workers, len(todo)), mp_context=ctx) as pool:
            for c, _ in zip(todo, pool.map(_camera_job, jobs)):
                done += 1
                if progress is not None:
                    progress(done / n, f"camera {c} done")
    else:
        for c in todo:
            def sub(frac, msg, _d=done):
                if progress is not None:
                    progress((_d + frac) / n, msg)

            with exp.espi_stack(c) as stack:
                phase_camera(
                    stack, outputs[c], config, camera=c, phase_step_rad=exp.phase_step_rad,
                    phase_sign=exp.phase_sign, wavelength_nm=exp.wavelength_nm, time_s=exp.time_s,
                    frame_rate_hz=exp.frame_rate_hz, progress=sub,
                )
            done += 1
    return outputs
