"""Sensitivity vectors of Eq. (2): how a displacement changes each camera's phase.

For a surface point ``P`` displaced by ``u`` (nm, world frame), camera ``k`` sees the phase change

    delta_phi_k = phase_sign * (2 pi / lambda) * e_k . u,        e_k = o_k - i            (*)

with ``i`` the unit propagation direction of the object (illumination) beam at ``P`` (from the
source to ``P``; constant for a collimated beam) and ``o_k`` the unit direction from ``P`` to the
centre of camera ``k``: the optical path source -> P -> camera shortens by ``e_k . u`` when ``P``
moves by ``u``. ``|e_k| = 2 cos(theta_k / 2)`` for an angle ``theta_k`` between illumination and
view. ``phase_sign`` is the experiment's declared convention (docs/experiment-format.md).

Stacking (*) for the cameras that see ``P`` gives ``d = E u`` with ``d_k = delta_phi_k * lambda /
(2 pi phase_sign)`` (nm) and ``E`` the (K, 3) matrix of rows ``e_k``. The paper's Eq. (2),
``u = lambda / (2 pi) * sum_k S_k delta_phi_k``, is its solution: the ``S_k`` are the columns of
the inverse ``E^-1`` (3 cameras) or of the pseudo-inverse ``(E^T W E)^-1 E^T W`` (4 cameras,
weighted least squares); :mod:`espi3d.displacement` computes them per vertex. When
``experiment.toml`` gives a calibrated ``sensitivity`` for a camera (the paper's static
calibration, Bruno et al. 2018), that vector replaces the geometric ``e_k`` at every point.
"""

from __future__ import annotations

import numpy as np

__all__ = ["sensitivity_vectors"]


def sensitivity_vectors(
    points_mm: np.ndarray,
    camera_centers_mm: np.ndarray,
    illumination: np.ndarray,
    calibrated: list[np.ndarray | None] | None = None,
) -> np.ndarray:
    """Sensitivity vectors ``e_k = o_k - i`` for every camera and point.

    Parameters
    ----------
    points_mm : (N, 3) ndarray
        Surface points, world frame, mm.
    camera_centers_mm : (K, 3) ndarray
        Camera centres, world frame, mm.
    illumination : (3,) or (N, 3) ndarray
        Unit propagation direction of the object beam (one for a collimated beam, or one per
        point, e.g. from ``Experiment.illumination_at``).
    calibrated : list of (3,) ndarray or None, optional
        Per camera, a calibrated sensitivity vector that replaces the geometric one, or None.

    Returns
    -------
    (K, N, 3) ndarray
        Unitless sensitivity vectors, world frame.

    Examples
    --------
    >>> e = sensitivity_vectors(np.zeros((1, 3)), np.array([[0.0, 0.0, 100.0]]), np.array([0.0, 0.0, -1.0]))
    >>> e[0, 0].tolist()   # camera straight above a beam coming straight down: pure out-of-plane
    [0.0, 0.0, 2.0]
    """
    p = np.asarray(points_mm, dtype=np.float64)
    c = np.asarray(camera_centers_mm, dtype=np.float64).reshape(-1, 3)
    i = np.asarray(illumination, dtype=np.float64)
    i = np.broadcast_to(i / np.linalg.norm(i, axis=-1, keepdims=True), p.shape)
    o = c[:, None, :] - p[None, :, :]
    o /= np.linalg.norm(o, axis=-1, keepdims=True)
    e = o - i[None]
    if calibrated is not None:
        if len(calibrated) != len(c):
            raise ValueError(f"calibrated has {len(calibrated)} entries for {len(c)} cameras")
        for k, s in enumerate(calibrated):
            if s is not None:
                e[k] = np.asarray(s, dtype=np.float64).reshape(3)
    return e
