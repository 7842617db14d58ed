"""Synthetic scenes for the matching and displacement tests (imported by tests/matching).

A sphere-cap shell (the paper's cornea / posterior sclera, radius 12 mm) seen by four OPENCV
cameras 30 deg from vertical (the paper's layout), under a collimated beam from above, with a
known smooth displacement field. Unwrapped phase maps are made independently of espi3d's
matching code: every pixel is cast (pixel_to_ray) onto the *analytic* sphere and the phase of
the hit point is (2 pi / lambda) e . u plus noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
from scipy import ndimage

from espi3d.camera import Camera, look_at, save_cameras
from espi3d.io import write_ply

R_MM = 12.0  # sphere radius (human eye)
THETA_MAX = np.deg2rad(60.0)  # polar extent of the cap
CENTER = np.array([0.0, 0.0, -R_MM])  # apex at the origin
WAVELENGTH_NM = 532.0
ILLUM = np.array([0.0, 0.0, -1.0])  # collimated, straight down


def cap_mesh(n_rings: int = 36, theta_max: float = THETA_MAX, radius: float = R_MM, center=CENTER):
    """UV-grid mesh of a sphere cap: a pole and rings; outward winding. Returns (V, F, normals)."""
    verts = [center + [0.0, 0.0, radius]]
    rings = []
    for i in range(1, n_rings + 1):
        th = theta_max * i / n_rings
        n_phi = max(6, int(round(2 * np.pi * np.sin(th) * n_rings / theta_max)))
        ph = np.arange(n_phi) * 2 * np.pi / n_phi + 0.5 * i
        ring = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.full(n_phi, np.cos(th))], axis=1)
        rings.append((len(verts), n_phi, ph))
        verts.extend(center + radius * ring)
    verts = np.array(verts)
    faces = []
    # fan around the pole, then strips between rings (by angular merge)
    s0, n0, _ = rings[0]
    for j in range(n0):
        faces.append((0, s0 + j, s0 + (j + 1) % n0))
    for (sa, na, pa), (sb, nb, pb) in zip(rings[:-1], rings[1:]):
        ia = ib = 0
        pa_u = np.mod(pa - pa[0], 2 * np.pi)
        pb_u = np.mod(pb - pa[0], 2 * np.pi)
        order_b = np.argsort(pb_u)
        pb_s = pb_u[order_b]
        while ia < na or ib < nb:
            a0 = sa + ia % na
            b0 = sb + order_b[ib % nb]
            na_ang = pa_u[ia + 1] if ia + 1 < na else 2 * np.pi + pa_u[0]
            nb_ang = pb_s[ib + 1] if ib + 1 < nb else 2 * np.pi + pb_s[0]
            if ib >= nb or (ia < na and na_ang <= nb_ang):
                faces.append((a0, b0, sa + (ia + 1) % na))
                ia += 1
            else:
                faces.append((a0, b0, sb + order_b[(ib + 1) % nb]))
                ib += 1
    faces = np.array(faces, dtype=np.int64)
    # make the winding outward
    fn = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    out = np.einsum("ij,ij->i", fn, verts[faces].mean(axis=1) - center)
    faces[out < 0] = faces[out < 0][:, [0, 2, 1]]
    normals = (verts - center) / radius
    return verts, faces, normals


def rig_cameras(tilt_deg: float = 30.0, distance_mm: float = 250.0, f_px: float = 2500.0,
                width: int = 320, height: int = 256, names=("cam1", "cam2", "cam3", "cam4")):
    cams = []
    for k, name in enumerate(names):
        az = np.deg2rad(45.0 + 90.0 * k)
        t = np.deg2rad(tilt_deg)
        c = distance_mm * np.array([np.sin(t) * np.cos(az), np.sin(t) * np.sin(az), np.cos(t)])
        R, tr = look_at(c, [0.0, 0.0, -3.0])
        params = (f_px * (1 + 0.002 * k), f_px, width / 2 + 3.0 - k, height / 2 - 2.0 + k,
                  -0.08, 0.02, 2e-4, -1e-4)
        cams.append(Camera(name, "OPENCV", width, height, params, R, tr))
    return cams


def displacement_field(points: np.ndarray, amplitude_nm: float = 400.0) -> np.ndarray:
    """(N, 3) smooth inflation-like field: mostly normal, with in-plane parts, nm."""
    n = (points - CENTER) / R_MM
    th = np.arccos(np.clip(n[:, 2], -1, 1))
    u = n * (1.0 - 0.3 * (th / THETA_MAX) ** 2)[:, None]
    u = u + 0.3 * np.stack([points[:, 0] / R_MM, 0.5 * points[:, 1] / R_MM, np.zeros(len(points))], axis=1)
    u = u + 0.2 * np.stack([-points[:, 1] / R_MM, points[:, 0] / R_MM, np.zeros(len(points))], axis=1)
    # an off-centre bulge (optic nerve head-like), so the field has no symmetry of the camera layout
    g = np.exp(-np.sum((points[:, :2] - [4.0, 2.0]) ** 2, axis=1) / (2 * 2.0**2))
    u = u + 0.8 * g[:, None] * n
    return amplitude_nm * u


def sensitivity_at(points, cam):
    o = cam.center_mm - points
    o /= np.linalg.norm(o, axis=1, keepdims=True)
    return o - ILLUM


def cast_sphere(cam: Camera):
    """Hit points (H, W, 3) of every pixel's ray on the analytic cap (NaN where it misses)."""
    rows, cols = np.mgrid[0:cam.height, 0:cam.width]
    xy = np.stack([cols.ravel() + 0.5, rows.ravel() + 0.5], axis=1)
    o, d = cam.pixel_to_ray(xy)
    oc = o - CENTER
    b = d @ oc
    c = oc @ oc - R_MM**2
    disc = b * b - c
    with np.errstate(invalid="ignore"):
        t = -b - np.sqrt(disc)
    p = o + t[:, None] * d
    n = (p - CENTER) / R_MM
    with np.errstate(invalid="ignore"):
        ok = (disc > 0) & (n[:, 2] >= np.cos(THETA_MAX))
    p[~ok] = np.nan
    return p.reshape(cam.height, cam.width, 3)


