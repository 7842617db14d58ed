"""Shape from any folder of photographs (``espi3d reconstruct``): cameras, dense cloud, mesh.

The shape stage needs an experiment (``experiment.toml``, GCP markers, the rig's table order);
this entry reconstructs a plain image set with the same SfM, dense stereo and Poisson surface:

* the image order is not assumed (``matching='auto'`` pairs by image similarity, see
  :mod:`espi3d.shape.sfm`), SfM recovers from splits and, unlike the stage, keeps the largest
  model when some images cannot be registered (listed in the summary);
* images in sub-folders are one camera per sub-folder (shared intrinsics), images directly in
  the folder one camera;
* the frame is COLMAP's (arbitrary origin, orientation and scale) unless a known distance
  between two camera centres is given (``scale_images`` and ``scale_distance_mm``): the model is
  then scaled to millimetres, origin and orientation unchanged;
* the dense voxel and disparity range are in pixels of the images (ground sample distance), so
  no option depends on the scene's size; dense points are kept inside the sparse cloud's
  robust bounding box. The voxel is 0.75 px rather than the rig's 0.2 px: a voxel is kept
  when its neighbourhood (3 voxels across) holds two observations, and with the few pairs
  that overlap in a sparse set of photographs a 0.2 px voxel keeps 15 % of the stereo points
  (Middlebury temple, 16 views, 12 pairs), 0.75 px 88 % (99.6 % of it inside every true
  silhouette); the rig's 40 overlapping pairs fill the finer grid.

Outputs (``DIR``, one folder written at once): ``cameras.json`` (every registered image),
``points.ply``, ``mesh.ply``, ``summary.json``, ``colmap/`` (the sparse model) and ``colmap.log``.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pycolmap  # after cv2 (see espi3d.shape.sfm)

from ..camera import Camera, save_cameras
from ..errors import StageError
from ..io import atomic_write_text, write_ply
from .dense import DenseOptions, DenseView, dense_cloud, select_pairs
from .mesh import MeshOptions, poisson_mesh
from .sfm import SfmImage, SfmOptions, run_sfm
from .stage import colmap_to_cameras

__all__ = ["ReconstructConfig", "find_images", "scale_to_distance", "reconstruct", "run_reconstruct"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm", ".ppm")


@dataclass(frozen=True)
class ReconstructConfig:
    """Options of ``espi3d reconstruct`` (defaults follow the images)."""

    sfm: SfmOptions = field(default_factory=lambda: SfmOptions(require_all=False))
    """Structure from motion (the largest model is kept when some images cannot be registered)."""
    dense: DenseOptions = field(default_factory=lambda: DenseOptions(voxel_px=0.75))
    """Dense stereo and fusion (a 0.75 px voxel: few views overlap, see the module docstring)."""
    mesh: MeshOptions = field(default_factory=MeshOptions)
    """Poisson surface."""
    scale_images: tuple[str, str] | None = None
    """Two image names (relative to the folder) whose camera centres are ``scale_distance_mm`` apart."""
    scale_distance_mm: float | None = None
    """Known distance between the centres of ``scale_images`` (mm); the model is scaled to it."""
    roi_margin: float = 0.1
    """Dense points are kept within the sparse cloud's 1-99 % box grown by this fraction of its size."""
    dense_mesh: bool = True
    """Build the dense cloud and the mesh (False: cameras and sparse model only)."""


def find_images(folder: Path) -> list[SfmImage]:
    """The images of ``folder`` (and of its sub-folders, one camera each), in name order."""
    folder = Path(folder)
    if not folder.is_dir():
        raise StageError("not a folder of images", folder)
    files = sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
                   and not any(part.startswith(".") for part in p.relative_to(folder).parts))
    images = []
    for k, p in enumerate(files):
        rel = p.relative_to(folder).as_posix()
        images.append(SfmImage(rel, rel.split("/")[0] if "/" in rel else "camera", k))
    if len(images) < 3:
        raise StageError(f"found {len(images)} images ({', '.join(IMAGE_SUFFIXES)}); need at least 3", folder)
    return images


def scale_to_distance(rec: pycolmap.Reconstruction, names: tuple[str, str], distance_mm: float) -> float:
    """Scale ``rec`` in place so that the two images' camera centres are ``distance_mm`` apart; the factor."""
    centres = []
    for n in names:
        im = rec.find_image_with_name(n)
        if im is None or not im.has_pose:
            raise StageError(f"scale image {n} is not registered")
        centres.append(np.asarray(im.projection_center()))
    d = float(np.linalg.norm(centres[0] - centres[1]))
    if d <= 0 or not distance_mm > 0:
        raise StageError(f"cannot scale: centres {d:g} apart, distance {distance_mm} mm")
    s = distance_mm / d
    rec.transform(pycolmap.Sim3d(s, pycolmap.Rotation3d(np.eye(3)), np.zeros((3, 1))))
    return s


def _image_points(rec: pycolmap.Reconstruction, names: list[str]) -> tuple[list[set], dict[int, np.ndarray]]:
    """Per image (in ``names`` order) the ids of the 3D points it observes; every point's xyz."""
    sets = []
    for n in names:
        im = rec.find_image_with_name(n)
        sets.append({p.point3D_id for p in im.points2D if p.has_point3D()})
    return sets, {pid: np.asarray(p.xyz) for pid, p in rec.points3D.items()}


