"""Per-point displacement uncertainty beyond the phase noise: filter bias and mesh error, and the drop rule.

The phase noise alone (:func:`espi3d.displacement.noise_model`) makes sigma optimistic where the
surface is steep or sharply curved (a stump's flanks, a grazing rim). Two further errors of each
camera's path-length change ``d_k`` are modelled, both from data a lab has:

* **Filter bias.** The phase stage smooths the complex phase change with a window of ``w`` px. Where
  the phase is curved within the window (dense, bending fringes across a steep feature) the smoothed
  phase is biased by about ``(w^2 - 1) / 24 * laplacian(phi)`` per pass. Filtering the stage's own
  (already filtered) unwrapped map once more with the same window measures that bias:
  ``b = box_w(phi) - phi`` (the linear part of the field removed where the window is cut by the mask,
  so that an edge is no curvature). Its local RMS over a small window is the term.
* **Mesh error.** A vertex off the true surface by ``h`` along its normal is seen by camera k at a
  pixel shifted by ``h * J_k n`` (``J_k``: the projection's Jacobian), where the phase differs by
  ``grad(phi_k) . J_k n * h``. ``h`` is not known; its scale is that of the dense cloud's scatter
  about the mesh's tangent plane within ``radius_mm`` (larger where the reconstruction is poorer),
  times a factor calibrated on the rig family.

Each term is a standard uncertainty of ``d_k`` (nm), independent between cameras, carried through the
vertex's Eq. (2) operator ``P``: ``var(u_i) += sum_k P_ik^2 (t_filter,k^2 + t_mesh,k^2)``.

Drop rule: a vertex-state whose sigma (length of the 3 components) exceeds ``drop_sigma_ratio`` times
the state's median over the shell, and whose filter-bias and mesh-error terms alone reach half that
median, is left without displacement (NaN) and counted as not measured: its expected error is more
than that multiple of the shell's typical error, partly from a bias that no averaging removes.
"""

from __future__ import annotations

import json

import cv2
import numpy as np

__all__ = [
    "filter_window_px",
    "filter_bias_rad",
    "phase_gradient",
    "normal_pixel_shift",
    "cloud_scatter_mm",
    "model_variance",
    "drop_mask",
    "refilter_noise_gain",
    "state_terms",
]


def filter_window_px(phase_file) -> tuple[int, int]:
    """The phase stage's filter window (px) and passes from a phase file's ``config_json`` ((1, 1): no filter).

    ``phase_file``: an open ``results/phase/<camera>.h5`` (h5py.File). WFF and Gaussian windows are
    taken as a box of the same side (the same support; a conservative bias scale).
    """
    try:
        cfg = json.loads(phase_file.attrs.get("config_json", "null"))
    except (TypeError, ValueError):
        cfg = None
    if not isinstance(cfg, dict) or cfg.get("filter", "box") == "none":
        return 1, 1  # a file that does not say how it was filtered: no bias term
    return max(int(cfg.get("window", 7) or 1), 1), max(int(cfg.get("passes", 1) or 1), 1)


def refilter_noise_gain(window: int, passes: int = 1) -> float:
    """Variance of ``box_w(n) - n`` over that of ``n``, for ``n`` white noise filtered by the stage's box.

    The re-filtered map's bias estimate (:func:`filter_bias_rad`) also holds this share of the map's
    residual noise variance; :func:`state_terms` removes it so that pure noise gives no bias term.
    """
    if window <= 1:
        return 0.0
    box = np.full((window, window), 1.0 / window**2)
    kf = np.ones((1, 1))
    for _ in range(max(int(passes), 1)):
        kf = _convolve_full(kf, box)
    kb = _convolve_full(kf, box)
    pad = (kb.shape[0] - kf.shape[0]) // 2
    kb[pad:pad + kf.shape[0], pad:pad + kf.shape[1]] -= kf
    return float(np.sum(kb**2) / np.sum(kf**2))


