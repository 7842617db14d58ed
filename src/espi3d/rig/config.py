"""Options of the virtual ESPI-3D rig (:class:`RigConfig`) and its named presets.

All lengths in mm unless the name says otherwise; the world frame is Z up with the rotary-table
axis on the Z axis and the specimen apex near the origin.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

__all__ = ["RigConfig", "SPECIMENS", "MARKER_DESIGNS"]

SPECIMENS = ("sclera", "cornea", "ball", "pyramid")
# The markers on the plate: a red disk with a black cross (the paper's), a black disk with a white
# cross (the other polarity), or coded squares (ArUco DICT_4X4_50, ids 1..M).
MARKER_DESIGNS = ("disk_cross", "dark_disk_bright_cross", "aruco")

# Per-camera lens imperfections (a 25 mm C-mount lens on a 1/2" sensor): principal-point offset on
# the sensor (um, so the same in every image size) and COLMAP OPENCV (k1, k2, p1, p2). With a
# ~7 deg half field of view these move the corners by 2-4 px at 1280x1024.
_PRINCIPAL_OFFSETS_UM = ((52.8, -38.4), (-28.8, 62.4), (76.8, 24.0), (-43.2, -67.2))
_DISTORTION = (
    (-0.150, 0.22, 4.0e-4, -3.0e-4),
    (-0.120, 0.15, -2.5e-4, 5.0e-4),
    (-0.180, 0.30, 3.0e-4, 2.0e-4),
    (-0.135, 0.18, -4.5e-4, -1.5e-4),
)
_FOCAL_SPREAD_MM = (0.00, 0.06, -0.05, 0.03)


@dataclass(frozen=True)
class RigConfig:
    """Everything the virtual rig simulates; defaults model the paper's sclera set-up."""

    # --- specimen ---------------------------------------------------------------------------
    specimen: str = "sclera"  # one of SPECIMENS
    seed: int = 0  # seeds the paint texture, speckle fields and noise (same seed -> same files)
    # --- cameras ----------------------------------------------------------------------------
    n_cameras: int = 4  # cameras on a ring around the Z axis
    camera_azimuths_deg: tuple[float, ...] = (45.0, 135.0, 225.0, 315.0)  # azimuth of each camera
    camera_angle_deg: float = 30.0  # tilt of every optical axis from the vertical (Z) axis
    width_px: int = 1280  # image width
    height_px: int = 1024  # image height
    pixel_size_um: float = 4.8  # pixel pitch (FL3-U3-13Y3M)
    focal_length_mm: float = 25.0  # lens focal length (f_px = focal_length_mm / pixel pitch)
    distance_mm: float | None = None  # camera centre to aim point (None: the shortest that frames all markers)
    aim_z_mm: float | None = None  # height of the aim point on the Z axis (None: specimen default)
    principal_offsets_um: tuple[tuple[float, float], ...] = _PRINCIPAL_OFFSETS_UM  # (x, y) per camera
    distortion: tuple[tuple[float, float, float, float], ...] = _DISTORTION  # OPENCV k1 k2 p1 p2
    focal_spread_mm: tuple[float, ...] = _FOCAL_SPREAD_MM  # per-camera focal length deviation
    # --- multi-view acquisition -------------------------------------------------------------
    positions: int = 20  # rotary-table positions over 360 deg (last = 0 deg = measuring position)
    supersampling: int = 2  # samples per pixel along each axis (anti-aliasing)
    texture_feature_mm: float = 0.3  # lattice of the finest paint octave (blobs ~0.15 mm, ~4 px)
    image_read_noise_dn: float = 1.0  # multi-view sensor read noise, 8-bit DN
    image_full_well_e: float = 10000.0  # electrons at 255 DN (shot noise)
    # --- ESPI -------------------------------------------------------------------------------
    wavelength_nm: float = 532.0  # laser wavelength
    illumination_direction: tuple[float, float, float] = (0.0, 0.0, -1.0)  # collimated, from the top
    phase_steps: int = 4  # frames per state
    phase_step_rad: float = -math.pi / 2  # reference shift between frames (paper's Eq. 1)
    phase_sign: int = 1  # delta_phi = phase_sign * 2 pi / lambda * e . u
    frame_rate_hz: float = 90.0  # camera frame rate
    speckle_size_px: float = 2.5  # mean speckle diameter, set by the aperture (pupil radius 1.22/size)
    reference_dn: float = 40.0  # reference-beam intensity, DN
    object_dn: float = 25.0  # mean object speckle intensity on a flat, normally lit spot, DN
    intensity_noise_dn: float = 2.0  # additive Gaussian noise of ESPI frames, DN
    decorrelation_per_um: float = 0.5  # fraction of the speckle renewed per um of displacement (0: none)
    espi_format: str = "h5"  # "h5" (espi/<cam>.h5) or "png" (espi/<cam>/<SSSSS>_<h>.png)
    # --- loading ----------------------------------------------------------------------------
    iop_start_mmhg: float = 5.0  # baseline IOP
    iop_end_mmhg: float = 30.0  # peak IOP
    iop_rate_mmhg_s: float = 1.0  # ramp rate
    unload: bool = False  # ramp back down to the baseline after the peak
    states: int = 60  # states sampled from the ramp (ignored with full_rate)
    full_rate: bool = False  # one state per phase-step cycle (90 fps / 4 frames: 562 states)
    peak_displacement_nm: float = 900.0  # largest |u| on the specimen at the peak IOP
    stiffening_mmhg: float = 15.0  # pressure scale of the stiffening (concave) load response
    rigid_body_nm: float = 0.0  # rigid-body translation at the peak IOP
    # --- truth ------------------------------------------------------------------------------
    truth_spacing_mm: float = 0.09  # spacing of the truth surface sample and mesh
    # --- markers ----------------------------------------------------------------------------
    marker_design: str = "disk_cross"  # one of MARKER_DESIGNS (disk_cross: red disk, black cross)

    def __post_init__(self):
        if self.specimen not in SPECIMENS:
            raise ValueError(f"specimen must be one of {SPECIMENS}, got {self.specimen!r}")
        if self.marker_design not in MARKER_DESIGNS:
            raise ValueError(f"marker_design must be one of {MARKER_DESIGNS}, got {self.marker_design!r}")
        if self.espi_format not in ("h5", "png"):
            raise ValueError(f"espi_format must be 'h5' or 'png', got {self.espi_format!r}")
        if self.n_cameras < 3 or self.n_cameras > len(self.camera_azimuths_deg):
            raise ValueError(
                f"n_cameras must be 3..{len(self.camera_azimuths_deg)} (one azimuth each), got {self.n_cameras}"
            )
        if self.positions < 3:
            raise ValueError(f"positions must be >= 3, got {self.positions}")
        if self.states < 2 and not self.full_rate:
            raise ValueError(f"states must be >= 2, got {self.states}")
        if self.phase_steps < 3:
            raise ValueError(f"phase_steps must be >= 3, got {self.phase_steps}")
        if self.phase_sign not in (1, -1):
            raise ValueError(f"phase_sign must be +1 or -1, got {self.phase_sign}")

    # --- derived ----------------------------------------------------------------------------
    @property
    def focal_px(self) -> float:
        """Nominal focal length in pixels."""
        return self.focal_length_mm / (self.pixel_size_um * 1e-3)

    @property
    def n_states(self) -> int:
        """Number of ESPI states written."""
        if self.full_rate:
            return len(_full_rate_ticks(self))
        return self.states

    def replace(self, **changes) -> "RigConfig":
        """A copy with ``changes`` (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "RigConfig":
        fields = {f.name for f in dataclasses.fields(cls)}
        kw = {}
        for k, v in d.items():
            if k not in fields:
                continue
            if isinstance(v, list):
                v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
            kw[k] = v
        return cls(**kw)

    @classmethod
    def preset(cls, specimen: str = "sclera", *, small: bool = False, **changes) -> "RigConfig":
        """The default rig for ``specimen``; ``small`` gives the fast test variant.

        The small variant keeps the field of view (320x256 pixels of 4x the pitch), uses 8
        table positions and 12 states, a coarser paint texture (same features per pixel) and a
        smaller peak displacement so that temporal unwrapping stays possible with so few states
        while the phase still wraps.
        """
        if specimen not in SPECIMENS:
            raise ValueError(f"specimen must be one of {SPECIMENS}, got {specimen!r}")
        kw: dict = {"specimen": specimen}
        if small:
            kw.update(
                width_px=320,
                height_px=256,
                pixel_size_um=19.2,
                positions=8,
                states=12,
                supersampling=3,
                texture_feature_mm=1.2,
                peak_displacement_nm=350.0,
                truth_spacing_mm=0.1,
            )
        kw.update(changes)
        return cls(**kw)


def _full_rate_ticks(cfg: RigConfig):
    import numpy as np

    period = cfg.phase_steps / cfg.frame_rate_hz
    ramp_s = (cfg.iop_end_mmhg - cfg.iop_start_mmhg) / cfg.iop_rate_mmhg_s
    total = ramp_s * (2 if cfg.unload else 1)
    return np.arange(int(math.floor(total / period + 1e-9))) * period
