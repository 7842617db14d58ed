"""CPU dense stereo: rectified pairs from the SfM poses, semi-global matching, fusion.

COLMAP's PatchMatch stereo needs CUDA, which the CPU wheels lack, so the dense cloud is built
here from the registered images with OpenCV:

1. Pair selection (:func:`select_pairs`): each image with the registered image that shares the
   most sparse points at a triangulation angle in ``[min_angle_deg, max_angle_deg]``.
2. Rectification straight from the distorted images: a common frame with the baseline as x
   axis (:func:`rectify_pair`; ``cv2.stereoRectify`` breaks down at the 20-45 deg rotations
   between table positions) and ``cv2.initUndistortRectifyMap`` with each camera's distortion,
   one remap per image, the window sized to the sparse points the pair shares.
3. ``cv2.StereoSGBM`` with a disparity search range set by the sparse points the pair shares;
   its ``disp12MaxDiff`` does the left-right consistency check (SGBM computes the right-image
   disparity internally), plus OpenCV's speckle filter. Pixels within a few pixels of a
   disparity jump or an unmatched pixel are dropped (:func:`discontinuity_mask`: foreground
   fattening at occluding edges), then a slant-following sub-pixel refinement.
4. Triangulation with the rectification's ``Q`` matrix, back to the common frame.
5. Fusion (:class:`VoxelFusion`): points of all pairs averaged in a voxel grid sized in pixels
   of the images (``voxel_px`` times the ground sample distance, :func:`ground_sample_mm`, so
   that the same options suit the rig and a photograph of a room), keeping only the
   voxels that several pairs agree on (the multi-view consistency that removes outliers), then a
   statistical outlier removal on k-nearest-neighbour distances (``scipy.spatial.cKDTree``).
   Points keep the mean grey level of the images; normals come from a local PCA, oriented
   towards the cameras that saw them, and each point is projected onto that local plane
   (one moving-least-squares step), which divides the stereo noise by about sqrt(k).

Pixel convention: COLMAP's (pixel centre at +0.5) is used outside; OpenCV's (centre at 0) only
inside, by shifting the principal point by 0.5 px.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable, Sequence

import cv2
import numba
import numpy as np
from scipy.spatial import cKDTree

from ..camera import Camera

log = logging.getLogger(__name__)

__all__ = ["DenseOptions", "DenseView", "ground_sample_mm", "select_pairs", "stereo_pair_points", "discontinuity_mask", "VoxelFusion", "estimate_normals", "dense_cloud"]


@dataclass(frozen=True)
class DenseOptions:
    """Options of the CPU dense stereo (defaults work on the paper's rig)."""

    min_angle_deg: float = 8.0  # smallest triangulation angle of a stereo pair
    max_angle_deg: float = 40.0  # largest triangulation angle of a stereo pair
    max_pairs: int = 40  # pairs used at most (spread evenly over the selected ones)
    block_size: int = 5  # SGBM matching block (px, odd)
    min_texture_dn: float = 3.0  # pixels whose local std (block window, DN) is below this are not matched (dark room, flat areas)
    refine_iterations: int = 3  # slant-following sub-pixel refinement of SGBM's disparities (0: off)
    refine_window: int = 9  # window of that refinement (px)
    uniqueness_ratio: int = 10  # SGBM: best cost must beat the second by this many percent
    disp12_max_diff: int = 1  # left-right check tolerance (px)
    speckle_window: int = 100  # speckle filter: blobs smaller than this (px) are removed
    speckle_range: int = 2  # speckle filter: disparity variation inside a blob (px)
    disparity_margin_px: float = 16.0  # added either side of the sparse points' disparity range
    max_disparities: int = 512  # a wider search than this skips the pair (bad geometry)
    voxel_mm: float | None = None
    """Fusion voxel edge (mm); None: ``voxel_px`` times the ground sample distance of the images."""
    voxel_px: float = 0.2
    """Fusion voxel edge in pixels of the reference images (ground sample distances; 0.008 mm on the full-size rig)."""
    min_support: int = 2  # observations (pair pixels) a voxel neighbourhood needs to be kept
    outlier_k: int = 12  # neighbours of the statistical outlier removal
    outlier_std: float = 2.5  # points farther than mean + this * std of the k-NN distances are dropped
    normal_k: int = 24  # neighbours of the PCA normals (and of the smoothing)
    smooth_passes: int = 2  # projections of each point onto its neighbours' plane (0: off; 2 measured best on the ball)
    stride: int = 1  # use every stride-th pixel of a disparity map (1: all)
    edge_jump_px: float = 1.0  # a disparity step larger than this (px) between neighbouring pixels is a depth discontinuity (0.5 measured the same)
    # Pixels this close (px) to a depth discontinuity or an unmatched pixel are dropped before the
    # refinement (0: off). Pyramid, full rig, cloud e_mu / e_sigma: 0.100 / 0.158 % off,
    # 0.064 / 0.075 % at 1, 0.059 / 0.065 % at 2, 0.057 / 0.062 % at 3 (-16 % points);
    # ball: 0.048 / 0.063 % off, 0.043 / 0.040 % at 2 and at 3. Jumps alone (no edge_invalid) at 2: 0.073 / 0.102 %.
    # End to end (validate-shape) at 3: pyramid 0.057 / 0.061 % (mesh 0.044 / 0.050 %), ball 0.044 / 0.040 %.
    edge_erode_px: int = 3
    edge_invalid: bool = True  # also treat unmatched (occluded, filtered, outside the image) pixels as discontinuities


@dataclass(frozen=True)
class DenseView:
    """A registered image: its camera (pose in the common frame) and pixels (H, W) uint8."""

    name: str
    camera: Camera
    image: np.ndarray


def _cv_K(cam: Camera) -> np.ndarray:
    K = cam.K.copy()
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return K


def _cv_dist(cam: Camera) -> np.ndarray:
    c = cam.intrinsics
    return np.array([c.get(k, 0.0) for k in ("k1", "k2", "p1", "p2", "k3")], dtype=np.float64)


def select_pairs(
    centers: np.ndarray,
    axes: np.ndarray,
    shared: np.ndarray,
    min_angle_deg: float,
    max_angle_deg: float,
    max_pairs: int,
    target_point: np.ndarray | None = None,
) -> list[tuple[int, int]]:
    """Choose stereo pairs.

    Parameters
    ----------
    centers : (N, 3) ndarray
        Camera centres.
    axes : (N, 3) ndarray
        Unit optical axes.
    shared : (N, N) ndarray
        Number of sparse points each pair of images shares.
    min_angle_deg, max_angle_deg : float
        Allowed angle between the rays from ``target_point`` to the two centres (or between
        the optical axes when ``target_point`` is None).
    max_pairs : int
        Upper bound on the number of pairs, taken evenly from the candidates in image order.

    Returns
    -------
    list of (int, int)
        Unique pairs ``(i, j)``, ``i`` the best partner's reference image.
    """
    n = len(centers)
    if target_point is not None:
        rays = target_point[None, :] - centers
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    else:
        rays = axes
    cosang = np.clip(rays @ rays.T, -1, 1)
    ang = np.degrees(np.arccos(cosang))
    ok = (ang >= min_angle_deg) & (ang <= max_angle_deg) & (shared > 0)
    pairs: list[tuple[int, int]] = []
    seen = set()
    for i in range(n):
        cand = np.where(ok[i])[0]
        if cand.size == 0:
            continue
        j = int(cand[np.argmax(shared[i, cand])])
        key = (min(i, j), max(i, j))
        if key not in seen:
            seen.add(key)
            pairs.append((i, j))
    if len(pairs) > max_pairs:
        idx = np.round(np.linspace(0, len(pairs) - 1, max_pairs)).astype(int)
        pairs = [pairs[k] for k in idx]
    return pairs


def refine_disparity(
    im1: np.ndarray, im2: np.ndarray, disp: np.ndarray, valid: np.ndarray, window: int = 9, iterations: int = 3
) -> np.ndarray:
    """Sub-pixel disparity refinement that follows the surface's slant (1D Lucas-Kanade).

    SGBM's smoothness terms and parabolic sub-pixel fit favour fronto-parallel surfaces: on
    the slanted flanks of a ball its disparities were biased by -0.3 px, on the top by +0.14 px
    (measured against ray-cast truth), i.e. tens of micrometres of depth. Here each pixel's
    right-image sample is taken at its own current disparity (so the window follows the slant)
    and a disparity correction constant over the window minimises the squared intensity
    difference (Gauss-Newton, box-filter sums).

    Parameters
    ----------
    im1, im2 : (H, W) ndarray
        Rectified left and right images.
    disp : (H, W) float ndarray
        Initial disparities (``x_right = x_left - d``).
    valid : (H, W) bool ndarray
    window : int
        Side of the square window (px).
    iterations : int

    Returns
    -------
    (H, W) float32 ndarray
    """
    I1 = im1.astype(np.float32)
    I2 = im2.astype(np.float32)
    gx = cv2.Sobel(I2, cv2.CV_32F, 1, 0, ksize=3, scale=1.0 / 8.0)
    H, W = I1.shape
    cols = np.broadcast_to(np.arange(W, dtype=np.float32), (H, W))
    rows = np.broadcast_to(np.arange(H, dtype=np.float32)[:, None], (H, W))
    d = np.where(valid, disp, 0).astype(np.float32)
    m = valid.astype(np.float32)
    for _ in range(iterations):
        mx = (cols - d).astype(np.float32)
        I2w = cv2.remap(I2, mx, rows.astype(np.float32), cv2.INTER_LINEAR)
        G = cv2.remap(gx, mx, rows.astype(np.float32), cv2.INTER_LINEAR)
        r = (I1 - I2w) * m
        num = cv2.boxFilter(r * G, -1, (window, window), normalize=False)
        den = cv2.boxFilter(G * G * m, -1, (window, window), normalize=False)
        step = np.where(den > 1e-3, -num / np.maximum(den, 1e-3), 0.0)
        d = d + np.clip(step, -0.5, 0.5).astype(np.float32) * m
    return d


def discontinuity_mask(disp: np.ndarray, valid: np.ndarray, jump_px: float, radius_px: int, invalid: bool = False) -> np.ndarray:
    """Pixels near a depth discontinuity of a disparity map (to be left out of the cloud).

    Block matching assigns the pixels beside an occluding edge the foreground's disparity
    (foreground fattening: the block there is dominated by the foreground's texture), and the
    slant-following refinement's window then mixes both surfaces, so creases come out rounded
    by 0.1-0.2 mm and the walls next to them scattered. The surface near such an edge is seen
    head-on by other pairs of the ring, so dropping a few pixels there loses little coverage
    and removes most of that error (measured on the pyramid: cloud e_mu 0.100 -> 0.057 %).
    Where the matcher gave up (occlusions, the left-right check, the speckle filter, the image
    border) the neighbouring pixels are as suspect as at a measured jump, hence ``invalid``.

    Parameters
    ----------
    disp : (H, W) float ndarray
        Disparities (px).
    valid : (H, W) bool ndarray
        Matched pixels.
    jump_px : float
        A disparity difference larger than this between 4-neighbours is a discontinuity.
    radius_px : int
        Half side (px) of the square neighbourhood flagged around each discontinuity.
    invalid : bool
        Also count a valid pixel next to an invalid one as a discontinuity.

    Returns
    -------
    (H, W) bool ndarray
        True within ``radius_px`` of a discontinuity.
    """
    v = valid
    edge = np.zeros(disp.shape, bool)
    dx = np.abs(np.diff(disp, axis=1)) > jump_px
    vx = v[:, 1:] & v[:, :-1]
    ex = dx & vx if not invalid else (dx & vx) | (v[:, 1:] ^ v[:, :-1])
    edge[:, 1:] |= ex
    edge[:, :-1] |= ex
    dy = np.abs(np.diff(disp, axis=0)) > jump_px
    vy = v[1:] & v[:-1]
    ey = dy & vy if not invalid else (dy & vy) | (v[1:] ^ v[:-1])
    edge[1:] |= ey
    edge[:-1] |= ey
    k = 2 * int(radius_px) + 1
    return cv2.dilate(edge.astype(np.uint8), np.ones((k, k), np.uint8)) > 0


def rectify_pair(c1: Camera, c2: Camera, sparse_points: np.ndarray, margin_px: float = 24.0, max_scale: float = 1.6):
    """Common rectified frame of two cameras (Fusiello-style), sized to the sparse points.

    The rectified x axis is the baseline, z the mean optical axis made orthogonal to it; both
    cameras keep their mean focal length. Unlike ``cv2.stereoRectify`` this stays sane for the
    wide (20-45 deg) rotations between table positions.

    Returns
    -------
    dict or None
        ``Rn`` (3, 3) rectified_from_world, ``f``, ``cx1``, ``cx2``, ``cy``, ``size`` (w, h),
        ``baseline_mm``; None if the pair must be swapped (``swap`` True) or is unusable.
    """
    b = c2.center_mm - c1.center_mm
    B = float(np.linalg.norm(b))
    if B < 1e-9 or len(sparse_points) < 10:
        return None
    x = b / B
    z = c1.optical_axis + c2.optical_axis
    z -= x * (z @ x)
    if np.linalg.norm(z) < 1e-6:
        return None
    z /= np.linalg.norm(z)
    y = np.cross(z, x)
    if y @ (c1.rotation[1] + c2.rotation[1]) < 0:
        return {"swap": True}
    Rn = np.stack([x, y, z])
    f = 0.5 * (np.sqrt(c1.intrinsics["fx"] * c1.intrinsics["fy"]) + np.sqrt(c2.intrinsics["fx"] * c2.intrinsics["fy"]))
    X1 = (sparse_points - c1.center_mm) @ Rn.T
    X2 = (sparse_points - c2.center_mm) @ Rn.T
    ok = (X1[:, 2] > 0) & (X2[:, 2] > 0)
    if ok.sum() < 10:
        return None
    u1 = f * X1[ok, 0] / X1[ok, 2]
    v1 = f * X1[ok, 1] / X1[ok, 2]
    u2 = f * X2[ok, 0] / X2[ok, 2]
    lo1, hi1 = np.percentile(u1, [0.5, 99.5])
    lo2, hi2 = np.percentile(u2, [0.5, 99.5])
    lov, hiv = np.percentile(v1, [0.5, 99.5])
    w = int(np.ceil(max(hi1 - lo1, hi2 - lo2) + 2 * margin_px))
    h = int(np.ceil(hiv - lov + 2 * margin_px))
    limit = max_scale * max(c1.width, c1.height)
    if w > limit or h > limit:
        return None
    # pixel (OpenCV convention) = f * X/Z + c
    cx1 = margin_px - lo1
    cx2 = margin_px - lo2
    cy = margin_px - lov
    return {"swap": False, "Rn": Rn, "f": f, "cx1": cx1, "cx2": cx2, "cy": cy, "size": (w, h), "baseline_mm": B}


def stereo_pair_points(
    left: DenseView,
    right: DenseView,
    sparse_points: np.ndarray,
    options: DenseOptions = DenseOptions(),
    _swapped: bool = False,
) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Dense points of one rectified pair, in the common frame.

    Parameters
    ----------
    left, right : DenseView
    sparse_points : (M, 3) ndarray
        Sparse points both images see (sets the rectified window and the disparity range).
    options : DenseOptions

    Returns
    -------
    points : (K, 3) float64 ndarray
    grey : (K,) float32 ndarray
        Grey level of the left image at the points.
    view_dir : (K, 3) float32 ndarray
        Unit vectors from the points to the left camera centre.
    Or None when the pair's geometry does not suit rectified stereo.
    """
    c1, c2 = left.camera, right.camera
    rect = rectify_pair(c1, c2, sparse_points)
    if rect is None:
        return None
    if rect["swap"]:
        return None if _swapped else stereo_pair_points(right, left, sparse_points, options, True)
    window = _disparity_window(rect, c1, c2, sparse_points, options)
    if window is None:
        log.info("pair %s-%s skipped: disparity range too wide", left.name, right.name)
        return None
    min_disp, num = window
    im1, im2, valid1, cx1p, cx2p = _rectified_images(left, right, rect, min_disp, num, options)
    disp, ok = _sgbm_disparity(im1, im2, valid1, min_disp, num, options)
    rows, cols = np.nonzero(ok)
    if rows.size == 0:
        return None
    f, cy, B, Rn = rect["f"], rect["cy"], rect["baseline_mm"], rect["Rn"]
    dv = disp[rows, cols].astype(np.float64)
    # x1 - x2 = f B / Z + (cx1 - cx2)
    Z = f * B / (dv - (cx1p - cx2p))
    good = Z > 0
    rows, cols, Z = rows[good], cols[good], Z[good]
    Xr = np.stack([(cols - cx1p) * Z / f, (rows - cy) * Z / f, Z], axis=1)
    Xw = Xr @ Rn + c1.center_mm
    grey = im1[rows, cols].astype(np.float32)
    view = c1.center_mm[None, :] - Xw
    view /= np.linalg.norm(view, axis=1, keepdims=True)
    return Xw, grey, view.astype(np.float32)


def _disparity_window(rect, c1, c2, sparse_points, options: DenseOptions) -> tuple[int, int] | None:
    """(minimum disparity, number of disparities) of SGBM from the sparse points, or None (too wide)."""
    Rn, f, cx1, cx2 = rect["Rn"], rect["f"], rect["cx1"], rect["cx2"]
    X1 = (sparse_points - c1.center_mm) @ Rn.T
    X2 = (sparse_points - c2.center_mm) @ Rn.T
    ok = (X1[:, 2] > 0) & (X2[:, 2] > 0)
    d = (f * X1[ok, 0] / X1[ok, 2] + cx1) - (f * X2[ok, 0] / X2[ok, 2] + cx2)
    lo, hi = np.percentile(d, [0.5, 99.5])
    min_disp = int(np.floor(lo - options.disparity_margin_px))
    num = int(np.ceil((hi - lo + 2 * options.disparity_margin_px) / 16.0)) * 16
    if num > options.max_disparities or num <= 0:
        return None
    return min_disp, num


def _rectified_images(left: DenseView, right: DenseView, rect, min_disp: int, num: int, options: DenseOptions):
    """The pair rectified (and padded on the left when SGBM's search would not fit); the left's valid pixels."""
    c1, c2 = left.camera, right.camera
    Rn, f, cx1, cx2, cy, size = (rect[k] for k in ("Rn", "f", "cx1", "cx2", "cy", "size"))
    P1 = np.array([[f, 0, cx1, 0], [0, f, cy, 0], [0, 0, 1, 0]], dtype=np.float64)
    P2 = np.array([[f, 0, cx2, 0], [0, f, cy, 0], [0, 0, 1, 0]], dtype=np.float64)
    R1 = Rn @ c1.rotation.T  # camera 1 frame -> rectified
    R2 = Rn @ c2.rotation.T
    m1x, m1y = cv2.initUndistortRectifyMap(_cv_K(c1), _cv_dist(c1), R1, P1, size, cv2.CV_32FC1)
    m2x, m2y = cv2.initUndistortRectifyMap(_cv_K(c2), _cv_dist(c2), R2, P2, size, cv2.CV_32FC1)
    im1 = cv2.remap(left.image, m1x, m1y, cv2.INTER_LINEAR, borderValue=0)
    im2 = cv2.remap(right.image, m2x, m2y, cv2.INTER_LINEAR, borderValue=0)
    valid1 = cv2.remap(np.full(left.image.shape, 255, np.uint8), m1x, m1y, cv2.INTER_NEAREST, borderValue=0) > 0
    if size[0] - (min_disp + num) <= options.block_size // 2 + 1:
        # SGBM needs the search to fit in the image: pad on the left.
        pad = int(min_disp + num + options.block_size)
        im1 = cv2.copyMakeBorder(im1, 0, 0, pad, 0, cv2.BORDER_CONSTANT, value=0)
        im2 = cv2.copyMakeBorder(im2, 0, 0, pad, 0, cv2.BORDER_CONSTANT, value=0)
        valid1 = np.pad(valid1, ((0, 0), (pad, 0)))
        return im1, im2, valid1, cx1 + pad, cx2 + pad
    return im1, im2, valid1, cx1, cx2


def _sgbm_disparity(im1, im2, valid1, min_disp: int, num: int, options: DenseOptions):
    """SGBM disparities (px) and the pixels kept: matched, off discontinuities, textured, on the stride."""
    bs = options.block_size
    sgbm = cv2.StereoSGBM_create(
        minDisparity=min_disp,
        numDisparities=num,
        blockSize=bs,
        P1=8 * bs * bs,
        P2=32 * bs * bs,
        disp12MaxDiff=options.disp12_max_diff,
        uniquenessRatio=options.uniqueness_ratio,
        speckleWindowSize=options.speckle_window,
        speckleRange=options.speckle_range,
        mode=cv2.STEREO_SGBM_MODE_SGBM,
    )
    disp = sgbm.compute(im1, im2).astype(np.float32) / 16.0
    ok = (disp > min_disp) & valid1
    if options.edge_erode_px > 0:
        ok &= ~discontinuity_mask(disp, ok, options.edge_jump_px, options.edge_erode_px, options.edge_invalid)
    if options.refine_iterations > 0:
        disp = refine_disparity(im1, im2, disp, ok, options.refine_window, options.refine_iterations)
    g = im1.astype(np.float32)
    mu = cv2.blur(g, (bs, bs))
    sd = np.sqrt(np.maximum(cv2.blur(g * g, (bs, bs)) - mu * mu, 0))
    ok &= sd >= options.min_texture_dn
    if options.stride > 1:
        sub = np.zeros_like(ok)
        sub[:: options.stride, :: options.stride] = True
        ok &= sub
    return disp, ok


def _grown(a: np.ndarray, n: int) -> np.ndarray:
    """``a`` with ``n`` rows, grown in place where the allocator can (its first rows kept)."""
    if not (a.flags.owndata and a.flags.c_contiguous):
        a = a.copy()
    a.resize((n,) + a.shape[1:], refcheck=False)  # no other reference to a exists
    return a


@numba.njit(cache=True)
def _insert_sorted(keys, s, g, v, count, n_old, add):  # pragma: no cover - numba
    """Merge the sorted keys ``add`` into the sorted ``keys[:n_old]`` in place, from the end.

    The arrays hold ``n_old + len(add)`` rows; the old rows move up to their merged places with
    their sums, the new keys get zero sums.
    """
    i = n_old - 1
    k = n_old + add.shape[0] - 1
    for j in range(add.shape[0] - 1, -1, -1):
        while i >= 0 and keys[i] > add[j]:
            keys[k] = keys[i]
            for c in range(3):
                s[k, c] = s[i, c]
                v[k, c] = v[i, c]
            g[k] = g[i]
            count[k] = count[i]
            i -= 1
            k -= 1
        keys[k] = add[j]
        for c in range(3):
            s[k, c] = 0.0
            v[k, c] = 0.0
        g[k] = 0.0
        count[k] = 0
        k -= 1


@numba.njit(cache=True)
def _neighbour_support(keys, count, bits):  # pragma: no cover - numba
    """Observations in each voxel's 3x3x3 neighbourhood (``keys`` sorted, as VoxelFusion encodes them)."""
    m = (1 << bits) - 1
    n = keys.shape[0]
    support = np.zeros(n, np.int64)
    for q in range(n):
        key = keys[q]
        a, b, c = (key >> (2 * bits)) & m, (key >> bits) & m, key & m
        total = 0
        for dx in range(-1, 2):
            for dy in range(-1, 2):
                for dz in range(-1, 2):
                    nk = ((a + dx) << (2 * bits)) | ((b + dy) << bits) | (c + dz)
                    p = np.searchsorted(keys, nk)
                    if p >= n:
                        p = n - 1
                    if keys[p] == nk:
                        total += count[p]
        support[q] = total
    return support


@numba.njit(cache=True)
def _accumulate(at, pts, grey, view, s, g, v, count):  # pragma: no cover - numba
    """Add point i onto voxel at[i]'s sums, in order (a sequential chain, as np.bincount's)."""
    for i in range(at.shape[0]):
        j = at[i]
        for k in range(3):
            s[j, k] += pts[i, k]
            v[j, k] += view[i, k]
        g[j] += grey[i]
        count[j] += 1


class VoxelFusion:
    """Running voxel-grid average of point clouds (sum and count per voxel).

    Parameters
    ----------
    voxel_mm : float
        Voxel edge length.
    """

    def __init__(self, voxel_mm: float):
        self.voxel_mm = float(voxel_mm)
        self._keys = np.zeros(0, np.int64)
        self._sum = np.zeros((0, 3))
        self._grey = np.zeros(0)
        self._view = np.zeros((0, 3))
        self._count = np.zeros(0, np.int64)
        self._origin: np.ndarray | None = None
        self._pending: list = []
        self._n_pending = 0

    _BITS = 21  # per axis: 2 M voxels of 0.03 mm = 63 m, far more than any scene here

    def _encode(self, ijk: np.ndarray) -> np.ndarray:
        off = 1 << (self._BITS - 1)
        ijk = ijk + off
        return (ijk[:, 0] << (2 * self._BITS)) | (ijk[:, 1] << self._BITS) | ijk[:, 2]

    def _decode(self, keys: np.ndarray) -> np.ndarray:
        m = (1 << self._BITS) - 1
        off = 1 << (self._BITS - 1)
        return np.stack([(keys >> (2 * self._BITS)) & m, (keys >> self._BITS) & m, keys & m], axis=1) - off

    def add(self, points: np.ndarray, grey: np.ndarray, view_dir: np.ndarray) -> None:
        """Accumulate (K, 3) points with their grey levels and viewing directions.

        Points are buffered and merged into the grid in batches (one sort per few million
        points, not one per pair).
        """
        if self._origin is None:
            self._origin = np.floor(points.mean(axis=0) / self.voxel_mm) * self.voxel_mm
        self._pending.append((points, np.asarray(grey, float), np.asarray(view_dir, float)))
        self._n_pending += len(points)
        if self._n_pending > 4_000_000:
            self._merge()

    def _merge(self) -> None:
        # The grid's keys stay sorted; each batch's points are added onto their voxels' running sums
        # in arrival order, which is the same chain of additions as one bincount over [old sums, new
        # points]: the sums do not depend on the batching. The grid grows in place (its arrays are
        # reallocated, the new voxels merged in from the end), so the peak is the grid once plus
        # the batch, not the grid twice; the batch's pieces are summed where they lie, never copied
        # into one array.
        if not self._pending:
            return
        pieces, self._pending, self._n_pending = self._pending, [], 0
        new_keys = np.concatenate([self._encode(np.floor((p - self._origin) / self.voxel_mm).astype(np.int64))
                                   for p, _, _ in pieces])
        ukeys, inv = np.unique(new_keys, return_inverse=True)
        del new_keys
        n_old = len(self._keys)
        pos = np.searchsorted(self._keys, ukeys)
        absent = np.ones(len(ukeys), bool)
        inside = pos < n_old
        absent[inside] = self._keys[pos[inside]] != ukeys[inside]
        # a new key's index in the merged grid: the old keys below it plus the new ones before it
        at = (pos + (np.cumsum(absent) - absent))[inv.reshape(-1)]
        add = ukeys[absent]
        del ukeys, inv, pos, inside, absent
        n = n_old + len(add)
        self._keys, self._sum, self._view, self._grey, self._count = (
            _grown(a, n) for a in (self._keys, self._sum, self._view, self._grey, self._count))
        _insert_sorted(self._keys, self._sum, self._grey, self._view, self._count, n_old, add)
        a = 0
        for p, g, v in pieces:
            _accumulate(at[a:a + len(p)], p, g, v, self._sum, self._grey, self._view, self._count)
            a += len(p)

    def result(self, min_support: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Voxel means whose 3x3x3 neighbourhood holds at least ``min_support`` observations.

        The fusion's last call: the grid is released as its means are taken.

        Returns
        -------
        points (K, 3), grey (K,), view (K, 3) unit, support (K,) int
        """
        self._merge()
        if len(self._keys) == 0:
            return np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)), np.zeros(0, np.int64)
        support = _neighbour_support(self._keys, self._count, self._BITS)
        keep = support >= min_support
        # the last call: each of the grid's arrays is released once its kept rows are out
        self._keys = None
        c = self._count[keep][:, None]
        self._count = None
        pts = self._sum[keep] / c
        self._sum = None
        grey = self._grey[keep] / c[:, 0]
        self._grey = None
        view = self._view[keep]
        self._view = None
        view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-12)
        return pts, grey, view, support[keep]


def remove_statistical_outliers(points: np.ndarray, k: int, std_ratio: float, *, chunk: int = 200_000) -> np.ndarray:
    """(N,) bool mask of points whose mean distance to their k neighbours is not an outlier.

    The neighbours are queried ``chunk`` points at a time (the distances and indices of all
    points at once are 16 (k + 1) bytes per point: 1.2 GB for a full-size cloud).
    """
    if len(points) <= k:
        return np.ones(len(points), bool)
    tree = cKDTree(points)
    md = np.empty(len(points))
    for a in range(0, len(points), chunk):
        dist, _ = tree.query(points[a:a + chunk], k=k + 1, workers=-1)
        md[a:a + chunk] = dist[:, 1:].mean(axis=1)
    return md <= md.mean() + std_ratio * md.std()


def estimate_normals(
    points: np.ndarray, view_dir: np.ndarray, k: int = 20, *, smooth: bool = False, chunk: int = 50_000
) -> tuple[np.ndarray, np.ndarray] | np.ndarray:
    """Unit normals by PCA of the k nearest neighbours, turned towards ``view_dir``.

    With ``smooth`` each point is also projected onto its neighbourhood's best-fit plane (a
    one-step moving-least-squares projection): the stereo noise along the normal drops by
    about sqrt(k) while the points stay where they are along the surface; the plane's bias
    on a curved surface is a^2 / (8 R) for a neighbourhood of radius a (0.1 um for the ball).
    At creases the plane rounds the edge, but the stereo had rounded it more (pyramid crease
    bands: 60 um mean error before, 50 um after smoothing); an edge-preserving variant (the plane
    of the neighbour with the least surface variation wherever a point's variation exceeds 1.5-3
    times the median) was measured no better (cloud e_mu 0.059 -> 0.060-0.065 %): with k = 24 at
    this noise a flat patch's variation (about 0.14) hardly differs from a crease's.

    Returns
    -------
    normals (N, 3), or (points (N, 3), normals (N, 3)) with ``smooth``.
    """
    tree = cKDTree(points)
    k = min(k, len(points))
    normals = np.empty_like(points)
    out = points.copy() if smooth else None
    for a in range(0, len(points), chunk):
        b = min(len(points), a + chunk)
        _, idx = tree.query(points[a:b], k=k, workers=-1)
        nbp = points[idx]
        cen = nbp.mean(axis=1, keepdims=True)
        nb = nbp - cen
        cov = np.einsum("nki,nkj->nij", nb, nb)
        _, vecs = np.linalg.eigh(cov)
        n = vecs[:, :, 0]
        flip = np.sum(n * view_dir[a:b], axis=1) < 0
        n[flip] *= -1
        normals[a:b] = n
        if smooth:
            off = np.sum((points[a:b] - cen[:, 0]) * n, axis=1)
            out[a:b] = points[a:b] - off[:, None] * n
    return (out, normals) if smooth else normals


def ground_sample_mm(views: Sequence[DenseView], pairs: Sequence[tuple[int, int]], sparse: Sequence[np.ndarray]) -> float:
    """Median ground sample distance (scene units per pixel) of the pairs' reference images.

    For each pair the sparse points it shares are put in its first image's camera: depth over
    focal length is the footprint of one pixel there. 1.0 when no pair has a point in front.

    Parameters
    ----------
    views : sequence of DenseView
    pairs : sequence of (int, int)
    sparse : sequence of (M, 3) ndarray
        The sparse points of each pair (world frame).
    """
    gs = []
    for (i, _), pts in zip(pairs, sparse):
        if len(pts) == 0:
            continue
        c = views[i].camera
        z = (np.asarray(pts) - c.center_mm) @ c.optical_axis
        f = np.sqrt(c.intrinsics["fx"] * c.intrinsics["fy"])
        gs.append(z[z > 0] / f)
    g = np.concatenate(gs) if gs else np.zeros(0)
    return float(np.median(g)) if len(g) else 1.0


def dense_cloud(
    views: Sequence[DenseView],
    pairs: Sequence[tuple[int, int]],
    shared_points: Callable[[int, int], np.ndarray],
    options: DenseOptions = DenseOptions(),
    *,
    keep: Callable[[np.ndarray], np.ndarray] | None = None,
    progress: Callable[[float, str], None] | None = None,
) -> dict[str, np.ndarray]:
    """Stereo on every pair, fused into one cloud.

    Parameters
    ----------
    views : sequence of DenseView
    pairs : sequence of (int, int)
        Indices into ``views``.
    shared_points : callable(i, j) -> (M, 3) ndarray
        Sparse points seen by both images.
    options : DenseOptions
    keep : callable((K, 3) points) -> (K,) bool, optional
        Region of interest (e.g. above the target plate).
    progress : callable(fraction, message), optional

    Returns
    -------
    dict
        ``points`` (N, 3), ``grey`` (N,) uint8, ``normals`` (N, 3), ``support`` (N,),
        ``pairs_used`` int, ``raw_points`` int, ``voxel_mm`` and ``ground_sample_mm`` floats.
    """
    prog = progress or (lambda f, m: None)
    sparse = [shared_points(i, j) for i, j in pairs]
    gsd = ground_sample_mm(views, pairs, sparse)
    voxel = options.voxel_mm if options.voxel_mm is not None else options.voxel_px * gsd
    fusion = VoxelFusion(voxel)
    used, raw = 0, 0
    for k, (i, j) in enumerate(pairs):
        prog(k / max(len(pairs), 1), f"dense stereo pair {k + 1} of {len(pairs)}")
        out = stereo_pair_points(views[i], views[j], sparse[k], options)
        if out is None:
            continue
        pts, grey, view = out
        if keep is not None:
            m = keep(pts)
            pts, grey, view = pts[m], grey[m], view[m]
        if len(pts) == 0:
            continue
        fusion.add(pts, grey, view)
        used += 1
        raw += len(pts)
    pts, grey, view, support = fusion.result(options.min_support)
    del fusion  # the grid's sums, before the neighbour trees are built
    if len(pts):
        m = remove_statistical_outliers(pts, options.outlier_k, options.outlier_std)
        pts, grey, view, support = pts[m], grey[m], view[m], support[m]
    if len(pts) > options.normal_k:
        normals = view
        for _ in range(options.smooth_passes):
            pts, normals = estimate_normals(pts, normals, options.normal_k, smooth=True)
        if options.smooth_passes == 0:
            normals = estimate_normals(pts, view, options.normal_k)
    else:
        normals = np.zeros_like(pts)
    prog(1.0, f"dense cloud: {len(pts)} points from {used} pairs")
    return {
        "points": pts,
        "grey": np.clip(np.round(grey), 0, 255).astype(np.uint8),
        "normals": normals,
        "support": support,
        "pairs_used": used,
        "raw_points": raw,
        "voxel_mm": float(voxel),
        "ground_sample_mm": float(gsd),
    }
