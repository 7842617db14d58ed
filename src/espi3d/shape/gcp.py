"""Ground control points: marker detection, triangulation and the similarity of Eq. (4).

A marker is a disk of uniform (red) albedo with a black cross through its centre, on the target
plate. :func:`detect_markers` finds them in a grey image: the disk's four quadrants are
uniform patches (local standard deviation at the noise level) brighter than the dark room, the
cross between them is dark; the sub-pixel centre is the intersection of the two arms, each
fitted as a line through its dark pixels weighted by their darkness (the anti-aliased edge
pixels weigh in proportion to their coverage, so the line is unbiased). The cross's centre is
the projection of the marker's centre under any perspective; a disk's centroid would not be.

:func:`triangulate` intersects the rays of all detections of a marker (least squares, rays from
the undistorted camera model). :func:`identify_markers` assigns the triangulated markers to the
known world coordinates of ``experiment.toml`` by trying every assignment with a similarity
fit (:func:`umeyama`), and refuses an ambiguous one (a symmetric layout) unless told which
marker is nearest to the first camera.

Eq. (4): ``X_w = s R X' + t`` maps the reconstruction frame (VCS) to the world (WCS).
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from ..camera import Camera
from ..errors import StageError

log = logging.getLogger(__name__)

__all__ = [
    "MarkerOptions",
    "detect_markers",
    "refine_cross_center",
    "triangulate",
    "umeyama",
    "identify_markers",
    "Similarity",
]


@dataclass(frozen=True)
class MarkerOptions:
    """Options of the marker detector (defaults work on the paper's rig)."""

    min_radius_px: float = 6.0
    """Smallest disk radius (px) accepted as a marker."""
    max_radius_px: float = 400.0
    """Largest disk radius (px)."""
    uniform_window_px: int = 3
    """Window of the local standard deviation."""
    uniform_std_dn: float = 4.0
    """Local std (DN) below which a patch is uniform."""
    min_level_dn: float = 18.0
    """The disk is brighter than this (dark room, black cross)."""
    max_level_dn: float = 200.0
    """And darker than this (a red disk on a monochrome sensor)."""
    fill_ratio: float = 0.5
    """Uniform quadrants cover at least this fraction of the disk."""
    inner_fraction: float = 0.8
    """Fit the cross inside this fraction of the disk radius."""
    max_line_rms_ratio: float = 0.1
    """Arm pixels' scatter about their lines, relative to the disk radius (thin arms)."""
    search_size_px: int = 480
    """Longest image side of the coarse search."""
    close_radii_px: tuple[int, ...] = (2, 3, 5, 8, 12, 18)
    """Closings tried to bridge the cross (its width varies with scale)."""


@dataclass(frozen=True)
class Similarity:
    """``X_w = scale * R @ X + t`` (Eq. 4)."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def apply(self, X: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(X) @ self.rotation.T + self.translation

    @property
    def matrix(self) -> np.ndarray:
        """(3, 4) ``[sR | t]``."""
        return np.hstack([self.scale * self.rotation, self.translation[:, None]])

    def to_dict(self) -> dict:
        return {"scale": float(self.scale), "rotation": self.rotation.tolist(), "translation_mm": self.translation.tolist()}


def umeyama(src: np.ndarray, dst: np.ndarray) -> Similarity:
    """Least-squares similarity ``dst ~ s R src + t`` (Umeyama 1991).

    Parameters
    ----------
    src, dst : (N, 3) ndarray, N >= 3 and not collinear

    References
    ----------
    S. Umeyama, "Least-squares estimation of transformation parameters between two point
    patterns", IEEE TPAMI 13(4), 1991.
    """
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    cov = b.T @ a / len(src)
    U, S, Vt = np.linalg.svd(cov)
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    var = (a * a).sum() / len(src)
    s = float(np.trace(np.diag(S) @ D) / var)
    t = md - s * R @ ms
    return Similarity(s, R, t)


def _line_fit(pts: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted total least squares line: (point on line, unit direction)."""
    c = (pts * w[:, None]).sum(0) / w.sum()
    d = pts - c
    cov = (d * w[:, None]).T @ d
    vals, vecs = np.linalg.eigh(cov)
    return c, vecs[:, 1]


def refine_cross_center(
    image: np.ndarray, center_xy: np.ndarray, radius_px: float, disk_level: float, options: MarkerOptions = MarkerOptions()
) -> tuple[np.ndarray, float, tuple[np.ndarray, np.ndarray]] | None:
    """Sub-pixel intersection of a marker's cross arms.

    Parameters
    ----------
    image : (H, W) ndarray
    center_xy : (2,) ndarray
        Rough centre, pixel coordinates (COLMAP convention).
    radius_px : float
        Rough disk radius in the image (the smaller semi-axis).
    disk_level : float
        Grey level of the disk (the arms are darker).

    Returns
    -------
    (centre_xy (2,), rms_px, (u1, u2) unit arm directions) or None when two arms are not found.
    """
    H, W = image.shape
    r_in = options.inner_fraction * radius_px
    x0, y0 = center_xy
    c0, c1 = int(max(0, np.floor(x0 - r_in))), int(min(W, np.ceil(x0 + r_in) + 1))
    r0, r1 = int(max(0, np.floor(y0 - r_in))), int(min(H, np.ceil(y0 + r_in) + 1))
    patch = image[r0:r1, c0:c1].astype(np.float64)
    yy, xx = np.mgrid[r0:r1, c0:c1]
    px = xx + 0.5
    py = yy + 0.5
    inside = (px - x0) ** 2 + (py - y0) ** 2 <= r_in * r_in
    black = float(np.percentile(patch[inside], 2)) if inside.any() else 0.0
    w = np.clip((disk_level - patch) / max(disk_level - black, 1e-6), 0, 1)
    w[~inside] = 0
    w[w < 0.15] = 0  # noise on the uniform quadrants
    sel = w > 0
    if sel.sum() < 8:
        return None
    pts = np.stack([px[sel], py[sel]], 1)
    ww = w[sel]
    # Split the dark pixels into the two arms by their angle around the rough centre: the
    # arms make two lines, so angles modulo pi cluster around two values.
    ang = np.mod(np.arctan2(pts[:, 1] - y0, pts[:, 0] - x0), np.pi)
    hist, edges = np.histogram(ang, bins=36, range=(0, np.pi), weights=ww)
    k1 = int(np.argmax(hist))
    a1 = 0.5 * (edges[k1] + edges[k1 + 1])
    near_centre = np.hypot(pts[:, 0] - x0, pts[:, 1] - y0) < 0.25 * r_in
    lines = []
    for a in (a1, None):
        if a is None:
            d = np.abs(np.angle(np.exp(2j * (ang - a1)))) / 2
            far = d > np.pi / 6
            hist2, _ = np.histogram(ang[far], bins=36, range=(0, np.pi), weights=ww[far])
            k2 = int(np.argmax(hist2))
            a = 0.5 * (edges[k2] + edges[k2 + 1])
        d = np.abs(np.angle(np.exp(2j * (ang - a)))) / 2
        m = (d < np.pi / 12) & ~near_centre
        if m.sum() < 4:
            return None
        # Refine with the fitted line: pixels within the arm's width of it.
        c, u = _line_fit(pts[m], ww[m])
        for _ in range(2):
            nrm = np.array([-u[1], u[0]])
            dist = np.abs((pts - c) @ nrm)
            along = np.abs((pts - c) @ u)
            width = np.sqrt(np.average(dist[m] ** 2, weights=ww[m])) * 3.0 + 1.0
            m = (dist < width) & (along > 0.25 * r_in)
            if m.sum() < 4:
                return None
            c, u = _line_fit(pts[m], ww[m])
        lines.append((c, u, m))
    (p1, u1, m1), (p2, u2, m2) = lines
    A = np.stack([u1, -u2], 1)
    if abs(np.linalg.det(A)) < 0.3:
        return None  # arms nearly parallel: not a cross
    s = np.linalg.solve(A, p2 - p1)
    xc = p1 + s[0] * u1
    res = []
    for p, u, m in lines:
        nrm = np.array([-u[1], u[0]])
        res.append(((pts[m] - p) @ nrm))
    rms = float(np.sqrt(np.mean(np.concatenate(res) ** 2)))
    return xc, rms, (u1, u2)


def detect_markers(image: np.ndarray, options: MarkerOptions = MarkerOptions()) -> list[dict]:
    """Find marker disks with a cross in a grey image (coarse search, full-resolution centre).

    Large images are searched at a reduced size (longest side about ``options.search_size_px``,
    an integer factor, area averaging), and every marker found there gets its sub-pixel centre
    from the arms at full resolution.
    """
    img = np.asarray(image)
    k = max(1, int(round(max(img.shape) / options.search_size_px)))
    if k == 1:
        return _detect(img, options)
    H, W = img.shape
    small = cv2.resize(img[: H - H % k, : W - W % k], (W // k, H // k), interpolation=cv2.INTER_AREA)
    out = []
    full = img.astype(np.float32)
    for d in _detect(small, options):
        # Pixel corners line up under integer area averaging: coordinates scale by k exactly.
        ref = refine_cross_center(full, d["xy"] * k, d["radius_px"] * k, d["level"], options)
        if ref is None:
            continue
        xy, rms, _ = ref
        if np.linalg.norm(xy - d["xy"] * k) > 0.3 * d["radius_px"] * k or rms > options.max_line_rms_ratio * d["radius_px"] * k:
            continue
        out.append({"xy": xy, "radius_px": d["radius_px"] * k, "level": d["level"], "line_rms_px": rms})
    return out


def _detect(image: np.ndarray, options: MarkerOptions) -> list[dict]:
    """Find marker disks with a cross in a grey image.

    Uniform patches (local standard deviation at the noise level) are candidate quadrants of a
    disk. For each, the patches of the same grey level nearby are joined by a morphological
    closing that bridges the thin cross; the joined blob must be a filled ellipse that holds a
    dark cross whose two arms intersect near its centre.

    Parameters
    ----------
    image : (H, W) uint8 or uint16 ndarray

    Returns
    -------
    list of dict
        One per marker found: ``xy`` (2,) sub-pixel centre (COLMAP pixel convention),
        ``radius_px`` (the disk's smaller semi-axis), ``level`` (disk grey level),
        ``line_rms_px`` (scatter of the arm pixels about the fitted lines).
    """
    img = np.asarray(image, dtype=np.float32)
    H, W = img.shape
    k = options.uniform_window_px
    mean = cv2.blur(img, (k, k))
    sq = cv2.blur(img * img, (k, k))
    std = np.sqrt(np.maximum(sq - mean * mean, 0))
    uniform = (std < options.uniform_std_dn) & (mean > options.min_level_dn) & (mean < options.max_level_dn)
    lab, n = ndimage.label(uniform)
    out: list[dict] = []
    if n == 0:
        return out
    objs = ndimage.find_objects(lab)
    min_quadrant = 0.1 * np.pi * options.min_radius_px**2
    done = np.zeros(n + 1, bool)
    for i, sl in enumerate(objs, start=1):
        if done[i]:
            continue
        m = lab[sl] == i
        if m.sum() < min_quadrant:
            continue
        level = float(np.median(img[sl][m]))
        tol = max(3.0 * options.uniform_std_dn / 2, 0.08 * level)
        ext = max(sl[0].stop - sl[0].start, sl[1].stop - sl[1].start)
        r0, r1 = max(0, sl[0].start - 2 * ext), min(H, sl[0].stop + 2 * ext)
        c0, c1 = max(0, sl[1].start - 2 * ext), min(W, sl[1].stop + 2 * ext)
        same = uniform[r0:r1, c0:c1] & (np.abs(img[r0:r1, c0:c1] - level) < tol)
        for rc in options.close_radii_px:
            found = _disk_from_seed(img, same, lab[r0:r1, c0:c1] == i, rc, (r0, c0), level, options)
            if found is not None:
                break
        if found is None:
            continue
        xy, b, rms, blob = found
        done[np.unique(lab[r0:r1, c0:c1][blob & (lab[r0:r1, c0:c1] > 0)])] = True
        out.append({"xy": xy, "radius_px": float(b), "level": level, "line_rms_px": rms})
    return out


def _disk_from_seed(img, same, seed_mask, rc, origin, level, options):
    """Blob of same-level uniform pixels around a seed, closed with radius ``rc``; checked."""
    st = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * rc + 1, 2 * rc + 1))
    closed = cv2.morphologyEx(same.astype(np.uint8), cv2.MORPH_CLOSE, st) > 0
    lab2, _ = ndimage.label(closed)
    seed = lab2[seed_mask & closed]
    if seed.size == 0:
        return None
    blob = lab2 == np.bincount(seed).argmax()
    r0, c0 = origin
    H, W = img.shape
    if blob[0, :].any() or blob[-1, :].any() or blob[:, 0].any() or blob[:, -1].any():
        return None  # runs beyond the search window (a large uniform region) or the image
    yy, xx = np.nonzero(blob)
    area = len(xx)
    if area < 10:
        return None
    xx = xx + c0 + 0.5
    yy = yy + r0 + 0.5
    cx, cy = xx.mean(), yy.mean()
    ev = np.linalg.eigvalsh(np.cov(np.stack([xx, yy])))
    if ev[0] <= 0:
        return None
    # A filled ellipse of semi-axes a, b has variances a^2/4, b^2/4.
    b, a = 2 * np.sqrt(ev[0]), 2 * np.sqrt(ev[1])
    if not (options.min_radius_px <= b and a <= options.max_radius_px):
        return None
    if area < options.fill_ratio * np.pi * a * b or area > 1.15 * np.pi * a * b or b < 0.3 * a:
        return None
    # The closing must have bridged a dark cross: the raw mask leaves a gap through the centre.
    if same[int(cy - r0 - 0.5), int(cx - c0 - 0.5)]:
        return None
    ref = refine_cross_center(img, np.array([cx, cy]), b, level, options)
    if ref is None:
        return None
    xy, rms, (u1, u2) = ref
    if np.hypot(xy[0] - cx, xy[1] - cy) > 0.3 * b or rms > options.max_line_rms_ratio * b:
        return None
    # The two arms cut the disk into four uniform sectors: each must hold its share of the
    # blob's raw (unclosed) pixels, which a corner of a blotchy print does not.
    sy, sx = np.nonzero(same & blob)
    v = np.stack([sx + c0 + 0.5 - xy[0], sy + r0 + 0.5 - xy[1]], 1)
    s1 = np.sign(v @ np.array([-u1[1], u1[0]]))
    s2 = np.sign(v @ np.array([-u2[1], u2[0]]))
    sectors = np.bincount(((s1 > 0) * 2 + (s2 > 0)).astype(int), minlength=4) / max(len(v), 1)
    if sectors.min() < 0.12:
        return None
    return xy, float(b), rms, blob


def triangulate(cameras: list[Camera], xy: np.ndarray) -> np.ndarray:
    """Least-squares intersection of the rays through ``xy[i]`` of ``cameras[i]``.

    Parameters
    ----------
    cameras : list of Camera (N >= 2)
    xy : (N, 2) ndarray
        Pixel coordinates (COLMAP convention), distorted.

    Returns
    -------
    (3,) ndarray
        The point minimising the sum of squared distances to the rays.
    """
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for cam, p in zip(cameras, np.asarray(xy, float)):
        o, d = cam.pixel_to_ray(p[None, :])
        d = d[0]
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ o
    return np.linalg.solve(A, b)


def refine_point(cameras: list[Camera], xy: np.ndarray, X0: np.ndarray, iterations: int = 10) -> np.ndarray:
    """Gauss-Newton refinement of a point by its reprojection error (px) in all cameras."""
    X = np.asarray(X0, float).copy()
    xy = np.asarray(xy, float)
    for _ in range(iterations):
        J = []
        r = []
        for cam, p in zip(cameras, xy):
            f0, _ = cam.project(X[None])
            r.append(f0[0] - p)
            Jc = np.zeros((2, 3))
            for k in range(3):
                dX = np.zeros(3)
                dX[k] = 1e-4
                f1, _ = cam.project((X + dX)[None])
                Jc[:, k] = (f1[0] - f0[0]) / 1e-4
            J.append(Jc)
        J = np.concatenate(J)
        r = np.concatenate(r)
        step = np.linalg.lstsq(J, -r, rcond=None)[0]
        X += step
        if np.linalg.norm(step) < 1e-10:
            break
    return X


def identify_markers(
    recon_points: list[np.ndarray],
    layout_mm: dict[str, np.ndarray],
    *,
    first_camera_center: np.ndarray | None = None,
    nearest_to_first_camera: str | None = None,
    camera_centers: np.ndarray | None = None,
    ambiguity_ratio: float = 3.0,
    source: str = "experiment.toml",
) -> tuple[dict[str, int], Similarity, float]:
    """Assign triangulated markers to the known layout.

    Parameters
    ----------
    recon_points : list of (3,) ndarray
        Triangulated marker centres, reconstruction frame.
    layout_mm : dict
        Marker id -> world position (``experiment.toml``).
    first_camera_center : (3,) ndarray, optional
        Centre of the first camera at the measuring position, reconstruction frame (only for
        ``nearest_to_first_camera``).
    nearest_to_first_camera : str, optional
        For a symmetric layout: the id of the marker nearest to the first camera.
    camera_centers : (M, 3) ndarray, optional
        Camera centres, reconstruction frame: an assignment that puts the cameras below the
        markers (world Z is up and the cameras look down on the plate) is rejected, which
        removes the mirror solutions of a planar layout.
    ambiguity_ratio : float
        The best assignment's RMS residual must be this many times smaller than the next one.
    source : str
        The file that lists ``layout_mm``, named in the error messages.

    Returns
    -------
    assignment : dict
        Marker id -> index into ``recon_points``.
    similarity : Similarity
        Reconstruction frame -> world (Eq. 4).
    rms_mm : float
        RMS residual of the fit.

    Raises
    ------
    StageError
        Fewer than 3 markers, a count that does not match, an ambiguous assignment, or none
        with the cameras above the markers.
    """
    ids = sorted(layout_mm)
    n = len(recon_points)
    if n < 3:
        raise StageError(f"found {n} markers in the images, need at least 3 of the {len(ids)} in {source}")
    if n > len(ids):
        raise StageError(f"found {n} markers in the images but {source} lists {len(ids)} ({', '.join(ids)})")
    P = np.asarray(recon_points, float)
    results = []
    for perm in itertools.permutations(ids, n):
        W = np.array([layout_mm[k] for k in perm])
        S = umeyama(P, W)
        if S.scale <= 0:
            continue
        rms = float(np.sqrt(np.mean(np.sum((S.apply(P) - W) ** 2, axis=1))))
        if camera_centers is not None and np.median(S.apply(camera_centers)[:, 2]) < W[:, 2].mean():
            continue
        results.append((rms, perm, S))
    if not results:
        raise StageError(f"no assignment of the {n} markers to {source} puts the cameras above the markers "
                         "(world Z up, towards the cameras)")
    results.sort(key=lambda r: r[0])
    best = results[0]
    size = float(np.sqrt(np.mean(np.sum((np.array(list(layout_mm.values())) - np.mean(list(layout_mm.values()), 0)) ** 2, 1))))
    tol = max(1e-3 * size, ambiguity_ratio * best[0])
    ties = [r for r in results if r[0] <= tol]
    if len(ties) > 1:
        if nearest_to_first_camera is None or first_camera_center is None:
            raise StageError(
                f"the marker layout of {source} is symmetric: {len(ties)} assignments of the "
                f"{n} markers fit equally well (RMS {best[0]:.3f} mm); make the layout asymmetric "
                "or name the marker nearest to the first camera (--marker-nearest-first-camera)"
            )
        if nearest_to_first_camera not in layout_mm:
            raise StageError(f"marker {nearest_to_first_camera!r} is not in {source} ({', '.join(ids)})")
        near = int(np.argmin(np.linalg.norm(P - first_camera_center, axis=1)))
        ties = [r for r in ties if r[1][near] == nearest_to_first_camera]
        if len(ties) != 1:
            raise StageError(
                f"naming {nearest_to_first_camera} as nearest to the first camera leaves "
                f"{len(ties)} assignments; the layout needs an asymmetric marker"
            )
        best = ties[0]
    rms, perm, S = best
    return {k: i for i, k in enumerate(perm)}, S, rms
