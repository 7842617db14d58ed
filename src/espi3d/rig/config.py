"""Options of the virtual ESPI-3D rig (:class:`RigConfig`) and its named presets.

All lengths in mm unless the name says otherwise; the world frame is Z up with the rotary-table
axis on the Z axis and the specimen apex near the origin.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

__all__ = ["RigConfig", "SPECIMENS", "MARKER_DESIGNS", "MARKER_LAYOUTS", "RIGS", "rig_preset", "beam_direction"]

SPECIMENS = ("sclera", "cornea", "ball", "pyramid")
# The markers on the plate: a red disk with a black cross (the paper's), a black disk with a white
# cross (the other polarity), or coded squares (ArUco DICT_4X4_50, ids 1..M).
MARKER_DESIGNS = ("disk_cross", "dark_disk_bright_cross", "aruco")
# Where the four markers sit: near the plate's corners at 225, 308, 45, 143 deg (asymmetric, so
# that identical markers can be told apart) or on a square (225, 315, 45, 135 deg).
MARKER_LAYOUTS = ("asymmetric", "square")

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
    n_cameras: int = 4  # cameras on a ring around the Z axis (3..6)
    # azimuth of each camera (None: evenly spread from 45 deg, 360 / n_cameras apart; resolved
    # on construction, so the config always holds the tuple)
    camera_azimuths_deg: tuple[float, ...] | None = None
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
    # (the three per-camera tables repeat from the first camera beyond four cameras)
    # principal-point offsets drawn by the seed, uniform in [-max, max] px along each axis per
    # camera (None: the ``principal_offsets_um`` table)
    principal_offset_max_px: float | None = None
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
    marker_layout: str = "asymmetric"  # one of MARKER_LAYOUTS
    # --- specimen geometry of the rig family (None: the specimen's own) ---------------------
    rim_angle_deg: float | None = None  # polar angle of the shell's lowest visible circle (clamp; sclera 60)
    field_base_angle_deg: float | None = None  # polar angle where the displacement field is clamped (None: the rim)
    stump_height_mm: float | None = None  # optic-nerve stump height above the shell (sclera 1.2, others none; 0: none)
    stump_radius_mm: float | None = None  # stump radius where its axis meets the shell (1.5)
    stump_tilt_deg: float = 0.0  # tilt of the stump's axis from the vertical
    stump_tilt_azimuth_deg: float = 0.0  # azimuth towards which the stump leans
    stump_flank_deg: float = 0.0  # flank's angle to the stump axis (0: a cylinder; > 0 narrows to the top)
    family: str | None = None  # name of the rig-family member (RIGS) it was made from, if any

    def __post_init__(self):
        if self.specimen not in SPECIMENS:
            raise ValueError(f"specimen must be one of {SPECIMENS}, got {self.specimen!r}")
        if self.marker_design not in MARKER_DESIGNS:
            raise ValueError(f"marker_design must be one of {MARKER_DESIGNS}, got {self.marker_design!r}")
        if self.espi_format not in ("h5", "png"):
            raise ValueError(f"espi_format must be 'h5' or 'png', got {self.espi_format!r}")
        if self.marker_layout not in MARKER_LAYOUTS:
            raise ValueError(f"marker_layout must be one of {MARKER_LAYOUTS}, got {self.marker_layout!r}")
        if self.camera_azimuths_deg is None:
            if not 3 <= self.n_cameras <= 6:
                raise ValueError(f"n_cameras must be 3..6, got {self.n_cameras}")
            object.__setattr__(self, "camera_azimuths_deg",
                               tuple(45.0 + 360.0 * k / self.n_cameras for k in range(self.n_cameras)))
        else:
            object.__setattr__(self, "camera_azimuths_deg", tuple(float(a) for a in self.camera_azimuths_deg))
        if self.n_cameras < 3 or self.n_cameras > len(self.camera_azimuths_deg):
            raise ValueError(
                f"n_cameras must be 3..{len(self.camera_azimuths_deg)} (one azimuth each), got {self.n_cameras}"
            )
        if self.principal_offset_max_px is not None and not self.principal_offset_max_px >= 0:
            raise ValueError(f"principal_offset_max_px must be >= 0, got {self.principal_offset_max_px}")
        if self.rim_angle_deg is not None and not 20.0 <= self.rim_angle_deg <= 120.0:
            raise ValueError(f"rim_angle_deg must be in [20, 120], got {self.rim_angle_deg}")
        if self.stump_height_mm is not None and self.stump_height_mm < 0:
            raise ValueError(f"stump_height_mm must be >= 0, got {self.stump_height_mm}")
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
        """The fields as a dict (JSON-ready); the rig family's fields only where not at their defaults.

        Leaving them out at their defaults keeps the bytes of ``truth/`` of a default rig as
        they were before the family existed (``from_dict`` restores the defaults).
        """
        d = dataclasses.asdict(self)
        for f in dataclasses.fields(self):
            if f.name in _FAMILY_FIELDS and d[f.name] == f.default:
                del d[f.name]
        return d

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

    @classmethod
    def family_member(cls, name: str, specimen: str | None = None, *, small: bool = False, **changes) -> "RigConfig":
        """The rig-family member ``name`` (:data:`RIGS`), its changes applied to the specimen's preset.

        ``specimen`` overrides the member's specimen; ``changes`` are applied last.
        """
        return rig_preset(name, specimen, small=small, **changes)


# Fields added with the rig family: written by to_dict only where they differ from the default.
_FAMILY_FIELDS = frozenset({
    "principal_offset_max_px", "marker_layout", "rim_angle_deg", "field_base_angle_deg", "stump_height_mm",
    "stump_radius_mm", "stump_tilt_deg", "stump_tilt_azimuth_deg", "stump_flank_deg", "family",
})


def beam_direction(tilt_deg: float, azimuth_deg: float = 0.0) -> tuple[float, float, float]:
    """Propagation direction of a collimated beam tilted ``tilt_deg`` from straight down.

    The beam comes from the side of azimuth ``azimuth_deg`` (deg from +X towards +Y), so it
    travels towards the opposite side: ``(-sin t cos a, -sin t sin a, -cos t)``.
    """
    t, a = math.radians(tilt_deg), math.radians(azimuth_deg)
    return (-math.sin(t) * math.cos(a), -math.sin(t) * math.sin(a), -math.cos(t))


# The rig family: each member a set of RigConfig changes from the specimen's preset (see
# RigConfig.preset), so tests and benchmarks do not depend on one geometry. ``specimen`` in a
# member is its default specimen.
RIGS: dict[str, dict] = {
    # today's rig (four cameras at 30 deg, 532 nm, red disks with black crosses)
    "default": {},
    # the independent simulator's rig (issue 18): five cameras at 25 deg, a HeNe laser,
    # principal points off by up to 6 px, a beam tilted 8 deg, a tilted stump with steep flanks,
    # dark disks with bright crosses
    "five_cam_25deg_633nm_offsets": {
        "n_cameras": 5, "camera_angle_deg": 25.0, "wavelength_nm": 632.8, "principal_offset_max_px": 6.0,
        "illumination_direction": beam_direction(8.0, 30.0), "marker_design": "dark_disk_bright_cross",
        "stump_height_mm": 0.8, "stump_tilt_deg": 15.0, "stump_tilt_azimuth_deg": 60.0, "stump_flank_deg": 8.0,
    },
    # the fewest cameras the chain accepts: every covered point a 3-tuple
    "three_cam": {"n_cameras": 3},
    # six cameras at 35 deg and a tall stump leaning 20 deg with steep flanks
    "six_cam_steep_stump": {
        "n_cameras": 6, "camera_angle_deg": 35.0, "stump_height_mm": 1.6, "stump_tilt_deg": 20.0,
        "stump_tilt_azimuth_deg": 200.0, "stump_flank_deg": 5.0,
    },
    # the shell continues down to 82 deg from the pole (its lowest mm seen at grazing angles)
    # and is clamped below what is seen, so the rim moves
    "grazing_rim": {"rim_angle_deg": 82.0, "field_base_angle_deg": 100.0},
    # coded targets on a square: no layout asymmetry needed; a beam tilted 10 deg
    "aruco_square": {"marker_design": "aruco", "marker_layout": "square",
                     "illumination_direction": beam_direction(10.0, 120.0)},
}


def rig_preset(name: str, specimen: str | None = None, *, small: bool = False, **changes) -> RigConfig:
    """The :class:`RigConfig` of rig-family member ``name`` (one of :data:`RIGS`).

    Parameters
    ----------
    name : str
        A key of :data:`RIGS`.
    specimen : str, optional
        The specimen (default: the member's, else ``sclera``).
    small : bool
        The fast test variant (:meth:`RigConfig.preset`).
    **changes
        Further field changes, applied last.
    """
    if name not in RIGS:
        raise ValueError(f"unknown rig {name!r}; the family: {', '.join(RIGS)}")
    member = dict(RIGS[name])
    spec = specimen or member.pop("specimen", "sclera")
    member.pop("specimen", None)
    if name != "default":
        member["family"] = name
    member.update(changes)
    return RigConfig.preset(spec, small=small, **member)


def _full_rate_ticks(cfg: RigConfig):
    import numpy as np

    period = cfg.phase_steps / cfg.frame_rate_hz
    ramp_s = (cfg.iop_end_mmhg - cfg.iop_start_mmhg) / cfg.iop_rate_mmhg_s
    total = ramp_s * (2 if cfg.unload else 1)
    return np.arange(int(math.floor(total / period + 1e-9))) * period
