"""Validation of the shape stage: the paper's Table 1 and more, against known truth.

* :func:`cloud_metrics`: number of points, mean number of neighbours in a 1-mm-radius sphere,
  mean and standard deviation of the absolute point-to-CAD distance (um) and both relative to
  the specimen's size (``e_mu``, ``e_sigma``, in percent). The CAD is the specimen's analytic
  surface (sphere zones, cylinders, annuli from ``truth/rig.json``), so distances are exact,
  not to the nearest vertex of a mesh.
* :func:`camera_errors`: camera centre (mm) and rotation (deg) errors, focal length (%) and a
  lens error (px: how far the estimated intrinsics + distortion put the true rays).
* :func:`load_middlebury` and :func:`align_cameras`: real data without markers (Middlebury
  rings) aligned to the true camera centres by a similarity; :func:`plain_colmap` is the
  baseline (pycolmap's defaults) they are compared with; :func:`silhouette_fraction` checks a
  dense cloud against the object's silhouettes in the true cameras.

``e_mu`` and ``e_sigma`` are relative to the specimen size: the ball's diameter (23.90 mm, as
the paper: 0.12 % of 23.9 mm = 29 um), the pyramid's base diameter, the sclera's or cornea's
shell-sphere diameter.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..camera import Camera
from .gcp import umeyama

__all__ = [
    "cad_distance",
    "specimen_size_mm",
    "cloud_metrics",
    "camera_errors",
    "rotation_error_deg",
    "load_middlebury",
    "align_cameras",
    "plain_colmap",
    "reconstruction_poses",
    "silhouette_fraction",
]


def _dist_primitive(kind: str, p: list[float], X: np.ndarray) -> np.ndarray:
    x, y, z = X[:, 0], X[:, 1], X[:, 2]
    if kind == "sphere":
        cx, cy, cz, R, zmin, zmax = p
        v = X - [cx, cy, cz]
        r = np.linalg.norm(v, axis=1)
        zs = cz + R * v[:, 2] / np.maximum(r, 1e-12)  # z of the radial projection on the sphere
        zc = np.clip(zs, max(zmin, cz - R), min(zmax, cz + R))
        inside = zc == zs
        rho = np.hypot(v[:, 0], v[:, 1])
        ring = np.sqrt(np.maximum(R * R - (zc - cz) ** 2, 0))
        d_edge = np.hypot(rho - ring, z - zc)
        return np.where(inside, np.abs(r - R), d_edge)
    if kind == "cylinder":
        ax, ay, r, z0, z1 = p
        rho = np.hypot(x - ax, y - ay)
        zc = np.clip(z, z0, z1)
        return np.hypot(rho - r, z - zc)
    if kind == "disk":
        ax, ay, zd, r_in, r_out = p
        rho = np.hypot(x - ax, y - ay)
        rc = np.clip(rho, r_in, r_out)
        return np.hypot(rho - rc, z - zd)
    if kind == "rect":
        zr, hx, hy = p
        return np.sqrt(np.maximum(np.abs(x) - hx, 0) ** 2 + np.maximum(np.abs(y) - hy, 0) ** 2 + (z - zr) ** 2)
    if kind in ("cone", "tdisk"):  # the rig family's tilted stump: the rig's own nearest-point code
        from types import SimpleNamespace

        from ..rig.specimens import Primitive
        from ..rig.strain_truth import true_surface

        return true_surface(SimpleNamespace(specimen_primitives=(Primitive(kind, tuple(p), 0, True),)), X)[2]
    raise ValueError(f"no distance for primitive kind {kind!r}")


def cad_distance(points_mm: np.ndarray, rig: dict, *, specimen: bool = True) -> np.ndarray:
    """(N,) unsigned distance (mm) of points to the specimen's analytic surface.

    Parameters
    ----------
    points_mm : (N, 3) ndarray, world frame
    rig : dict
        Parsed ``truth/rig.json`` (``specimen.primitives``).
    specimen : bool
        False: the distance to the rest of the scene (mount, plate) instead.
    """
    X = np.asarray(points_mm, float)
    d = np.full(len(X), np.inf)
    for prim in rig["specimen"]["primitives"]:
        if bool(prim["specimen"]) == specimen:
            d = np.minimum(d, _dist_primitive(prim["kind"], prim["params"], X))
    return d


def specimen_size_mm(rig: dict) -> tuple[float, str]:
    """Reference size for e_mu / e_sigma and what it is."""
    sp = rig["specimen"]
    name = sp["name"]
    if name == "pyramid":
        r = max(p["params"][2] for p in sp["primitives"] if p["kind"] == "cylinder" and p["specimen"])
        return 2 * r, "pyramid base diameter"
    if name == "ball":
        return 2 * sp["shell_radius_mm"], "ball diameter"
    return 2 * sp["shell_radius_mm"], f"{name} shell sphere diameter"


def _specimen_z_range(rig: dict) -> tuple[float, float]:
    zs = []
    for p in rig["specimen"]["primitives"]:
        if not p["specimen"]:
            continue
        q = p["params"]
        if p["kind"] == "sphere":
            zs += [max(q[4], q[2] - q[3]), min(q[5], q[2] + q[3])]
        elif p["kind"] == "cylinder":
            zs += [q[3], q[4]]
        elif p["kind"] == "disk":
            zs += [q[2]]
    return min(zs), max(zs)


def cloud_metrics(
    points_mm: np.ndarray,
    rig: dict,
    *,
    gate_mm: float = 1.0,
    neighbour_radius_mm: float = 1.0,
    neighbour_samples: int = 2000,
    seed: int = 0,
) -> dict:
    """Table 1 of the paper for a cloud (or mesh vertices) against the specimen's CAD.

    The specimen is segmented as the paper did in CloudCompare: points within the specimen's
    height range, within ``gate_mm`` of the CAD and nearer to it than to the mount or the
    plate (those are not the specimen); the number left out is reported.
    """
    X = np.asarray(points_mm, float)
    zlo, zhi = _specimen_z_range(rig)
    d = cad_distance(X, rig)
    seg = (X[:, 2] >= zlo - 0.05) & (X[:, 2] <= zhi + gate_mm) & (d < gate_mm)
    seg &= d < cad_distance(X, rig, specimen=False)
    Xs, ds = X[seg], d[seg]
    size, what = specimen_size_mm(rig)
    out = {
        "n_points": int(len(Xs)),
        "n_points_excluded": int(len(X) - len(Xs)),
        "segmentation": f"z in specimen range, distance to CAD < {gate_mm} mm and nearer to it than to the mount/plate",
    }
    if len(Xs) == 0:
        return out | {"neighbours_1mm": 0.0, "mu_abs_um": None, "sigma_um": None, "e_mu_pct": None, "e_sigma_pct": None}
    tree = cKDTree(Xs)
    rng = np.random.default_rng(seed)
    q = Xs[rng.choice(len(Xs), min(neighbour_samples, len(Xs)), replace=False)]
    nb = tree.query_ball_point(q, neighbour_radius_mm, return_length=True, workers=-1) - 1
    mu = float(np.mean(ds)) * 1e3
    sd = float(np.std(ds)) * 1e3
    return out | {
        "neighbours_1mm": float(np.mean(nb)),
        "mu_abs_um": mu,
        "sigma_um": sd,
        "median_abs_um": float(np.median(ds)) * 1e3,
        "e_mu_pct": 100 * mu * 1e-3 / size,
        "e_sigma_pct": 100 * sd * 1e-3 / size,
        "reference_size_mm": size,
        "e_relative_to": what,
    }


def rotation_error_deg(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle (deg) of ``Ra @ Rb.T``."""
    c = (np.trace(Ra @ Rb.T) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1))))


