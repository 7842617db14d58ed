"""Camera model of Eq. (3): pinhole projection with lens distortion, in COLMAP's conventions.

One :class:`Camera` is a physical camera at one pose: intrinsics and distortion in COLMAP's
parameter order, and the rigid transform ``cam_from_world`` (rotation, translation in mm) that
maps world points (WCS, mm) into the camera frame (CCS_k, mm; z along the optical axis).

Conventions (written down once, used everywhere in espi3d):

* Pixel coordinates are ``(x, y)`` = (column, row) as COLMAP uses them: the top-left *corner* of
  the image is ``(0, 0)`` and the centre of pixel ``[row, col]`` is ``(col + 0.5, row + 0.5)``.
  Use :func:`pixel_to_index` to go to array indices.
* Transforms are named target-from-source: ``x_cam = R @ X_world + t`` with ``R, t`` from
  ``cam_from_world``; the camera centre in the world is ``-R.T @ t``.
* Supported models, with COLMAP's parameter order: ``SIMPLE_PINHOLE (f, cx, cy)``,
  ``PINHOLE (fx, fy, cx, cy)``, ``SIMPLE_RADIAL (f, cx, cy, k)``, ``RADIAL (f, cx, cy, k1, k2)``,
  ``OPENCV (fx, fy, cx, cy, k1, k2, p1, p2)``,
  ``FULL_OPENCV (fx, fy, cx, cy, k1, k2, p1, p2, k3, k4, k5, k6)``. The distortion formulas are
  those of COLMAP's ``src/colmap/sensor/models.h`` (Brown-Conrady radial + tangential), so a
  point lands where COLMAP would put it.

The JSON schema of ``cameras.json`` (truth and results alike) is::

    {"cameras": {"cam1": {"model": "OPENCV", "width": 1280, "height": 1024,
                          "params": [...],
                          "cam_from_world": {"rotation": [[...], [...], [...]],
                                             "translation_mm": [tx, ty, tz]}}, ...},
     ...any extra top-level keys...}
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import Espi3dError

__all__ = [
    "CAMERA_MODELS",
    "Camera",
    "distort",
    "undistort",
    "pixel_to_index",
    "load_cameras",
    "save_cameras",
    "look_at",
]

#: COLMAP camera model name -> parameter names, in COLMAP's order.
CAMERA_MODELS: dict[str, tuple[str, ...]] = {
    "SIMPLE_PINHOLE": ("f", "cx", "cy"),
    "PINHOLE": ("fx", "fy", "cx", "cy"),
    "SIMPLE_RADIAL": ("f", "cx", "cy", "k1"),
    "RADIAL": ("f", "cx", "cy", "k1", "k2"),
    "OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"),
    "FULL_OPENCV": ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
}


def _named(model: str, params) -> dict[str, float]:
    names = CAMERA_MODELS[model]
    d = dict(zip(names, (float(p) for p in params)))
    if "f" in d:
        d["fx"] = d["fy"] = d["f"]
    return d


def _dist_coeffs(model: str, params) -> dict[str, float]:
    d = _named(model, params)
    return {k: d.get(k, 0.0) for k in ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")}


def distort(uv: np.ndarray, model: str, params) -> np.ndarray:
    """Apply the lens distortion of ``model`` to normalised image coordinates.

    Parameters
    ----------
    uv : (..., 2) ndarray
        Undistorted normalised coordinates ``(x/z, y/z)``.
    model : str
        A key of :data:`CAMERA_MODELS`.
    params : sequence of float
        The model's parameters in COLMAP order (only the distortion terms are used).

    Returns
    -------
    (..., 2) ndarray
        Distorted normalised coordinates.
    """
    c = _dist_coeffs(model, params)
    u = uv[..., 0]
    v = uv[..., 1]
    r2 = u * u + v * v
    num = 1.0 + r2 * (c["k1"] + r2 * (c["k2"] + r2 * c["k3"]))
    den = 1.0 + r2 * (c["k4"] + r2 * (c["k5"] + r2 * c["k6"]))
    radial = num / den
    uv2 = 2.0 * u * v
    du = u * radial + c["p1"] * uv2 + c["p2"] * (r2 + 2.0 * u * u)
    dv = v * radial + c["p2"] * uv2 + c["p1"] * (r2 + 2.0 * v * v)
    return np.stack([du, dv], axis=-1)


def undistort(uvd: np.ndarray, model: str, params, iterations: int = 40) -> np.ndarray:
    """Invert :func:`distort` by Newton iterations with a numerical Jacobian.

    Parameters
    ----------
    uvd : (..., 2) ndarray
        Distorted normalised coordinates.
    model, params
        As for :func:`distort`.
    iterations : int, optional
        Upper bound on Newton steps; it stops early at 1e-14 change.

    Returns
    -------
    (..., 2) ndarray
        Undistorted normalised coordinates.
    """
    uvd = np.asarray(uvd, dtype=np.float64)
    if model in ("SIMPLE_PINHOLE", "PINHOLE"):
        return uvd.copy()
    uv = uvd.copy()
    eps = 1e-7
    for _ in range(iterations):
        f0 = distort(uv, model, params) - uvd
        fu = (distort(uv + [eps, 0.0], model, params) - uvd - f0) / eps
        fv = (distort(uv + [0.0, eps], model, params) - uvd - f0) / eps
        a, c = fu[..., 0], fu[..., 1]
        b, d = fv[..., 0], fv[..., 1]
        det = a * d - b * c
        det = np.where(np.abs(det) < 1e-12, 1e-12, det)
        step_u = (d * f0[..., 0] - b * f0[..., 1]) / det
        step_v = (-c * f0[..., 0] + a * f0[..., 1]) / det
        uv[..., 0] -= step_u
        uv[..., 1] -= step_v
        if np.nanmax(np.abs(step_u), initial=0) < 1e-14 and np.nanmax(np.abs(step_v), initial=0) < 1e-14:
            break
    return uv


def pixel_to_index(xy: np.ndarray) -> np.ndarray:
    """COLMAP pixel coordinates ``(x, y)`` -> fractional array indices ``(row, col)``."""
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack([xy[..., 1] - 0.5, xy[..., 0] - 0.5], axis=-1)


@dataclass(frozen=True)
class Camera:
    """A calibrated camera at one pose (Eq. 3).

    Parameters
    ----------
    name : str
        Camera name, as in ``experiment.toml``.
    model : str
        COLMAP model name, a key of :data:`CAMERA_MODELS`.
    width, height : int
        Image size in pixels.
    params : tuple of float
        Model parameters in COLMAP order (focal lengths and principal point in pixels).
    rotation : (3, 3) ndarray
        Rotation of ``cam_from_world``.
    translation_mm : (3,) ndarray
        Translation of ``cam_from_world`` in mm.
    """

    name: str
    model: str
    width: int
    height: int
    params: tuple[float, ...]
    rotation: np.ndarray = field(repr=False)
    translation_mm: np.ndarray = field(repr=False)

    def __post_init__(self):
        if self.model not in CAMERA_MODELS:
            raise ValueError(f"unknown camera model {self.model!r}; allowed: {sorted(CAMERA_MODELS)}")
        if len(self.params) != len(CAMERA_MODELS[self.model]):
            raise ValueError(
                f"camera model {self.model} takes {len(CAMERA_MODELS[self.model])} params "
                f"{CAMERA_MODELS[self.model]}, got {len(self.params)}"
            )
        object.__setattr__(self, "params", tuple(float(p) for p in self.params))
        object.__setattr__(self, "rotation", np.asarray(self.rotation, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "translation_mm", np.asarray(self.translation_mm, dtype=np.float64).reshape(3))

    # --- intrinsics -------------------------------------------------------------------------
    @property
    def intrinsics(self) -> dict[str, float]:
        """Named parameters; ``fx``/``fy`` are filled in for single-focal models."""
        return _named(self.model, self.params)

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix ``A_k`` of Eq. (3) (no skew), COLMAP pixel convention."""
        d = self.intrinsics
        return np.array([[d["fx"], 0.0, d["cx"]], [0.0, d["fy"], d["cy"]], [0.0, 0.0, 1.0]])

    @property
    def center_mm(self) -> np.ndarray:
        """(3,) camera centre in the world frame, mm."""
        return -self.rotation.T @ self.translation_mm

    @property
    def optical_axis(self) -> np.ndarray:
        """(3,) unit viewing direction (camera +z) in the world frame."""
        return self.rotation[2].copy()

    # --- geometry ---------------------------------------------------------------------------
    def world_to_cam(self, points_mm: np.ndarray) -> np.ndarray:
        """Map (N, 3) world points to the camera frame, mm."""
        return np.asarray(points_mm, dtype=np.float64) @ self.rotation.T + self.translation_mm

    def project(self, points_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project world points to pixels (Eq. 3 with distortion).

        Parameters
        ----------
        points_mm : (N, 3) ndarray
            World points, mm.

        Returns
        -------
        xy : (N, 2) ndarray
            Pixel coordinates ``(x, y)``, COLMAP convention; NaN for points behind the camera.
        depth_mm : (N,) ndarray
            z in the camera frame, mm.
        """
        pc = self.world_to_cam(points_mm)
        z = pc[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = pc[:, :2] / z[:, None]
        uv[z <= 0] = np.nan
        uvd = distort(uv, self.model, self.params)
        d = self.intrinsics
        xy = np.empty_like(uvd)
        xy[:, 0] = d["fx"] * uvd[:, 0] + d["cx"]
        xy[:, 1] = d["fy"] * uvd[:, 1] + d["cy"]
        return xy, z

    def pixel_to_ray(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Back-project pixels to world rays (the inverse of :meth:`project`).

        Parameters
        ----------
        xy : (N, 2) ndarray
            Pixel coordinates, COLMAP convention.

        Returns
        -------
        origin_mm : (3,) ndarray
            The camera centre in the world, mm.
        directions : (N, 3) ndarray
            Unit ray directions in the world frame.
        """
        xy = np.asarray(xy, dtype=np.float64)
        d = self.intrinsics
        uvd = np.stack([(xy[:, 0] - d["cx"]) / d["fx"], (xy[:, 1] - d["cy"]) / d["fy"]], axis=-1)
        uv = undistort(uvd, self.model, self.params)
        rays = np.concatenate([uv, np.ones((uv.shape[0], 1))], axis=1)
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        return self.center_mm, rays @ self.rotation

    def in_image(self, xy: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """(N,) bool: pixel coordinates inside the image, ``margin_px`` from its border."""
        x, y = xy[:, 0], xy[:, 1]
        with np.errstate(invalid="ignore"):
            return (
                (x >= margin_px)
                & (y >= margin_px)
                & (x <= self.width - margin_px)
                & (y <= self.height - margin_px)
            )

    # --- serialisation ----------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {
            "model": self.model,
            "width": int(self.width),
            "height": int(self.height),
            "params": list(self.params),
            "cam_from_world": {
                "rotation": self.rotation.tolist(),
                "translation_mm": self.translation_mm.tolist(),
            },
        }

    @classmethod
    def from_dict(cls, name: str, d: dict) -> "Camera":
        pose = d["cam_from_world"]
        return cls(
            name=name,
            model=d["model"],
            width=int(d["width"]),
            height=int(d["height"]),
            params=tuple(d["params"]),
            rotation=np.asarray(pose["rotation"], dtype=np.float64),
            translation_mm=np.asarray(pose["translation_mm"], dtype=np.float64),
        )


def look_at(center_mm, target_mm, up=(0.0, 0.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """``cam_from_world`` (R, t) of a camera at ``center_mm`` looking at ``target_mm``.

    The image's x axis (camera +x) is horizontal, ``z x (-up)``, and image rows (camera +y)
    run towards ``+up``, so the world's up is at the bottom of the image.
    """
    c = np.asarray(center_mm, dtype=np.float64)
    z = np.asarray(target_mm, dtype=np.float64) - c
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, -up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    return R, -R @ c


def load_cameras(path: str | Path) -> dict[str, Camera]:
    """Read a ``cameras.json`` (schema in the module docstring) into ``{name: Camera}``."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
        return {name: Camera.from_dict(name, d) for name, d in data["cameras"].items()}
    except FileNotFoundError:
        raise Espi3dError("file not found (expected a cameras.json)", path) from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as exc:
        raise Espi3dError(f"not a valid cameras.json: {exc}", path) from None


def save_cameras(path: str | Path, cameras: dict[str, Camera] | list[Camera], **extra) -> Path:
    """Write ``cameras.json`` atomically; ``extra`` keys go to the top level."""
    from .io import atomic_write_text

    if not isinstance(cameras, dict):
        cameras = {c.name: c for c in cameras}
    data = {"cameras": {name: cam.to_dict() for name, cam in cameras.items()}, **extra}
    return atomic_write_text(path, json.dumps(data, indent=2))
