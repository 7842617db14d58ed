"""Ground control points: marker detection, triangulation and the similarity of Eq. (4).

Two designs of marker on the target plate (:class:`MarkerDesign`, ``[gcp.marker]`` of
``experiment.toml``):

* ``disk_cross``: a disk of uniform albedo with a cross through its centre, the cross darker
  than the disk (our rig: a red disk, a black cross) or brighter (a dark disk, a white cross),
  at any grey level. :func:`detect_markers` finds them in a grey image: the disk's four
  quadrants are uniform patches (local standard deviation at the noise level), the cross
  between them differs from them; the sub-pixel centre is the intersection of the two arms,
  each fitted as a line through its pixels weighted by their contrast to the disk (the
  anti-aliased edge pixels weigh in proportion to their coverage, so the line is unbiased). A
  brighter cross is found as a darker one in the negative image. The cross's centre is the
  projection of the marker's centre under any perspective; a disk's centroid would not be.
  Such markers are all alike: their identity comes from the layout (:func:`identify_markers`).
* ``aruco``: coded square targets of an OpenCV dictionary (ArUco, AprilTag), found by
  :func:`detect_coded_markers` (``cv2.aruco.ArucoDetector``); the centre is the intersection of
  the square's diagonals (the projection of its centre under any perspective) and the id comes
  from the code, so no layout asymmetry is needed.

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
    "MarkerDesign",
    "MARKER_DESIGNS",
    "CROSS_POLARITIES",
    "detect_markers",
    "detect_coded_markers",
    "detect_charuco_corners",
    "summarize_candidates",
    "fit_coded_markers",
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
    min_level_dn: float | None = None
    """The disk's grey level is at least this (DN; None: any level)."""
    max_level_dn: float | None = None
    """The disk's grey level is at most this (DN; None: any level)."""
    min_contrast_dn: float = 12.0
    """The cross differs from the disk by at least this (DN)."""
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


MARKER_DESIGNS = ("auto", "disk_cross", "aruco", "charuco")
CROSS_POLARITIES = ("auto", "darker", "brighter")


@dataclass(frozen=True)
class MarkerDesign:
    """What the markers look like (``[gcp.marker]`` of ``experiment.toml``; docs/experiment-format.md)."""

    design: str = "auto"
    """``disk_cross``, ``aruco`` (coded squares of ``aruco_dictionary``) or ``auto`` (a disk with a cross)."""
    cross: str = "auto"
    """``disk_cross``: the cross is ``darker`` or ``brighter`` than the disk, or ``auto`` (both tried)."""
    disk_diameter_mm: float | None = None
    """``disk_cross``: the disk's diameter (with ``cross_width_mm`` it sets how wide a gap is bridged)."""
    cross_width_mm: float | None = None
    """``disk_cross``: the width of the cross's arms."""
    aruco_dictionary: str = "DICT_4X4_50"
    """``aruco``, ``charuco``: an OpenCV predefined dictionary (``DICT_4X4_50``, ``DICT_APRILTAG_36h11``, ...)."""
    charuco_squares: tuple[int, int] | None = None
    """``charuco``: the board's squares (columns, rows); its inner corners are the markers."""
    charuco_square_mm: float | None = None
    """``charuco``: side of a chessboard square."""
    charuco_marker_mm: float | None = None
    """``charuco``: side of a coded marker in a white square."""

    def __post_init__(self):
        if self.design not in MARKER_DESIGNS:
            raise ValueError(f"design must be one of {', '.join(MARKER_DESIGNS)}, got {self.design!r}")
        if self.cross not in CROSS_POLARITIES:
            raise ValueError(f"cross must be one of {', '.join(CROSS_POLARITIES)}, got {self.cross!r}")
        if self.coded:
            aruco_dictionary(self.aruco_dictionary)
        if self.design == "charuco":
            if self.charuco_squares is None or len(self.charuco_squares) != 2 or min(self.charuco_squares) < 2:
                raise ValueError("charuco needs charuco_squares = [columns, rows], each >= 2")
            if not (self.charuco_square_mm and self.charuco_marker_mm and 0 < self.charuco_marker_mm < self.charuco_square_mm):
                raise ValueError("charuco needs charuco_square_mm > charuco_marker_mm > 0")

    @property
    def coded(self) -> bool:
        """The markers carry their id in a code."""
        return self.design in ("aruco", "charuco")

    @property
    def polarities(self) -> tuple[str, ...]:
        """The cross polarities to try (``darker`` first: our rig's)."""
        return ("darker", "brighter") if self.cross == "auto" else (self.cross,)

    @property
    def cross_ratio(self) -> float | None:
        """Arm width over disk radius, when both sizes are given."""
        if self.disk_diameter_mm and self.cross_width_mm:
            return self.cross_width_mm / (0.5 * self.disk_diameter_mm)
        return None

    def describe(self) -> str:
        """The expected marker in words (for the error that markers were not found)."""
        if self.design == "charuco":
            c, r = self.charuco_squares
            return f"the inner corners of a {c}x{r} ChArUco board of {self.aruco_dictionary} codes"
        if self.coded:
            return f"{self.aruco_dictionary} coded squares"
        cross = {"auto": "a darker or brighter cross", "darker": "a darker cross", "brighter": "a brighter cross"}
        size = ""
        if self.disk_diameter_mm:
            size = f" ({self.disk_diameter_mm:g} mm" + (f", arms {self.cross_width_mm:g} mm)" if self.cross_width_mm else ")")
        return f"disks with {cross[self.cross]}{size}"