def lens_error_px(est: Camera, truth: Camera, n: int = 21) -> float:
    """Largest pixel offset over the image between where truth and estimate put the same rays."""
    xs = np.linspace(0.5, truth.width - 0.5, n)
    ys = np.linspace(0.5, truth.height - 0.5, n)
    xy = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    t0 = Camera("t", truth.model, truth.width, truth.height, truth.params, np.eye(3), np.zeros(3))
    e0 = Camera("e", est.model, est.width, est.height, est.params, np.eye(3), np.zeros(3))
    _, rays = t0.pixel_to_ray(xy)
    q, _ = e0.project(rays * 100.0)
    return float(np.max(np.linalg.norm(q - xy, axis=1)))


def camera_errors(est: dict[str, Camera], truth: dict[str, Camera]) -> dict:
    """Centre (mm), rotation (deg), focal (%), principal point (px) and lens (px) errors."""
    out = {}
    for name, t in truth.items():
        if name not in est:
            continue
        e = est[name]
        fe = np.sqrt(e.intrinsics["fx"] * e.intrinsics["fy"])
        ft = np.sqrt(t.intrinsics["fx"] * t.intrinsics["fy"])
        out[name] = {
            "center_error_mm": float(np.linalg.norm(e.center_mm - t.center_mm)),
            "rotation_error_deg": rotation_error_deg(e.rotation, t.rotation),
            "focal_error_pct": float(100 * (fe - ft) / ft),
            "principal_point_error_px": float(
                np.hypot(e.intrinsics["cx"] - t.intrinsics["cx"], e.intrinsics["cy"] - t.intrinsics["cy"])
            ),
            "lens_error_px": lens_error_px(e, t),
        }
    return out


