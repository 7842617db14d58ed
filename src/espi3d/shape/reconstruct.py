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
* or markers are given (:func:`read_markers`: a TOML ``[markers_mm]`` table of id = [x, y, z],
  or an ``experiment.toml``'s ``[gcp.markers_mm]``): they are found in the registered images with
  the shape stage's detector, triangulated from the SfM cameras and matched to the table
  (:mod:`espi3d.shape.gcp`), and the model is moved by the fitted similarity (Eq. 4) into the
  markers' frame, mm (:func:`transform_to_markers`). Two markers only give a known distance
  between two 3D points: the model is scaled to it, COLMAP's origin and orientation kept;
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
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping

import cv2
import numpy as np
import pycolmap  # after cv2 (see espi3d.shape.sfm)

from ..camera import Camera, save_cameras
from ..errors import ExperimentError, StageError
from ..experiment import _check_value, _flat, _read_text
from ..io import atomic_write_text, write_ply
from .dense import DenseOptions, DenseView, dense_cloud, select_pairs
from .gcp import MarkerOptions, Similarity, detect_markers, identify_markers
from .mesh import MeshOptions, poisson_mesh
from .sfm import SfmImage, SfmOptions, run_sfm
from .stage import colmap_to_cameras, locate_markers

__all__ = ["ReconstructConfig", "find_images", "read_markers", "scale_to_distance", "transform_to_markers",
           "reconstruct", "run_reconstruct"]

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
    marker_detection: MarkerOptions = field(default_factory=MarkerOptions)
    """Detection of the markers (disk with a cross), used when markers are given."""
    min_marker_views: int = 3
    """Images a marker must be detected in to count."""
    marker_match_px: float = 2.0
    """Reprojection distance (px) that ties a detection to a marker."""
    marker_nearest_first_camera: str | None = None
    """Symmetric layouts only: id of the marker nearest the camera of the first registered image (name order)."""
    cameras_above_markers: bool = False
    """The markers' Z axis points towards the cameras: rules out the mirror assignments of a planar layout."""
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


def read_markers(path: Path) -> dict[str, np.ndarray]:
    """Marker id -> world position (3,) mm, from ``[markers_mm]`` (or ``[gcp.markers_mm]``) of a TOML file.

    The table has the layout of ``[gcp.markers_mm]`` in docs/experiment-format.md, so an
    experiment's ``experiment.toml`` can be given as it is; other tables of the file are ignored.

    Raises
    ------
    StageError
        A file that is missing, not UTF-8 or not TOML; no such table; a value that is not 3
        numbers; fewer than 2 markers; 3 or more on one line; 2 at the same place.
    """
    path = Path(path)
    if not path.is_file():
        raise StageError("no such markers file" if not path.exists() else "is not a file; expected a TOML markers file", path)
    try:
        data = tomllib.loads(_read_text(path))
    except ExperimentError as exc:
        raise StageError(exc.message, path) from None
    except tomllib.TOMLDecodeError as exc:
        raise StageError(f"invalid TOML: {_flat(exc)}", path) from None
    except RecursionError:
        raise StageError("invalid TOML: arrays or tables nested too deeply", path) from None
    key, table = "markers_mm", data.get("markers_mm")
    if table is None and isinstance(data.get("gcp"), dict):
        key, table = "gcp.markers_mm", data["gcp"].get("markers_mm")
    if table is None:
        raise StageError("no [markers_mm] table (marker id = [x, y, z] in mm, see docs/reconstruct.md)", path)
    if not isinstance(table, dict):
        raise StageError(f"'{key}' must be a table of marker id = [x, y, z] (mm)", path)
    for k, v in table.items():
        try:
            _check_value(path, f"{key}.{k}", "vec3", v)
        except ExperimentError as exc:
            raise StageError(exc.message, path) from None
    markers = {str(k): np.asarray(v, dtype=np.float64) for k, v in table.items()}
    if len(markers) < 2:
        raise StageError(f"[{key}] lists {len(markers)} marker(s); need 2 (a known distance) or at least 3 "
                         "(the similarity of Eq. 4)", path)
    X = np.array(list(markers.values()))
    sv = np.linalg.svd(X - X.mean(0), compute_uv=False)
    if sv[0] <= 0:
        raise StageError(f"the markers of [{key}] are all at the same place", path)
    if len(markers) >= 3 and sv[1] <= 1e-6 * sv[0]:
        raise StageError(f"the {len(markers)} markers of [{key}] lie on one line: the similarity of Eq. 4 needs "
                         "3 that do not (or give exactly 2 for a known distance)", path)
    return markers


def _transform(rec: pycolmap.Reconstruction, S: Similarity) -> None:
    """Move ``rec`` (cameras and points) by ``X -> S.scale S.rotation X + S.translation``."""
    rec.transform(pycolmap.Sim3d(S.scale, pycolmap.Rotation3d(S.rotation), np.reshape(S.translation, (3, 1))))


def _rms(v) -> float | None:
    return float(np.sqrt(np.mean(np.square(v)))) if len(v) else None


def _seen(detections: dict[str, list[dict]], located: list[dict], min_views: int) -> str:
    """What the detector saw, for the error that too few markers were found (one line)."""
    n_det = sum(len(d) for d in detections.values())
    with_det = {n: len(d) for n, d in detections.items() if d}
    if not n_det:
        return f"no marker (a disk with a cross) detected in any of the {len(detections)} registered images"
    listed = ", ".join(f"{n} {k}" for n, k in sorted(with_det.items())[:4]) + (", ..." if len(with_det) > 4 else "")
    views = ", ".join(str(len(m["images"])) for m in located) or "none"
    return (f"{n_det} detections in {len(with_det)} of {len(detections)} registered images ({listed}); "
            f"markers located in >= {min_views} images: {len(located)} (views: {views})")


def transform_to_markers(rec: pycolmap.Reconstruction, image_root: Path, markers_mm: Mapping[str, np.ndarray],
                         config: "ReconstructConfig", *, source: str = "the markers file") -> dict:
    """Find the markers in the registered images and move ``rec`` into their frame (Eq. 4), in place.

    Every registered image is searched with :func:`espi3d.shape.gcp.detect_markers`, the
    detections are grouped into triangulated markers from the SfM cameras
    (:func:`espi3d.shape.stage.locate_markers`) and assigned to ``markers_mm`` by
    :func:`espi3d.shape.gcp.identify_markers`, whose similarity moves the model. With exactly two
    markers only their distance is used: the model is scaled about COLMAP's origin.

    Parameters
    ----------
    rec : pycolmap.Reconstruction
        The SfM model (COLMAP's frame); transformed in place.
    image_root : Path
        The folder the image names of ``rec`` are relative to.
    markers_mm : mapping
        Marker id -> world position (3,), mm (:func:`read_markers`).
    config : ReconstructConfig
        The ``marker_*`` options and ``cameras_above_markers``.
    source : str
        The markers file's name, for the messages.

    Returns
    -------
    dict
        JSON-ready: ``method``, ``scale`` (mm per SfM unit), ``similarity_world_from_reconstruction``,
        ``rms_residual_mm`` and ``residuals_mm`` (distance of each fitted marker from its given
        position; None for two markers), ``reprojection_px`` and ``reprojection_px_max`` (the
        given markers projected into every image they were detected in, after the transform; for
        two markers the triangulated ones), ``missing_markers``, ``views`` (images per marker id;
        None for two markers), ``located_views`` (images per located marker), ``detections``.

    Raises
    ------
    StageError
        Fewer markers found than needed (3, or 2 for a two-marker file), or an ambiguous
        assignment (a symmetric layout).
    """
    image_root = Path(image_root)
    cams = colmap_to_cameras(rec)
    detections = {n: detect_markers(_grey(image_root / n), config.marker_detection, cross="auto")
                  for n in sorted(cams)}
    found = locate_markers(detections, cams, min_views=config.min_marker_views, match_px=config.marker_match_px)
    ids = sorted(markers_mm)
    need = 2 if len(ids) == 2 else 3
    if len(found) < need:
        raise StageError(f"found {len(found)} of the {len(ids)} markers of {source} ({', '.join(ids)}), need "
                         f"{need}: {_seen(detections, found, config.min_marker_views)}; check that the markers are "
                         "in view and in focus, or the --marker-detection.* options", image_root)
    if len(ids) == 2 and len(found) > 2:
        # Any two of them would give a scale: refuse rather than guess which are the given ones.
        raise StageError(f"found {len(found)} markers in the images but {source} lists 2 ({', '.join(ids)}): cannot "
                         "tell which two are the given ones; list them all (3 or more give the similarity of Eq. 4)",
                         image_root)
    # More markers than listed: keep those seen in the most images (the others are spurious).
    found = sorted(found, key=lambda m: -len(m["images"]))[: len(ids)]
    P = np.array([m["point"] for m in found])
    if len(ids) == 2:
        d_rec = float(np.linalg.norm(P[0] - P[1]))
        S = Similarity(float(np.linalg.norm(markers_mm[ids[0]] - markers_mm[ids[1]])) / d_rec, np.eye(3), np.zeros(3))
        assignment, rms_mm, residuals = dict(zip(ids, range(2))), None, None
        method = f"scale only: the distance between markers {ids[0]} and {ids[1]} (COLMAP's origin and orientation)"
    else:
        order = sorted(cams)
        assignment, S, rms_mm = identify_markers(
            list(P), dict(markers_mm), first_camera_center=cams[order[0]].center_mm,
            nearest_to_first_camera=config.marker_nearest_first_camera,
            camera_centers=np.array([c.center_mm for c in cams.values()]) if config.cameras_above_markers else None,
            source=source)
        residuals = {mid: float(np.linalg.norm(S.apply(P[k][None])[0] - markers_mm[mid])) for mid, k in assignment.items()}
        method = "similarity (Eq. 4) fitted to the markers"
    _transform(rec, S)
    wcams = colmap_to_cameras(rec)
    errors = []
    for mid, k in assignment.items():
        X = markers_mm[mid] if residuals is not None else S.apply(P[k][None])[0]
        for name, xy in zip(found[k]["images"], found[k]["xy"]):
            errors.append(float(np.linalg.norm(wcams[name].project(X[None])[0][0] - xy)))
    return {
        "markers_file": source,
        "method": method,
        "scale": float(S.scale),
        "similarity_world_from_reconstruction": S.to_dict(),
        "rms_residual_mm": rms_mm,
        "residuals_mm": residuals,
        "reprojection_px": _rms(errors),
        "reprojection_px_max": max(errors) if errors else None,
        "missing_markers": sorted(set(ids) - set(assignment)) if residuals is not None else [],
        "views": {mid: len(found[k]["images"]) for mid, k in assignment.items()} if residuals is not None else None,
        "located_views": [len(m["images"]) for m in found],
        "detections": int(sum(len(d) for d in detections.values())),
    }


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
    _transform(rec, Similarity(s, np.eye(3), np.zeros(3)))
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
                progress: Callable[[float, str], None] | None = None, *,
                markers_mm: Mapping[str, np.ndarray] | None = None, markers_source: str = "the markers file") -> dict:
    """SfM, optional scaling or markers' frame, dense cloud and mesh of the images of ``image_root``, built in ``work``.

    Parameters
    ----------
    markers_mm : mapping, optional
        Marker id -> world position (3,), mm (:func:`read_markers`): the model is moved into
        their frame (:func:`transform_to_markers`); not with ``config.scale_images``.
    markers_source : str
        The markers file's name, for the summary and the messages.

    Returns
    -------
    dict
        ``reconstruction`` (pycolmap), ``cameras`` (name -> Camera), ``cloud`` and ``mesh``
        (dicts of arrays, None without ``dense_mesh``), ``summary`` (JSON-ready; ``gcp`` with
        the markers' residuals when they are given).
    """
    prog = progress or (lambda f, m: None)
    image_root = Path(image_root)
    by_distance = config.scale_images is not None and config.scale_distance_mm is not None
    if by_distance and markers_mm is not None:
        raise StageError("give markers or a known distance between two camera centres (--scale-images), not both",
                         markers_source)
    images = find_images(image_root)
    sec: dict[str, float] = {}
    t0 = time.perf_counter()
    rec, info = run_sfm(image_root, images, work / "sfm", config.sfm, ordered=False, log_path=work / "colmap.log",
                        progress=lambda f, m: prog(0.45 * f, m))
    sec["sfm"] = time.perf_counter() - t0
    scale, gcp = None, None
    frame = "COLMAP's (arbitrary origin, orientation and scale)"
    if by_distance:
        scale = scale_to_distance(rec, tuple(config.scale_images), config.scale_distance_mm)
        frame = "millimetres (known distance between two camera centres)"
    elif markers_mm is not None:
        t0 = time.perf_counter()
        prog(0.45, "markers")
        gcp = transform_to_markers(rec, image_root, markers_mm, config, source=markers_source)
        sec["gcp"] = time.perf_counter() - t0
        scale = gcp["scale"]
        frame = (f"the markers' frame ({markers_source}), mm" if gcp["residuals_mm"] is not None else
                 f"millimetres (known distance between the two markers of {markers_source}); COLMAP's origin "
                 "and orientation")
    cams = colmap_to_cameras(rec)
    summary = {"images": len(images), "sfm": info, "registered_images": info["registered_images"],
               "unregistered": info["unregistered"], "scale_factor": scale, "frame": frame}
    if gcp is not None:
        summary["gcp"] = gcp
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
                    markers: Path | None = None, overwrite: bool = False,
                    progress: Callable[[float, str], None] | None = None) -> Path:
    """Reconstruct ``images_folder`` into ``out_dir`` (built beside it, moved into place when complete).

    Parameters
    ----------
    markers : Path, optional
        A TOML file with the markers' world coordinates (:func:`read_markers`); the outputs are
        then in their frame, mm.

    Raises
    ------
    StageError
        ``out_dir`` exists without ``overwrite``, a bad markers file, too few images, no SfM
        model, too few markers found, no dense points.
    """
    prog = progress or (lambda f, m: None)
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise StageError("exists; pass overwrite=True (--overwrite) to replace it", out_dir)
    markers_mm = read_markers(markers) if markers is not None else None
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", dir=out_dir.parent))
    try:
        res = reconstruct(Path(images_folder), tmp, config, prog, markers_mm=markers_mm,
                          markers_source=str(markers) if markers is not None else "the markers file")
        summary = res["summary"] | {"config": dataclasses.asdict(config), "images_folder": str(images_folder),
                                    "markers_file": str(markers) if markers is not None else None}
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
