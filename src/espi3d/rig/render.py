"""Cameras of the virtual rig and the multi-view images (dark-field diffuse lighting).

Every pixel is the mean of ``supersampling**2`` rays cast through a stratified grid of points
in the pixel (anti-aliasing); each ray hits the specimen, its mount or the target plate, whose
albedo comes from the 3D paint texture (or the printed pattern and the markers on the plate).
The rays use the same camera model as the truth (:meth:`espi3d.camera.Camera.pixel_to_ray`), so
a truth point projects onto the pixel that shows it.
"""

from __future__ import annotations

import math

import numpy as np

from ..camera import Camera, look_at
from .config import RigConfig
from ._kernels import _MARKER_BLACK, _MARKER_RED, _MARKER_WHITE, _albedo_many, _render_kernel, _undistort_opencv
from .specimens import Specimen, scene_arrays

__all__ = ["make_cameras", "principal_offsets_px", "markers_out_of_view", "rz", "table_angles_deg", "position_camera",
           "pixel_rays", "render_view",
           "shade", "surface_albedo", "marker_arrays", "marker_ids", "ARUCO_DICTIONARY"]

ARUCO_DICTIONARY = "DICT_4X4_50"  # the coded markers of marker_design = "aruco"


def marker_ids(cfg: RigConfig, specimen: Specimen) -> dict[str, str]:
    """The name of each marker in ``experiment.toml``: its id (``M1``...) or, coded, its code (``1``...)."""
    if cfg.marker_design == "aruco":
        return {k: str(i + 1) for i, k in enumerate(specimen.markers_mm)}
    return {k: k for k in specimen.markers_mm}


