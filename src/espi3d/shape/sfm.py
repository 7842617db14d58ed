"""Structure from motion with self-calibration through pycolmap (COLMAP).

SIFT features, matching on chosen pairs, incremental mapping and bundle adjustment. One COLMAP
camera per image folder (``CameraMode.PER_FOLDER``: ``multiview/<camera>/`` on the rig, the
one folder of a plain image set), so each camera gets one set of intrinsics and distortion.

Options that follow the images (:func:`resolve_options`): fields left ``None`` are set from the
image size. Below 1000 px on the long side SIFT starts on the 2x upsampled image
(``first_octave=-1``) and keeps 8192 features (4096 and the native octave above); the
inlier counts that start a model and register an image scale with the square root of the image
area against the rig's 1280 x 1024 (30 / 100 there, 15 / 50 at 640 x 480, clipped to those
bounds); SIFT's contrast threshold is lowered (``texture_peak_factor``) when the median image
gives fewer than ``min_features_per_image`` features (dark, low-texture specimens).

Pair selection (``matching``):

* ``'ring'`` (:func:`ring_pairs`): within a camera, every image with its ``overlap`` next
  neighbours along the table sequence (wrapping around when it closes a ring). Across cameras
  the offset between table positions that see the specimen from the same side is found by
  probing (:func:`cross_camera_offsets`): the measuring image of one camera is matched with
  every image of the other and the offset with the most verified inliers is used.
* ``'similarity'`` (:func:`similarity_pairs`): the order is unknown (a folder of photographs,
  file names not in ring order): a coarse all-pairs pass on the largest SIFT features (ratio
  test and a RANSAC fundamental matrix) ranks every image against every other and each image
  is matched with its ``similar_neighbours`` most similar ones, which on a ring are its ring
  neighbours (the ring order recovered from the images). The first model then gives the
  geometry the ranking lacks: every pair of views at most ``spatial_max_angle_deg`` apart
  (:func:`spatial_pairs`) not matched yet is matched and all tracks are triangulated again
  with the model's poses before the final bundle adjustment. A ring with a gap (Middlebury's
  templeRing: 32 deg between two views, each other's 6th most similar at best) is otherwise
  left open there, and the views at its ends tilt out of the ring (0.39 deg, 0.22 deg with
  the gap closed).
* ``'exhaustive'``: every pair.
* ``'auto'`` (default): exhaustive up to ``exhaustive_max_images`` images, else ring when the
  caller knows the order (``ordered=True``, the rig's table positions), else similarity.

Final bundle adjustment (:func:`run_sfm`): one global adjustment with a Cauchy loss of
``final_ba_loss_scale_px`` (0.5 px), which stops the few wrong matches that survive COLMAP's
filters from pulling the poses (Middlebury temple ring, 47 views: mean camera-centre error
0.28-0.34 % of the ring radius before, 0.12-0.14 % after).

Recovery (:func:`run_sfm`): when mapping splits into several models or leaves images out, the
steps COLMAP users take are tried in turn until every image is registered: relaxed initial-pair
and registration thresholds with the largest model extended (mapping resumed from it, which
merges what the other models held), exhaustive matching, more features (a lower contrast
threshold, upsampled octave, twice the features). The largest model of all attempts is kept;
the error names every step and what it gave.

Rig (``rig='auto'``): the ESPI cameras are fixed to each other and only the table turns, so each
table position is one frame of a rig of the camera folders (:func:`rig_problem` says when the
images form one). COLMAP's rig model then poses a frame once (6 unknowns per table position and
6 per camera, against 6 per image). The cameras' poses in the rig are not known beforehand:
they come from a small model without rig of the reference camera's whole sequence and the
images of the other cameras that share the most matches with it (:func:`rig_bootstrap_images`);
those poses pose every image, the points are triangulated with them, and one global bundle
adjustment of the rig refines everything before the final one. COLMAP's documented way, mapping
again from scratch with the rig, was slower than mapping without it (at full size each frame
added cost a local and a global rig adjustment). When no rig model holds every image, the
database goes back to one rig per camera and the steps below run as without it.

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

With a 7 deg half field of view the extra terms trade against focal length and distance, so the
default is SIMPLE_RADIAL, as the paper's VisualSFM (one radial coefficient). The principal point
is refined in one final global bundle adjustment only when the half field of view across the
image width is at least ``principal_point_min_half_fov_deg`` (10 deg): on the Middlebury temple
ring (12 deg) a principal point fixed at the image centre tilts every view by 0.75-0.8 deg and
refining it brings that to about 0.2 deg with the centres unchanged; on the rig (7 deg) it is
absorbed by the pose (rotation errors 0.14-0.19 deg, GCPs at 0.05 px) and refining it moved the
centres (table above), so it stays fixed there.

COLMAP's own log goes to a file (its stderr is redirected there while it runs); the mapper's
callbacks drive the ``progress`` callback.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
import pycolmap  # after cv2: pycolmap's wheel exports zlib symbols that break cv2's PNG writer

from ..errors import StageError

log = logging.getLogger(__name__)

__all__ = [
    "SfmOptions",
    "SfmImage",
    "resolve_options",
    "ring_pairs",
    "similarity_pairs",
    "spatial_pairs",
    "views_within",
    "cross_camera_offsets",
    "rig_problem",
    "rig_bootstrap_images",
    "table_angle_error_deg",
    "run_sfm",
    "colmap_log_to",
    "image_pose",
]

CAMERA_MODEL_CHOICES = ("SIMPLE_RADIAL", "RADIAL", "OPENCV", "SIMPLE_PINHOLE", "PINHOLE", "FULL_OPENCV")
MATCHING_CHOICES = ("auto", "ring", "similarity", "exhaustive")
RIG_CHOICES = ("auto", "none")
_RIG_AREA_PX = 1280 * 1024  # the image area the fixed thresholds were measured at


@dataclass(frozen=True)
class SfmOptions:
    """Options of the structure-from-motion step (``None``: chosen from the images, see :func:`resolve_options`)."""

    camera_model: str = "SIMPLE_RADIAL"
    """COLMAP model shared by all images of a camera (measured choice, see the module docstring)."""
    max_image_size: int | None = None
    """Longest side (px) the SIFT extractor works on (None: the images' own, at most 3200)."""
    max_num_features: int | None = None
    """SIFT features kept per image (None: 8192 below 1000 px on the long side, else 4096)."""
    first_octave: int | None = None
    """SIFT's first octave (-1 upsamples 2x; None: -1 below 1000 px on the long side, else 0)."""
    peak_threshold: float = 0.004
    """SIFT contrast threshold (COLMAP's default 0.0067); lower finds more on plaster-like surfaces."""
    min_features_per_image: int = 1000
    """A median image with fewer features than this is low-texture: SIFT is rerun with a lower threshold."""
    texture_peak_factor: float = 0.33
    """Factor on ``peak_threshold`` for low-texture images and for the 'more features' recovery step."""
    abs_pose_min_num_inliers: int | None = None
    """2D-3D inliers needed to register a new image (None: 15-30 from the image area)."""
    init_min_num_inliers: int | None = None
    """Inliers needed by the initial image pair (None: 50-100 from the image area)."""
    matching: str = "auto"
    """Pairs to match: 'auto', 'ring' (table order), 'similarity' (most similar images), 'exhaustive'."""
    exhaustive_max_images: int = 24
    """'auto' matches every pair up to this many images."""
    similar_neighbours: int = 4
    """'similarity': each image is matched with this many most similar images."""
    spatial_max_angle_deg: float = 40.0
    """'similarity': after the first model, also match the pairs whose views differ by at most this angle and triangulate again (0: off)."""
    overlap: int = 2
    """'ring': neighbours along the table sequence matched with each image."""
    closed_ring: bool | None = None
    """'ring': the sequence wraps around (None: decided by the caller from the table angles)."""
    cross_window: int = 0
    """'ring': positions either side of the probed cross-camera offset."""
    probe_step: int = 2
    """'ring': probe every probe_step-th position of the other cameras."""
    min_cross_inliers: int = 30
    """Verified inliers that make a cross-camera probe count."""
    refine_principal_point: bool = False
    """Let the mapper's bundle adjustments move cx, cy (unstable while the model grows)."""
    final_ba_principal_point: bool | None = None
    """The final global bundle adjustment also refines cx, cy (None: when the half field of view >= 10 deg)."""
    principal_point_min_half_fov_deg: float = 10.0
    """Half field of view (across the width) from which ``final_ba_principal_point=None`` refines cx, cy."""
    final_ba_loss_scale_px: float = 0.5
    """Cauchy loss scale (px) of the final global bundle adjustment (0: plain least squares, no final BA unless cx, cy are refined)."""
    recover: bool = True
    """Try relaxed thresholds, exhaustive matching and more features when mapping splits or leaves images out."""
    require_all: bool = True
    """Fail unless every image is registered (False: return the largest model and list the rest)."""
    num_threads: int = 1
    """Threads for COLMAP. 1 (the default) gives bit-identical results for the same images and
    options; -1 (all cores) is faster on a many-core machine, but COLMAP's multi-threaded mapper
    is then not repeatable (docs/measurements.md: 17 runs on byte-identical inputs gave 13
    different meshes, focal lengths 2.9 px apart)."""
    seed: int = 0
    """COLMAP's random seed, for repeatable runs."""
    min_num_matches: int = 15
    """Verified matches for a pair to enter the mapper."""
    rig: str = "none"
    """'auto': map each table position as one frame of a rig of the camera folders (COLMAP's rig
    model) when the images form one (several folders, the same positions and file names);
    'none': every image posed on its own."""

    def __post_init__(self):
        if self.camera_model not in CAMERA_MODEL_CHOICES:
            raise ValueError(f"camera_model={self.camera_model!r}; allowed: {CAMERA_MODEL_CHOICES}")
        if self.matching not in MATCHING_CHOICES:
            raise ValueError(f"matching={self.matching!r}; allowed: {MATCHING_CHOICES}")
        if self.rig not in RIG_CHOICES:
            raise ValueError(f"rig={self.rig!r}; allowed: {RIG_CHOICES}")
        if self.overlap < 1 or self.similar_neighbours < 1:
            raise ValueError(f"overlap={self.overlap}, similar_neighbours={self.similar_neighbours}; must be >= 1")


@dataclass(frozen=True)
class SfmImage:
    """One input image: its name relative to the image root, camera and table position index."""

    name: str
    camera: str
    position: int


def image_size_px(image_root: Path, images: Sequence[SfmImage]) -> tuple[int, int]:
    """(width, height) of the largest first image of each camera (px), read from the files."""
    first: dict[str, str] = {}
    for im in images:
        first.setdefault(im.camera, im.name)
    best = (0, 0)
    for name in first.values():
        img = cv2.imread(str(Path(image_root) / name), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise StageError("unreadable image", Path(image_root) / name)
        if img.shape[0] * img.shape[1] > best[0] * best[1]:
            best = (int(img.shape[1]), int(img.shape[0]))
    return best


def resolve_options(options: SfmOptions, size_px: tuple[int, int], n_images: int, ordered: bool = True) -> SfmOptions:
    """The options with every ``None``/``'auto'`` field chosen from the images.

    Parameters
    ----------
    options : SfmOptions
    size_px : (int, int)
        Image width and height (px).
    n_images : int
    ordered : bool
        The images' positions follow the table (ring) order.

    Returns
    -------
    SfmOptions
        Concrete options (``final_ba_principal_point`` stays None: it needs the focal length).
    """
    long_side = max(size_px)
    small = long_side < 1000
    s = float(np.sqrt(size_px[0] * size_px[1] / _RIG_AREA_PX))
    matching = options.matching
    if matching == "auto":
        matching = "exhaustive" if n_images <= options.exhaustive_max_images else ("ring" if ordered else "similarity")
    pick = {
        "max_image_size": min(max(long_side, 1), 3200),
        "max_num_features": 8192 if small else 4096,
        "first_octave": -1 if small else 0,
        "abs_pose_min_num_inliers": int(np.clip(round(30 * s), 15, 30)),
        "init_min_num_inliers": int(np.clip(round(100 * s), 50, 100)),
    }
    change = {k: v for k, v in pick.items() if getattr(options, k) is None}
    return dataclasses.replace(options, matching=matching, **change)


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


def spatial_pairs(rec: pycolmap.Reconstruction, max_angle_deg: float) -> list[tuple[str, str]]:
    """Pairs of registered images that view the scene from directions at most ``max_angle_deg`` apart.

    Both the optical axes and the rays from the two camera centres to the median of the
    model's points must be within the angle: nearby views of the same scene, which SIFT
    matches across. Found from a first model, they close what the similarity ranking left
    open (a ring with a gap of 32 deg whose two ends are not among each other's most similar
    images: the ends' poses then bend out of the ring's plane).

    Returns
    -------
    list of (str, str)
        Unique unordered pairs of image names, sorted.
    """
    ims = [rec.image(i) for i in rec.reg_image_ids()]
    if len(ims) < 2 or rec.num_points3D() == 0:
        return []
    centre = np.median(np.array([p.xyz for p in rec.points3D.values()]), axis=0)
    R = np.array([np.asarray(im.cam_from_world().rotation.matrix()) for im in ims])
    C = np.array([np.asarray(im.projection_center()) for im in ims])
    names = [im.name for im in ims]
    return sorted((min(names[i], names[j]), max(names[i], names[j])) for i, j in views_within(R, C, centre, max_angle_deg))


def views_within(R: np.ndarray, C: np.ndarray, centre: np.ndarray, max_angle_deg: float) -> list[tuple[int, int]]:
    """Index pairs ``i < j`` of views whose optical axes and rays to ``centre`` are both within the angle.

    Parameters
    ----------
    R : (N, 3, 3) ndarray
        ``cam_from_world`` rotations (the optical axis in the world is ``R[i, 2]``).
    C : (N, 3) ndarray
        Camera centres.
    centre : (3,) ndarray
        A point of the scene (the median of the model's points).
    max_angle_deg : float
    """
    axes = np.asarray(R)[:, 2, :]
    rays = np.asarray(centre, float) - np.asarray(C, float)
    rays = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    cmin = np.cos(np.radians(max_angle_deg))
    close = np.triu((axes @ axes.T >= cmin) & (rays @ rays.T >= cmin), 1)
    return [(int(i), int(j)) for i, j in zip(*np.nonzero(close))]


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


def _names_by_camera(images: Sequence[SfmImage]) -> dict[str, dict[int, str]]:
    """camera -> table position -> image name."""
    by_cam: dict[str, dict[int, str]] = {}
    for im in images:
        by_cam.setdefault(im.camera, {})[im.position] = im.name
    return by_cam


def rig_problem(images: Sequence[SfmImage]) -> str | None:
    """Why the images are not the frames of one multi-camera rig (None: they are).

    COLMAP groups a rig's images into frames by the name left after each camera's folder
    prefix, so the rig model needs two or more cameras, every image named ``<camera>/<file>``,
    every camera at the same table positions, and at each position one file name in all folders.
    """
    by_cam = _names_by_camera(images)
    if len(by_cam) < 2:
        return "one camera"
    if len({frozenset(pos) for pos in by_cam.values()}) > 1:
        return "the cameras were not at the same table positions"
    for cam, pos in by_cam.items():
        for name in pos.values():
            if not name.startswith(f"{cam}/") or "/" in name[len(cam) + 1 :]:
                return f"image {name} is not a file of folder {cam}/"
    for p in next(iter(by_cam.values())):
        files = {pos[p][len(cam) + 1 :] for cam, pos in by_cam.items()}
        if len(files) > 1:
            return f"table position {p} has different file names in the camera folders ({', '.join(sorted(files))})"
    return None


def rig_bootstrap_images(
    images: Sequence[SfmImage], inliers: dict[tuple[str, str], int], min_inliers: int, per_camera: int = 2
) -> tuple[str, list[str]] | None:
    """The reference camera and the images of the small model that gives the rig's sensor poses.

    COLMAP's rig model needs each camera's pose in the rig (``sensor_from_rig``); unknown, it is
    read from a model without rig in which every camera has an image in a frame of the
    reference camera. That model holds the reference camera's whole table sequence (the camera
    with the most verified cross-camera inliers) and, of every other camera, the ``per_camera``
    images with the most inliers with one of the reference camera's images: a quarter of the
    images on a four-camera rig.

    Parameters
    ----------
    images : sequence of SfmImage
    inliers : dict
        ``(name_a, name_b) -> verified inliers`` (names sorted within the key).
    min_inliers : int
        Inliers that tie an image to the reference camera's sequence.
    per_camera : int

    Returns
    -------
    (str, list of str) or None
        The reference camera and the image names; None when a camera has no image tied to it.
    """
    cam_of = {im.name: im.camera for im in images}
    cams = sorted({im.camera for im in images})
    cross: dict[str, int] = {c: 0 for c in cams}
    for (a, b), n in inliers.items():
        if a in cam_of and b in cam_of and cam_of[a] != cam_of[b]:
            cross[cam_of[a]] += n
            cross[cam_of[b]] += n
    ref = max(cams, key=lambda c: (cross[c], -cams.index(c)))
    best: dict[str, int] = {}
    for (a, b), n in inliers.items():
        if a in cam_of and b in cam_of and (cam_of[a] == ref) != (cam_of[b] == ref) and n >= min_inliers:
            other = b if cam_of[a] == ref else a
            best[other] = max(best.get(other, 0), n)
    names = [im.name for im in images if im.camera == ref]
    for cam in cams:
        if cam == ref:
            continue
        tied = sorted((n for n in best if cam_of[n] == cam), key=lambda n: (-best[n], n))
        if not tied:
            return None
        names += tied[:per_camera]
    return ref, names


def table_angle_error_deg(rec: pycolmap.Reconstruction, images: Sequence[SfmImage], angles_deg: Sequence[float]) -> float | None:
    """Largest difference (deg) between an image's rotation from its camera's last position and the table's.

    Only the table turns, so a camera's view at position ``p`` is its view at the last
    (measuring) position turned by ``angles_deg[p] - angles_deg[-1]`` about the table axis: the
    angle of the relative rotation of the two ``cam_from_world`` poses is that table angle (an
    independent check of the poses when the angles are known). None when no pair is registered.
    """
    by_cam = _names_by_camera(images)
    worst = None
    for pos in by_cam.values():
        last = max(pos)
        if last >= len(angles_deg):
            continue
        ref = rec.find_image_with_name(pos[last])
        if ref is None or not ref.has_pose:
            continue
        R0 = np.asarray(ref.cam_from_world().rotation.matrix())
        for p, name in pos.items():
            im = rec.find_image_with_name(name)
            if p == last or p >= len(angles_deg) or im is None or not im.has_pose:
                continue
            R = np.asarray(im.cam_from_world().rotation.matrix()) @ R0.T
            got = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0)))
            want = abs((angles_deg[p] - angles_deg[last] + 180.0) % 360.0 - 180.0)
            worst = max(worst or 0.0, float(abs(got - want)))
    return worst