def load_middlebury(folder: str | Path) -> tuple[list[str], dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """Image names and ``(K, R, t)`` per image of a Middlebury ``*_par.txt`` (P = K [R t])."""
    folder = Path(folder)
    par = next(folder.glob("*_par.txt"))
    lines = par.read_text().split("\n")
    out = {}
    for line in lines[1:]:
        f = line.split()
        if len(f) < 22:
            continue
        v = np.array(f[1:22], float)
        out[f[0]] = (v[:9].reshape(3, 3), v[9:18].reshape(3, 3), v[18:21])
    return sorted(out), out


def align_cameras(est_poses: dict[str, tuple[np.ndarray, np.ndarray]], truth_poses: dict[str, tuple[np.ndarray, np.ndarray]]) -> dict:
    """Similarity from the estimated to the true camera centres, then per-camera errors.

    Parameters
    ----------
    est_poses, truth_poses : dict name -> (R (3, 3), t (3,))
        ``cam_from_world`` of each image.

    Returns
    -------
    dict
        ``center_errors`` (N,) in the truth's units, ``rotation_errors_deg`` (N,), ``scale``,
        ``ring_radius`` (mean distance of the true centres from their centroid).
    """
    names = [n for n in truth_poses if n in est_poses]
    ce = np.array([-est_poses[n][0].T @ est_poses[n][1] for n in names])
    ct = np.array([-truth_poses[n][0].T @ truth_poses[n][1] for n in names])
    S = umeyama(ce, ct)
    err = np.linalg.norm(S.apply(ce) - ct, axis=1)
    rot = np.array([rotation_error_deg(est_poses[n][0] @ S.rotation.T, truth_poses[n][0]) for n in names])
    return {
        "names": names,
        "center_errors": err,
        "rotation_errors_deg": rot,
        "scale": S.scale,
        "ring_radius": float(np.mean(np.linalg.norm(ct - ct.mean(0), axis=1))),
    }


def validate_experiment(exp_root: Path, results_dir: Path) -> dict:
    """Every figure of the issue for a simulated experiment and its shape results."""
    from ..camera import load_cameras
    from ..io import read_ply

    exp_root = Path(exp_root)
    rig = json.loads((exp_root / "truth" / "rig.json").read_text())
    summary = json.loads((results_dir / "shape" / "summary.json").read_text())
    pts = read_ply(results_dir / "shape" / "points.ply")["vertices"]
    mesh = read_ply(results_dir / "shape" / "mesh.ply")["vertices"]
    cloud = cloud_metrics(pts, rig)
    meshm = cloud_metrics(mesh, rig)
    cams = camera_errors(load_cameras(results_dir / "cameras.json"), load_cameras(exp_root / "truth" / "cameras.json"))
    out = dict(cloud)
    out.update(
        {
            "specimen": rig["specimen"]["name"],
            "mesh": meshm,
            "gcp_reprojection_px": summary["gcp"]["reprojection_px"],
            "gcp_reprojection_px_measuring": summary["gcp"]["reprojection_px_measuring"],
            "gcp_residual_rms_mm": summary["gcp"]["rms_residual_mm"],
            "registered_images": summary["registered_images"],
            "total_images": summary["total_images"],
            "camera_center_error_mm": float(np.max([c["center_error_mm"] for c in cams.values()])),
            "camera_rotation_error_deg": float(np.max([c["rotation_error_deg"] for c in cams.values()])),
            "focal_error_pct": float(np.max([abs(c["focal_error_pct"]) for c in cams.values()])),
            "lens_error_px": float(np.max([c["lens_error_px"] for c in cams.values()])),
            "cameras": cams,
            "camera_model": summary["camera_model"],
            "seconds": summary["seconds"],
        }
    )
    return out


def plain_colmap(image_root: str | Path, names: list[str], work_dir: str | Path) -> "pycolmap.Reconstruction":
    """The baseline a lab would otherwise run: pycolmap's defaults end to end, largest model.

    SIFT with pycolmap's default options, exhaustive matching, incremental mapping, nothing
    tuned; used by the tests and benchmarks to compare :func:`espi3d.shape.sfm.run_sfm` with.
    """
    import cv2  # noqa: F401  (before pycolmap, see espi3d.shape.sfm)
    import pycolmap

    work = Path(work_dir)
    (work / "sparse").mkdir(parents=True, exist_ok=True)
    db = work / "database.db"
    if db.exists():
        db.unlink()
    pycolmap.extract_features(db, Path(image_root), image_names=list(names), device=pycolmap.Device.cpu)
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    models = pycolmap.incremental_mapping(db, Path(image_root), work / "sparse")
    return max(models.values(), key=lambda m: m.num_reg_images()) if models else None


def reconstruction_poses(rec) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``cam_from_world`` (R, t) of every registered image of a pycolmap reconstruction, by name."""
    out = {}
    for iid in rec.reg_image_ids():
        im = rec.image(iid)
        T = im.cam_from_world()
        out[im.name] = (np.asarray(T.rotation.matrix()), np.asarray(T.translation))
    return out


def silhouette_fraction(points: np.ndarray, truth: dict, images: dict[str, np.ndarray], *, level_dn: float = 20.0,
                        dilate_px: int = 3) -> dict[str, float]:
    """Per view, the fraction of points (truth frame) that project inside the object's silhouette.

    ``truth`` maps names to Middlebury ``(K, R, t)``; ``images`` to grey images (H, W) in which
    the object is brighter than ``level_dn`` against a dark background (Middlebury's
    temple and dino), dilated by ``dilate_px`` for the calibration's own error. Points behind the
    camera or outside the image count as outside.
    """
    import cv2

    out = {}
    X = np.asarray(points, float)
    k = 2 * dilate_px + 1
    for name, img in images.items():
        K, R, t = truth[name]
        xc = X @ R.T + t
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (xc @ K.T)[:, :2] / xc[:, 2:3]
        sil = cv2.dilate((img > level_dn).astype(np.uint8), np.ones((k, k), np.uint8)) > 0
        u, v = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
        ok = (xc[:, 2] > 0) & (u >= 0) & (v >= 0) & (u < img.shape[1]) & (v < img.shape[0])
        inside = np.zeros(len(X), bool)
        inside[ok] = sil[v[ok], u[ok]]
        out[name] = float(inside.mean()) if len(X) else 0.0
    return out