def _dense(rec, image_root: Path, cams: dict[str, Camera], config: ReconstructConfig, prog) -> tuple[dict, int]:
    """Dense stereo over the pairs of registered images, fused; (cloud, number of pairs)."""
    names = sorted(cams)
    sets, xyz = _image_points(rec, names)
    shared = np.array([[len(a & b) if a is not b else 0 for b in sets] for a in sets])
    all_pts = np.array(list(xyz.values())) if xyz else np.zeros((0, 3))
    if len(all_pts) < 10:
        raise StageError(f"the sparse model has {len(all_pts)} points: too few for dense stereo", image_root)
    lo, hi = np.percentile(all_pts, [1, 99], axis=0)
    pad = config.roi_margin * (hi - lo)
    lo, hi = lo - pad, hi + pad
    views = [DenseView(n, cams[n], _grey(image_root / n)) for n in names]
    d = config.dense
    pairs = select_pairs(np.array([c.camera.center_mm for c in views]), np.array([c.camera.optical_axis for c in views]),
                         shared, d.min_angle_deg, d.max_angle_deg, d.max_pairs, np.median(all_pts, axis=0))

    def shared_points(i, j):
        s = sets[i] & sets[j]
        return np.array([xyz[p] for p in s]) if s else np.zeros((0, 3))

    def keep(p):
        return np.all((p >= lo) & (p <= hi), axis=1)

    cloud = dense_cloud(views, pairs, shared_points, d, keep=keep, progress=lambda f, m: prog(0.5 + 0.35 * f, m))
    if len(cloud["points"]) < 100:
        raise StageError(f"dense stereo gave {len(cloud['points'])} points from {len(pairs)} pairs: too little "
                         "texture or too wide a baseline between the views", image_root)
    return cloud, len(pairs)


def _grey(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise StageError("unreadable image", path)
    return img


def reconstruct(image_root: Path, work: Path, config: ReconstructConfig = ReconstructConfig(),
                progress: Callable[[float, str], None] | None = None) -> dict:
    """SfM, optional scaling, dense cloud and mesh of the images of ``image_root``, built in ``work``.

    Returns
    -------
    dict
        ``reconstruction`` (pycolmap), ``cameras`` (name -> Camera), ``cloud`` and ``mesh``
        (dicts of arrays, None without ``dense_mesh``), ``summary`` (JSON-ready).
    """
    prog = progress or (lambda f, m: None)
    image_root = Path(image_root)
    images = find_images(image_root)
    sec: dict[str, float] = {}
    t0 = time.perf_counter()
    rec, info = run_sfm(image_root, images, work / "sfm", config.sfm, ordered=False, log_path=work / "colmap.log",
                        progress=lambda f, m: prog(0.45 * f, m))
    sec["sfm"] = time.perf_counter() - t0
    scale = None
    if config.scale_images is not None and config.scale_distance_mm is not None:
        scale = scale_to_distance(rec, tuple(config.scale_images), config.scale_distance_mm)
    cams = colmap_to_cameras(rec)
    summary = {"images": len(images), "sfm": info, "registered_images": info["registered_images"],
               "unregistered": info["unregistered"], "scale_factor": scale,
               "frame": "millimetres (known distance between two camera centres)" if scale else
               "COLMAP's (arbitrary origin, orientation and scale)"}
    cloud = mesh = None
    if config.dense_mesh:
        t0 = time.perf_counter()
        cloud, n_pairs = _dense(rec, image_root, cams, config, prog)
        sec["dense"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        prog(0.85, "Poisson surface")
        mesh = poisson_mesh(cloud["points"], cloud["normals"], cloud["grey"], config.mesh, work_dir=work)
        sec["mesh"] = time.perf_counter() - t0
        summary["dense"] = {"n_points": int(len(cloud["points"])), "pairs": n_pairs, "pairs_used": int(cloud["pairs_used"]),
                            "raw_points": int(cloud["raw_points"]), "voxel": cloud["voxel_mm"],
                            "ground_sample": cloud["ground_sample_mm"]}
        summary["mesh"] = {"n_vertices": int(len(mesh["vertices"])), "n_faces": int(len(mesh["faces"]))}
    summary["seconds"] = sec
    return {"reconstruction": rec, "cameras": cams, "cloud": cloud, "mesh": mesh, "summary": summary}


def run_reconstruct(images_folder: Path, out_dir: Path, config: ReconstructConfig = ReconstructConfig(), *,
                    overwrite: bool = False, progress: Callable[[float, str], None] | None = None) -> Path:
    """Reconstruct ``images_folder`` into ``out_dir`` (built beside it, moved into place when complete).

    Raises
    ------
    StageError
        ``out_dir`` exists without ``overwrite``, too few images, no SfM model, no dense points.
    """
    prog = progress or (lambda f, m: None)
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise StageError("exists; pass overwrite=True (--overwrite) to replace it", out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        res = reconstruct(Path(images_folder), tmp, config, prog)
        summary = res["summary"] | {"config": dataclasses.asdict(config), "images_folder": str(images_folder)}
        summary["seconds"]["total"] = time.perf_counter() - t_start
        if res["cloud"] is not None:
            c, m = res["cloud"], res["mesh"]
            write_ply(tmp / "points.ply", c["points"], normals=c["normals"], grey=c["grey"])
            write_ply(tmp / "mesh.ply", m["vertices"], m["faces"], normals=m["normals"], grey=m["grey"])
        (tmp / "colmap").mkdir()
        res["reconstruction"].write(str(tmp / "colmap"))
        shutil.rmtree(tmp / "sfm", ignore_errors=True)
        save_cameras(tmp / "cameras.json", res["cameras"], source="espi3d reconstruct", frame=summary["frame"])
        atomic_write_text(tmp / "summary.json", json.dumps(summary, indent=2, default=str))
        if out_dir.exists():
            shutil.rmtree(out_dir)
        tmp.rename(out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    prog(1.0, "reconstruction done")
    return out_dir
