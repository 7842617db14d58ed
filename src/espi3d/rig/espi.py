"""ESPI frames of the virtual rig: a smooth reference beam and the object speckle field.

For camera ``k`` each pixel sees (through its centre ray, at the measuring position) a surface
point ``P``; the object field there is a circular-Gaussian speckle field ``O`` (white complex
noise low-passed by the circular pupil of the lens, so the mean speckle diameter is
``speckle_size_px``), scaled by the laser light the point returns, and its phase follows the
displacement:

    delta_phi = phase_sign * (2 pi / lambda) * e_k . u(P),   e_k = o_k - i.

Frame ``h`` (1-based) of a state is ``I_h = |R exp(-i (h - 1) delta) + O exp(i delta_phi)|^2``
with ``delta = phase_step_rad``, i.e. ``I_h = A + B cos(phi + (h - 1) delta)`` with
``phi = phi_speckle - phi_reference + delta_phi``, exactly the convention of
docs/experiment-format.md. All frames of a state share the state's displacement (no motion
during the phase-step cycle). Speckle decorrelation: the object field drifts from one independent
speckle realisation to the next as the local ``|u|`` grows (``decorrelation_per_um``), so the
correlation with the reference state falls as the specimen deforms. Pixels that see no specimen
receive no object light (the reference alone: no fringes).
"""

from __future__ import annotations

import math

import numpy as np

from ..camera import Camera
from .config import RigConfig
from .loading import amplitude_nm, load_factor, unit_field, _RIGID_DIRECTION
from .render import pixel_rays
from .specimens import Specimen, cast_rays
from ._kernels import _frames_kernel
from .texture import paint_albedo

__all__ = ["PixelGeometry", "pixel_geometry", "speckle_field", "EspiCamera"]


class PixelGeometry:
    """What each pixel of a camera sees at the measuring position.

    Attributes
    ----------
    points_mm : (H, W, 3) ndarray
        Surface point hit by the pixel's centre ray (NaN where none).
    normals : (H, W, 3) ndarray
    specimen : (H, W) bool
        The pixel sees the specimen (not the mount, the plate or nothing).
    sensitivity : (H, W, 3) ndarray
        ``e_k = o_k - i`` (0 off the specimen).
    """

    def __init__(self, points_mm, normals, specimen, sensitivity, primitive):
        self.points_mm = points_mm
        self.normals = normals
        self.specimen = specimen
        self.sensitivity = sensitivity
        self.primitive = primitive


def pixel_geometry(cfg: RigConfig, spec: Specimen, cam: Camera) -> PixelGeometry:
    """Cast each pixel's centre ray of ``cam`` (measuring pose) once."""
    H, W = cam.height, cam.width
    d = pixel_rays(cam, supersampling=1).reshape(-1, 3) @ cam.rotation
    t, idx, nrm = cast_rays(spec, cam.center_mm, d)
    is_spec = np.array([p.specimen for p in spec.primitives] + [False])[idx]
    pts = cam.center_mm + t[:, None] * d
    pts[idx < 0] = np.nan
    o = cam.center_mm - pts
    with np.errstate(invalid="ignore"):
        o /= np.linalg.norm(o, axis=1, keepdims=True)
    i = np.asarray(cfg.illumination_direction, dtype=np.float64)
    i = i / np.linalg.norm(i)
    e = o - i
    e[~is_spec] = 0.0
    return PixelGeometry(pts.reshape(H, W, 3), nrm.reshape(H, W, 3), is_spec.reshape(H, W), e.reshape(H, W, 3),
                         idx.reshape(H, W))


def speckle_field(shape: tuple[int, int], speckle_size_px: float, rng: np.random.Generator) -> np.ndarray:
    """Fully developed speckle: circular-Gaussian complex field with ``E|O|^2 = 1``.

    White complex noise is low-passed by a circular pupil of radius ``1.22 / speckle_size_px``
    cycles per pixel (the Airy disk of the aperture is the speckle).
    """
    H, W = shape
    noise = rng.standard_normal((H, W)) + 1j * rng.standard_normal((H, W))
    fy = np.fft.fftfreq(H)[:, None]
    fx = np.fft.fftfreq(W)[None, :]
    pupil = (fx * fx + fy * fy) <= (1.22 / speckle_size_px) ** 2
    field = np.fft.ifft2(np.fft.fft2(noise) * pupil)
    field /= np.sqrt(np.mean(np.abs(field) ** 2))
    return field.astype(np.complex64)


