"""Phase stage: speckle frames -> filtered, unwrapped phase-change maps (Eq. (1) of the paper).

Core functions (pure NumPy/Numba, no I/O):

- retrieval: :func:`retrieve` (N-step least squares, modulation, mean intensity, saturation
  and under-exposure flags), :func:`phase_difference` (one arctangent per pixel),
  :func:`complex_difference`, :func:`step_weights`;
- filtering: :func:`filter_phasor`, :func:`filter_phase` (sin/cos), :func:`wff_filter`
  (windowed Fourier filtering), :func:`estimate_noise`;
- unwrapping: :func:`unwrap_temporal`, :func:`unwrap_spatial` (quality-guided or weighted
  least squares), :func:`residues`, :func:`wrap`.

Stage: :class:`PhaseConfig`, :func:`run_phase` (``espi3d phase EXPERIMENT``) and
:func:`phase_camera` (one camera, any frame stack) writing ``results/phase/<camera>.h5``.
"""

from .filtering import FILTER_METHODS, estimate_noise, filter_phase, filter_phasor, wff_filter
from .retrieval import Retrieval, complex_difference, phase_difference, retrieve, retrieve_phase, step_weights
from .stage import MODES, UNWRAP_METHODS, PhaseConfig, phase_camera, run_phase
from .unwrap import SPATIAL_METHODS, phase_quality, residues, unwrap_spatial, unwrap_temporal, wrap

__all__ = [
    "FILTER_METHODS",
    "MODES",
    "SPATIAL_METHODS",
    "UNWRAP_METHODS",
    "PhaseConfig",
    "Retrieval",
    "complex_difference",
    "estimate_noise",
    "filter_phase",
    "filter_phasor",
    "phase_camera",
    "phase_difference",
    "phase_quality",
    "residues",
    "retrieve",
    "retrieve_phase",
    "run_phase",
    "step_weights",
    "unwrap_spatial",
    "unwrap_temporal",
    "wff_filter",
    "wrap",
]
