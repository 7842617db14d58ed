"""The shape stage (``espi3d shape EXPERIMENT``): SfM, GCPs, dense cloud, mesh, cameras.

Reads ``multiview/`` and ``[gcp]`` of the experiment, writes ``results/cameras.json`` and
``results/shape/{points.ply, mesh.ply, summary.json, colmap/, colmap.log}``. Everything is
built in a temporary folder beside ``results/shape`` and moved into place only when the whole
stage succeeded, so a failed run never leaves a half model under the final name.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2  # noqa: F401  (before pycolmap: its wheel exports zlib symbols that break cv2)
import numpy as np
import pycolmap

from ..camera import Camera, save_cameras
from ..errors import StageError
from ..faults import require_space
from ..experiment import Experiment, read_image, toml_before_region
from ..io import atomic_write_text, ensure_results_dir, write_ply
from ..memory import release_memory
from ..options import to_mapping
from ..records import check, recorded
from .dense import DenseOptions, DenseView, dense_cloud, select_pairs
from .gcp import (MarkerDesign, MarkerOptions, detect_charuco_corners, detect_coded_markers, detect_markers, fit_coded_markers, identify_markers,
                  refine_point, summarize_candidates, triangulate)
from .mesh import MeshOptions, poisson_mesh
from .segment import REGION_JSON, SegmentOptions, detect_shell, plate_plane, write_region_json
from .sfm import SfmImage, SfmOptions, run_sfm

log = logging.getLogger(__name__)

__all__ = ["ShapeConfig", "run_shape", "colmap_to_cameras", "locate_markers", "locate_coded_markers", "marker_design",
           "find_gcps"]


@dataclass(frozen=True)
class ShapeConfig:
    """Options of the shape stage (defaults work on the paper's rig)."""

    sfm: SfmOptions = field(default_factory=SfmOptions)
    """Structure from motion."""
    markers: MarkerOptions = field(default_factory=MarkerOptions)
    """Marker detection."""
    dense: DenseOptions = field(default_factory=DenseOptions)
    """Dense stereo and fusion."""
    mesh: MeshOptions = field(default_factory=MeshOptions)
    """Poisson surface."""
    segment: SegmentOptions = field(default_factory=SegmentOptions)
    """The shell/mount cut of the mesh (``mesh.ply``'s vertex property ``shell``, ``region.json``)."""
    min_marker_views: int = 3
    """Images a marker must be detected in to count."""
    marker_match_px: float = 2.0
    """Reprojection distance (px) that ties a detection to a marker."""
    marker_nearest_first_camera: str | None = None
    """Symmetric layouts only: id of the marker nearest the first camera (overrides gcp.nearest_first_camera)."""
    plate_margin_mm: float = 0.5
    """Dense points closer than this to the marker plane (the plate) are dropped."""
    roi_radius_mm: float | None = None
    """Keep dense points within this distance of the table axis (None: the markers' radius)."""

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _sim3d(S) -> pycolmap.Sim3d:
    return pycolmap.Sim3d(S.scale, pycolmap.Rotation3d(S.rotation), S.translation.reshape(3, 1))


def colmap_to_cameras(rec: pycolmap.Reconstruction, names: dict[str, str] | None = None) -> dict[str, Camera]:
    """Every registered image of ``rec`` as an espi3d :class:`Camera` (same model and params).

    ``names`` maps image names to the camera names to use (default: the image name).
    """
    out = {}
    for iid in rec.reg_image_ids():
        im = rec.image(iid)
        cam = rec.camera(im.camera_id)
        T = im.cam_from_world()
        name = names.get(im.name, im.name) if names else im.name
        out[im.name] = Camera(
            name,
            cam.model.name,
            int(cam.width),
            int(cam.height),
            tuple(float(p) for p in cam.params),
            np.asarray(T.rotation.matrix()),
            np.asarray(T.translation),
        )
    return out


def locate_markers(
    detections: dict[str, list[dict]],
    cameras: dict[str, Camera],
    *,
    min_views: int = 3,
    match_px: float = 2.0,
) -> list[dict]:
    """Group marker detections of many images into 3D markers (reconstruction frame).

    Every pair of detections in two images is triangulated; the candidate that the most
    detections of other images reproject onto (within ``match_px``) becomes a marker, its
    detections are removed, and so on.

    Returns
    -------
    list of dict
        ``point`` (3,), ``images`` list of names, ``xy`` (K, 2) detections, ``rms_px``.
    """
    items = [(name, d["xy"]) for name, ds in detections.items() for d in ds if name in cameras]
    if not items:
        return []
    names = [n for n, _ in items]
    xy = np.array([p for _, p in items])
    M = len(items)
    # Per detection: its camera's pose, focal length and the undistorted ray.
    R = np.array([cameras[n].rotation for n in names])
    t = np.array([cameras[n].translation_mm for n in names])
    f = np.array([np.sqrt(cameras[n].intrinsics["fx"] * cameras[n].intrinsics["fy"]) for n in names])
    C = np.array([cameras[n].center_mm for n in names])
    D = np.array([cameras[n].pixel_to_ray(p[None])[1][0] for n, p in items])
    Rd = np.einsum("mij,mj->mi", R, D)
    u_det = Rd[:, :2] / Rd[:, 2:3]
    img_id = np.unique(names, return_inverse=True)[1]

    def reproj(X):  # (K, 3) -> (K, M) px, pinhole part (distortion is in the undistorted rays)
        xc = np.einsum("mij,kj->kmi", R, X) + t[None]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = xc[..., :2] / xc[..., 2:3]
            e = f[None] * np.linalg.norm(u - u_det[None], axis=2)
        e[xc[..., 2] <= 0] = np.inf
        return np.where(np.isfinite(e), e, np.inf)

    used = np.zeros(M, bool)
    markers = []
    rng = np.random.default_rng(0)
    while True:
        best = _best_candidate(C, D, img_id, used, reproj, match_px, rng)
        if best is None or best[0] < min_views:
            break
        err = reproj(best[1][None])[0]
        err[used] = np.inf
        chosen = {}
        for k in np.nonzero(err < match_px)[0]:
            if names[k] not in chosen or err[k] < err[chosen[names[k]]]:
                chosen[names[k]] = k
        idx = np.array(sorted(chosen.values()))
        cams = [cameras[names[k]] for k in idx]
        Xr = refine_point(cams, xy[idx], triangulate(cams, xy[idx]))
        res = np.array([np.linalg.norm(c.project(Xr[None])[0][0] - p) for c, p in zip(cams, xy[idx])])
        used[idx] = True
        used |= reproj(Xr[None])[0] < match_px  # duplicate blobs of the same marker
        markers.append(
            {"point": Xr, "images": [names[k] for k in idx], "xy": xy[idx], "rms_px": float(np.sqrt(np.mean(res**2)))}
        )
    return markers


def locate_coded_markers(
    detections: dict[str, list[dict]],
    cameras: dict[str, Camera],
    *,
    min_views: int = 3,
    match_px: float = 2.0,
) -> list[dict]:
    """Coded marker detections (``id``) of many images as 3D markers (reconstruction frame).

    The detections of one code are triangulated together; the detection farthest from the
    point's reprojection is dropped while it is farther than ``match_px`` (a code misread in one
    image, or a second marker of the same code), and a code seen in fewer than ``min_views``
    images is left out.

    Returns
    -------
    list of dict
        ``id``, ``point`` (3,), ``images`` list of names, ``xy`` (K, 2) detections, ``rms_px``.
    """
    by_id: dict[int, list[tuple[str, np.ndarray]]] = {}
    for name, ds in detections.items():
        if name in cameras:
            for d in ds:
                by_id.setdefault(int(d["id"]), []).append((name, np.asarray(d["xy"], float)))
    markers = []
    for code, items in sorted(by_id.items()):
        while len({n for n, _ in items}) >= max(2, min_views):
            cams = [cameras[n] for n, _ in items]
            xy = np.array([p for _, p in items])
            X = refine_point(cams, xy, triangulate(cams, xy))
            res = np.array([np.linalg.norm(c.project(X[None])[0][0] - q) for c, q in zip(cams, xy)])
            worst = int(np.argmax(res))
            if res[worst] <= match_px and len({n for n, _ in items}) == len(items):
                markers.append({"id": code, "point": X, "images": [n for n, _ in items], "xy": xy,
                                "rms_px": float(np.sqrt(np.mean(res**2)))})
                break
            items = items[:worst] + items[worst + 1:]
    return markers


def marker_design(exp: Experiment) -> MarkerDesign:
    """The experiment's ``[gcp.marker]`` as a :class:`MarkerDesign` (defaults where a key is absent)."""
    try:
        keys = dict(exp.gcp_marker)
        if "charuco_squares" in keys:
            keys["charuco_squares"] = tuple(keys["charuco_squares"])
        return MarkerDesign(**keys)
    except (TypeError, ValueError) as exc:
        raise StageError(f"[gcp.marker]: {exc}", exp.root / "experiment.toml") from None


def _best_candidate(C, D, img_id, used, reproj, match_px: float, rng) -> tuple[int, np.ndarray] | None:
    """(support, point) of the ray-pair midpoint that the most other images' detections reproject onto.

    ``C``, ``D``: per detection its camera centre and unit ray; pairs of free detections of two
    images with at least 2 deg of parallax are triangulated (4000 pairs at most, drawn by ``rng``).
    """
    free = np.nonzero(~used)[0]
    a, b = np.meshgrid(free, free, indexing="ij")
    sel = (a < b) & (img_id[a] != img_id[b])
    a, b = a[sel], b[sel]
    cosang = np.abs(np.sum(D[a] * D[b], axis=1))
    ok = cosang < np.cos(np.radians(2.0))  # enough parallax to triangulate
    a, b = a[ok], b[ok]
    if len(a) == 0:
        return None
    if len(a) > 4000:
        k = rng.choice(len(a), 4000, replace=False)
        a, b = a[k], b[k]
    # Midpoints of the two rays.
    w0 = C[a] - C[b]
    bb = np.sum(D[a] * D[b], axis=1)
    dd = np.sum(D[a] * w0, axis=1)
    ee = np.sum(D[b] * w0, axis=1)
    den = 1 - bb * bb
    sa = (bb * ee - dd) / den
    sb = (ee - bb * dd) / den
    X = 0.5 * (C[a] + sa[:, None] * D[a] + C[b] + sb[:, None] * D[b])
    best = None
    for k0 in range(0, len(X), 500):
        err = reproj(X[k0 : k0 + 500])
        err[:, used] = np.inf
        inl = err < match_px
        # support = number of distinct images with an inlier
        sup = np.array([len(np.unique(img_id[row])) for row in inl])
        kbest = int(np.argmax(sup))
        if best is None or sup[kbest] > best[0]:
            best = (int(sup[kbest]), X[k0 + kbest])
    return best


def _closed_ring(angles: np.ndarray | None) -> bool:
    if angles is None or len(angles) < 3:
        return False
    a = np.sort(np.mod(angles, 360.0))
    gaps = np.diff(np.concatenate([a, [a[0] + 360.0]]))
    # A full turn: the wrap-around gap is no larger than the usual step.
    return bool(gaps[-1] <= 1.5 * np.median(gaps[:-1]))


def shape_inputs(exp: Experiment, results_dir: Path) -> list[Path]:
    """The raw data the shape stage reads: experiment.toml (less [shell]) and every multi-view image."""
    return [toml_before_region(exp)] + [p for c in exp.camera_names for p in exp.multiview_images(c)]


def shape_outputs(exp: Experiment, results_dir: Path) -> list[Path]:
    """The files later stages read: the mesh, the summary and the measuring cameras."""
    shape = Path(results_dir) / "shape"
    return [shape / "mesh.ply", shape / "summary.json", Path(results_dir) / "cameras.json"]


@recorded("shape", inputs=shape_inputs, outputs=shape_outputs)
def run_shape(
    exp: Experiment,
    out_dir: Path,
    config: ShapeConfig = ShapeConfig(),
    *,
    overwrite: bool = False,
    progress: Callable[[float, str], None] | None = None,
) -> Path:
    """Reconstruct the specimen and the measuring cameras (Sections 2.1 and 3.1).

    Parameters
    ----------
    exp : Experiment
    out_dir : Path
        The results folder (normally ``exp.results_dir``).
    config : ShapeConfig
    overwrite : bool
        Replace an existing ``results/shape``.
    progress : callable(fraction, message), optional

    Returns
    -------
    Path
        ``out_dir/shape`` (with ``out_dir/cameras.json`` written beside it).

    Raises
    ------
    StageError
        Existing results without ``overwrite``, too few images, unregistered images, a model
        split in several, missing or ambiguous markers, an empty dense cloud or mesh.
    """
    prog = progress or (lambda f, m: None)
    out_dir = Path(out_dir)
    final = out_dir / "shape"
    if final.exists() and not overwrite:
        if check(out_dir, "shape", to_mapping(config), inputs=shape_inputs(exp, out_dir),
                 outputs=shape_outputs(exp, out_dir), experiment_root=exp.root):
            log.info("%s is current (same options and images); kept", final)
            return final
        raise StageError("results exist from other options or images; pass overwrite=True (--overwrite) to "
                         "replace them", final)
    if not exp.gcp_mm:
        raise StageError("experiment.toml has no [gcp.markers_mm]: the shape stage needs ground control points", exp.root / "experiment.toml")
    ensure_results_dir(out_dir)
    # The cloud, mesh and COLMAP model take a few times the images' size (a rough bound: the
    # stage's output size is not known before the dense stage).
    images_bytes = sum(p.stat().st_size for p in shape_inputs(exp, out_dir)[1:])
    require_space(out_dir, 3 * images_bytes + (256 << 20), "the shape stage")
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    tmp = Path(tempfile.mkdtemp(prefix=".shape.", dir=out_dir))
    tmp.chmod(0o755)  # mkdtemp makes 0700; results are for everyone to read
    try:
        summary, cameras = _run(exp, tmp, config, prog, timings)
        summary["seconds"] = {**timings, "total": time.perf_counter() - t_start}
        atomic_write_text(tmp / "summary.json", json.dumps(summary, indent=2))
        # Publish: the shape folder first, then the cameras that go with it.
        if final.exists():
            old = out_dir / f".shape.old.{time.time_ns()}"
            final.rename(old)
            tmp.rename(final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(final)
        save_cameras(
            out_dir / "cameras.json",
            cameras,
            source="espi3d shape",
            frame="world (experiment.toml GCPs), mm; pose of each camera's last multi-view image",
            camera_model=config.sfm.camera_model,
        )
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    prog(1.0, "shape done")
    return final


def _images(exp: Experiment) -> tuple[list[SfmImage], dict[str, Path]]:
    """Every multi-view image as an :class:`SfmImage` named ``<camera>/<file>``, and its path."""
    images: list[SfmImage] = []
    paths: dict[str, Path] = {}
    for cam in exp.camera_names:
        for j, p in enumerate(exp.multiview_images(cam)):
            name = f"{cam}/{p.name}"
            images.append(SfmImage(name, cam, j))
            paths[name] = p
    n_pos = {cam: sum(1 for im in images if im.camera == cam) for cam in exp.camera_names}
    if min(n_pos.values()) < 3:
        raise StageError(f"each camera needs at least 3 multi-view images, got {n_pos}", exp.root / "multiview")
    return images, paths


def _grey(path: Path) -> np.ndarray:
    img = read_image(path)  # grey, one-line error, no library output
    if img.dtype != np.uint8:
        img = (img / 257.0).astype(np.uint8) if img.dtype == np.uint16 else img.astype(np.uint8)
    return img


def _rms(v) -> float | None:
    return float(np.sqrt(np.mean(np.square(v)))) if len(v) else None


@dataclass
class _Gcp:
    """The ground control points found and the similarity (Eq. 4) they give."""

    markers: list[dict]
    assignment: dict[str, int]
    S: object
    rms_mm: float
    last: dict[str, str]
    cross: str = "code"
    """The polarity the markers were found with (``darker``, ``brighter``), or ``code``."""


def find_gcps(exp: Experiment, rcams: dict[str, Camera], images: list[SfmImage], grey_images: dict[str, np.ndarray],
              config: ShapeConfig, image_root: Path) -> _Gcp:
    """Detect the markers in every image, locate them in 3D and match them to experiment.toml's.

    ``rcams``: the registered images' cameras in the reconstruction frame (by image name);
    ``images``: every multi-view image (``SfmImage``), ``grey_images`` their pixels.

    Disks with a cross of unknown polarity (``cross = "auto"``) are searched with a darker cross
    first (our rig's), then with a brighter one; the first polarity whose markers fit the layout
    is kept (the other would be an extra pass over every image, and its detections, if any, are
    not markers). Large images are searched at a reduced size first; when no polarity finds the
    markers there, they are searched again at full resolution (markers too small for the coarse
    search: a disk under ``min_radius_px`` there) if the measuring images, searched first, show
    3 or more markers at that resolution (a few times the coarse search's cost per image).
    """
    cams = exp.camera_names
    design = marker_design(exp)
    last = {cam: max((im for im in images if im.camera == cam), key=lambda im: im.position).name for cam in cams}
    centers = np.array([c.center_mm for c in rcams.values()])
    near = config.marker_nearest_first_camera or exp.gcp_nearest_first_camera
    seen: list[tuple[str, int, list[dict]]] = []
    failure: StageError | None = None
    max_side = max(max(np.shape(g)) for g in grey_images.values())
    passes = [(config.markers, cross) for cross in (("code",) if design.coded else design.polarities)]
    if not design.coded and max_side > 1.5 * config.markers.search_size_px:
        full = dataclasses.replace(config.markers, search_size_px=int(max_side))
        passes += [(full, cross) for cross in design.polarities]
    for options, cross in passes:
        candidates: list[dict] = []
        if options is not config.markers:
            if failure is not None:
                break  # found at the coarse size, and refused (a symmetric layout): no finer search
            probe = sum(len(detect_markers(grey_images[last[c]], options, cross=cross, cross_ratio=design.cross_ratio,
                                           candidates=candidates)) for c in cams if last[c] in grey_images)
            if probe < 3:
                seen.append((f"{cross} cross at full resolution (measuring images)", probe, candidates))
                continue
            candidates = []
        if design.design == "charuco":
            detections = {im.name: detect_charuco_corners(grey_images[im.name], design, candidates=candidates)
                          for im in images}
            markers = locate_coded_markers(detections, rcams, min_views=config.min_marker_views,
                                           match_px=config.marker_match_px)
        elif design.coded:
            detections = {im.name: detect_coded_markers(grey_images[im.name], design.aruco_dictionary,
                                                        candidates=candidates) for im in images}
            markers = locate_coded_markers(detections, rcams, min_views=config.min_marker_views,
                                           match_px=config.marker_match_px)
        else:
            detections = {im.name: detect_markers(grey_images[im.name], options, cross=cross,
                                                  cross_ratio=design.cross_ratio, candidates=candidates)
                          for im in images}
            markers = locate_markers(detections, rcams, min_views=config.min_marker_views,
                                     match_px=config.marker_match_px)
        n_det = sum(len(d) for d in detections.values())
        label = "coded" if design.coded else f"{cross} cross" + ("" if options is config.markers else " at full resolution")
        seen.append((label, n_det, candidates))
        if len(markers) < min(3, len(exp.gcp_mm)):
            continue
        try:
            if design.coded:
                by_id, S, rms_mm = fit_coded_markers({m["id"]: m["point"] for m in markers}, exp.gcp_mm,
                                                     camera_centers=centers)
                index = {m["id"]: i for i, m in enumerate(markers)}
                assignment = {k: index[code] for k, code in by_id.items()}
            else:
                if len(markers) > len(exp.gcp_mm):
                    markers = sorted(markers, key=lambda m: -len(m["images"]))[: len(exp.gcp_mm)]
                first_center = rcams[last[cams[0]]].center_mm if last[cams[0]] in rcams else None
                assignment, S, rms_mm = identify_markers(
                    [m["point"] for m in markers],
                    exp.gcp_mm,
                    first_camera_center=first_center,
                    nearest_to_first_camera=near,
                    camera_centers=centers,
                )
        except StageError as exc:
            failure = failure or exc
            continue
        return _Gcp(markers, assignment, S, rms_mm, last, cross)
    if failure is not None:
        raise failure
    raise StageError(_not_found(exp, design, seen, len(images), config), image_root)


def _not_found(exp: Experiment, design: MarkerDesign, seen, n_images: int, config: ShapeConfig) -> str:
    """One line: what was expected and, per pass (polarity, scale), what the detector saw."""
    parts = []
    for label, n_det, candidates in seen:
        parts.append(f"{label}: {n_det} detections, {summarize_candidates(candidates)}")
    hint = ""
    if not design.coded and design.cross != "auto":
        other = "brighter" if design.cross == "darker" else "darker"
        hint = f' (cross = "auto" also tries a {other} cross)'
    return (f"found fewer than 3 of the markers {', '.join(sorted(exp.gcp_mm))} in >= {config.min_marker_views} "
            f"of {n_images} images; expected {design.describe()}; seen: {' | '.join(parts)}; check that the "
            f"markers are in view and in focus, and [gcp.marker] of experiment.toml{hint}")


def _gcp_summary(exp: Experiment, gcp: _Gcp, wcams: dict[str, Camera], config: ShapeConfig) -> dict:
    """Residuals (mm) and reprojection (px) of the world GCPs in every image they were found in."""
    cams = exp.camera_names
    residuals = {mid: float(np.linalg.norm(gcp.S.apply(gcp.markers[k]["point"][None])[0] - exp.gcp_mm[mid]))
                 for mid, k in gcp.assignment.items()}
    per_cam: dict[str, list[float]] = {c: [] for c in cams}
    per_cam_meas: dict[str, list[float]] = {c: [] for c in cams}
    for mid, k in gcp.assignment.items():
        for name, xy in zip(gcp.markers[k]["images"], gcp.markers[k]["xy"]):
            q, _ = wcams[name].project(exp.gcp_mm[mid][None])
            e = float(np.linalg.norm(q[0] - xy))
            cam = name.split("/")[0]
            per_cam[cam].append(e)
            if name == gcp.last[cam]:
                per_cam_meas[cam].append(e)
    all_err = [e for v in per_cam.values() for e in v]
    return {
        "similarity_world_from_reconstruction": gcp.S.to_dict(),
        "rms_residual_mm": gcp.rms_mm,
        "residuals_mm": residuals,
        "missing_markers": sorted(set(exp.gcp_mm) - set(gcp.assignment)),
        "views": {mid: len(gcp.markers[k]["images"]) for mid, k in gcp.assignment.items()},
        "reprojection_px": _rms(all_err),
        "reprojection_px_per_camera": {c: _rms(v) for c, v in per_cam.items()},
        "reprojection_px_measuring": _rms([e for v in per_cam_meas.values() for e in v]),
        "reprojection_px_measuring_per_camera": {c: _rms(v) for c, v in per_cam_meas.items()},
        "identity": _identity(exp, config),
        "design": dataclasses.asdict(marker_design(exp)),
        "found_as": gcp.cross,
    }


def _identity(exp: Experiment, config: ShapeConfig) -> str:
    """How the markers got their ids: codes, the layout, or the named nearest marker."""
    if marker_design(exp).coded:
        return "code ids"
    near = config.marker_nearest_first_camera or exp.gcp_nearest_first_camera
    return "layout match" if near is None else f"nearest to first camera = {near}"


def _sparse_tracks(rec, reg: list[str]):
    """Per registered image the ids of its 3D points, the shared-point counts of image pairs, the points."""
    idx_of = {n: i for i, n in enumerate(reg)}
    tracks: dict[int, set] = {}
    pts3d = {}
    for pid, p in rec.points3D.items():
        tracks[pid] = {idx_of[rec.image(el.image_id).name] for el in p.track.elements}
        pts3d[pid] = p.xyz
    shared = np.zeros((len(reg), len(reg)), np.int64)
    per_image: list[list[int]] = [[] for _ in reg]
    for pid, ims in tracks.items():
        li = sorted(ims)
        for a in li:
            per_image[a].append(pid)
        for ia, a in enumerate(li):
            for b in li[ia + 1 :]:
                shared[a, b] += 1
                shared[b, a] += 1
    return per_image, shared, pts3d


def _dense(exp: Experiment, rec, images, wcams, grey_images, config: ShapeConfig, prog, image_root) -> tuple[dict, list]:
    """Dense stereo over the selected pairs of registered images, fused into one cloud (world frame)."""
    reg = [im.name for im in images if im.name in wcams]
    views = [DenseView(n, wcams[n], grey_images[n]) for n in reg]
    per_image, shared, pts3d = _sparse_tracks(rec, reg)
    plate_z = float(np.mean([v[2] for v in exp.gcp_mm.values()]))
    gcp_xy = np.array([v[:2] for v in exp.gcp_mm.values()])
    roi_r = config.roi_radius_mm or float(np.max(np.linalg.norm(gcp_xy, axis=1)))
    sparse_xyz = np.array([pts3d[p] for p in pts3d]) if pts3d else np.zeros((0, 3))
    target = np.median(sparse_xyz[sparse_xyz[:, 2] > plate_z + config.plate_margin_mm], axis=0) if len(sparse_xyz) else None
    centers = np.array([v.camera.center_mm for v in views])
    axes = np.array([v.camera.optical_axis for v in views])
    pairs = select_pairs(centers, axes, shared, config.dense.min_angle_deg, config.dense.max_angle_deg,
                         config.dense.max_pairs, target)

    def shared_points(i, j):
        s = set(per_image[i]) & set(per_image[j])
        return np.array([pts3d[p] for p in s]) if s else np.zeros((0, 3))

    def keep(p):
        return (p[:, 2] > plate_z + config.plate_margin_mm) & (np.hypot(p[:, 0], p[:, 1]) < roi_r)

    cloud = dense_cloud(views, pairs, shared_points, config.dense, keep=keep, progress=lambda f, m: prog(0.5 + 0.35 * f, m))
    if len(cloud["points"]) < 100:
        raise StageError(f"the dense stage gave {len(cloud['points'])} points from {len(pairs)} pairs: too little "
                         "texture or too wide a baseline between the table positions", image_root)
    return cloud, pairs


def _measuring_cameras(exp: Experiment, wcams: dict[str, Camera], last: dict[str, str], image_root) -> dict[str, Camera]:
    """Each ESPI camera at its measuring position (its last multi-view image), named as the camera."""
    meas = {}
    for cam in exp.camera_names:
        if last[cam] not in wcams:
            raise StageError(f"the measuring image of camera {cam} ({last[cam]}) was not registered", image_root / cam)
        meas[cam] = dataclasses.replace(wcams[last[cam]], name=cam)
    return meas


def _run(exp: Experiment, work: Path, config: ShapeConfig, prog, timings) -> tuple[dict, dict[str, Camera]]:
    """SfM, GCPs (Eq. 4), dense cloud and Poisson mesh into ``work``; (summary, measuring cameras)."""
    images, paths = _images(exp)
    image_root = exp.root / "multiview"
    t0 = time.perf_counter()
    rec, sfm_info = run_sfm(image_root, images, work / "sfm", config.sfm, closed_ring=_closed_ring(exp.table_angles_deg),
                            table_angles_deg=exp.table_angles_deg, log_path=work / "colmap.log",
                            progress=lambda f, m: prog(0.45 * f, m))
    timings["sfm"] = time.perf_counter() - t0
    release_memory()  # COLMAP's mapping leaves its freed bundle adjustments on the heap
    for cam in exp.camera_names:
        if not any(im.camera == cam and rec.find_image_with_name(im.name) is not None for im in images):
            raise StageError(f"no image of camera {cam} was registered", image_root / cam)

    t0 = time.perf_counter()
    prog(0.45, "markers")
    grey_images = {im.name: _grey(paths[im.name]) for im in images}
    gcp = find_gcps(exp, colmap_to_cameras(rec), images, grey_images, config, image_root)
    rec.transform(_sim3d(gcp.S))
    wcams = colmap_to_cameras(rec)
    gcp_info = _gcp_summary(exp, gcp, wcams, config)
    timings["gcp"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    prog(0.5, "dense stereo")
    cloud, pairs = _dense(exp, rec, images, wcams, grey_images, config, prog, image_root)
    timings["dense"] = time.perf_counter() - t0
    write_ply(work / "points.ply", cloud["points"], normals=cloud["normals"], grey=cloud["grey"])
    del grey_images  # the multi-view images, before the mesh's octree
    release_memory()

    t0 = time.perf_counter()
    prog(0.85, "Poisson surface")
    mesh = poisson_mesh(cloud["points"], cloud["normals"], cloud["grey"], config.mesh, work_dir=work)
    # The specimen region (issue 19): which vertices are the painted shell, not its mount.
    plate_point, plate_normal = plate_plane(exp.gcp_mm, exp.table_axis)
    region = detect_shell(mesh["vertices"], mesh["faces"], mesh["grey"], plate_point, plate_normal, config.segment)
    write_ply(work / "mesh.ply", mesh["vertices"], mesh["faces"], normals=mesh["normals"], grey=mesh["grey"],
              extra={"shell": region.vertex.astype(np.uint8)})
    write_region_json(work / REGION_JSON, region)
    timings["mesh"] = time.perf_counter() - t0

    (work / "colmap").mkdir()
    rec.write(str(work / "colmap"))
    shutil.rmtree(work / "sfm", ignore_errors=True)
    meas = _measuring_cameras(exp, wcams, gcp.last, image_root)
    summary = {
        "config": config.to_dict(),
        "sfm": sfm_info,
        "camera_model": config.sfm.camera_model,
        "intrinsics": {cam: {"model": c.model, "params": list(c.params)} for cam, c in meas.items()},
        "gcp": gcp_info,
        "dense": {"n_points": int(len(cloud["points"])), "pairs": len(pairs), "pairs_used": int(cloud["pairs_used"]),
                  "raw_points": int(cloud["raw_points"])},
        "mesh": {"n_vertices": int(len(mesh["vertices"])), "n_faces": int(len(mesh["faces"])),
                 "poisson_depth": int(mesh["depth"])},
        "registered_images": sfm_info["registered_images"],
        "total_images": sfm_info["total_images"],
        "gcp_reprojection_px": gcp_info["reprojection_px"],
    }
    return summary, meas