class EspiCamera:
    """Frame generator of one camera (state by state, so nothing large is held)."""

    def __init__(self, cfg: RigConfig, spec: Specimen, cam: Camera, cam_index: int):
        self.cfg = cfg
        self.cam = cam
        self.k = cam_index
        self.geo = pixel_geometry(cfg, spec, cam)
        H, W = cam.height, cam.width
        m = self.geo.specimen
        pts = self.geo.points_mm[m]
        # Phase per unit load factor and the displacement magnitude that drives decorrelation.
        U = np.zeros((H, W, 3))
        U[m] = amplitude_nm(cfg) * unit_field(spec, pts)
        rb = cfg.rigid_body_nm * _RIGID_DIRECTION
        self.u_unit = U + np.where(m[..., None], rb, 0.0)  # nm at g = 1
        k_wave = cfg.phase_sign * 2.0 * math.pi / cfg.wavelength_nm
        self.phase_unit = (k_wave * np.sum(self.geo.sensitivity * self.u_unit, axis=-1)).astype(np.float32)
        self.u_mag_unit = np.linalg.norm(self.u_unit, axis=-1).astype(np.float32)
        # Object intensity: laser light returned by the paint (obliquity n . -i, reflectance).
        refl = np.zeros((H, W))
        i = np.asarray(cfg.illumination_direction, dtype=np.float64)
        i = i / np.linalg.norm(i)
        obliq = np.clip(-(self.geo.normals[m] @ i), 0.0, 1.0)
        refl[m] = obliq * (0.6 + 0.4 * paint_albedo(pts, cfg.texture_feature_mm, cfg.seed))
        self.obj_amp = np.sqrt(cfg.object_dn * refl).astype(np.float32)
        # Smooth reference: a Gaussian-profile spherical beam (slowly varying amplitude and phase).
        yy, xx = np.mgrid[0:H, 0:W]
        rr = ((xx - W / 2) ** 2 + (yy - H / 2) ** 2) / (0.5 * (W * W + H * H) / 4)
        self.ref_amp = np.sqrt(cfg.reference_dn * np.exp(-0.35 * rr)).astype(np.float32)
        self.ref_phase = (3.0 * rr + 0.7 * (xx / W)).astype(np.float32)
        self.ref = np.stack([self.ref_amp * np.exp(1j * (self.ref_phase - h * cfg.phase_step_rad))
                             for h in range(cfg.phase_steps)]).astype(np.complex64)
        self._fields: dict[int, np.ndarray] = {}

    def _field(self, j: int) -> np.ndarray:
        if j not in self._fields:
            rng = np.random.default_rng([self.cfg.seed, 2, self.k, j])
            self._fields[j] = speckle_field((self.cam.height, self.cam.width), self.cfg.speckle_size_px, rng)
        return self._fields[j]

    def _field_stack(self, g: float) -> np.ndarray:
        """The independent speckle realisations the object field passes through up to ``g``."""
        d_max = self.cfg.decorrelation_per_um * 1e-3 * abs(g) * float(self.u_mag_unit.max(initial=0.0))
        n = int(np.floor(d_max)) + 2
        for old in [x for x in self._fields if x < int(np.floor(d_max)) - 1]:
            del self._fields[old]
        return np.stack([self._field(j) for j in range(n)])

    def frames(self, state: int, iop_mmhg: float) -> np.ndarray:
        """(N, H, W) uint8 frames of one state."""
        cfg = self.cfg
        g = float(load_factor(cfg, iop_mmhg))
        fields = self._field_stack(g)
        rng = np.random.default_rng([cfg.seed, 3, self.k, state])
        noise = rng.standard_normal((cfg.phase_steps, self.cam.height, self.cam.width), dtype=np.float32)
        out = np.empty((cfg.phase_steps, self.cam.height, self.cam.width), dtype=np.uint8)
        _frames_kernel(g, max(cfg.decorrelation_per_um, 0.0) * 1e-3, self.obj_amp, self.phase_unit, self.u_mag_unit,
                       fields, self.ref, noise, np.float32(cfg.intensity_noise_dn), out)
        return out




def true_phase(rig, camera: str, states) -> np.ndarray:
    """Truth phase change (rad) vs state 0 of every pixel of a camera: what Eq. (1) should give.

    ``phase_sign * 2 pi / lambda * e_k . u(P)`` at the surface point ``P`` the pixel's centre
    sees at the measuring position; NaN where the pixel sees no specimen.

    Parameters
    ----------
    rig : RigConfig, dict, str or Path
        As for :func:`espi3d.rig.true_displacement` (the experiment folder works).
    camera : str
        Camera name (``cam1`` ...).
    states : int or (S,) int array

    Returns
    -------
    (H, W) float64 ndarray for a scalar state, (S, H, W) for an array.
    """
    from .loading import _as_config, schedule
    from .render import make_cameras
    from .specimens import build_specimen

    cfg = _as_config(rig)
    spec = build_specimen(cfg)
    cams = {c.name: c for c in make_cameras(cfg, spec)}
    if camera not in cams:
        raise ValueError(f"camera must be one of {sorted(cams)}, got {camera!r}")
    geo = pixel_geometry(cfg, spec, cams[camera])
    m = geo.specimen
    _, iop = schedule(cfg)
    st = np.asarray(states)
    g = np.atleast_1d(load_factor(cfg, iop[st]))
    u1 = amplitude_nm(cfg) * unit_field(spec, geo.points_mm[m]) + cfg.rigid_body_nm * _RIGID_DIRECTION
    k_wave = cfg.phase_sign * 2.0 * math.pi / cfg.wavelength_nm
    ph1 = k_wave * np.sum(geo.sensitivity[m] * u1, axis=1)
    out = np.full((len(g),) + m.shape, np.nan)
    out[:, m] = g[:, None] * ph1[None, :]
    return out[0] if st.ndim == 0 else out