def aruco_dictionary(name: str):
    """The OpenCV predefined dictionary ``name`` (``DICT_4X4_50``, ``DICT_APRILTAG_36h11``, ...)."""
    code = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(code, int):
        known = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_") and not n.endswith(("H5", "H9", "H10", "H11", "H12")))
        raise ValueError(f"aruco_dictionary {name!r} is not an OpenCV dictionary (one of {', '.join(known)})")
    return cv2.aruco.getPredefinedDictionary(code)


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
    if disk_level - black < options.min_contrast_dn:
        return None  # no cross darker than the disk (a uniform patch, or a cross of the other polarity)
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


def detect_markers(
    image: np.ndarray,
    options: MarkerOptions = MarkerOptions(),
    *,
    cross: str = "darker",
    cross_ratio: float | None = None,
    candidates: list | None = None,
) -> list[dict]:
    """Find marker disks with a cross in a grey image (coarse search, full-resolution centre).

    Large images are searched at a reduced size (longest side about ``options.search_size_px``,
    an integer factor, area averaging), and every marker found there gets its sub-pixel centre
    from the arms at full resolution.

    Parameters
    ----------
    image : (H, W) uint8 or uint16 ndarray
    options : MarkerOptions
    cross : str
        ``darker`` (the cross darker than the disk), ``brighter`` (searched in the negative image)
        or ``auto`` (both; every detection says which).
    cross_ratio : float, optional
        Arm width over disk radius (:attr:`MarkerDesign.cross_ratio`): the gap to bridge is
        tried first at that width.
    candidates : list, optional
        Filled with the disk-like blobs that were rejected (``level`` DN of the disk in
        ``image``, ``radius_px``, ``cross``, ``reason``), for an error that says what was seen.

    Returns
    -------
    list of dict
        ``xy`` (2,) sub-pixel centre (COLMAP pixel convention), ``radius_px`` (the disk's smaller
        semi-axis), ``level`` (disk grey level in ``image``), ``line_rms_px`` (scatter of the arm
        pixels about the fitted lines), ``cross`` (``darker`` or ``brighter``).
    """
    img = np.asarray(image)
    if cross == "auto":
        return [d for c in ("darker", "brighter")
                for d in detect_markers(img, options, cross=c, cross_ratio=cross_ratio, candidates=candidates)]
    if cross not in ("darker", "brighter"):
        raise ValueError(f"cross must be darker, brighter or auto, got {cross!r}")
    lo, hi = options.min_level_dn, options.max_level_dn
    top = float(np.iinfo(img.dtype).max) if np.issubdtype(img.dtype, np.integer) else float(np.max(img))
    if cross == "brighter":
        # A brighter cross is a darker one in the negative: levels and limits map by top - x.
        img = (top - img.astype(np.float32)).astype(img.dtype) if np.issubdtype(img.dtype, np.integer) else top - img
        lo, hi = (None if hi is None else top - hi), (None if lo is None else top - lo)

    def level_of(x: float) -> float:
        return top - x if cross == "brighter" else x

    seen: list | None = [] if candidates is not None else None
    k = max(1, int(round(max(img.shape) / options.search_size_px)))
    if k == 1:
        out = _detect(img, options, lo, hi, cross_ratio, seen, top if cross == "brighter" else None)
    else:
        H, W = img.shape
        small = cv2.resize(img[: H - H % k, : W - W % k], (W // k, H // k), interpolation=cv2.INTER_AREA)
        out = []
        full = img.astype(np.float32)
        for d in _detect(small, options, lo, hi, cross_ratio, seen, top if cross == "brighter" else None):
            # Pixel corners line up under integer area averaging: coordinates scale by k exactly.
            ref = refine_cross_center(full, d["xy"] * k, d["radius_px"] * k, d["level"], options)
            reason = None
            if ref is None:
                reason = "no cross at full resolution"
            else:
                xy, rms, _ = ref
                if np.linalg.norm(xy - d["xy"] * k) > 0.3 * d["radius_px"] * k or rms > options.max_line_rms_ratio * d["radius_px"] * k:
                    reason = "cross off centre or arms not straight at full resolution"
            if reason is not None:
                if seen is not None:
                    seen.append({"level": d["level"], "radius_px": d["radius_px"], "reason": reason})
                continue
            out.append({"xy": xy, "radius_px": d["radius_px"] * k, "level": d["level"], "line_rms_px": rms})
        if seen is not None:
            for c in seen:
                c["radius_px"] *= k
    for d in out:
        d["level"] = level_of(d["level"])
        d["cross"] = cross
    if candidates is not None:
        for c in seen:
            candidates.append({**c, "level": level_of(c["level"]), "cross": cross})
    return out


def detect_coded_markers(image: np.ndarray, dictionary: str = "DICT_4X4_50", *, candidates: list | None = None) -> list[dict]:
    """Find coded square markers (ArUco, AprilTag) of an OpenCV dictionary in a grey image.

    ``cv2.aruco.ArucoDetector`` finds and decodes the squares; each of the four outer edges is
    then fitted as a line through the pixels of a band about it, weighted by the squared image
    gradient across it (twice, from the corners of the last fit), and the centre is the
    intersection of the diagonals of the corners the lines give. On the small virtual rig this
    halves the error of OpenCV's own corners (0.09 against 0.22 px RMS).

    Parameters
    ----------
    image : (H, W) uint8 ndarray
    dictionary : str
        An OpenCV predefined dictionary name (``DICT_4X4_50``, ``DICT_APRILTAG_36h11``, ...).
    candidates : list, optional
        Filled with the square candidates that did not decode (``side_px``, ``reason``).

    Returns
    -------
    list of dict
        ``xy`` (2,) sub-pixel centre (COLMAP pixel convention: OpenCV's corners, whose pixel
        centres are integers, plus 0.5), ``id`` (the code), ``side_px`` (mean side),
        ``corners`` (4, 2).
    """
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_CONTOUR
    d = aruco_dictionary(dictionary)
    corners, ids, rejected = cv2.aruco.ArucoDetector(d, params).detectMarkers(img)
    out = []
    if ids is not None:
        g = img.astype(np.float32)
        gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
        gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
        for c, i in zip(corners, ids.ravel()):
            q = c.reshape(4, 2).astype(np.float64) + 0.5
            for _ in range(2):
                q = _square_edges(gx, gy, q, d.markerSize + 2)
                if q is None:
                    break
            if q is None:
                continue
            side = float(np.mean(np.linalg.norm(q - np.roll(q, 1, 0), axis=1)))
            out.append({"xy": _diagonals(q), "id": int(i), "side_px": side, "corners": q})
    if candidates is not None:
        for c in rejected:
            q = c.reshape(4, 2)
            candidates.append({"side_px": float(np.mean(np.linalg.norm(q - np.roll(q, 1, 0), axis=1))),
                               "reason": "squares that do not decode"})
    return out


def _diagonals(q: np.ndarray) -> np.ndarray:
    """Intersection of the diagonals q0-q2 and q1-q3 of a quadrilateral (4, 2)."""
    s = np.linalg.solve(np.stack([q[2] - q[0], q[1] - q[3]], 1), q[1] - q[0])
    return q[0] + s[0] * (q[2] - q[0])


def _square_edges(gx: np.ndarray, gy: np.ndarray, q: np.ndarray, cells: int) -> np.ndarray | None:
    """Corners (4, 2) of a coded square from lines fitted to its four outer edges.

    Each edge's pixels lie within a band of 0.4 cell about the side between two corners
    (leaving out 15 % at each end, near the corners); they weigh by the squared gradient across
    the side, so the line follows the step from the black border to the white quiet zone.
    """
    H, W = gx.shape
    side = float(np.mean(np.linalg.norm(q - np.roll(q, 1, 0), axis=1)))
    band = max(1.5, 0.4 * side / cells)
    lines = []
    for k in range(4):
        a, b = q[k], q[(k + 1) % 4]
        length = float(np.linalg.norm(b - a))
        u = (b - a) / length
        nrm = np.array([-u[1], u[0]])
        lo = np.maximum(np.floor(np.minimum(a, b) - band - 1).astype(int), 0)
        hi = np.minimum(np.ceil(np.maximum(a, b) + band + 1).astype(int), [W - 1, H - 1])
        yy, xx = np.mgrid[lo[1]:hi[1] + 1, lo[0]:hi[0] + 1]
        yy, xx = yy.ravel(), xx.ravel()
        P = np.stack([xx + 0.5, yy + 0.5], 1)
        t = (P - a) @ u / length
        sel = (t > 0.15) & (t < 0.85) & (np.abs((P - a) @ nrm) < band)
        w = (gx[yy, xx] * nrm[0] + gy[yy, xx] * nrm[1])[sel] ** 2
        if sel.sum() < 4 or w.sum() <= 0:
            return None
        lines.append(_line_fit(P[sel], w))
    out = []
    for k in range(4):
        (p1, u1), (p2, u2) = lines[k - 1], lines[k]
        A = np.stack([u1, -u2], 1)
        if abs(np.linalg.det(A)) < 0.3:
            return None
        s = np.linalg.solve(A, p2 - p1)
        out.append(p1 + s[0] * u1)
    return np.array(out)


def detect_charuco_corners(image: np.ndarray, design: MarkerDesign, *, candidates: list | None = None) -> list[dict]:
    """The inner chessboard corners of a ChArUco board (``cv2.aruco.CharucoDetector``), each with its id.

    Parameters
    ----------
    image : (H, W) uint8 ndarray
    design : MarkerDesign
        ``design = "charuco"`` with the board's squares, square and marker sides.
    candidates : list, optional
        Filled with the board's codes that were seen (``side_px``, ``reason``) when no corner
        could be interpolated from them.

    Returns
    -------
    list of dict
        ``xy`` (2,) sub-pixel corner (COLMAP pixel convention: OpenCV's plus 0.5), ``id`` (the
        corner's index on the board, row by row).
    """
    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    board = cv2.aruco.CharucoBoard(tuple(int(x) for x in design.charuco_squares), float(design.charuco_square_mm),
                                   float(design.charuco_marker_mm), aruco_dictionary(design.aruco_dictionary))
    corners, ids, marker_corners, marker_ids = cv2.aruco.CharucoDetector(board).detectBoard(img)
    if ids is None or len(ids) == 0:
        if candidates is not None and marker_ids is not None:
            for c in marker_corners:
                q = c.reshape(4, 2)
                candidates.append({"side_px": float(np.mean(np.linalg.norm(q - np.roll(q, 1, 0), axis=1))),
                                   "reason": "board codes with no corner between them"})
        return []
    return [{"xy": c.reshape(2).astype(np.float64) + 0.5, "id": int(i)} for c, i in zip(corners, ids.ravel())]


def summarize_candidates(candidates: list[dict], limit: int = 3) -> str:
    """What the detector saw but rejected, in a few words per kind (for a one-line error)."""
    if not candidates:
        return "no disk-like or square candidate"
    groups: dict[tuple, list[dict]] = {}
    for c in candidates:
        groups.setdefault((c.get("cross"), c["reason"]), []).append(c)
    parts = []
    for (cross, reason), cs in sorted(groups.items(), key=lambda kv: -len(kv[1]))[:limit]:
        if "side_px" in cs[0]:
            sz = [c["side_px"] for c in cs]
            parts.append(f"{len(cs)} {reason} (sides {min(sz):.0f}-{max(sz):.0f} px)")
            continue
        lv = np.array([c["level"] for c in cs])
        r = np.array([c["radius_px"] for c in cs])
        # The most common level (a 10 DN window): markers repeat at one level, a print does not.
        lo = max(range(int(lv.min()), int(lv.max()) + 1), key=lambda x: int(np.sum((lv >= x) & (lv < x + 10))))
        near = (lv >= lo) & (lv < lo + 10)
        parts.append(f"{len(cs)} uniform disk-like blobs of {lv.min():.0f}-{lv.max():.0f} DN (most, {near.sum()}, at "
                     f"{lo}-{lo + 10} DN, radius {np.median(r[near]):.0f} px), radius {r.min():.0f}-{r.max():.0f} px, "
                     f"searched for a {cross} cross: {reason}")
    more = len(groups) - limit
    return "; ".join(parts) + (f"; and {more} other kinds" if more > 0 else "")


def _detect(image: np.ndarray, options: MarkerOptions, lo: float | None = None, hi: float | None = None,
            cross_ratio: float | None = None, seen: list | None = None, negative_of: float | None = None) -> list[dict]:
    """Find marker disks with a darker cross in a grey image.

    Uniform patches (local standard deviation at the noise level) are candidate quadrants of a
    disk. For each, the patches of the same grey level nearby are joined by a morphological
    closing that bridges the thin cross; the joined blob must be a filled ellipse that holds a
    dark cross whose two arms intersect near its centre.

    Parameters
    ----------
    image : (H, W) uint8 or uint16 ndarray
    lo, hi : float, optional
        Limits of the disk's grey level (DN).
    cross_ratio : float, optional
        Arm width over disk radius: the closing of that width is tried first.
    seen : list, optional
        Filled with the disk-like blobs rejected (``level``, ``radius_px``, ``reason``).
    negative_of : float, optional
        ``image`` is the negative ``negative_of - original``: the level tolerance follows the
        original level (shading scales it, noise does not).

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
    # Uniform: local scatter at the noise level of that grey level (3 sigma, at most
    # uniform_std_dn), so that at the dark end a black disk stays apart from a dark print.
    uniform = std < np.clip(3.0 * _noise_at(mean, std, negative_of), 1.5, options.uniform_std_dn)
    if lo is not None:
        uniform &= mean > lo
    if hi is not None:
        uniform &= mean < hi
    lab, n = ndimage.label(uniform)
    out: list[dict] = []
    if n == 0:
        return out
    objs = ndimage.find_objects(lab)
    min_quadrant = 0.1 * np.pi * options.min_radius_px**2
    done = np.zeros(n + 1, bool)
    sizes = np.bincount(lab.ravel(), minlength=n + 1)
    biggest = min(2 * options.max_radius_px, 0.5 * max(H, W))
    for i, sl in enumerate(objs, start=1):
        if done[i] or sizes[i] < min_quadrant:
            continue
        ext = max(sl[0].stop - sl[0].start, sl[1].stop - sl[1].start)
        if ext > biggest:
            continue  # the dark room or a large uniform region: no disk's quadrant
        m = lab[sl] == i
        level = float(np.median(img[sl][m]))
        # Same level: within the seed's own scatter (noise and the shading across it) or 3 % of
        # the disk's level in the image given, which keeps a disk apart from a print of a nearby
        # grey beside it at any level (a black disk at 4 DN beside a print at 11 DN).
        tol = max(3.0 * float(np.std(img[sl][m])), 2.0, 0.03 * (level if negative_of is None else negative_of - level))
        r0, r1 = max(0, sl[0].start - 2 * ext), min(H, sl[0].stop + 2 * ext)
        c0, c1 = max(0, sl[1].start - 2 * ext), min(W, sl[1].stop + 2 * ext)
        same = uniform[r0:r1, c0:c1] & (np.abs(img[r0:r1, c0:c1] - level) < tol)
        radii = tuple(options.close_radii_px)
        if cross_ratio is not None:
            # A quadrant spans about the disk's radius: bridge an arm of cross_ratio radii first.
            first = int(np.ceil(0.5 * cross_ratio * ext)) + 1
            radii = (first,) + tuple(r for r in radii if r != first)
        found, best_reason, best_b = None, None, None
        for rc in radii:
            res = _disk_from_seed(img, same, lab[r0:r1, c0:c1] == i, rc, (r0, c0), level, options)
            if res[0] is not None:
                found = res
                break
            if res[1] is not None and (best_reason is None or _REASONS.index(res[1]) > _REASONS.index(best_reason)):
                best_reason, best_b = res[1], res[2]
        if found is None:
            if seen is not None and best_reason is not None:
                seen.append({"level": level, "radius_px": float(best_b), "reason": best_reason})
            continue
        xy, b, rms, blob = found
        done[np.unique(lab[r0:r1, c0:c1][blob & (lab[r0:r1, c0:c1] > 0)])] = True
        out.append({"xy": xy, "radius_px": float(b), "level": level, "line_rms_px": rms})
    return out


def _noise_at(mean: np.ndarray, std: np.ndarray, negative_of: float | None, bins: int = 32) -> np.ndarray:
    """Per pixel, the image's noise (DN) at that pixel's grey level: per level bin, the 10th
    percentile of the local standard deviation (the flat patches of that level), interpolated."""
    top = float(mean.max()) if negative_of is None else negative_of
    edges = np.linspace(0.0, max(top, 1.0), bins + 1)
    idx = np.clip(np.searchsorted(edges, mean.ravel(), side="right") - 1, 0, bins - 1)
    order = np.argsort(idx, kind="stable")
    counts = np.bincount(idx, minlength=bins)
    sd = std.ravel()[order]
    noise = np.full(bins, np.nan)
    start = 0
    for b, c in enumerate(counts):
        if c >= 20:
            noise[b] = np.percentile(sd[start:start + c], 10)
        start += c
    ok = np.isfinite(noise)
    if not ok.any():
        return np.full(mean.shape, np.inf, np.float32)
    centres = 0.5 * (edges[1:] + edges[:-1])
    return np.interp(mean, centres[ok], noise[ok]).astype(np.float32)


# Why a disk-shaped blob was not taken as a marker, from the least to the most marker-like.
_REASONS = ("no gap through its centre", "no cross of enough contrast", "cross off centre or arms not straight",
            "uneven quadrants")


def _disk_from_seed(img, same, seed_mask, rc, origin, level, options):
    """Blob of same-level uniform pixels around a seed, closed with radius ``rc``; checked.

    Returns ``(xy, b, rms, blob)`` for a marker, else ``(None, reason, b)``: ``reason`` is one
    of ``_REASONS`` once the blob is a filled ellipse of the allowed size (``b`` its smaller
    semi-axis), None before.
    """
    st = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * rc + 1, 2 * rc + 1))
    closed = cv2.morphologyEx(same.astype(np.uint8), cv2.MORPH_CLOSE, st) > 0
    lab2, _ = ndimage.label(closed)
    seed = lab2[seed_mask & closed]
    if seed.size == 0:
        return None, None, None
    blob = lab2 == np.bincount(seed).argmax()
    r0, c0 = origin
    if blob[0, :].any() or blob[-1, :].any() or blob[:, 0].any() or blob[:, -1].any():
        return None, None, None  # runs beyond the search window (a large uniform region) or the image
    yy, xx = np.nonzero(blob)
    area = len(xx)
    if area < 10:
        return None, None, None
    xx = xx + c0 + 0.5
    yy = yy + r0 + 0.5
    cx, cy = xx.mean(), yy.mean()
    ev = np.linalg.eigvalsh(np.cov(np.stack([xx, yy])))
    if ev[0] <= 0:
        return None, None, None
    # A filled ellipse of semi-axes a, b has variances a^2/4, b^2/4.
    b, a = 2 * np.sqrt(ev[0]), 2 * np.sqrt(ev[1])
    if not (options.min_radius_px <= b and a <= options.max_radius_px):
        return None, None, None
    if area < options.fill_ratio * np.pi * a * b or area > 1.15 * np.pi * a * b or b < 0.3 * a:
        return None, None, None
    # The closing must have bridged a dark cross: the raw mask leaves a gap through the centre.
    if same[int(cy - r0 - 0.5), int(cx - c0 - 0.5)]:
        return None, _REASONS[0], b
    ref = refine_cross_center(img, np.array([cx, cy]), b, level, options)
    if ref is None:
        return None, _REASONS[1], b
    xy, rms, (u1, u2) = ref
    if np.hypot(xy[0] - cx, xy[1] - cy) > 0.3 * b or rms > options.max_line_rms_ratio * b:
        return None, _REASONS[2], b
    # The two arms cut the disk into four uniform sectors: each must hold its share of the
    # blob's raw (unclosed) pixels, which a corner of a blotchy print does not.
    sy, sx = np.nonzero(same & blob)
    v = np.stack([sx + c0 + 0.5 - xy[0], sy + r0 + 0.5 - xy[1]], 1)
    s1 = np.sign(v @ np.array([-u1[1], u1[0]]))
    s2 = np.sign(v @ np.array([-u2[1], u2[0]]))
    sectors = np.bincount(((s1 > 0) * 2 + (s2 > 0)).astype(int), minlength=4) / max(len(v), 1)
    if sectors.min() < 0.12:
        return None, _REASONS[3], b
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
                "or name the marker nearest to the first camera (gcp.nearest_first_camera in experiment.toml, "
                "or --marker-nearest-first-camera)"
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


def fit_coded_markers(
    points: dict[int, np.ndarray],
    layout_mm: dict[str, np.ndarray],
    *,
    camera_centers: np.ndarray | None = None,
    source: str = "experiment.toml",
) -> tuple[dict[str, int], Similarity, float]:
    """The similarity (Eq. 4) of coded markers, whose ids name the layout's keys.

    Parameters
    ----------
    points : dict
        Code id -> triangulated centre (3,), reconstruction frame.
    layout_mm : dict
        Marker key (the code id as a decimal string) -> world position (3,), mm.
    camera_centers : (M, 3) ndarray, optional
        Camera centres, reconstruction frame: the fit must put them above the markers.

    Returns
    -------
    assignment : dict
        Layout key -> code id.
    similarity : Similarity
    rms_mm : float

    Raises
    ------
    StageError
        Fewer than 3 of the layout's codes located, or the cameras below the markers.
    """
    pairs = {k: int(k) for k in layout_mm if str(k).isdigit() and int(k) in points}
    if len(pairs) < 3:
        others = sorted(set(points) - {int(k) for k in layout_mm if str(k).isdigit()})
        raise StageError(f"located {len(pairs)} of the {len(layout_mm)} coded markers of {source} "
                         f"({', '.join(sorted(layout_mm))}), need at least 3"
                         + (f"; codes seen that {source} does not list: {', '.join(map(str, others))}" if others else ""))
    keys = sorted(pairs)
    P = np.array([points[pairs[k]] for k in keys])
    W = np.array([layout_mm[k] for k in keys])
    S = umeyama(P, W)
    if camera_centers is not None and np.median(S.apply(camera_centers)[:, 2]) < W[:, 2].mean():
        raise StageError(f"the coded markers of {source} put the cameras below the markers "
                         "(world Z must point up, towards the cameras)")
    rms = float(np.sqrt(np.mean(np.sum((S.apply(P) - W) ** 2, axis=1))))
    return pairs, S, rms