def correlated_noise(rng, shape, std, corr_px):
    """Gaussian noise low-passed like a phase-filter window, rescaled to ``std`` per pixel."""
    if corr_px <= 0:
        return rng.normal(0.0, std, shape)
    w = ndimage.gaussian_filter(rng.normal(0.0, 1.0, shape), corr_px, mode="wrap")
    return w * (std / w.std())


@dataclass
class Scene:
    cameras: list
    verts: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    scales: np.ndarray  # (S,) state amplitude factors
    amplitude_nm: float
    noise_rad: float
    phase: list = field(default_factory=list)  # per camera (S, H, W)
    mask: list = field(default_factory=list)
    modulation: list = field(default_factory=list)
    hits: list = field(default_factory=list)

    def u_true(self, points):
        return self.scales[:, None, None] * displacement_field(points, self.amplitude_nm)[None]


def make_scene(n_states=5, amplitude_nm=400.0, noise_rad=0.05, corr_px=2.0, seed=0, n_rings=36,
               phase_sign=1, wavelength_nm=WAVELENGTH_NM, cameras=None):
    rng = np.random.default_rng(seed)
    cams = cameras or rig_cameras()
    verts, faces, normals = cap_mesh(n_rings)
    scales = np.linspace(0.0, 1.0, n_states)
    sc = Scene(cams, verts, faces, normals, scales, amplitude_nm, noise_rad)
    for cam in cams:
        hit = cast_sphere(cam)
        ok = np.isfinite(hit[..., 0])
        ph = np.full((n_states, cam.height, cam.width), np.nan, np.float32)
        pts = hit[ok]
        e = sensitivity_at(pts, cam)
        base = displacement_field(pts, amplitude_nm)
        for s, a in enumerate(scales):
            clean = phase_sign * (2 * np.pi / wavelength_nm) * np.einsum("ij,ij->i", e, a * base)
            noise = correlated_noise(rng, (cam.height, cam.width), noise_rad, corr_px)[ok] if s > 0 else 0.0
            ph[s][ok] = clean + noise
        sc.phase.append(ph)
        sc.mask.append(np.broadcast_to(ok, ph.shape).astype(np.uint8))
        sc.modulation.append(np.where(ok, 0.5, 0.0).astype(np.float32))
        sc.hits.append(hit)
    return sc


def write_stage_inputs(sc: Scene, root: Path, *, phase_sign=1, wavelength_nm=WAVELENGTH_NM,
                       iop=None, swap_phase=None, attrs_wavelength=None, illumination=ILLUM,
                       sensitivity=None, camera_names=None, noise_factor=1.0):
    """Write cameras.json, shape/mesh.ply and phase/<cam>.h5 under ``root/results``; return a duck-typed exp."""
    res = root / "results"
    (res / "phase").mkdir(parents=True, exist_ok=True)
    save_cameras(res / "cameras.json", sc.cameras)
    write_ply(res / "shape" / "mesh.ply", sc.verts, sc.faces, normals=sc.normals)
    n_s = len(sc.scales)
    src = list(range(len(sc.cameras)))
    if swap_phase:
        a, b = swap_phase
        src[a], src[b] = src[b], src[a]
    for k, cam in enumerate(sc.cameras):
        j = src[k]
        with h5py.File(res / "phase" / f"{cam.name}.h5", "w") as f:
            f["phase_rad"] = sc.phase[j]
            f["mask"] = sc.mask[j]
            f["modulation"] = sc.modulation[j]
            f["mean_intensity"] = np.ones((cam.height, cam.width), np.float32)
            f["noise_rad"] = np.array([0.0] + [sc.noise_rad * noise_factor] * (n_s - 1), np.float32)
            f["refresh_states"] = np.zeros(0, np.int32)
            f.attrs["wavelength_nm"] = attrs_wavelength or wavelength_nm
            f.attrs["complete"] = 1
    names = camera_names or [c.name for c in sc.cameras]
    sens = sensitivity or [None] * len(names)
    specs = [SimpleNamespace(name=c.name, pixel_size_um=4.8, width_px=c.width, height_px=c.height,
                             sensitivity=s) for c, s in zip(sc.cameras, sens)][: len(names)]
    illum = np.asarray(illumination, dtype=float)
    return SimpleNamespace(
        root=root, results_dir=res, truth_dir=None, wavelength_nm=wavelength_nm, phase_sign=phase_sign,
        camera_names=names, cameras=specs, n_states=n_s,
        time_s=np.arange(n_s, dtype=float), iop_mmhg=np.asarray(iop if iop is not None else 5.0 + 5.0 * sc.scales),
        illumination_at=lambda p: np.broadcast_to(illum / np.linalg.norm(illum), np.shape(p)).copy(),
    )
