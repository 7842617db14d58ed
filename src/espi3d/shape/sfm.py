"""Structure from motion with self-calibration through pycolmap (COLMAP).

SIFT features, matching on pairs chosen from the rotary-table order (so the cost grows about
linearly with the number of table positions), incremental mapping and bundle adjustment. One
COLMAP camera per physical camera (``CameraMode.PER_FOLDER`` over ``multiview/<camera>/``), so
each camera gets one set of intrinsics and distortion shared by all its images.

Pair selection (:func:`ring_pairs`): within a camera, every image with its ``overlap`` next
neighbours along the table sequence (wrapping around when the sequence closes a ring). Across
cameras the offset between table positions that see the specimen from the same side is unknown
in advance; it is found by probing (:func:`cross_camera_offsets`): the measuring image of one
camera is matched with every image of the other (linear in the number of positions), and the
offset with the most verified inliers is used for all positions, with ``cross_window`` positions
either side.

Lens model (measured on the default rig, ball, 80 images 1280x1024, whose true lenses are OPENCV
with 11-14 px principal-point offsets; the same SfM model refined by a global bundle adjustment
with the candidate model, cameras then put in the world by the GCPs):

=================  =================  ============  ==========  ============
model              principal point    centre error  focal err   GCP reproj.
=================  =================  ============  ==========  ============
SIMPLE_RADIAL      fixed (centre)     0.11-0.70 mm  <= 0.22 %   0.042 px
SIMPLE_RADIAL      refined            0.53-0.69 mm  <= 0.24 %   0.029 px
RADIAL             refined            1.2-1.5 mm    <= 0.59 %   0.029 px
OPENCV             refined            3.2-3.3 mm    <= 1.26 %   0.029 px
=================  =================  ============  ==========  ============

With a 7 deg half field of view the extra terms trade against focal length and distance (the
OPENCV fit also bent the sparse ball by +119 um), so the default is SIMPLE_RADIAL with the
principal point fixed, as the paper's VisualSFM (one radial coefficient). The fixed principal
point is absorbed by the pose (rotation errors 0.14-0.19 deg), which leaves the projection of
the GCPs at the measuring position at 0.05 px.

COLMAP's own log goes to a file (its stderr is redirected there while it runs); the mapper's
callbacks drive the ``progress`` callback.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import cv2  # noqa: F401  (before pycolmap: its wheel exports zlib symbols that break cv2's PNG writer)
import numpy as np
import pycolmap

from ..errors import StageError

log = logging.getLogger(__name__)

__all__ = [
    "SfmOptions",
    "SfmImage",
    "ring_pairs",
    "cross_camera_offsets",
    "run_sfm",
    "colmap_log_to",
]

CAMERA_MODEL_CHOICES = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "SIMPLE_PINHOLE", "PINHOLE", "FULL_OPENCV")
MATCHING_CHOICES = ("ring", "exhaustive")


@dataclass(frozen=True)
class SfmOptions:
    """Options of the structure-from-motion step (defaults work on the paper's rig)."""

    camera_model: str = "SIMPLE_RADIAL"  # COLMAP model shared by all images of a camera (measured choice, see docs)
    max_image_size: int = 1280  # longest side (px) the SIFT extractor works on; keypoints come back in full-res pixels
    max_num_features: int = 4096  # SIFT features kept per image (matching cost grows with its square)
    first_octave: int = 0  # SIFT's first octave (-1 upsamples the image 2x: 4x the extraction cost)
    peak_threshold: float = 0.004  # SIFT contrast threshold (COLMAP default 0.0067); lower finds more on plaster-like surfaces
    abs_pose_min_num_inliers: int = 30  # 2D-3D inliers needed to register a new image
    init_min_num_inliers: int = 100  # inliers needed by the initial image pair
    matching: str = "ring"  # "ring": pairs from the table order (linear cost); "exhaustive": every pair
    overlap: int = 2  # ring matching: neighbours along the table sequence matched with each image
    closed_ring: bool | None = None  # the sequence wraps around (None: decided from the table angles, else False)
    cross_window: int = 0  # ring matching: positions either side of the probed cross-camera offset
    probe_step: int = 2  # ring matching: probe every probe_step-th position of the other cameras
    min_cross_inliers: int = 30  # verified inliers that make a cross-camera probe count
    refine_principal_point: bool = False  # let the mapper's bundle adjustments move cx, cy (unstable while growing)
    final_ba_principal_point: bool = False  # one last global bundle adjustment that also refines cx, cy
    num_threads: int = -1  # threads for COLMAP (-1: all cores)
    seed: int = 0  # COLMAP's random seed, for repeatable runs
    min_num_matches: int = 15  # verified matches for a pair to enter the mapper

    def __post_init__(self):
        if self.camera_model not in CAMERA_MODEL_CHOICES:
            raise ValueError(f"camera_model={self.camera_model!r}; allowed: {CAMERA_MODEL_CHOICES}")
        if self.matching not in MATCHING_CHOICES:
            raise ValueError(f"matching={self.matching!r}; allowed: {MATCHING_CHOICES}")
        if self.overlap < 1:
            raise ValueError(f"overlap={self.overlap}; must be >= 1")


@dataclass(frozen=True)
class SfmImage:
    """One input image: its name relative to the image root, camera and table position index."""

    name: str
    camera: str
    position: int


@contextlib.contextmanager
def colmap_log_to(path: Path | None):
    """Send COLMAP's glog output (written to file descriptor 2) to ``path`` while inside.

    COLMAP logs from C++ straight to the process's stderr; redirecting the descriptor is the one
    way to keep it out of the terminal without losing it. ``None`` leaves stderr alone.
    """
    if path is None:
        yield
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sys.stderr.flush()
    saved = os.dup(2)
    with open(path, "ab") as f:
        os.dup2(f.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)


def ring_pairs(
    images: Sequence[SfmImage],
    overlap: int,
    closed: bool,
    cross_offsets: dict[tuple[str, str], int] | None = None,
    cross_window: int = 1,
) -> list[tuple[str, str]]:
    """Image pairs to match from the table order.

    Parameters
    ----------
    images : sequence of SfmImage
        All images; positions run 0..P-1 per camera.
    overlap : int
        Each image is paired with the next ``overlap`` positions of the same camera.
    closed : bool
        The sequence is a full ring (the last position neighbours the first).
    cross_offsets : dict, optional
        ``(camA, camB) -> d``: position ``p`` of A sees the specimen as position ``p + d`` of B.
    cross_window : int
        Positions either side of ``p + d`` also paired.

    Returns
    -------
    list of (str, str)
        Unique unordered pairs of image names.
    """
    by_cam: dict[str, dict[int, str]] = {}
    for im in images:
        by_cam.setdefault(im.camera, {})[im.position] = im.name
    pairs: set[tuple[str, str]] = set()

    def add(a: str, b: str):
        if a != b:
            pairs.add((a, b) if a < b else (b, a))

    for cam, pos in by_cam.items():
        n = max(pos) + 1
        for p, name in pos.items():
            for d in range(1, overlap + 1):
                q = p + d
                if closed:
                    q %= n
                if q in pos:
                    add(name, pos[q])
    for (a, b), d in (cross_offsets or {}).items():
        pa, pb = by_cam[a], by_cam[b]
        n = max(pb) + 1
        for p, name in pa.items():
            for w in range(-cross_window, cross_window + 1):
                q = p + d + w
                if closed:
                    q %= n
                if q in pb:
                    add(name, pb[q])
    return sorted(pairs)


def _write_pairs(path: Path, pairs: Sequence[tuple[str, str]]) -> None:
    path.write_text("".join(f"{a} {b}\n" for a, b in pairs))


def _pair_inliers(database_path: Path) -> dict[tuple[str, str], int]:
    db = pycolmap.Database.open(str(database_path))
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, counts = db.read_two_view_geometry_num_inliers()
    finally:
        db.close()
    out = {}
    for pid, n in zip(pair_ids, counts):
        i, j = pycolmap.pair_id_to_image_pair(pid)
        a, b = names[i], names[j]
        out[(a, b) if a < b else (b, a)] = int(n)
    return out


def cross_camera_offsets(
    images: Sequence[SfmImage],
    inliers: dict[tuple[str, str], int],
    closed: bool,
    min_inliers: int,
) -> dict[tuple[str, str], int]:
    """Best position offset per camera pair from the probe matches.

    Returns ``(camA, camB) -> d`` for the pairs whose best probe has ``min_inliers`` or more.
    """
    by_cam: dict[str, dict[int, str]] = {}
    for im in images:
        by_cam.setdefault(im.camera, {})[im.position] = im.name
    cams = sorted(by_cam)
    out = {}
    for ia, a in enumerate(cams):
        for b in cams[ia + 1 :]:
            best, best_d = 0, None
            for p, na in by_cam[a].items():
                for q, nb in by_cam[b].items():
                    key = (na, nb) if na < nb else (nb, na)
                    n = inliers.get(key, 0)
                    if n > best:
                        best, best_d = n, q - p
            if best_d is not None and best >= min_inliers:
                if closed:
                    best_d %= max(by_cam[b]) + 1
                out[(a, b)] = best_d
    return out


def _probe_pairs(images: Sequence[SfmImage], step: int = 1) -> list[tuple[str, str]]:
    """The last (measuring) image of each camera against every image of every other camera."""
    by_cam: dict[str, dict[int, str]] = {}
    for im in images:
        by_cam.setdefault(im.camera, {})[im.position] = im.name
    cams = sorted(by_cam)
    pairs = set()
    for ia, a in enumerate(cams):
        last = by_cam[a][max(by_cam[a])]
        for b in cams:
            if b == a:
                continue
            for q, nb in by_cam[b].items():
                if q % step:
                    continue
                pairs.add((last, nb) if last < nb else (nb, last))
    return sorted(pairs)


def run_sfm(
    image_root: Path,
    images: Sequence[SfmImage],
    work_dir: Path,
    options: SfmOptions = SfmOptions(),
    *,
    closed_ring: bool = False,
    log_path: Path | None = None,
    progress: Callable[[float, str], None] | None = None,
) -> tuple[pycolmap.Reconstruction, dict]:
    """Run SIFT extraction, pair matching and incremental mapping.

    Parameters
    ----------
    image_root : Path
        Folder the image names are relative to; the first path component of a name is its
        camera folder (one COLMAP camera per folder).
    images : sequence of SfmImage
        The images, with camera and table-position index.
    work_dir : Path
        Empty or new folder for ``database.db``, pair lists and the ``sparse/`` models.
    options : SfmOptions
    closed_ring : bool
        The table sequence closes a full turn (used when ``options.closed_ring`` is None).
    log_path : Path, optional
        COLMAP's log file.
    progress : callable(fraction, message), optional

    Returns
    -------
    reconstruction : pycolmap.Reconstruction
        The single model holding all images.
    info : dict
        ``pairs`` (matched pairs), ``cross_offsets``, ``registered_images``, ``total_images``,
        ``mean_reprojection_error_px``, ``num_points3D``.

    Raises
    ------
    StageError
        Too few images, no model, a split into several models, or images left unregistered.
    """
    prog = progress or (lambda f, m: None)
    work_dir = Path(work_dir)
    work_dir.mkdir(parents=True, exist_ok=True)
    if len(images) < 3:
        raise StageError(f"structure from motion needs at least 3 images, got {len(images)}", image_root)
    closed = options.closed_ring if options.closed_ring is not None else closed_ring
    db_path = work_dir / "database.db"
    if db_path.exists():
        db_path.unlink()
    pycolmap.set_random_seed(options.seed)
    names = [im.name for im in images]

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = options.camera_model
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = options.max_image_size
    extraction.num_threads = options.num_threads
    extraction.sift.max_num_features = options.max_num_features
    extraction.sift.peak_threshold = options.peak_threshold
    extraction.sift.first_octave = options.first_octave
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.num_threads
    device = pycolmap.Device.cpu

    import time

    sec: dict[str, float] = {}
    t0 = time.perf_counter()
    with colmap_log_to(log_path):
        prog(0.0, "SIFT features")
        pycolmap.extract_features(
            db_path,
            image_root,
            image_names=names,
            camera_mode=pycolmap.CameraMode.PER_FOLDER,
            reader_options=reader,
            extraction_options=extraction,
            device=device,
        )
        sec["features"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        cross: dict[tuple[str, str], int] = {}
        if options.matching == "exhaustive":
            prog(0.2, "matching (exhaustive)")
            pycolmap.match_exhaustive(db_path, matching_options=matching, device=device)
            n_pairs = len(names) * (len(names) - 1) // 2
        else:
            cams = {im.camera for im in images}
            pairs = ring_pairs(images, options.overlap, closed)
            if len(cams) > 1:
                probes = [p for p in _probe_pairs(images, options.probe_step) if p not in set(pairs)]
                prog(0.2, f"matching ({len(pairs)} ring pairs, {len(probes)} cross-camera probes)")
                _match_pairs(db_path, work_dir / "pairs_ring.txt", pairs + probes, matching, device)
                cross = cross_camera_offsets(images, _pair_inliers(db_path), closed, options.min_cross_inliers)
                done = set(pairs) | set(probes)
                extra = [p for p in ring_pairs(images, 0, closed, cross, options.cross_window) if p not in done]
                prog(0.35, f"matching ({len(extra)} cross-camera pairs, offsets {cross})")
                if extra:
                    _match_pairs(db_path, work_dir / "pairs_cross.txt", extra, matching, device)
                n_pairs = len(done) + len(extra)
            else:
                prog(0.2, f"matching ({len(pairs)} ring pairs)")
                _match_pairs(db_path, work_dir / "pairs_ring.txt", pairs, matching, device)
                n_pairs = len(pairs)

        sec["matching"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        mapper = pycolmap.IncrementalPipelineOptions()
        mapper.min_num_matches = options.min_num_matches
        mapper.num_threads = options.num_threads
        mapper.random_seed = options.seed
        mapper.ba_refine_principal_point = options.refine_principal_point
        mapper.multiple_models = True
        mapper.mapper.abs_pose_min_num_inliers = options.abs_pose_min_num_inliers
        mapper.mapper.init_min_num_inliers = options.init_min_num_inliers
        n_total = len(names)
        state = {"n": 0}

        def _next():
            state["n"] += 1
            prog(0.4 + 0.6 * min(state["n"], n_total) / n_total, f"mapping: {state['n']} of {n_total} images")

        sparse = work_dir / "sparse"
        sparse.mkdir(exist_ok=True)
        prog(0.4, "incremental mapping")
        models = pycolmap.incremental_mapping(
            db_path,
            image_root,
            sparse,
            options=mapper,
            initial_image_pair_callback=_next,
            next_image_callback=_next,
        )
    sec["mapping"] = time.perf_counter() - t0
    if not models:
        raise StageError(
            "structure from motion found no model: the images share too few features "
            "(textureless specimen? too large a table step?); add texture or table positions",
            image_root,
        )
    sizes = sorted(((m.num_reg_images(), k) for k, m in models.items()), reverse=True)
    rec = models[sizes[0][1]]
    if len(models) > 1 and sizes[0][0] < len(names):
        raise StageError(
            f"structure from motion split into {len(models)} models of "
            f"{[s for s, _ in sizes]} images (of {len(names)}); the sequence has a gap: use smaller "
            f"table steps, more overlap (overlap={options.overlap}) or matching='exhaustive'",
            image_root,
        )
    registered = {rec.image(i).name for i in rec.reg_image_ids()}
    missing = [n for n in names if n not in registered]
    if missing:
        cams_missing = sorted({im.camera for im in images if im.name in missing})
        raise StageError(
            f"{len(missing)} of {len(names)} images were not registered ({', '.join(missing[:4])}"
            f"{', ...' if len(missing) > 4 else ''}; cameras {cams_missing}): too little overlap or texture",
            image_root,
        )
    if options.final_ba_principal_point:
        ba = pycolmap.BundleAdjustmentOptions()
        ba.refine_principal_point = True
        ba.print_summary = False
        with colmap_log_to(log_path):
            pycolmap.bundle_adjustment(rec, ba)
    info = {
        "pairs": int(n_pairs),
        "cross_offsets": {f"{a}-{b}": int(d) for (a, b), d in cross.items()},
        "registered_images": len(registered),
        "total_images": len(names),
        "num_points3D": int(rec.num_points3D()),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "seconds": sec,
    }
    prog(1.0, f"registered {len(registered)} of {len(names)} images")
    return rec, info


def _match_pairs(db_path, pairs_file, pairs, matching, device) -> None:
    _write_pairs(pairs_file, pairs)
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(pairs_file)
    pycolmap.match_image_pairs(db_path, matching_options=matching, pairing_options=pairing, device=device)


def image_pose(rec: pycolmap.Reconstruction, name: str) -> tuple[np.ndarray, np.ndarray]:
    """``cam_from_world`` (R (3, 3), t (3,)) of image ``name`` in the reconstruction frame."""
    im = rec.find_image_with_name(name)
    if im is None or not im.has_pose:
        raise StageError(f"image {name} is not registered in the reconstruction")
    T = im.cam_from_world()
    return np.asarray(T.rotation.matrix()), np.asarray(T.translation)