def _convolve_full(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Full 2-D convolution of two small kernels."""
    out = np.zeros((a.shape[0] + b.shape[0] - 1, a.shape[1] + b.shape[1] - 1))
    for i in range(b.shape[0]):
        for j in range(b.shape[1]):
            out[i:i + a.shape[0], j:j + a.shape[1]] += b[i, j] * a
    return out


def _box_mean(values: np.ndarray, weight: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean of ``values`` over the ``weight > 0`` pixels of each ``window`` box, and the box's weight sum."""
    k = (int(window), int(window))
    num = cv2.boxFilter(values * weight, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    den = cv2.boxFilter(weight, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.maximum(den, 1e-12), 0.0), den


def phase_gradient(phase_rad: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Phase gradient (rad/px) of an unwrapped map, and the map with its invalid pixels filled.

    Invalid pixels take the 3 x 3 mean of their valid neighbours (then 0), so that central
    differences at the mask's edge use one side only in effect. Returns ``(gx, gy, filled)``.
    """
    v = np.asarray(valid, dtype=bool)
    w = v.astype(np.float64)
    ph = np.where(v, np.asarray(phase_rad, dtype=np.float64), 0.0)
    mean3, _ = _box_mean(ph, w, 3)
    filled = np.where(v, ph, mean3)
    gy, gx = np.gradient(filled)
    return gx, gy, filled


def filter_bias_rad(phase_rad: np.ndarray, valid: np.ndarray, window: int, *, rms_window: int = 5) -> np.ndarray:
    """(H, W) local RMS of the phase filter's bias (rad), measured by filtering the map once more.

    Parameters
    ----------
    phase_rad : (H, W) ndarray
        The phase stage's unwrapped (filtered) phase change, rad.
    valid : (H, W) bool ndarray
    window : int
        The phase stage's filter window, px (1: no filter, bias 0).
    rms_window : int
        Side of the box over which the bias is averaged in quadrature (the bias is a smooth field;
        the noise of the estimate is not).

    Returns
    -------
    (H, W) ndarray, rad; 0 at invalid pixels.
    """
    v = np.asarray(valid, dtype=bool)
    if window <= 1 or not v.any():
        return np.zeros(v.shape)
    w = v.astype(np.float64)
    gx, gy, filled = phase_gradient(phase_rad, v)
    h, wd = v.shape
    yy, xx = np.mgrid[0:h, 0:wd].astype(np.float64)
    mean, _ = _box_mean(filled, w, window)
    # where the mask cuts the window its centroid is off the pixel: a linear field then shifts the
    # mean by grad . offset, which is no bias of the stage's (symmetric) filter
    cx, _ = _box_mean(xx, w, window)
    cy, _ = _box_mean(yy, w, window)
    b = np.where(v, mean - filled - gx * (cx - xx) - gy * (cy - yy), 0.0)
    ms, _ = _box_mean(b * b, w, rms_window)
    return np.where(v, np.sqrt(np.maximum(ms, 0.0)), 0.0)  # running box sums can round below 0


def normal_pixel_shift(cameras, vertices: np.ndarray, normals: np.ndarray, step_mm: float = 1e-3) -> np.ndarray:
    """(K, N, 2) pixel shift per mm of vertex offset along its normal, ``J_k n`` (px/mm), per camera."""
    V = np.asarray(vertices, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    out = np.empty((len(cameras), len(V), 2))
    for k, cam in enumerate(cameras):
        a, _ = cam.project(V)
        b, _ = cam.project(V + step_mm * n)
        out[k] = (b - a) / step_mm
    return out


def cloud_scatter_mm(vertices: np.ndarray, normals: np.ndarray, cloud_mm: np.ndarray, radius_mm: float,
                     *, min_points: int = 3) -> np.ndarray:
    """(N,) RMS distance (mm) of the dense cloud's points within ``radius_mm`` of each vertex from its tangent plane.

    Vertices with fewer than ``min_points`` cloud points near them get the median of the others
    (the mesh there rests on Poisson's interpolation, not on fewer errors).
    """
    from scipy.spatial import cKDTree

    V = np.asarray(vertices, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    out = np.full(len(V), np.nan)
    cloud = np.asarray(cloud_mm, dtype=np.float64)
    if len(cloud) >= min_points and len(V):
        tree = cKDTree(cloud)
        for i, idx in enumerate(tree.query_ball_point(V, radius_mm)):
            if len(idx) >= min_points:
                z = (cloud[idx] - V[i]) @ n[i]
                out[i] = np.sqrt(np.mean(z * z))
    ok = np.isfinite(out)
    out[~ok] = np.median(out[ok]) if ok.any() else 0.0
    return out


def model_variance(P: np.ndarray, term_nm: np.ndarray) -> np.ndarray:
    """(N, 3) variance of u (nm^2) from independent per-camera terms ``term_nm`` (K, N) through ``P`` (N, 3, K)."""
    t = np.nan_to_num(np.asarray(term_nm, dtype=np.float64).T)  # (N, K)
    return np.einsum("nik,nk->ni", np.asarray(P) ** 2, t * t)


def drop_mask(sigma_nm: np.ndarray, ratio: float, within: np.ndarray | None = None,
              model_var: np.ndarray | None = None, bias_ratio: float = 0.5) -> np.ndarray:
    """(N,) bool: vertices whose sigma length exceeds ``ratio`` x the median over the measured ones.

    Parameters
    ----------
    sigma_nm : (N, 3) ndarray
        Total sigma, NaN where not measured.
    ratio : float
        ``<= 0`` drops nothing.
    within : (N,) bool ndarray, optional
        Vertices the median is taken over (the shell).
    model_var : (N, 3) ndarray, optional
        The filter-bias and mesh-error share of ``sigma_nm**2``: only vertices where its length is
        at least ``bias_ratio`` x the median are dropped (a vertex whose sigma is large from noise
        alone, a 3-tuple at a grazing angle, is noisier but not biased: its sigma says so).
    """
    sg = np.asarray(sigma_nm, dtype=np.float64)
    s = np.linalg.norm(sg, axis=1)
    ok = np.isfinite(s)
    ref = ok if within is None else ok & within
    if ratio <= 0 or not ref.any():
        return np.zeros(len(s), bool)
    med = float(np.median(s[ref]))
    with np.errstate(invalid="ignore"):
        drop = ok & (s > ratio * med)
        if model_var is not None:
            drop &= np.sqrt(np.sum(np.asarray(model_var, dtype=np.float64), axis=1)) >= bias_ratio * med
    return drop


def state_terms(maps, plans, matched: np.ndarray, windows, shift_px_per_mm: np.ndarray, sigma_h_mm: np.ndarray,
                to_nm: float, *, noise_nm: np.ndarray | None = None,
                filter_factor: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Per camera and vertex, the filter-bias and mesh-error terms (nm) of one state.

    Parameters
    ----------
    maps : list of (phase (H, W), valid (H, W))
        Each camera's unwrapped phase change of the state (rad) and its validity.
    plans : list of SamplingPlan
        The matching's sampling plans (:class:`espi3d.matching.Matching`).
    matched : (K, N) bool ndarray
    windows : list of (window, passes)
        Each camera's phase filter (:func:`filter_window_px`).
    shift_px_per_mm : (K, N, 2) ndarray
        :func:`normal_pixel_shift`.
    sigma_h_mm : (N,) ndarray
        Standard uncertainty of each vertex's position along its normal, mm.
    to_nm : float
        rad -> nm of path length (``lambda / (2 pi phase_sign)``).
    noise_nm : (K,) ndarray, optional
        Each camera's path-length noise of the state (nm): its share in the re-filtered estimate
        (:func:`refilter_noise_gain`) is removed, so that noise is not counted twice.
    filter_factor : float
        Factor on the measured filter bias.

    Returns
    -------
    filter_nm, mesh_nm : (K, N) ndarray
        0 where the camera is not matched or its pixel is invalid.
    """
    from .matching import sample_map_scaled

    k_n, n = matched.shape
    filt = np.zeros((k_n, n))
    mesh = np.zeros((k_n, n))
    tmp = np.empty(n)
    scale = abs(float(to_nm))
    for k, ((ph, valid), plan, (window, passes)) in enumerate(zip(maps, plans, windows)):
        v = np.asarray(valid, dtype=bool) & np.isfinite(ph)
        vm = v.astype(np.uint8)
        b = filter_bias_rad(ph, v, window) * passes
        sample_map_scaled(b.astype(np.float32), plan, vm, matched[k], scale * filter_factor, tmp, jump_rad=None)
        b2 = np.nan_to_num(tmp) ** 2
        if noise_nm is not None and np.isfinite(noise_nm[k]):
            b2 = np.maximum(b2 - refilter_noise_gain(window, passes) * (float(noise_nm[k]) * filter_factor) ** 2, 0.0)
        filt[k] = np.sqrt(b2)
        gx, gy, _ = phase_gradient(ph, v)
        sample_map_scaled(gx.astype(np.float32), plan, vm, matched[k], 1.0, tmp, jump_rad=None)
        g = np.nan_to_num(tmp) * shift_px_per_mm[k, :, 0]
        sample_map_scaled(gy.astype(np.float32), plan, vm, matched[k], 1.0, tmp, jump_rad=None)
        g += np.nan_to_num(tmp) * shift_px_per_mm[k, :, 1]
        mesh[k] = np.abs(g) * scale * np.asarray(sigma_h_mm)
    return filt, mesh