def marker_arrays(cfg: RigConfig, specimen: Specimen) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The markers as the albedo kernel draws them: centres (M, 2), design parameters (6,), cells (M, G, G).

    ``disk_cross``: a red disk with a black cross; ``dark_disk_bright_cross``: a black disk with a
    white cross (the other polarity, as an independent simulator drew them); ``aruco``: the codes
    of :func:`marker_ids` of ``ARUCO_DICTIONARY`` (a black square of side the disk's diameter,
    in a white quiet zone one cell wide).
    """
    centres = np.ascontiguousarray(np.stack([m[:2] for m in specimen.markers_mm.values()]))
    r, hw = specimen.marker_radius_mm, specimen.cross_half_width_mm
    if cfg.marker_design == "aruco":
        import cv2

        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, ARUCO_DICTIONARY))
        cells = d.markerSize + 2  # the code and its black border
        pats = []
        for code in marker_ids(cfg, specimen).values():
            bits = cv2.aruco.generateImageMarker(d, int(code), cells, borderBits=1) > 127
            pats.append(np.pad(np.where(bits, _MARKER_WHITE, _MARKER_BLACK), 1, constant_values=_MARKER_WHITE))
        half = r * (cells + 2) / cells
        return centres, np.array([r * r, hw, 0.0, 0.0, half, 1.0]), np.ascontiguousarray(np.stack(pats))
    disk, cross = (_MARKER_BLACK, _MARKER_WHITE) if cfg.marker_design == "dark_disk_bright_cross" else (_MARKER_RED, _MARKER_BLACK)
    return centres, np.array([r * r, hw, disk, cross, 0.0, 0.0]), np.zeros((len(centres), 1, 1))



def rz(angle_deg: float) -> np.ndarray:
    """(3, 3) rotation about +Z by ``angle_deg``."""
    a = math.radians(angle_deg)
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def table_angles_deg(cfg: RigConfig) -> np.ndarray:
    """(P,) table angle of each multi-view position; the last is 0 (the measuring position)."""
    step = 360.0 / cfg.positions
    return np.mod(np.arange(1, cfg.positions + 1) * step, 360.0)


def make_cameras(cfg: RigConfig, specimen: Specimen) -> list[Camera]:
    """The cameras at the measuring position (``cam_from_world`` in the world frame)."""
    if cfg.distance_mm is None:
        return _make_cameras(cfg, specimen, auto_distance_mm(cfg, specimen))
    return _make_cameras(cfg, specimen, cfg.distance_mm)


def auto_distance_mm(cfg: RigConfig, specimen: Specimen, margin: float = 0.03) -> float:
    """Shortest camera distance (1 mm steps) at which every marker disk is in every image.

    ``margin`` is the fraction of the image kept free at each border.
    """
    markers = np.stack(list(specimen.markers_mm.values()))
    for dist in np.arange(120.0, 600.0, 1.0):
        cams = _make_cameras(cfg, specimen, float(dist))
        ok = True
        for cam in cams:
            xy, z = cam.project(markers)
            r = specimen.marker_radius_mm * cam.intrinsics["fx"] / z
            lo_x, lo_y = margin * cam.width, margin * cam.height
            if (np.any(xy[:, 0] - r < lo_x) or np.any(xy[:, 0] + r > cam.width - lo_x)
                    or np.any(xy[:, 1] - r < lo_y) or np.any(xy[:, 1] + r > cam.height - lo_y)):
                ok = False
                break
        # and what the writer checks (a coded square's corners, small frames): a distance that
        # met the first test and passes this one is the one it always was
        if ok and markers_out_of_view(cams, specimen, cfg) is None:
            return float(dist)
    raise ValueError("no camera distance up to 600 mm frames all markers")


def markers_out_of_view(cams, specimen: Specimen, cfg: RigConfig) -> str | None:
    """The first camera that does not see every marker whole at the measuring position, else None."""
    # A coded square's corners lie sqrt(2) disk radii from its centre.
    extent_mm = specimen.marker_radius_mm * (math.sqrt(2.0) if cfg.marker_design == "aruco" else 1.0)
    markers = np.stack(list(specimen.markers_mm.values()))
    for cam in cams:
        xy, z = cam.project(markers)
        r_px = extent_mm * cam.intrinsics["fx"] / np.median(z)
        if not np.all(cam.in_image(xy, margin_px=r_px + 2)):
            return cam.name
    return None


def _make_cameras(cfg: RigConfig, specimen: Specimen, distance_mm: float) -> list[Camera]:
    aim = np.array([0.0, 0.0, specimen.aim_z_mm if cfg.aim_z_mm is None else cfg.aim_z_mm])
    tilt = math.radians(cfg.camera_angle_deg)
    px_mm = cfg.pixel_size_um * 1e-3
    cams = []
    for k in range(cfg.n_cameras):
        az = math.radians(cfg.camera_azimuths_deg[k])
        centre = aim + distance_mm * np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt)])
        R, t = look_at(centre, aim)
        f = (cfg.focal_length_mm + cfg.focal_spread_mm[k % len(cfg.focal_spread_mm)]) / px_mm
        k1, k2, p1, p2 = cfg.distortion[k % len(cfg.distortion)]
        if cfg.principal_offset_max_px is None:
            ox, oy = cfg.principal_offsets_um[k % len(cfg.principal_offsets_um)]
            cx, cy = cfg.width_px / 2 + ox / cfg.pixel_size_um, cfg.height_px / 2 + oy / cfg.pixel_size_um
        else:
            dx, dy = principal_offsets_px(cfg)[k]
            cx, cy = cfg.width_px / 2 + dx, cfg.height_px / 2 + dy
        params = (f, f, cx, cy, k1, k2, p1, p2)
        cams.append(Camera(f"cam{k + 1}", "OPENCV", cfg.width_px, cfg.height_px, params, R, t))
    return cams


def principal_offsets_px(cfg: RigConfig) -> np.ndarray:
    """(n_cameras, 2) principal-point offsets from the image centre, px.

    Drawn by the seed, uniform in ``[-principal_offset_max_px, +principal_offset_max_px]`` along
    each axis per camera, when that is set; else the ``principal_offsets_um`` table (over the pitch).
    """
    if cfg.principal_offset_max_px is None:
        um = np.array([cfg.principal_offsets_um[k % len(cfg.principal_offsets_um)] for k in range(cfg.n_cameras)])
        return um / cfg.pixel_size_um
    rng = np.random.default_rng([cfg.seed, 7])
    return rng.uniform(-1.0, 1.0, (cfg.n_cameras, 2)) * cfg.principal_offset_max_px


def position_camera(cam: Camera, angle_deg: float) -> Camera:
    """Camera ``cam`` seen from the specimen frame with the table at ``angle_deg``.

    ``cam_from_world_p = cam_from_world_meas * Rz(angle)``: the table turns the specimen (and
    the plate) by ``angle`` about +Z, which is the same as turning the camera by ``-angle``.
    """
    return Camera(cam.name, cam.model, cam.width, cam.height, cam.params, cam.rotation @ rz(angle_deg), cam.translation_mm)




def camera_rays(cam: Camera, xy: np.ndarray) -> np.ndarray:
    """Unit ray directions in the *camera* frame of pixels ``xy`` (N, 2), COLMAP convention.

    The inverse of :meth:`Camera.project` up to the pose (same model as
    :meth:`Camera.pixel_to_ray`, solved with an analytic Newton step for OPENCV).
    """
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    if cam.model != "OPENCV":
        _, d = cam.pixel_to_ray(xy)
        return d @ cam.rotation.T
    fx, fy, cx, cy, k1, k2, p1, p2 = cam.params
    uvd = np.stack([(xy[:, 0] - cx) / fx, (xy[:, 1] - cy) / fy], axis=1)
    uv = np.empty_like(uvd)
    _undistort_opencv(uvd, k1, k2, p1, p2, uv)
    rays = np.concatenate([uv, np.ones((len(uv), 1))], axis=1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return rays


def pixel_rays(cam: Camera, rows: np.ndarray | None = None, supersampling: int = 1) -> np.ndarray:
    """Unit ray directions in the camera frame through a stratified grid in each pixel.

    Parameters
    ----------
    cam : Camera
    rows : (R,) int ndarray, optional
        Image rows to cover (all by default).
    supersampling : int
        ``s``: ``s x s`` rays per pixel at offsets ``(i + 0.5) / s``; ``1`` gives the pixel centre.

    Returns
    -------
    (R, W, s*s, 3) float64 ndarray
        In the camera frame, so one set serves every table position.
    """
    rows = np.arange(cam.height) if rows is None else np.asarray(rows)
    s = int(supersampling)
    off = (np.arange(s) + 0.5) / s
    oy, ox = np.meshgrid(off, off, indexing="ij")
    x = np.arange(cam.width)[None, :, None] + ox.reshape(1, 1, -1)
    y = rows[:, None, None] + oy.reshape(1, 1, -1)
    x, y = np.broadcast_arrays(x, y)
    xy = np.stack([x.ravel(), y.ravel()], axis=1)
    return camera_rays(cam, xy).reshape(len(rows), cam.width, s * s, 3)


def shade(normals: np.ndarray) -> np.ndarray:
    """Diffuse dark-field lighting (LED ring around the specimen, symmetric about Z).

    Low-angle light: a surface facing up gets 0.55, a surface facing sideways 1.0. The ring is
    symmetric about the table axis, so a point keeps its shading in every table position.
    """
    nz = np.clip(normals[:, 2], -1.0, 1.0)
    return 0.55 + 0.45 * np.sqrt(1.0 - nz * nz)


def material_table(cfg: RigConfig) -> np.ndarray:
    """(3, 5) texture of each material: feature_mm, seed, low, high, contrast."""
    f = cfg.texture_feature_mm
    s = cfg.seed
    return np.array([
        [f, s & 0x7FFFFFFF, 0.12, 0.92, 1.6],  # paint (paint_albedo defaults)
        [2.5 * f, (s + 101) & 0x7FFFFFFF, 0.18, 0.55, 1.6],  # mount
        [2.0 * f, (s + 202) & 0x7FFFFFFF, 0.08, 0.80, 2.5],  # printed plate pattern
    ], dtype=np.float64)






def surface_albedo(cfg: RigConfig, specimen: Specimen, points: np.ndarray, material: np.ndarray) -> np.ndarray:
    """Albedo at scene points (specimen frame) of the given materials (as the renderer sees them)."""
    pts = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3)
    mat = np.ascontiguousarray(material, dtype=np.int64).reshape(-1)
    return _albedo_many(mat, pts, material_table(cfg), *marker_arrays(cfg, specimen))


def render_radiance(cfg: RigConfig, specimen: Specimen, cam_p: Camera, dirs_cam: np.ndarray) -> np.ndarray:
    """Mean radiance (0..1) per pixel of rays ``dirs_cam`` (R, W, S, 3) from camera ``cam_p``."""
    R_, W_, S_ = dirs_cam.shape[:3]
    kinds, params, mats = scene_arrays(specimen)
    out = np.empty(R_ * W_)
    _render_kernel(np.ascontiguousarray(cam_p.center_mm), np.ascontiguousarray(cam_p.rotation),
                   np.ascontiguousarray(dirs_cam.reshape(R_ * W_, S_, 3)), kinds, params, mats, material_table(cfg),
                   *marker_arrays(cfg, specimen), out)
    return out.reshape(R_, W_)


def render_view(cfg: RigConfig, specimen: Specimen, cam_p: Camera, rays_cam, rng: np.random.Generator,
                chunk_rows: int = 256) -> np.ndarray:
    """One 8-bit multi-view image.

    Parameters
    ----------
    cfg : RigConfig
    specimen : Specimen
    cam_p : Camera
        The camera at this table position (see :func:`position_camera`).
    rays_cam : callable or ndarray
        ``rays_cam(rows) -> (R, W, S, 3)`` camera-frame ray directions (or the full array).
    rng : numpy Generator
        Sensor noise.

    Returns
    -------
    (H, W) uint8 ndarray
    """
    H = cam_p.height
    rad = np.empty((H, cam_p.width))
    for r0 in range(0, H, chunk_rows):
        rows = np.arange(r0, min(H, r0 + chunk_rows))
        dirs = rays_cam(rows) if callable(rays_cam) else rays_cam[rows]
        rad[rows] = render_radiance(cfg, specimen, cam_p, dirs)
    dn = 255.0 * rad
    # Shot noise (Poisson, approximated as Gaussian) plus read noise.
    sigma = np.sqrt(cfg.image_read_noise_dn ** 2 + dn * (255.0 / cfg.image_full_well_e))
    dn = dn + sigma * rng.standard_normal(dn.shape)
    return np.clip(np.rint(dn), 0, 255).astype(np.uint8)