def similarity_pairs(
    database_path: Path, names: Sequence[str], k: int, *, per_image: int = 512, seed: int = 0
) -> list[tuple[str, str]]:
    """Pairs of each image with its ``k`` most similar images, found without any image order.

    A coarse all-pairs pass ranks the images: the ``per_image`` largest-scale SIFT features of
    every image (already in the database) are matched with a ratio test and the matches
    verified by a fundamental matrix (RANSAC); the number of inliers is the similarity. Large
    features suffice to tell neighbouring views from distant ones, and the pass costs
    ``(per_image / features)^2`` of exhaustive matching. (A bag of words was tried first: on
    the Middlebury temple's repeated columns a quarter of its top-6 pairs were > 40 deg apart.)
    Components of the resulting graph are joined by their most similar pair.

    Parameters
    ----------
    database_path : Path
        COLMAP database holding the images' SIFT keypoints and descriptors.
    names : sequence of str
    k : int
        Most similar images matched with each image.
    per_image : int
        Largest-scale features per image used by the ranking pass.
    seed : int
        OpenCV's RANSAC seed.

    Returns
    -------
    list of (str, str)
        Unique unordered pairs, sorted.
    """
    feats = _read_features(database_path, names, per_image)
    cv2.setRNGSeed(seed)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    n = len(names)
    S = np.full((n, n), -np.inf)
    for i in range(n):
        for j in range(i + 1, n):
            S[i, j] = S[j, i] = _verified_matches(matcher, feats[i], feats[j])
    pairs = {(min(i, j), max(i, j)) for i in range(n) for j in np.argsort(-S[i], kind="stable")[: min(k, n - 1)]}
    pairs |= _connect(S, pairs)
    return sorted((min(names[i], names[j]), max(names[i], names[j])) for i, j in pairs)


def _read_features(database_path: Path, names: Sequence[str], per_image: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(xy (K, 2), descriptors (K, 128) float32) of each image's ``per_image`` largest-scale features."""
    db = pycolmap.Database.open(str(database_path))
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        out = []
        for name in names:
            kp = np.asarray(db.read_keypoints(ids[name]))
            d = np.asarray(db.read_descriptors(ids[name]).data, np.float32)
            scale = np.abs(kp[:, 2] * kp[:, 5] - kp[:, 3] * kp[:, 4]) if len(kp) else np.zeros(0)
            keep = np.argsort(-scale, kind="stable")[:per_image]
            out.append((kp[keep, :2].astype(np.float32), d[keep]))
        return out
    finally:
        db.close()


def _verified_matches(matcher, a: tuple[np.ndarray, np.ndarray], b: tuple[np.ndarray, np.ndarray]) -> float:
    """Ratio-test matches of two feature sets that a RANSAC fundamental matrix keeps (count)."""
    if len(a[1]) < 8 or len(b[1]) < 8:
        return 0.0
    good = [m[0] for m in matcher.knnMatch(a[1], b[1], k=2) if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    if len(good) < 8:
        return float(len(good)) * 0.1
    pa = a[0][[m.queryIdx for m in good]]
    pb = b[0][[m.trainIdx for m in good]]
    _, inl = cv2.findFundamentalMat(pa, pb, cv2.FM_RANSAC, 2.0, 0.999)
    return float(inl.sum()) if inl is not None else 0.0


def _connect(S: np.ndarray, pairs: set[tuple[int, int]]) -> set[tuple[int, int]]:
    """Extra pairs joining the components of the pair graph, each by its most similar link."""
    n = len(S)
    parent = list(range(n))

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j in pairs:
        parent[root(i)] = root(j)
    extra = set()
    while len({root(i) for i in range(n)}) > 1:
        comp = np.array([root(i) for i in range(n)])
        cross = np.where(comp[:, None] != comp[None, :], S, -np.inf)
        i, j = np.unravel_index(int(np.argmax(cross)), cross.shape)
        extra.add((min(i, j), max(i, j)))
        parent[root(i)] = root(j)
    return extra


def _mapper_options(opts: SfmOptions, relaxed: bool) -> pycolmap.IncrementalPipelineOptions:
    """COLMAP's incremental mapper options; ``relaxed`` halves the inlier thresholds and angles."""
    m = pycolmap.IncrementalPipelineOptions()
    m.min_num_matches = opts.min_num_matches
    m.num_threads = opts.num_threads
    m.random_seed = opts.seed
    m.ba_refine_principal_point = opts.refine_principal_point
    m.multiple_models = True
    m.mapper.abs_pose_min_num_inliers = opts.abs_pose_min_num_inliers
    m.mapper.init_min_num_inliers = opts.init_min_num_inliers
    if relaxed:
        m.min_num_matches = max(8, opts.min_num_matches // 2)
        m.min_model_size = 3
        m.init_num_trials = 400
        m.mapper.abs_pose_min_num_inliers = max(8, opts.abs_pose_min_num_inliers // 2)
        m.mapper.init_min_num_inliers = max(15, opts.init_min_num_inliers // 2)
        m.mapper.abs_pose_min_inlier_ratio = 0.1
        m.mapper.init_min_tri_angle = 4.0
        m.mapper.max_reg_trials = 6
    return m


def _largest(models: dict) -> pycolmap.Reconstruction | None:
    if not models:
        return None
    return max(models.values(), key=lambda m: (m.num_reg_images(), m.num_points3D()))


class _SfmRun:
    """The state of one SfM run: database, matching mode, attempts made (see :func:`run_sfm`)."""

    def __init__(self, image_root, images, work_dir, opts: SfmOptions, closed: bool, prog):
        self.root, self.images, self.work, self.opts, self.closed = Path(image_root), list(images), Path(work_dir), opts, closed
        self.prog = prog
        self.names = [im.name for im in images]
        self.db = self.work / "database.db"
        self.cross: dict[tuple[str, str], int] = {}
        self.tried: list[str] = []
        self.matched: set[str] = set()
        self.pairs_done: set[tuple[str, str]] = set()
        self.sec: dict[str, float] = {}
        why = rig_problem(images) if opts.rig == "auto" else "rig='none'"
        self.rig = why is None
        self.rig_info: dict = {"why_not": why}  # "used" is read off the final model

    def _time(self, key, t0):
        self.sec[key] = self.sec.get(key, 0.0) + time.perf_counter() - t0

    def extract(self, peak: float, first_octave: int, n_features: int) -> float:
        """SIFT into a fresh database; returns the median number of features per image."""
        t0 = time.perf_counter()
        if self.db.exists():
            self.db.unlink()
        self.matched = set()
        self.pairs_done = set()
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = self.opts.camera_model
        ex = pycolmap.FeatureExtractionOptions()
        ex.max_image_size = self.opts.max_image_size
        ex.num_threads = self.opts.num_threads
        ex.sift.max_num_features = n_features
        ex.sift.peak_threshold = peak
        ex.sift.first_octave = first_octave
        self.prog(0.0, "SIFT features")
        pycolmap.extract_features(self.db, self.root, image_names=self.names, camera_mode=pycolmap.CameraMode.PER_FOLDER,
                                  reader_options=reader, extraction_options=ex, device=pycolmap.Device.cpu)
        db = pycolmap.Database.open(str(self.db))
        try:
            n = [db.num_keypoints_for_image(im.image_id) for im in db.read_all_images()]
        finally:
            db.close()
        self._time("features", t0)
        return float(np.median(n))

    def match(self, mode: str) -> None:
        """Match the pairs of ``mode`` ('ring', 'similarity', 'exhaustive'); pairs already matched are skipped."""
        t0 = time.perf_counter()
        mo = pycolmap.FeatureMatchingOptions()
        mo.num_threads = self.opts.num_threads
        if mode == "exhaustive":
            self.prog(0.2, "matching (exhaustive)")
            pycolmap.match_exhaustive(self.db, matching_options=mo, device=pycolmap.Device.cpu)
        elif mode == "similarity":
            pairs = similarity_pairs(self.db, self.names, self.opts.similar_neighbours, seed=self.opts.seed)
            self.prog(0.2, f"matching ({len(pairs)} pairs of similar images)")
            _match_pairs(self.db, self.work / "pairs_similar.txt", pairs, mo, pycolmap.Device.cpu)
            self.pairs_done |= set(pairs)
        else:
            self._match_ring(mo)
        self.matched.add(mode)
        self._time("matching", t0)

    def _match_ring(self, mo) -> None:
        o, images, dev = self.opts, self.images, pycolmap.Device.cpu
        pairs = ring_pairs(images, o.overlap, self.closed)
        if len({im.camera for im in images}) == 1:
            self.prog(0.2, f"matching ({len(pairs)} ring pairs)")
            _match_pairs(self.db, self.work / "pairs_ring.txt", pairs, mo, dev)
            return
        probes = [p for p in _probe_pairs(images, o.probe_step) if p not in set(pairs)]
        self.prog(0.2, f"matching ({len(pairs)} ring pairs, {len(probes)} cross-camera probes)")
        _match_pairs(self.db, self.work / "pairs_ring.txt", pairs + probes, mo, dev)
        self.cross = cross_camera_offsets(images, _pair_inliers(self.db), self.closed, o.min_cross_inliers)
        done = set(pairs) | set(probes)
        extra = [p for p in ring_pairs(images, 0, self.closed, self.cross, o.cross_window) if p not in done]
        self.prog(0.35, f"matching ({len(extra)} cross-camera pairs, offsets {self.cross})")
        if extra:
            _match_pairs(self.db, self.work / "pairs_cross.txt", extra, mo, dev)

    def match_spatial(self, rec: pycolmap.Reconstruction) -> int:
        """Match the pairs of ``rec``'s registered images that :func:`spatial_pairs` finds and were not matched yet."""
        t0 = time.perf_counter()
        pairs = [p for p in spatial_pairs(rec, self.opts.spatial_max_angle_deg) if p not in self.pairs_done]
        if pairs:
            self.prog(0.2, f"matching ({len(pairs)} pairs of nearby views)")
            mo = pycolmap.FeatureMatchingOptions()
            mo.num_threads = self.opts.num_threads
            _match_pairs(self.db, self.work / "pairs_spatial.txt", pairs, mo, pycolmap.Device.cpu)
            self.pairs_done |= set(pairs)
        self._time("matching", t0)
        return len(pairs)

    def map(self, relaxed: bool, tag: str, input_model: pycolmap.Reconstruction | None = None,
            image_names: Sequence[str] = ()) -> dict:
        """Incremental mapping into ``sparse_<tag>/`` (resumed from ``input_model``; of ``image_names`` only, when given)."""
        t0 = time.perf_counter()
        n_total, state = len(image_names) or len(self.names), {"n": 0}

        def _next():
            state["n"] += 1
            self.prog(0.4 + 0.6 * min(state["n"], n_total) / n_total, f"mapping: {state['n']} of {n_total} images")

        out = self.work / f"sparse_{tag}"
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        inp = ""
        if input_model is not None:
            inp = self.work / f"input_{tag}"
            inp.mkdir(exist_ok=True)
            input_model.write(str(inp))
        self.prog(0.4, f"incremental mapping ({tag})")
        options = _mapper_options(self.opts, relaxed)
        if image_names:
            options.image_names = list(image_names)
        models = pycolmap.incremental_mapping(self.db, self.root, out, options=options,
                                              input_path=str(inp), initial_image_pair_callback=_next,
                                              next_image_callback=_next)
        self._time("mapping", t0)
        return dict(models)

    def attempt(self, label: str, relaxed: bool, best):
        """Map once (and, relaxed, extend the largest model by resuming from it); the larger of it and ``best``."""
        tag = f"{len(self.tried)}"
        models = self.map(relaxed, tag)
        rec = _largest(models)
        sizes = sorted((m.num_reg_images() for m in models.values()), reverse=True)
        note = f"{label}: models of {sizes} images" if sizes else f"{label}: no model"
        if relaxed and rec is not None and 0 < rec.num_reg_images() < len(self.names):
            ext = _largest(self.map(True, tag + "x", rec))
            if ext is not None and ext.num_reg_images() > rec.num_reg_images():
                rec = ext
            note += f", largest extended to {rec.num_reg_images()}"
        self.tried.append(note)
        log.info("SfM attempt %s", note)
        return rec if best is None or (rec is not None and rec.num_reg_images() > best.num_reg_images()) else best

    def attempt_rig(self):
        """Map the table positions as frames of one rig; the model, or None (the reason in ``tried``).

        The sensor poses come from a small model without rig (:func:`rig_bootstrap_images`),
        which holds the reference camera's whole sequence: its poses and the sensor poses pose
        every image (:meth:`_posed_frames`), and COLMAP's mapper, resumed from that model,
        registers any frame left unposed and refines frames, sensor poses and intrinsics together
        (6 unknowns per table position and 6 per camera instead of 6 per image). Mapping COLMAP's
        way from scratch with the rig was slower than without it: each frame added took a local
        and a global rig bundle adjustment, about 45 s each at full size.
        """
        t0 = time.perf_counter()
        boot = rig_bootstrap_images(self.images, _pair_inliers(self.db), self.opts.min_cross_inliers)
        if boot is None:
            self.tried.append(f"rig: a camera shares fewer than {self.opts.min_cross_inliers} verified matches "
                              "with every image of the others")
            return None
        ref, names = boot
        rec0 = _largest(self.map(False, "rig0", image_names=names))
        cam_of = {im.name: im.camera for im in self.images}
        held = {cam_of[rec0.image(i).name] for i in rec0.reg_image_ids()} if rec0 is not None else set()
        missing = sorted({im.camera for im in self.images} - held)
        if missing:
            self.tried.append(f"rig: the model of {len(names)} images for the sensor poses left out cameras {missing}")
            return None
        self._set_rig(ref, rec0)
        self.rig_info.update(reference=ref, bootstrap_images=len(names), bootstrap_s=time.perf_counter() - t0)
        rec = self._posed_frames(rec0)
        if rec.num_reg_images() < len(self.names):  # a frame without its reference image: the mapper registers it
            models = self.map(False, "rig", input_model=rec)
            rec = _largest(models)
            sizes = sorted((m.num_reg_images() for m in models.values()), reverse=True)
        else:
            sizes = [rec.num_reg_images()]
        self.tried.append(f"rig of {len(held)} cameras (reference {ref}, sensor poses from {rec0.num_reg_images()} "
                          f"images): " + (f"models of {sizes} images" if sizes else "no model"))
        log.info("SfM attempt %s", self.tried[-1])
        return rec

    def _posed_frames(self, rec0: pycolmap.Reconstruction) -> pycolmap.Reconstruction:
        """Every image, each frame posed as ``rec0`` poses its reference image; triangulated and adjusted.

        The reference camera's whole sequence is in ``rec0``, so its poses and the sensor poses
        pose every image; the points are triangulated with those poses, then one global bundle
        adjustment refines frames, sensor poses, intrinsics and points.
        """
        t0 = time.perf_counter()
        db = pycolmap.Database.open(str(self.db))
        try:
            cache = pycolmap.DatabaseCacheOptions()
            cache.min_num_matches = self.opts.min_num_matches
            full = pycolmap.Reconstruction()
            full.load(pycolmap.DatabaseCache.create(db, cache))
        finally:
            db.close()
        for cid, cam in rec0.cameras.items():
            full.camera(cid).params = cam.params
        for rid, rig in rec0.rigs.items():
            for sensor in rig.non_ref_sensors:
                full.rig(rid).set_sensor_from_rig(sensor, rig.sensor_from_rig(sensor))
        for fid, frame in rec0.frames.items():
            if frame.has_pose:
                full.frame(fid).rig_from_world = frame.rig_from_world
                full.register_frame(fid)
        out = self.work / "sparse_posed"
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        self.prog(0.6, f"triangulating {full.num_reg_images()} posed images")
        # One retriangulation and adjustment of the points (poses and intrinsics kept): the final
        # robust bundle adjustment (:func:`_finish`) refines everything from there. COLMAP's
        # default five refinements took longer than mapping without the rig.
        options = _mapper_options(self.opts, False)
        options.ba_global_max_refinements = 1
        rec = pycolmap.triangulate_points(full, self.db, self.root, out, clear_points=True, options=options,
                                          refine_intrinsics=False)
        # Then frames, sensor poses, intrinsics and points together, as the mapper's global adjustment.
        pycolmap.bundle_adjustment(rec, options.get_global_bundle_adjustment())
        self._time("mapping", t0)
        return rec

    def _set_rig(self, ref: str | None, rec0: pycolmap.Reconstruction | None = None) -> None:
        """Write the rig (``ref`` first, sensor poses from ``rec0``) into the database; None: one rig per camera."""
        cams = sorted({im.camera for im in self.images})
        if ref is None:
            configs = [pycolmap.RigConfig(cameras=[pycolmap.RigConfigCamera(image_prefix=f"{c}/", ref_sensor=True)])
                       for c in cams]
        else:
            configs = [pycolmap.RigConfig(cameras=[pycolmap.RigConfigCamera(image_prefix=f"{c}/", ref_sensor=c == ref)
                                                   for c in [ref] + [c for c in cams if c != ref]])]
        db = pycolmap.Database.open(str(self.db))
        try:
            pycolmap.apply_rig_config(configs, db, rec0)
        finally:
            db.close()

    def spatial(self, rec):
        """Match the nearby views ``rec`` reveals, then triangulate every match again with its poses.

        The final bundle adjustment (:func:`_finish`) then refines the poses with the new
        tracks; mapping again from scratch gave the same poses (templeRing) at several times
        the cost.
        """
        n = self.match_spatial(rec)
        if n == 0:
            return rec
        t0 = time.perf_counter()
        out = self.work / "sparse_spatial"
        shutil.rmtree(out, ignore_errors=True)
        out.mkdir(parents=True)
        self.prog(0.9, f"triangulating with {n} more pairs")
        new = pycolmap.triangulate_points(rec, self.db, self.root, out, clear_points=True,
                                          options=_mapper_options(self.opts, False))
        self._time("mapping", t0)
        self.tried.append(f"{n} pairs of views within {self.opts.spatial_max_angle_deg:g} deg matched and triangulated")
        log.info("SfM step %s", self.tried[-1])
        return new

    def complete(self, rec) -> bool:
        return rec is not None and rec.num_reg_images() == len(self.names)

    def solve(self):
        """Features, matching and mapping, then the recovery steps until every image is registered."""
        o = self.opts
        median = self.extract(o.peak_threshold, o.first_octave, o.max_num_features)
        peak, octave, feats = o.peak_threshold, o.first_octave, o.max_num_features
        if median < o.min_features_per_image:
            peak *= o.texture_peak_factor
            median = self.extract(peak, octave, feats)
            self.tried.append(f"low texture: peak_threshold {peak:.2g} ({median:.0f} features per image)")
        self.match(o.matching)
        best = None
        if self.rig:
            best = self.attempt_rig()
            if self.complete(best):
                return best
            self._set_rig(None)  # back to one pose per image
        best = self.attempt(f"{o.matching} matching", False, best)
        if o.matching == "similarity" and o.spatial_max_angle_deg > 0 and best is not None and best.num_reg_images() > 2:
            best = self.spatial(best)
        if self.complete(best) or not o.recover:
            return best
        steps = [("relaxed thresholds", None)]
        if "exhaustive" not in self.matched:
            steps.append(("relaxed + exhaustive matching", lambda: self.match("exhaustive")))
        mode = "exhaustive"  # every recovery step from here on has matched all pairs

        def more():
            self.extract(peak * o.texture_peak_factor, -1, 2 * feats)
            self.match(mode)

        steps.append((f"relaxed + more features (peak_threshold {peak * o.texture_peak_factor:.2g}, first_octave -1, "
                      f"{2 * feats} features) + {mode} matching", more))
        for label, prepare in steps:
            if prepare is not None:
                prepare()
            best = self.attempt(label, True, best)
            if self.complete(best):
                break
        return best


def _principal_point_refined(rec: pycolmap.Reconstruction, opts: SfmOptions) -> bool:
    """Decide ``final_ba_principal_point`` (None: from the half field of view of the widest camera)."""
    if opts.final_ba_principal_point is not None:
        return opts.final_ba_principal_point
    half_fov = max(np.degrees(np.arctan(c.width / (2 * c.mean_focal_length()))) for c in rec.cameras.values())
    return bool(half_fov >= opts.principal_point_min_half_fov_deg)


def _finish(rec: pycolmap.Reconstruction, opts: SfmOptions) -> bool:
    """The final global bundle adjustment: robust (Cauchy) and, where chosen, with the principal point.

    The mapper's bundle adjustments are plain least squares, so the few wrong matches that
    survive its filters (repeated structures of a real object) pull the poses; a final Cauchy
    loss of 0.5 px reduced the temple ring's mean centre error from 0.28-0.34 % to 0.12-0.14 %
    of the ring radius (four mapped models; 1 px: 0.16-0.17 %, 2 px: 0.21-0.23 %). With the
    rig model the frames are refined and the sensor poses kept. Returns whether the principal
    point was refined.
    """
    refine = _principal_point_refined(rec, opts)
    if refine or opts.final_ba_loss_scale_px > 0:
        ba = pycolmap.BundleAdjustmentOptions()
        ba.refine_principal_point = refine
        ba.print_summary = False
        # Ceres' threads sum the reduced system in the order they finish: with more than one the
        # poses differ between runs in their last bits (1e-13 mm on the full-size sclera), and so
        # does everything after them. One thread is as fast on a 2-core machine (13 s against 15 s
        # for 5 iterations there).
        ba.ceres.solver_options.num_threads = int(opts.num_threads)
        # A rig's sensor poses stay as its global adjustment left them: refining them here too
        # made this adjustment 2.4 times slower (small ball: 29 s against 12 s, 100 iterations).
        ba.refine_sensor_from_rig = False
        if opts.final_ba_loss_scale_px > 0:
            ba.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
            ba.ceres.loss_function_scale = float(opts.final_ba_loss_scale_px)
        pycolmap.bundle_adjustment(rec, ba)
    return refine


def run_sfm(
    image_root: Path,
    images: Sequence[SfmImage],
    work_dir: Path,
    options: SfmOptions = SfmOptions(),
    *,
    closed_ring: bool = False,
    ordered: bool = True,
    table_angles_deg: Sequence[float] | None = None,
    log_path: Path | None = None,
    progress: Callable[[float, str], None] | None = None,
) -> tuple[pycolmap.Reconstruction, dict]:
    """Run SIFT extraction, pair matching and incremental mapping, recovering from splits.

    Parameters
    ----------
    image_root : Path
        Folder the image names are relative to; the first path component of a name is its
        camera folder (one COLMAP camera per folder).
    images : sequence of SfmImage
        The images, with camera and table-position index.
    work_dir : Path
        Empty or new folder for ``database.db``, pair lists and the ``sparse_*/`` models.
    options : SfmOptions
        ``None`` fields are chosen from the images (:func:`resolve_options`).
    closed_ring : bool
        The table sequence closes a full turn (used when ``options.closed_ring`` is None).
    ordered : bool
        The positions follow the ring order ('auto' matching may then use 'ring').
    table_angles_deg : sequence of float, optional
        Table angle of each position (deg), when known: the poses are checked against them
        (:func:`table_angle_error_deg`).
    log_path : Path, optional
        COLMAP's log file.
    progress : callable(fraction, message), optional

    Returns
    -------
    reconstruction : pycolmap.Reconstruction
        The largest model (with ``require_all``, the one holding every image).
    info : dict
        ``pairs`` (matched pairs), ``cross_offsets``, ``registered_images``, ``total_images``,
        ``unregistered`` (names), ``attempts`` (what was tried), ``options`` (the resolved ones),
        ``principal_point_refined``, ``mean_reprojection_error_px``, ``num_points3D``, ``seconds``,
        ``rig`` (``used``, ``why_not``, and with the rig ``reference``, ``bootstrap_images``,
        ``bootstrap_s``), ``table_angle_error_deg`` (None without the angles).

    Raises
    ------
    StageError
        Too few images, no model, or (``require_all``) images left unregistered after every
        recovery step; the message lists the steps.
    """
    prog = progress or (lambda f, m: None)
    if len(images) < 3:
        raise StageError(f"structure from motion needs at least 3 images, got {len(images)}", image_root)
    opts = resolve_options(options, image_size_px(image_root, images), len(images), ordered)
    closed = opts.closed_ring if opts.closed_ring is not None else closed_ring
    Path(work_dir).mkdir(parents=True, exist_ok=True)
    pycolmap.set_random_seed(opts.seed)
    run = _SfmRun(image_root, images, work_dir, opts, closed, prog)
    with colmap_log_to(log_path):
        rec = run.solve()
        _check_result(rec, run)
        t0 = time.perf_counter()
        refined = _finish(rec, opts)
        run.sec["final_ba"] = time.perf_counter() - t0
    registered = {rec.image(i).name for i in rec.reg_image_ids()}
    db = pycolmap.Database.open(str(run.db))
    try:
        n_pairs = db.num_matched_image_pairs()
    finally:
        db.close()
    info = {
        "pairs": int(n_pairs),
        "cross_offsets": {f"{a}-{b}": int(d) for (a, b), d in run.cross.items()},
        "registered_images": len(registered),
        "total_images": len(run.names),
        "unregistered": [n for n in run.names if n not in registered],
        "attempts": run.tried,
        "options": dataclasses.asdict(opts),
        "principal_point_refined": refined,
        "num_points3D": int(rec.num_points3D()),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
        "seconds": run.sec,
        "rig": {**run.rig_info, "used": any(r.num_sensors() > 1 for r in rec.rigs.values())},
        "table_angle_error_deg": None if table_angles_deg is None else table_angle_error_deg(rec, run.images, table_angles_deg),
    }
    prog(1.0, f"registered {len(registered)} of {len(run.names)} images")
    return rec, info


def _check_result(rec, run: _SfmRun) -> None:
    """No model, or (``require_all``) images left out: one StageError naming what was tried."""
    tried = "; ".join(run.tried)
    if rec is None or rec.num_reg_images() == 0:
        raise StageError(f"structure from motion found no model (tried: {tried}): the images share too few "
                         "features (textureless specimen? too large a step between views?)", run.root)
    names = run.names
    registered = {rec.image(i).name for i in rec.reg_image_ids()}
    missing = [n for n in names if n not in registered]
    if missing and run.opts.require_all:
        cams = sorted({im.camera for im in run.images if im.name in missing})
        raise StageError(
            f"{len(missing)} of {len(names)} images were not registered ({', '.join(missing[:4])}"
            f"{', ...' if len(missing) > 4 else ''}; cameras {cams}) after trying {tried}: too little overlap "
            "or texture (add texture or views, or require_all=False for the largest model)", run.root)
    if missing:
        log.warning("SfM registered %d of %d images (tried: %s)", len(registered), len(names), tried)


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
