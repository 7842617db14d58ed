"""Surface strain of a triangulated shell under a displacement field (pure; arrays in, arrays out).

Two routes to the in-plane deformation of a surface, both ending in the same kinematics
(:func:`strain_from_gradient`):

* **per triangle** (:func:`triangle_deformation`, after MultiDIC's ``triSurfaceDeformation``):
  the deformation gradient of each flat triangle from its edge vectors and normal. Exact for a
  piecewise-linear field, but on a mesh of 0.02 mm edges and nanometre displacements a single
  triangle's strain is dominated by the phase noise (3 nm over 0.02 mm is 1.5e-4, as large as
  the strain itself);
* **over a gauge** (:func:`build_gauge_operator`, :func:`gauge_strain`): a weighted
  least-squares fit of the displacement gradient over the points within ``gauge_mm`` of each
  vertex in its tangent plane. The fit depends only on the geometry, so it is one sparse linear
  operator, built once and applied to every state; the per-point sigma is propagated through
  the same operator.

The gauge fit (per vertex ``i``; its tangent plane ``e1, e2``, normal ``n`` is the weighted
least-squares plane of the gauge's points, since a mesh's vertex normal is off by degrees and
would tilt the tangent coordinates): for each neighbour
``j`` with offset ``d = x_j - x_i``, tangent coordinates ``a = (d.e1, d.e2)`` and height
``h = d.n``, the displacement is modelled as ``u_j = u0 + G a + g h`` (three components each), by
least squares with the biweight kernel ``w = (1 - rho^2 / r^2)^2`` (``rho = |a|``). ``G = [du/da1,
du/da2]`` (3x2) is the surface displacement gradient. The height term makes the fit exact for
any affine field of 3D space on a curved surface (rigid rotations in particular give exactly
zero strain); on a symmetric gauge it is orthogonal to ``a`` and costs ``G`` no precision.

Kinematics, with ``B = [e1 e2]`` (3x2) the reference tangent basis and ``F = B + G`` the in-plane
deformation gradient (3x2, tangent plane -> 3D):

* right Cauchy-Green ``C = F^T F`` (2x2), Green-Lagrange ``E = (C - I)/2 = (B^T G + G^T B +
  G^T G)/2`` (computed in that form: no cancellation at strains of 1e-5);
* Euler-Almansi ``e = F^-T E F^-1``, expressed in the deformed tangent basis ``Q`` of
  ``F = Q R`` (QR decomposition);
* principal values ``E1 >= E2`` of ``E`` and the 3D unit direction of ``E1`` in the tangent
  plane (the direction of ``E2`` is ``n x d1``); area change ``J = sqrt(det C)``; maximum
  shear ``(E1 - E2)/2``; von Mises equivalent strain of a membrane of incompressible material
  (``E3 = -(E1 + E2)``): ``(2/sqrt 3) sqrt(E1^2 + E1 E2 + E2^2)``.

Units: positions mm, displacements nm, strains dimensionless (nm/mm = 1e-6).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "tangent_basis",
    "strain_from_gradient",
    "principal_2x2",
    "triangle_deformation",
    "GaugeOperator",
    "build_gauge_operator",
    "GaugeSupport",
    "gauge_support",
    "gauge_gradient",
    "gauge_strain",
    "gauge_strain_states",
    "select_gauge",
    "correlation_factor",
    "residual_correlation_length",
    "smoothing_bias_variance",
    "add_smoothing_bias",
    "half_gauge_support",
    "remove_rigid_body",
    "strain_from_components",
    "tensor_from_basis",
    "tensor_to_basis",
    "NM_PER_MM",
]

NM_PER_MM = 1e6
"""Nanometres per millimetre: a gradient in nm/mm divided by this is dimensionless."""


def tangent_basis(normals: np.ndarray) -> np.ndarray:
    """Orthonormal tangent basis ``e1, e2`` of each normal, with ``e1 x e2 = n``.

    ``e1`` is the world X axis projected on the tangent plane (the Y axis where the normal is
    within 45 deg of X), so that neighbouring vertices get nearly the same basis.

    Parameters
    ----------
    normals : (N, 3) ndarray
        Surface normals (need not be unit length).

    Returns
    -------
    basis : (N, 2, 3) ndarray
        ``basis[:, 0]`` = e1, ``basis[:, 1]`` = e2, unit vectors in the world frame.
    """
    n = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    ref = np.where(np.abs(n[:, :1]) < math.sqrt(0.5), np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    e1 = ref - np.sum(ref * n, axis=1, keepdims=True) * n
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(n, e1)
    return np.stack([e1, e2], axis=1)


def principal_2x2(E11, E22, E12):
    """Principal values and angle of symmetric 2x2 tensors.

    Returns
    -------
    E1, E2 : ndarray
        Largest and smallest eigenvalue (``E1 >= E2``).
    theta : ndarray
        Angle (rad) of the ``E1`` eigenvector from ``e1`` towards ``e2``, in (-pi/2, pi/2].
    """
    m = 0.5 * (E11 + E22)
    d = 0.5 * (E11 - E22)
    R = np.hypot(d, E12)
    return m + R, m - R, 0.5 * np.arctan2(E12, d)


def _equivalent(E1, E2):
    """Von Mises equivalent strain of an incompressible membrane (E3 = -(E1 + E2))."""
    return (2.0 / math.sqrt(3.0)) * np.sqrt(np.maximum(E1 * E1 + E1 * E2 + E2 * E2, 0.0))


def strain_from_gradient(G: np.ndarray, basis: np.ndarray, *, almansi: bool = False) -> dict:
    """Kinematics of the in-plane displacement gradient (see the module docstring).

    Parameters
    ----------
    G : (..., 3, 2) ndarray
        Dimensionless displacement gradient ``[du/da1, du/da2]`` in the tangent basis.
    basis : (..., 2, 3) ndarray
        Reference tangent basis ``e1, e2`` (broadcast against ``G``'s leading axes).
    almansi : bool, optional
        Also return the Euler-Almansi tensor, the deformed basis and ``F``/``C``.

    Returns
    -------
    dict
        ``E`` (..., 3): E11, E22, E12; ``principal`` (..., 2): E1 >= E2; ``direction_max`` (..., 3):
        unit 3D direction of E1; ``theta`` (...): its angle from e1 (rad); ``J`` (...): area ratio;
        ``area_change`` = J - 1; ``max_shear`` = (E1 - E2)/2; ``equivalent``. With ``almansi``:
        ``F`` (..., 3, 2), ``C`` (..., 2, 2), ``e`` (..., 3): e11, e22, e12 in ``basis_deformed``
        (..., 2, 3), and ``principal_almansi`` (..., 2).
    """
    G = np.asarray(G, dtype=np.float64)
    B = np.swapaxes(np.asarray(basis, dtype=np.float64), -1, -2)  # (..., 3, 2)
    BtG = np.einsum("...ck,...cl->...kl", B, G)
    GtG = np.einsum("...ck,...cl->...kl", G, G)
    Em = 0.5 * (BtG + np.swapaxes(BtG, -1, -2) + GtG)
    E11, E22, E12 = Em[..., 0, 0], Em[..., 1, 1], Em[..., 0, 1]
    E1, E2, theta = principal_2x2(E11, E22, E12)
    c, s = np.cos(theta), np.sin(theta)
    dmax = c[..., None] * B[..., :, 0] + s[..., None] * B[..., :, 1]
    # det C = (1 + 2 E11)(1 + 2 E22) - 4 E12^2, expanded so that small strains keep their digits
    detC_m1 = 2.0 * (E11 + E22) + 4.0 * (E11 * E22 - E12 * E12)
    J = np.sqrt(np.maximum(1.0 + detC_m1, 0.0))
    out = {
        "E": np.stack([E11, E22, E12], axis=-1),
        "principal": np.stack([E1, E2], axis=-1),
        "direction_max": dmax,
        "theta": theta,
        "J": J,
        "area_change": detC_m1 / (1.0 + J),  # J - 1 without cancellation
        "max_shear": 0.5 * (E1 - E2),
        "equivalent": _equivalent(E1, E2),
    }
    if almansi:
        F = B + G
        C = np.einsum("...ck,...cl->...kl", F, F)
        Q, R = np.linalg.qr(F)
        Rinv = np.linalg.inv(R)
        e = np.einsum("...ki,...kl,...lj->...ij", Rinv, Em, Rinv)
        out.update(
            F=F, C=C,
            e=np.stack([e[..., 0, 0], e[..., 1, 1], e[..., 0, 1]], axis=-1),
            basis_deformed=np.swapaxes(Q, -1, -2),
            # principal stretches squared are 1 + 2 E_i: e_i = E_i / (1 + 2 E_i)
            principal_almansi=np.stack([E1 / (1.0 + 2.0 * E1), E2 / (1.0 + 2.0 * E2)], axis=-1),
        )
    return out


def tensor_to_basis(T3: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Components (11, 22, 12) of 3D tangent tensors (..., 3, 3) in a 2D basis (..., 2, 3).

    With :func:`tensor_from_basis`, moves a strain from one tangent basis to another (the
    other's plane may be tilted: the tensor is projected on it).
    """
    M = np.einsum("...ki,...ij,...lj->...kl", basis, T3, basis)
    return np.stack([M[..., 0, 0], M[..., 1, 1], 0.5 * (M[..., 0, 1] + M[..., 1, 0])], axis=-1)


def tensor_from_basis(E: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """3D tensors (..., 3, 3) ``B E B^T`` of 2D components (..., 3) in a basis (..., 2, 3)."""
    M = np.stack([np.stack([E[..., 0], E[..., 2]], -1), np.stack([E[..., 2], E[..., 1]], -1)], -2)
    return np.einsum("...ki,...kl,...lj->...ij", basis, M, basis)


def strain_from_components(E: np.ndarray, basis: np.ndarray) -> dict:
    """Principal values, direction and derived scalars of Green-Lagrange components E (..., 3) in a basis.

    Returns :func:`strain_from_gradient`'s keys (without the Almansi ones).
    """
    E11, E22, E12 = E[..., 0], E[..., 1], E[..., 2]
    E1, E2, theta = principal_2x2(E11, E22, E12)
    dmax = np.cos(theta)[..., None] * basis[..., 0, :] + np.sin(theta)[..., None] * basis[..., 1, :]
    detC_m1 = 2.0 * (E11 + E22) + 4.0 * (E11 * E22 - E12 * E12)
    J = np.sqrt(np.maximum(1.0 + detC_m1, 0.0))
    return {
        "E": E, "principal": np.stack([E1, E2], -1), "direction_max": dmax, "theta": theta,
        "J": J, "area_change": detC_m1 / (1.0 + J), "max_shear": 0.5 * (E1 - E2),
        "equivalent": _equivalent(E1, E2),
    }


def triangle_deformation(points_mm: np.ndarray, faces: np.ndarray, u_nm: np.ndarray,
                         *, normals: np.ndarray | None = None) -> dict:
    """Per-triangle deformation of a surface mesh (MultiDIC's ``triSurfaceDeformation``).

    Each triangle's basis is ``e1`` along its first edge and ``e2 = n x e1``; its displacement
    gradient is ``G = [u1 - u0, u2 - u0] D^-1`` with ``D`` the reference edges in that basis.
    Vertex values average the triangles' 3D tangent tensors ``B E B^T`` weighted by area and
    take their components in the vertex basis (:func:`tangent_basis` of ``normals``, or of the
    area-weighted triangle normals).

    Parameters
    ----------
    points_mm : (N, 3) ndarray
        Reference vertex positions, mm.
    faces : (M, 3) int ndarray
        Triangles.
    u_nm : (N, 3) or (S, N, 3) ndarray
        Displacement per vertex (and state), nm.
    normals : (N, 3) ndarray, optional
        Vertex normals for the vertex basis.

    Returns
    -------
    dict
        ``triangle``: :func:`strain_from_gradient` per triangle with ``almansi=True`` (arrays
        (M, ...) or (S, M, ...)) plus ``basis`` (M, 2, 3) and ``area_mm2`` (M,); ``vertex``:
        ``E``, ``principal``, ``direction_max``, ``J``, ``area_change``, ``max_shear``,
        ``equivalent`` per vertex (area-weighted) plus ``basis`` (N, 2, 3). NaN where a
        displacement is NaN.
    """
    P = np.asarray(points_mm, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    u = np.asarray(u_nm, dtype=np.float64) / NM_PER_MM
    d1 = P[f[:, 1]] - P[f[:, 0]]
    d2 = P[f[:, 2]] - P[f[:, 0]]
    cr = np.cross(d1, d2)
    dbl = np.linalg.norm(cr, axis=1)
    area = 0.5 * dbl
    nt = cr / np.maximum(dbl, 1e-300)[:, None]
    e1 = d1 / np.maximum(np.linalg.norm(d1, axis=1), 1e-300)[:, None]
    e2 = np.cross(nt, e1)
    bt = np.stack([e1, e2], axis=1)  # (M, 2, 3)
    D = np.empty((len(f), 2, 2))
    D[:, 0, 0] = np.sum(d1 * e1, axis=1)
    D[:, 1, 0] = 0.0
    D[:, 0, 1] = np.sum(d2 * e1, axis=1)
    D[:, 1, 1] = np.sum(d2 * e2, axis=1)
    Dinv = np.linalg.inv(D)
    du = np.stack([u[..., f[:, 1], :] - u[..., f[:, 0], :], u[..., f[:, 2], :] - u[..., f[:, 0], :]], axis=-1)
    G = du @ Dinv  # (..., M, 3, 2)
    tri = strain_from_gradient(G, bt, almansi=True)
    tri["basis"] = bt
    tri["area_mm2"] = area

    if normals is None:
        vn = np.zeros_like(P)
        for j in range(3):
            np.add.at(vn, f[:, j], cr)
    else:
        vn = np.asarray(normals, dtype=np.float64)
    bv = tangent_basis(vn)
    from scipy.sparse import csr_matrix

    T = tensor_from_basis(tri["E"], bt)  # (..., M, 3, 3)
    lead = T.shape[:-3]
    Tm = np.moveaxis(T, -3, 0).reshape(len(f), -1)
    # vertex <- adjacent triangles, weighted by area; a NaN triangle makes its vertices NaN
    A = csr_matrix((np.repeat(area, 3), (f.ravel(), np.repeat(np.arange(len(f)), 3))), shape=(len(P), len(f)))
    wsum = np.asarray(A.sum(axis=1)).ravel()
    with np.errstate(invalid="ignore", divide="ignore"):
        Tv = (A @ Tm) / wsum[:, None]
    Tv = np.moveaxis(Tv.reshape((len(P),) + lead + (3, 3)), 0, -3)
    vert = strain_from_components(tensor_to_basis(Tv, bv), bv)
    vert["basis"] = bv
    return {"triangle": tri, "vertex": vert}


@dataclass(frozen=True)
class GaugeOperator:
    """The gauge least-squares fit of every vertex as a sparse linear operator (geometry only).

    Row ``i`` of ``L1`` (``L2``) gives ``du/da1`` (``du/da2``) at vertex ``i`` in nm/mm as a
    weighted sum of the displacements of the support points ``support`` (indices into the
    vertices): ``G[:, :, k] = L_k @ u[support]``. Rows of vertices without a valid fit are empty.
    """

    L1: object
    """(N, P) scipy.sparse CSR matrix, 1/mm: d/da1 of the fit at each vertex."""
    L2: object
    """(N, P) scipy.sparse CSR matrix, 1/mm: d/da2 of the fit at each vertex."""
    P11: object
    """(N, P) CSR, ``L1 * L1`` elementwise (variance propagation), 1/mm^2."""
    P22: object
    """(N, P) CSR, ``L2 * L2`` elementwise, 1/mm^2."""
    P12: object
    """(N, P) CSR, ``L1 * L2`` elementwise, 1/mm^2."""
    support: np.ndarray
    """(P,) int: the vertices whose displacements the fits use."""
    basis: np.ndarray
    """(N, 2, 3) float: tangent basis e1, e2 of every vertex; e1 x e2 = the normal of the gauge's
    fitted plane (``fit_normal``; the vertex normal where there is no fit)."""
    valid: np.ndarray
    """(N,) bool: the vertex has a gauge fit."""
    n_gauge: np.ndarray
    """(N,) int: support points in the vertex's gauge (0 without a fit)."""
    gauge_mm: float
    """Gauge radius in the tangent plane, mm (the largest, with per-vertex radii)."""
    support_spacing_mm: float
    """Voxel size of the support subsample, mm (0: every vertex is a support point; the finest
    with per-vertex radii)."""
    truncated: int
    """Vertices whose gauge held more support points than the query kept (their gauge is the nearest ones)."""
    radius_mm: np.ndarray | None = None
    """(N,) float: each vertex's gauge radius, mm (NaN without a fit)."""
    variance_factor: np.ndarray | None = None
    """(N,) float >= 0: factor on the propagated strain variance for spatially correlated
    displacement errors (:func:`correlation_factor`); None: errors taken as independent."""


def _dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot products over a last axis of length 3 (broadcast), without a batched matmul."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _gram(X: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(B, m, m) weighted Gram matrices ``sum_k w X_ki X_kj`` of (B, k, m) rows.

    The sums are NumPy's pairwise sums of ``(X_ki w_k) X_kj`` over ``k`` (``np.sum(..., axis=1)``),
    bit for bit, without the (B, k) temporaries.
    """
    X = np.ascontiguousarray(X, dtype=np.float64)
    w = np.ascontiguousarray(np.broadcast_to(w, X.shape[:2]), dtype=np.float64)
    G = np.empty(X.shape[:1] + (X.shape[-1],) * 2)
    if X.shape[1] == 0:
        G[...] = 0.0
        return G
    _gram_rows(X, w, G, np.empty((max(len(X), 1), X.shape[1])))
    return G


def _pairwise_block(a, lo, n):  # pragma: no cover - numba
    """NumPy's pairwise sum of ``a[lo:lo + n]`` for ``n <= 128`` (8 accumulators from 8 values on)."""
    if n < 8:
        res = -0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    while i < n - n % 8:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


def _pairwise(a, lo, n):  # pragma: no cover - numba
    """NumPy's pairwise sum of ``a[lo:lo + n]``: blocks of at most 128 values, halves (rounded to 8)
    above, added as NumPy's recursion adds them (evaluated with a stack: no recursion, which
    Numba's cache does not keep)."""
    if n <= 128:
        return _pairwise_block(a, lo, n)
    todo_lo = np.empty(128, np.int64)
    todo_n = np.empty(128, np.int64)  # -1: add the last two sums
    vals = np.empty(128)
    top = 0
    nv = 0
    todo_lo[0] = lo
    todo_n[0] = n
    top = 1
    while top > 0:
        top -= 1
        t_lo = todo_lo[top]
        t_n = todo_n[top]
        if t_n < 0:
            vals[nv - 2] = vals[nv - 2] + vals[nv - 1]
            nv -= 1
        elif t_n <= 128:
            vals[nv] = _pairwise_block(a, t_lo, t_n)
            nv += 1
        else:
            n2 = t_n // 2
            n2 -= n2 % 8
            todo_n[top] = -1
            todo_lo[top + 1] = t_lo + n2
            todo_n[top + 1] = t_n - n2
            todo_lo[top + 2] = t_lo
            todo_n[top + 2] = n2
            top += 3
    return vals[0]


def _gram_rows_py(X, w, G, buf):  # pragma: no cover - numba
    """The body of :func:`_gram`: each row's products into ``buf`` (one per row), then summed."""
    nb, k, m = X.shape
    for b in prange(nb):
        a = buf[b]
        for i in range(m):
            for j in range(i, m):
                for q in range(k):
                    a[q] = X[b, q, i] * w[b, q] * X[b, q, j]
                v = _pairwise(a, 0, k)
                G[b, i, j] = v
                G[b, j, i] = v


def _subsample(points: np.ndarray, idx: np.ndarray, spacing: float) -> np.ndarray:
    """One index per occupied voxel of size ``spacing`` (the first in ``idx`` order)."""
    if spacing <= 0:
        return idx
    key = np.floor(points[idx] / spacing).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    return idx[np.sort(first)]


@dataclass(frozen=True)
class GaugeSupport:
    """The support points of every gauge radius, chosen from all the centres (see :func:`gauge_support`).

    Blocks of rows of one operator (``build_gauge_operator(..., rows=...)``) share it, so that
    every block fits exactly the rows the whole operator would.
    """

    levels: np.ndarray
    """(L,) float: the distinct gauge radii, mm, ascending."""
    supports: tuple
    """L (P_l,) int arrays: the support subsample of each radius (vertex indices, ascending)."""
    spacings: tuple
    """L floats: the voxel size of each subsample, mm (0: not thinned)."""
    support: np.ndarray
    """(P,) int: the union of the subsamples, ascending (the operator's columns)."""


def _radius_and_centres(points_mm, gauge_mm, centre_mask):
    N = len(points_mm)
    radius = np.broadcast_to(np.asarray(gauge_mm, dtype=np.float64), (N,))
    if not np.all(radius > 0):
        raise ValueError(f"gauge_mm must be > 0, got {np.min(radius)}")
    cen = np.flatnonzero(np.ones(N, bool) if centre_mask is None else np.asarray(centre_mask, bool))
    return radius, cen


def gauge_support(points_mm: np.ndarray, gauge_mm, *, support_mask: np.ndarray | None = None,
                  centre_mask: np.ndarray | None = None, target_points: int = 64, workers: int = 1) -> GaugeSupport:
    """The support subsample of a gauge operator (the first step of :func:`build_gauge_operator`).

    Parameters are those of :func:`build_gauge_operator`.

    Returns
    -------
    GaugeSupport
    """
    P = np.asarray(points_mm, dtype=np.float64)
    radius, cen = _radius_and_centres(P, gauge_mm, centre_mask)
    sup_all = np.flatnonzero(np.ones(len(P), bool) if support_mask is None else np.asarray(support_mask, bool))
    levels = np.unique(radius[cen]) if len(cen) else np.atleast_1d(np.max(np.asarray(gauge_mm, np.float64)))
    supports, spacings = [], []
    for r in levels:
        spacing, support = _support_subsample(P, sup_all, cen[radius[cen] == r], float(r), target_points, workers)
        supports.append(support)
        spacings.append(spacing)
    union = supports[0] if len(supports) == 1 else np.unique(np.concatenate(supports))
    return GaugeSupport(levels=levels, supports=tuple(supports), spacings=tuple(spacings), support=union)


def build_gauge_operator(
    points_mm: np.ndarray,
    normals: np.ndarray,
    gauge_mm,
    *,
    support_mask: np.ndarray | None = None,
    centre_mask: np.ndarray | None = None,
    target_points: int = 64,
    min_points: int = 10,
    max_normal_angle_deg: float = 20.0,
    min_isotropy: float = 0.1,
    height_term: bool = True,
    fit_normal: bool = True,
    plane_fraction: float = 1.0,
    point_weights: np.ndarray | None = None,
    block: int = 8192,
    workers: int = 1,
    rows: slice | None = None,
    plan: GaugeSupport | None = None,
) -> GaugeOperator:
    """Build the gauge least-squares operator of a surface (see the module docstring).

    Parameters
    ----------
    points_mm : (N, 3) ndarray
        Vertex positions, mm.
    normals : (N, 3) ndarray
        Vertex normals (outward; need not be unit).
    gauge_mm : float or (N,) ndarray
        Gauge radius in the tangent plane, mm; per vertex (a few distinct values, e.g. from
        :func:`select_gauge`) for an adaptive gauge: each radius gets its own support subsample,
        so every gauge holds about ``target_points`` support points.
    support_mask : (N,) bool ndarray, optional
        Vertices whose displacement may enter a fit (measured in every state). Default all.
    centre_mask : (N,) bool ndarray, optional
        Vertices that get a fit. Default: all.
    target_points : int, optional
        About this many support points per gauge: a mesh denser than that is subsampled (one
        vertex per voxel) before fitting. The phase noise of neighbouring vertices is
        correlated over the phase filter's window anyway, so the dropped vertices add little
        information, and the operator stays ``N x target_points`` at any mesh density.
    min_points : int, optional
        Fewer support points in the gauge: no fit (NaN).
    max_normal_angle_deg : float, optional
        Neighbours whose normal differs more from the centre's are left out (the other side of
        a crease, the wall of the optic-nerve stump seen from the sclera).
    min_isotropy : float, optional
        Smallest allowed ratio of the two principal second moments of the gauge's tangent
        coordinates: a gauge that is a strip (a thin covered band) does not fix both derivatives.
    height_term : bool, optional
        Fit the height term ``g h`` (exact for affine fields on curved surfaces).
    fit_normal : bool, optional
        Take each gauge's tangent plane from a weighted plane fit of its points (the basis
        returned in the operator) instead of the given vertex normal.
    plane_fraction : float, optional
        Radius of that plane fit in gauge radii: smaller keeps the plane local, so that a gauge
        next to a crease (the optic-nerve stump's base) takes the plane of its own side.
    point_weights : (N,) ndarray, optional
        Weight of each vertex in the fits, multiplying the kernel: ``1 / sigma^2`` of its
        displacement makes the fit the best linear unbiased one for independent errors (the
        noise grows where fewer cameras or a grazing view measure a vertex). Default equal.
    block : int, optional
        Vertices per vectorised block (memory ~ block * 4 * target_points * 100 bytes).
    workers : int, optional
        Threads of the KD-tree queries.
    rows : slice, optional
        Build only the rows of these vertices (a contiguous range): the operator's rows, basis,
        ``valid``, ``n_gauge`` and ``radius_mm`` are then those of ``rows``, each exactly as in
        the whole operator. Blocks of rows bound the memory (the whole operator of 1.2 M
        vertices is ~4 GB); pass the same ``plan`` to every block.
    plan : GaugeSupport, optional
        The support subsample (:func:`gauge_support` with the same points, radii and masks);
        computed here when not given.

    Returns
    -------
    GaugeOperator
    """
    from scipy.sparse import csr_matrix
    from scipy.spatial import cKDTree

    P = np.asarray(points_mm, dtype=np.float64)
    N = len(P)
    radius, cen = _radius_and_centres(P, gauge_mm, centre_mask)
    if plan is None:
        plan = gauge_support(P, gauge_mm, support_mask=support_mask, centre_mask=centre_mask,
                             target_points=target_points, workers=workers)
    r0, r1, _ = (slice(None) if rows is None else rows).indices(N)
    n_rows = max(r1 - r0, 0)
    if rows is not None:
        cen = cen[(cen >= r0) & (cen < r1)]
    # the basis and normal of the rows' vertices only (and of the support points below): each
    # vertex's is its own, and a block of rows costs no pass over the whole mesh
    normals = np.asarray(normals)
    basis = tangent_basis(normals[r0:r1])
    nrm = np.cross(basis[:, 0], basis[:, 1])
    pw_all = None if point_weights is None else np.asarray(point_weights, np.float64)
    fit = dict(cos_max=math.cos(math.radians(max_normal_angle_deg)), min_points=min_points,
               min_isotropy=min_isotropy, height_term=height_term, fit_normal=fit_normal,
               plane_fraction=plane_fraction, workers=workers)
    parts = []
    n_gauge = np.zeros(n_rows, dtype=np.int32)
    valid = np.zeros(n_rows, dtype=bool)
    truncated = 0
    levels = plan.levels
    for r, support in zip(levels, plan.supports):
        r = float(r)
        cen_r = cen[radius[cen] == r]
        if not len(cen_r):
            continue
        kq = int(min(max(2 * target_points, 2 * min_points), max(len(support), 1)))
        if len(support) < min_points:
            continue
        tree = cKDTree(P[support])
        Ps = P[support]
        sup_basis = tangent_basis(normals[support])
        Ns = np.cross(sup_basis[:, 0], sup_basis[:, 1])
        del sup_basis
        pw = np.ones(len(support)) if pw_all is None else pw_all[support]
        if not np.all(np.isfinite(pw) & (pw >= 0)):
            raise ValueError("point_weights must be finite and >= 0")
        for b0 in range(0, len(cen_r), block):
            ci = cen_r[b0:b0 + block]
            rows_b, cols_b, v1_b, v2_b, centres, counts, trunc = _fit_block(P, ci, tree, Ps, Ns, nrm, pw, basis,
                                                                            r0=r0, r=r, kq=kq, **fit)
            # columns as vertex indices until every radius's support is known
            parts.append((rows_b - r0, support[cols_b], v1_b, v2_b))
            n_gauge[centres - r0] = counts
            valid[centres - r0] = True
            truncated += trunc
    support = plan.support
    # vertex -> column (``support`` is sorted and unique: what ``searchsorted`` gives, by lookup)
    column = np.zeros(N, dtype=np.int64)
    column[support] = np.arange(len(support))
    parts = [(rw, column[cl], v1, v2) for rw, cl, v1, v2 in parts]
    cols_a, indptr, d1, d2 = _csr_arrays(parts, n_rows)
    # the five matrices share one sparsity pattern (same index arrays, no copies)
    shape = (n_rows, max(len(support), 1))
    L1, L2, P11, P22, P12 = (csr_matrix((d, cols_a, indptr), shape=shape, copy=False)
                             for d in (d1, d2, d1 * d1, d2 * d2, d1 * d2))
    return GaugeOperator(L1=L1, L2=L2, P11=P11, P22=P22, P12=P12, support=support,
                         basis=basis,
                         valid=valid, n_gauge=n_gauge, gauge_mm=float(levels.max()),
                         support_spacing_mm=float(min(plan.spacings)), truncated=truncated,
                         radius_mm=np.where(valid, radius[r0:r1], np.nan))


def _support_subsample(P, sup_all, cen, r: float, target_points: int, workers: int):
    """(voxel size, support indices): a mesh denser than ``target_points`` per gauge disc is thinned.

    The voxel size starts from the density that gives ``target_points`` and is corrected twice by
    the count measured at 500 probe centres.
    """
    from scipy.spatial import cKDTree

    spacing = 0.0
    support = sup_all
    if len(sup_all) and len(cen):
        rng = np.random.default_rng(0)
        probe = P[cen[rng.choice(len(cen), min(len(cen), 500), replace=False)]]

        def mean_count(idx):
            return float(np.mean([len(x) for x in cKDTree(P[idx]).query_ball_point(probe, r, workers=workers)]))

        if mean_count(sup_all) > 1.5 * target_points:
            spacing = r * math.sqrt(math.pi / target_points)
            for _ in range(2):
                support = _subsample(P, sup_all, spacing)
                spacing *= math.sqrt(max(mean_count(support), 1.0) / target_points)
            support = _subsample(P, sup_all, spacing)
    return spacing, support


def _fit_block(P, ci, tree, Ps, Ns, nrm, pw, basis, *, r0, r, kq, cos_max, min_points, min_isotropy, height_term,
               fit_normal, plane_fraction, workers):
    """The gauge fits of the centres ``ci``: the operator's entries, the fitted centres and counts.

    ``Ps``, ``Ns``: the support points and their normals; ``nrm``, ``basis``: the normals and
    bases of the vertices from ``r0`` on (vertex ``i`` at ``i - r0``). Writes each fitted gauge's
    tangent basis into ``basis`` (when ``fit_normal``).
    """
    dist, nb = tree.query(P[ci], k=kq, distance_upper_bound=r * 1.01, workers=workers)
    if kq == 1:
        dist, nb = dist[:, None], nb[:, None]
    found = np.isfinite(dist)
    truncated = int(np.sum(found[:, -1]))
    nbc = np.where(found, nb, 0)
    off = Ps[nbc] - P[ci][:, None, :]
    n_mesh = nrm[ci - r0]
    # batched products of tiny matrices are slow in NumPy: the sums are written out
    side = found & (_dot3(Ns[nbc], n_mesh[:, None, :]) >= cos_max)
    wp = pw[nbc]
    if fit_normal:
        # the tangent plane at the gauge's scale: the weighted least-squares plane of the
        # neighbours (a mesh's vertex normal is off by degrees, which would tilt the
        # tangent coordinates and correlate the height term with them)
        w0, oc = _plane_weights(off, side, wp, r * r * plane_fraction * plane_fraction)
        cov3 = _gram(oc, w0)
        _, vec = np.linalg.eigh(cov3)
        n0 = vec[:, :, 0]
        n0 *= np.where(np.sum(n0 * n_mesh, axis=1) < 0, -1.0, 1.0)[:, None]
        n0 = np.where((side.sum(axis=1) >= 3)[:, None], n0, n_mesh)
        bb = tangent_basis(n0)
        basis[ci - r0] = bb
        e1, e2 = bb[:, 0], bb[:, 1]
    else:
        e1, e2, n0 = basis[ci - r0, 0], basis[ci - r0, 1], n_mesh
    # tangent coordinates and height, in gauge radii
    X, w, ok = _gauge_design(off, np.ascontiguousarray(e1), np.ascontiguousarray(e2), np.ascontiguousarray(n0),
                             side, wp, float(r), bool(height_term))
    M = _gram(X, w)
    cnt = ok.sum(axis=1)
    # tangent second moments about the weighted centroid: a strip gauge is rejected
    sw = np.maximum(M[:, 0, 0], 1e-300)
    mu = M[:, 0, 1:3] / sw[:, None]
    S = M[:, 1:3, 1:3] / sw[:, None, None] - np.einsum("bi,bj->bij", mu, mu)
    ev = np.linalg.eigvalsh(S)
    good = (cnt >= min_points) & (ev[:, 1] > 0) & (ev[:, 0] >= min_isotropy * np.maximum(ev[:, 1], 1e-300))
    # a vanishing height column (a plane) must not make M singular; the ridge is far
    # below the column's weight on any curved surface (h/r ~ r/2R ~ 1e-2)
    M[:, 3, 3] += 1e-14 * sw + (0.0 if height_term else 1.0)
    M[~good] = np.eye(4)
    Minv = np.linalg.inv(M)
    # d/da_k rows of (X^T W X)^-1 X^T W, back to 1/mm (the columns were scaled by 1/r)
    Lk = _derivative_rows(Minv, X, w, float(r))
    good_rows = np.flatnonzero(good)
    rr, kk = np.nonzero(ok[good_rows])
    return (ci[good_rows][rr], nb[good_rows][rr, kk], Lk[good_rows, 0][rr, kk], Lk[good_rows, 1][rr, kk],
            ci[good_rows], cnt[good_rows], truncated)


def _plane_weights(off, side, wp, r2):
    """The plane fit's weights ``w0`` (B, k) and the offsets from their weighted centroid (B, k, 3)
    (NumPy's expressions of :func:`_fit_block`, bit for bit: the sums over ``k`` pairwise)."""
    off = np.ascontiguousarray(off, dtype=np.float64)
    w0 = np.empty(off.shape[:2])
    oc = np.empty_like(off)
    if off.size:
        _plane_weights_rows(off, np.ascontiguousarray(side), np.ascontiguousarray(wp, dtype=np.float64), float(r2),
                            w0, oc, np.empty((len(off), off.shape[1])))
    return w0, oc


def _plane_weights_rows_py(off, side, wp, r2, w0, oc, buf):  # pragma: no cover - numba
    nb, k = w0.shape
    for b in prange(nb):
        a = buf[b]
        for q in range(k):
            d2 = (off[b, q, 0] * off[b, q, 0] + off[b, q, 1] * off[b, q, 1] + off[b, q, 2] * off[b, q, 2]) / r2
            t = 1.0 - d2
            w0[b, q] = t * t * wp[b, q] if (side[b, q] and d2 < 1.0) else 0.0
        sw0 = _pairwise(w0[b], 0, k)
        sw0 = sw0 if (sw0 >= 1e-300 or sw0 != sw0) else 1e-300
        for c in range(3):
            for q in range(k):
                a[q] = w0[b, q] * off[b, q, c]
            c0 = _pairwise(a, 0, k) / sw0
            for q in range(k):
                oc[b, q, c] = off[b, q, c] - c0


def _gauge_design(off, e1, e2, n0, side, wp, r, height_term):
    """The fit's design rows ``[1, a1, a2, h]`` (B, k, 4) in gauge radii, weights (B, k) and the
    points kept (B, k) (NumPy's expressions of :func:`_fit_block`, bit for bit)."""
    off = np.ascontiguousarray(off, dtype=np.float64)
    X = np.empty(off.shape[:2] + (4,))
    w = np.empty(off.shape[:2])
    ok = np.empty(off.shape[:2], dtype=bool)
    if off.size:
        _gauge_design_rows(off, e1, e2, n0, np.ascontiguousarray(side), np.ascontiguousarray(wp, dtype=np.float64),
                           r, height_term, X, w, ok)
    return X, w, ok


def _gauge_design_rows_py(off, e1, e2, n0, side, wp, r, height_term, X, w, ok):  # pragma: no cover - numba
    nb, k = w.shape
    for b in prange(nb):
        for q in range(k):
            o0, o1, o2 = off[b, q, 0], off[b, q, 1], off[b, q, 2]
            a1 = (o0 * e1[b, 0] + o1 * e1[b, 1] + o2 * e1[b, 2]) / r
            a2 = (o0 * e2[b, 0] + o1 * e2[b, 1] + o2 * e2[b, 2]) / r
            hh = (o0 * n0[b, 0] + o1 * n0[b, 1] + o2 * n0[b, 2]) / r
            rho2 = a1 * a1 + a2 * a2
            keep = side[b, q] and rho2 < 1.0 and abs(hh) < 1.0 and wp[b, q] > 0
            t = 1.0 - rho2
            ok[b, q] = keep
            w[b, q] = t * t * wp[b, q] if keep else 0.0
            X[b, q, 0] = 1.0
            X[b, q, 1] = a1
            X[b, q, 2] = a2
            X[b, q, 3] = hh if height_term else 0.0


def _derivative_rows(Minv, X, w, r):
    """(B, 2, k) rows ``d/da1``, ``d/da2`` of ``(X^T W X)^-1 X^T W`` in 1/mm (bit for bit the
    NumPy sum over the four columns, times the weight, over ``r``)."""
    out = np.empty((len(X), 2, X.shape[1]))
    if X.size:
        _derivative_rows_py_jit(np.ascontiguousarray(Minv), X, w, r, out)
    return out


def _derivative_rows_py(Minv, X, w, r, out):  # pragma: no cover - numba
    nb, k = w.shape
    for b in prange(nb):
        for i in range(2):
            m0, m1, m2, m3 = Minv[b, i + 1, 0], Minv[b, i + 1, 1], Minv[b, i + 1, 2], Minv[b, i + 1, 3]
            for q in range(k):
                t = m0 * X[b, q, 0] + m1 * X[b, q, 1] + m2 * X[b, q, 2] + m3 * X[b, q, 3]
                out[b, i, q] = t * w[b, q] / r


def _csr_arrays(parts, N: int):
    """Column indices, row pointers and the two derivative rows' values of the operator, rows sorted."""
    if not parts:
        return np.zeros(0, np.int32), np.zeros(N + 1, np.int64), np.zeros(0), np.zeros(0)
    rows_a = np.concatenate([p[0] for p in parts])
    cols_a = np.concatenate([p[1] for p in parts]).astype(np.int32)
    d1 = np.concatenate([p[2] for p in parts])
    d2 = np.concatenate([p[3] for p in parts])
    # one gauge radius gives the rows in order already (the stable sort would not move them)
    if len(rows_a) > 1 and not np.all(rows_a[1:] >= rows_a[:-1]):
        order = np.argsort(rows_a, kind="stable")
        rows_a, cols_a, d1, d2 = rows_a[order], cols_a[order], d1[order], d2[order]
    indptr = np.zeros(N + 1, dtype=np.int64)
    indptr[1:] = np.cumsum(np.bincount(rows_a, minlength=N)[:N])
    return cols_a, indptr, d1, d2


def gauge_gradient(op: GaugeOperator, u_nm: np.ndarray) -> np.ndarray:
    """Displacement gradient of every vertex by the gauge fit.

    Parameters
    ----------
    op : GaugeOperator
    u_nm : (N, 3) or (S, N, 3) ndarray
        Displacement of every vertex, nm (only the support points are read).

    Returns
    -------
    G : (N, 3, 2) or (S, N, 3, 2) ndarray
        Dimensionless gradient ``[du/da1, du/da2]``; NaN where the vertex has no fit.
    """
    u = np.asarray(u_nm, dtype=np.float64)
    single = u.ndim == 2
    u = u[None] if single else u
    # one row per operator row (a block of vertices has fewer rows than u has points)
    out = np.empty((len(u), op.L1.shape[0], 3, 2))
    for s in range(len(u)):
        us = u[s][op.support]
        out[s, :, :, 0] = op.L1 @ us
        out[s, :, :, 1] = op.L2 @ us
    out /= NM_PER_MM
    out[:, ~op.valid] = np.nan
    return out[0] if single else out


def gauge_strain(op: GaugeOperator, u_nm: np.ndarray, sigma_nm: np.ndarray | None = None) -> dict:
    """Strain of every vertex over its gauge, with propagated standard uncertainties.

    Parameters
    ----------
    op : GaugeOperator
    u_nm : (N, 3) or (S, N, 3) ndarray
        Displacement, nm.
    sigma_nm : same shape as ``u_nm``, optional
        Standard uncertainty of each displacement component, nm, propagated as independent
        between points and components, then multiplied by ``op.variance_factor`` where set (the
        phase filter correlates neighbouring vertices: :func:`correlation_factor`).

    Returns
    -------
    dict
        :func:`strain_from_gradient`'s keys (leading axes (S, N) or (N,)) plus ``G`` (..., 3, 2);
        with ``sigma_nm`` also ``E_sigma`` (..., 3), ``E_cov`` (..., 3, 3) (covariance of E11,
        E22, E12), ``principal_sigma`` (..., 2) and ``direction_sigma_rad`` (...), all to first
        order in the gradient.
    """
    u = np.asarray(u_nm, dtype=np.float64)
    single = u.ndim == 2
    G = gauge_gradient(op, u[None] if single else u)
    basis = op.basis
    out = strain_from_gradient(G, basis[None])
    out["G"] = G
    if sigma_nm is not None:
        sg = np.asarray(sigma_nm, dtype=np.float64)
        sg = sg[None] if single else sg
        cov = _strain_covariance(op, sg)
        if op.variance_factor is not None:
            cov *= op.variance_factor[:, None, None]
        out.update(_principal_sigma(out["E"], cov))
        out["E_cov"] = cov
        out["E_sigma"] = np.sqrt(np.maximum(np.stack([cov[..., 0, 0], cov[..., 1, 1], cov[..., 2, 2]], -1), 0.0))
    if single:
        out = {k: v[0] for k, v in out.items()}
    return out


def select_gauge(points_mm: np.ndarray, normals: np.ndarray, u_nm: np.ndarray, sigma_nm: np.ndarray,
                 radii_mm, *, threshold: float = 2.0, sample_spacing_mm: float | None = None,
                 **operator_options) -> np.ndarray:
    """Per-vertex gauge radius by the intersection of confidence intervals (LPA-ICI).

    A large gauge averages the noise and a small one follows fast changes of the strain (the
    cornea's limbal ring is 0.3 mm wide). For each vertex the strain is fitted at every radius,
    from the smallest up; the radius kept is the largest whose interval ``E +- threshold *
    sigma`` (each component of ``E``) still meets the intervals of all the smaller ones: where
    the strain is smooth at the gauge's scale the estimates agree and the gauge grows; where a
    larger gauge smooths a feature, its estimate leaves the smaller ones' intervals and the growth
    stops (Katkovnik's rule for local polynomial fits). Done on one state (the largest
    deformation, where the smoothing error is largest), so one operator serves every state.

    Parameters
    ----------
    points_mm, normals : (N, 3) ndarray
        As for :func:`build_gauge_operator`.
    u_nm, sigma_nm : (N, 3) ndarray
        The state's displacement and its standard uncertainty, nm.
    radii_mm : sequence of float
        Candidate gauge radii, mm.
    threshold : float, optional
        Half-width of the intervals in sigmas. The propagated sigma is too small where the
        phase filter correlates neighbouring vertices, so the value is set by measurement.
    sample_spacing_mm : float, optional
        Choose the radius at one vertex per voxel of this size only (default: half the smallest
        radius) and give every other vertex that of the nearest chosen one: the radius changes
        over the scale of the features, not of the mesh, and a dense mesh costs no more.
    **operator_options
        Passed to :func:`build_gauge_operator` (``centre_mask`` limits the vertices chosen for).

    Returns
    -------
    (N,) ndarray
        Radius of every vertex, mm (the largest radius where no radius gives a fit).
    """
    from scipy.spatial import cKDTree

    radii = np.sort(np.asarray(radii_mm, dtype=np.float64))
    P = np.asarray(points_mm, dtype=np.float64)
    opts = dict(operator_options)
    cmask = opts.pop("centre_mask", None)
    cand = np.flatnonzero(np.ones(len(P), bool) if cmask is None else np.asarray(cmask, bool))
    spacing = 0.5 * radii[0] if sample_spacing_mm is None else float(sample_spacing_mm)
    sample = _subsample(P, cand, spacing)
    if len(sample) == 0:
        return np.full(len(P), radii[-1])
    centre = np.zeros(len(P), dtype=bool)
    centre[sample] = True
    chosen = _ici_radii(P, normals, u_nm, sigma_nm, radii, threshold, centre, opts)[sample]
    nearest = cKDTree(P[sample]).query(P, workers=int(opts.get("workers", 1)))[1]
    return chosen[nearest]


def _ici_radii(points_mm, normals, u_nm, sigma_nm, radii, threshold, centre, opts) -> np.ndarray:
    """(N,) ICI radius of the vertices ``centre`` (see :func:`select_gauge`)."""
    ref = tangent_basis(normals)
    N = len(points_mm)
    chosen = np.full(N, radii[-1])
    lo = np.full((N, 3), -np.inf)
    hi = np.full((N, 3), np.inf)
    alive = np.ones(N, dtype=bool)
    started = np.zeros(N, dtype=bool)
    for r in radii:
        op = build_gauge_operator(points_mm, normals, float(r), centre_mask=centre, **opts)
        res = gauge_strain(op, u_nm, sigma_nm)
        E = tensor_to_basis(tensor_from_basis(res["E"], op.basis), ref)
        sg = res["E_sigma"]
        del op, res
        fin = np.isfinite(E).all(axis=1) & np.isfinite(sg).all(axis=1)
        new_lo = np.maximum(lo, E - threshold * sg)
        new_hi = np.minimum(hi, E + threshold * sg)
        ok = alive & fin & (new_lo <= new_hi).all(axis=1)
        chosen[ok] = r
        lo[ok], hi[ok] = new_lo[ok], new_hi[ok]
        # a conflict, or a gap after the first fit, ends the growth
        alive &= ~(fin & ~ok) & ~(started & ~fin)
        started |= ok
    return chosen


def correlation_factor(op: GaugeOperator, points_mm: np.ndarray, correlation_mm: float) -> np.ndarray:
    """Factor on each gauge's propagated strain variance for spatially correlated displacement errors.

    The phase filter averages the speckle noise over a window of pixels, so the displacement
    errors of support points closer than a few filter windows on the surface are correlated;
    the gauge's least squares, which weighs them as independent, then claims too small a
    variance. With a Gaussian correlation ``rho(d) = exp(-d^2 / (2 l^2))`` of the errors the
    variance of the derivative rows ``L_k`` is ``sum_jk L_kj L_kl rho_jl sigma^2`` instead of
    ``sum_j L_kj^2 sigma^2``; their ratio (both rows together, sigma taken constant over the
    gauge) is the factor returned. It is 1 where the support points are far apart against
    ``l`` and grows as ``l^2`` times their density once they are closer; the derivative rows
    change sign across the gauge, so a correlation length approaching the gauge radius makes it
    fall again (correlated errors then look like a rigid shift, which has no gradient).

    Parameters
    ----------
    op : GaugeOperator
        Its columns index ``op.support`` into ``points_mm``.
    points_mm : (N, 3) ndarray
        Vertex positions, mm.
    correlation_mm : float
        ``l``, mm (:func:`residual_correlation_length`); 0 gives 1 everywhere.

    Returns
    -------
    (rows,) ndarray
        The factor (NaN where the vertex has no fit).
    """
    n = op.L1.shape[0]
    out = np.full(n, np.nan)
    if not correlation_mm > 0:
        out[op.valid] = 1.0
        return out
    L1, L2 = op.L1.tocsr(), op.L2.tocsr()
    xyz = np.ascontiguousarray(np.asarray(points_mm, dtype=np.float64)[op.support])
    f = _correlated_quadratic(L1.indptr.astype(np.int64), L1.indices.astype(np.int64), L1.data.astype(np.float64),
                              L2.data.astype(np.float64), xyz, 0.5 / float(correlation_mm) ** 2)
    out[op.valid] = f[op.valid]
    return out


def _correlated_quadratic_py(indptr, cols, l1, l2, xyz, inv2l2):  # pragma: no cover - numba
    """(rows,) ``sum_jk (L1j L1k + L2j L2k) rho_jk / sum_j (L1j^2 + L2j^2)`` per CSR row."""
    n = len(indptr) - 1
    out = np.ones(n)
    for i in prange(n):
        a, b = indptr[i], indptr[i + 1]
        num = 0.0
        den = 0.0
        for p in range(a, b):
            j = cols[p]
            sq = l1[p] * l1[p] + l2[p] * l2[p]
            den += sq
            num += sq
            for q in range(p + 1, b):
                k = cols[q]
                dx = xyz[j, 0] - xyz[k, 0]
                dy = xyz[j, 1] - xyz[k, 1]
                dz = xyz[j, 2] - xyz[k, 2]
                t = (dx * dx + dy * dy + dz * dz) * inv2l2
                if t < 18.0:  # rho < 1.5e-8 beyond
                    num += 2.0 * math.exp(-t) * (l1[p] * l1[q] + l2[p] * l2[q])
        if den > 0:
            out[i] = max(num, 0.0) / den
    return out


try:
    from numba import njit, prange

    _correlated_quadratic = njit(cache=True, nogil=True, parallel=True)(_correlated_quadratic_py)
    _pairwise_block = njit(cache=True, nogil=True)(_pairwise_block)
    _pairwise = njit(cache=True, nogil=True)(_pairwise)
    _gram_rows = njit(cache=True, nogil=True, parallel=True)(_gram_rows_py)
    _plane_weights_rows = njit(cache=True, nogil=True, parallel=True)(_plane_weights_rows_py)
    _gauge_design_rows = njit(cache=True, nogil=True, parallel=True)(_gauge_design_rows_py)
    _derivative_rows_py_jit = njit(cache=True, nogil=True, parallel=True)(_derivative_rows_py)
except ImportError:  # pragma: no cover - numba is a dependency; kept importable without it
    prange = range
    _correlated_quadratic = _correlated_quadratic_py
    _gram_rows = _gram_rows_py
    _plane_weights_rows = _plane_weights_rows_py
    _gauge_design_rows = _gauge_design_rows_py
    _derivative_rows_py_jit = _derivative_rows_py


def residual_correlation_length(points_mm: np.ndarray, chi2: np.ndarray, *, max_lag_mm: float,
                                n_centres: int = 4000, max_pairs: int = 48, seed: int = 0) -> float | None:
    """Correlation length of the displacement errors, measured from the 4-tuples' residual field.

    A vertex seen by four cameras has one redundant phase: its least-squares residual is phase
    noise only (the displacement cancels), filtered as every phase is, so its spatial
    correlation is that of the displacement errors. Only ``chi2 = r^2 / sigma^2`` is stored;
    for Gaussian residuals ``corr(chi2_i, chi2_j) = rho_ij^2``. The correlation of ``chi2``
    between vertex pairs is measured in distance bins, and ``l`` of ``rho = exp(-d^2 / 2 l^2)``
    fitted to the bins where ``0.6 < rho < 0.95``: at larger lags the noise level's own
    variation across the surface, not the filter, correlates ``chi2`` (on the ``--small`` cornea
    rig ``chi2`` gives rho 0.59 at 0.4 mm where the true errors give 0.49, and the same as they
    within 0.02 below 0.3 mm).

    Parameters
    ----------
    points_mm : (N, 3) ndarray
        Vertex positions, mm.
    chi2 : (N,) or (S, N) ndarray
        Normalised squared residual of the vertices with one redundant camera (NaN elsewhere),
        of one or more states (pairs pooled over them).
    max_lag_mm : float
        Largest distance considered (the gauge radius: a longer correlation does not matter to
        the gauge, :func:`correlation_factor`).
    n_centres, max_pairs, seed : int, optional
        Sampled vertices, nearest neighbours per vertex and scale, random seed.

    Returns
    -------
    float or None
        ``l``, mm; None when fewer than two bins fall in the fitted range.
    """
    from scipy.spatial import cKDTree

    P = np.asarray(points_mm, dtype=np.float64)
    c2 = np.atleast_2d(np.asarray(chi2, dtype=np.float64))
    ok = np.isfinite(c2).all(axis=0)
    if ok.any():
        # a few outlying 4-tuples (grazing views, the stump's wall) would dominate a correlation
        # of squares: clipped at the 99th percentile of each state, which leaves a Gaussian's
        # rho^2 within a few per cent
        c2 = np.minimum(c2, np.percentile(c2[:, ok], 99.0, axis=1)[:, None])
    idx = np.flatnonzero(ok)
    if len(idx) < 100:
        return None
    rng = np.random.default_rng(seed)
    centres = rng.choice(idx, min(n_centres, len(idx)), replace=False)
    spacing = max(float(np.median(cKDTree(P[idx]).query(P[centres], k=2)[0][:, 1])), 1e-3 * max_lag_mm)
    edges = np.geomspace(spacing, max_lag_mm, 16)
    # pairs at every scale without listing whole balls (a 1 mm ball of a full-size mesh holds
    # ~8000 vertices): the nearest neighbours among the vertices thinned to one per voxel of
    # 0, 4, 16, ... mesh spacings
    a, b = [], []
    voxel = 0.0
    while True:
        level = _subsample(P, idx, voxel)
        k = int(min(max_pairs, len(level)))
        dist, nb = cKDTree(P[level]).query(P[centres], k=k, distance_upper_bound=max_lag_mm)
        dist, nb = dist.reshape(len(centres), k), nb.reshape(len(centres), k)
        keep = np.isfinite(dist)
        other = level[np.where(keep, nb, 0)]
        keep &= other != centres[:, None]
        a.append(np.broadcast_to(centres[:, None], keep.shape)[keep])
        b.append(other[keep])
        if voxel * 4.0 > max_lag_mm:
            break
        voxel = 4.0 * spacing if voxel == 0.0 else 4.0 * voxel
    a, b = np.concatenate(a), np.concatenate(b)
    d = np.linalg.norm(P[a] - P[b], axis=1)
    lags, rhos = [], []
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (d >= lo) & (d < hi)
        if m.sum() < 200:
            continue
        x, y = c2[:, a[m]].ravel(), c2[:, b[m]].ravel()
        c = np.corrcoef(x, y)[0, 1]
        if np.isfinite(c) and 0.6**2 < c < 0.95**2:
            lags.append(float(np.sqrt(np.mean(d[m] ** 2))))
            rhos.append(math.sqrt(c))
    if len(lags) < 2:
        return None
    lags, rhos = np.asarray(lags), np.asarray(rhos)
    # -2 ln rho = d^2 / l^2: least squares through the origin in d^2
    y = -2.0 * np.log(rhos)
    return float(math.sqrt(np.sum(lags**4) / np.sum(lags**2 * y)))


def half_gauge_support(plan: GaugeSupport) -> GaugeSupport:
    """The support of a single-radius plan for the gauge of radius ``r / sqrt 2`` (same points).

    The check of :func:`smoothing_bias_variance` fits the same support points over the smaller
    disc (about half as many), so one read of the support serves both fits.
    """
    if len(plan.levels) != 1:
        raise ValueError("the half-gauge check needs one gauge radius")
    return GaugeSupport(levels=plan.levels / math.sqrt(2.0), supports=plan.supports, spacings=plan.spacings,
                        support=plan.support)


def smoothing_bias_variance(E: np.ndarray, var: np.ndarray, E_half: np.ndarray, var_half: np.ndarray,
                            *, z: float = 2.0) -> np.ndarray:
    """Squared smoothing bias of a gauge's strain, estimated from the fit over half its area.

    A gauge averages the strain over its disc; where the strain changes within it (the cornea's
    limbal ring, 0.3 mm wide, under a 1 mm gauge), the fit is biased. For a smooth field the
    bias grows as ``r^2``, so the fit over radius ``r / sqrt 2`` carries half of it and their
    difference ``d = E - E_half`` estimates half the bias: ``b = 2 d``. ``d`` also holds noise
    (variance ``var_half - var``: the larger gauge's estimate is nearly a smoothing of the
    smaller's), so the bias is counted only where ``|d|`` exceeds ``z`` of its sigma (as in
    Katkovnik's intersection of confidence intervals), and then as ``4 (d^2 - var_d)``.

    Parameters
    ----------
    E, var : (..., 3) ndarray
        Strain components and their (noise) variance over the gauge.
    E_half, var_half : (..., 3) ndarray
        The same over the half-area gauge, in the same basis.
    z : float, optional
        Threshold in sigmas of ``d``.

    Returns
    -------
    (..., 3) ndarray
        The bias variance to add to ``var`` (0 where not significant or not finite).
    """
    d = np.asarray(E, np.float64) - np.asarray(E_half, np.float64)
    var_d = np.maximum(np.asarray(var_half, np.float64) - np.asarray(var, np.float64), 0.0)
    with np.errstate(invalid="ignore"):
        sig = (d * d > z * z * var_d) & np.isfinite(d)
    return np.where(sig, 4.0 * np.maximum(d * d - var_d, 0.0), 0.0)


def add_smoothing_bias(res: dict, res_half: dict, basis: np.ndarray, basis_half: np.ndarray, *,
                       z: float = 2.0) -> dict:
    """:func:`gauge_strain`'s result with the smoothing bias added to its uncertainty.

    ``res_half`` is :func:`gauge_strain` over the half-area gauge (radius ``r / sqrt 2``, each
    gauge in its own fitted tangent basis ``basis_half``); its strain is moved into ``basis``
    and :func:`smoothing_bias_variance` is added to the diagonal of ``E_cov``; ``E_sigma``,
    ``principal_sigma`` and ``direction_sigma_rad`` follow. The strain itself is unchanged
    (the larger gauge's, whose noise is lower). Adds ``bias_sigma`` (..., 3).
    """
    E_half = tensor_to_basis(tensor_from_basis(res_half["E"], basis_half), basis)
    var = np.stack([res["E_cov"][..., k, k] for k in range(3)], -1)
    var_half = np.stack([res_half["E_cov"][..., k, k] for k in range(3)], -1)
    b2 = smoothing_bias_variance(res["E"], var, E_half, var_half, z=z)
    out = dict(res)
    cov = res["E_cov"] + b2[..., :, None] * np.eye(3)
    out["E_cov"] = cov
    out["E_sigma"] = np.sqrt(np.maximum(np.stack([cov[..., k, k] for k in range(3)], -1), 0.0))
    out.update(_principal_sigma(res["E"], cov))
    out["bias_sigma"] = np.sqrt(b2)
    return out


def _strain_covariance(op: GaugeOperator, sigma_nm: np.ndarray) -> np.ndarray:
    """(S, N, 3, 3) covariance of the linearised E11, E22, E12 (dimensionless^2)."""
    P11, P22, P12 = op.P11, op.P22, op.P12
    e1, e2 = op.basis[:, 0], op.basis[:, 1]
    cov = np.empty((len(sigma_nm), P11.shape[0], 3, 3))
    for s in range(len(sigma_nm)):
        v = sigma_nm[s][op.support] ** 2
        S11, S22, S12 = P11 @ v, P22 @ v, P12 @ v  # (N, 3) per world component
        # E11 = sum_j L1j e1.u_j, E22 = sum_j L2j e2.u_j, E12 = 1/2 sum_j (L2j e1 + L1j e2).u_j
        c00 = np.sum(e1 * e1 * S11, 1)
        c11 = np.sum(e2 * e2 * S22, 1)
        c01 = np.sum(e1 * e2 * S12, 1)
        c22 = 0.25 * np.sum(e1 * e1 * S22 + 2 * e1 * e2 * S12 + e2 * e2 * S11, 1)
        c02 = 0.5 * np.sum(e1 * (e1 * S12 + e2 * S11), 1)
        c12 = 0.5 * np.sum(e2 * (e1 * S22 + e2 * S12), 1)
        cov[s] = np.stack([np.stack([c00, c01, c02], -1), np.stack([c01, c11, c12], -1),
                           np.stack([c02, c12, c22], -1)], -2)
    cov /= NM_PER_MM**2
    cov[:, ~op.valid] = np.nan
    return cov


def _principal_sigma(E: np.ndarray, cov: np.ndarray) -> dict:
    """First-order sigma of E1, E2 and of the principal angle from the covariance of E."""
    d = 0.5 * (E[..., 0] - E[..., 1])
    R = np.maximum(np.hypot(d, E[..., 2]), 1e-300)
    c2, s2 = d / R, E[..., 2] / R
    g1 = np.stack([0.5 + 0.5 * c2, 0.5 - 0.5 * c2, s2], -1)
    g2 = np.stack([0.5 - 0.5 * c2, 0.5 + 0.5 * c2, -s2], -1)
    # theta = atan2(E12, d) / 2
    gt = np.stack([-0.25 * s2 / R, 0.25 * s2 / R, 0.5 * c2 / R], -1)
    q = lambda g: np.sqrt(np.maximum(np.einsum("...i,...ij,...j->...", g, cov, g), 0.0))  # noqa: E731
    return {"principal_sigma": np.stack([q(g1), q(g2)], -1), "direction_sigma_rad": q(gt)}


def remove_rigid_body(points_mm: np.ndarray, u_nm: np.ndarray, weights: np.ndarray | None = None):
    """Remove the least-squares rigid-body motion (finite rotation + translation) of a state.

    Finds ``R, t`` minimising ``sum_i w_i |R x_i + t - (x_i + u_i)|^2`` (Kabsch) over the points
    with a finite displacement and returns the displacement left once the deformed shape is
    moved back, ``u' = R^T (x + u - t) - x``. Strain is invariant under it.

    Parameters
    ----------
    points_mm : (N, 3) ndarray
        Reference positions, mm.
    u_nm : (N, 3) ndarray
        Displacement, nm (NaN where unknown: left NaN, not used).
    weights : (N,) ndarray, optional
        Point weights (vertex areas); default equal.

    Returns
    -------
    u_deformation_nm : (N, 3) ndarray
        The displacement without its rigid-body part, nm.
    rotation : (3, 3) ndarray
        ``R``.
    translation_nm : (3,) ndarray
        ``t``, nm.
    """
    x = np.asarray(points_mm, dtype=np.float64)
    u = np.asarray(u_nm, dtype=np.float64)
    ok = np.isfinite(u).all(axis=1)
    w = np.ones(len(x)) if weights is None else np.asarray(weights, dtype=np.float64)
    ok &= np.isfinite(w) & (w > 0)
    if ok.sum() < 3:
        return u.copy(), np.eye(3), np.zeros(3)
    wk = w[ok] / w[ok].sum()
    xc = x[ok] - wk @ x[ok]
    um = wk @ u[ok]
    uc = (u[ok] - um) / NM_PER_MM
    # H = sum w (x - xbar)(y - ybar)^T with y = x + u, kept apart so that nanometres keep their digits
    H = np.einsum("i,ij,ik->jk", wk, xc, xc + uc)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    xbar = wk @ x[ok]
    # t = ybar - R xbar, in nm relative to the rotation about xbar: t = xbar + um - R xbar
    t_nm = um + (xbar - R @ xbar) * NM_PER_MM
    # u' = R^T (x + u - t) - x = R^T u + (R^T - I)(x - xbar) - R^T um, all in nm
    Rt = R.T
    out = u @ Rt.T + ((x - xbar) @ (Rt - np.eye(3)).T) * NM_PER_MM - Rt @ um
    out[~np.isfinite(u).all(axis=1)] = np.nan
    return out, R, t_nm


def gauge_strain_states(op: GaugeOperator, u_sup: np.ndarray, sigma_sup: np.ndarray,
                        op_half: GaugeOperator | None = None, *, z: float = 2.0, dtype=np.float64) -> dict:
    """The stored strain fields of a batch of states in one fused pass (the strain stage's path).

    The same numbers, bit for bit, as :func:`gauge_strain` state by state (and, with
    ``op_half``, :func:`add_smoothing_bias` with the half-gauge's :func:`gauge_strain`): every
    sum is taken in the order NumPy and SciPy take it there. One pass over the operator's rows
    serves all the states (their values lie side by side in memory), and no per-vertex
    temporaries are made, so the cost is the multiply-adds of the fits.

    Parameters
    ----------
    op : GaugeOperator
        Its columns index the rows of ``u_sup`` (``op.support`` is not read); ``variance_factor``
        applied where set.
    u_sup, sigma_sup : (P, 3, S) ndarray (float32 or float64)
        Displacement of the support points and its standard uncertainty per component, nm,
        states on the last axis.
    op_half : GaugeOperator, optional
        The fit over half the gauge's area on the same columns (:func:`half_gauge_support`):
        its smoothing bias is added to the uncertainty (:func:`add_smoothing_bias`).
    z : float, optional
        Threshold of that comparison, in sigmas of the difference.
    dtype : {float64, float32}, optional
        Of the results: float32 is the float64 result rounded to nearest (as ``astype``), half the
        memory for a result that is stored as float32.

    Returns
    -------
    dict
        ``E``, ``E_sigma`` (S, N, 3) and ``principal``, ``principal_sigma`` (S, N, 2) of ``dtype``;
        NaN where the vertex has no fit.
    """
    u = np.asarray(u_sup)
    sg = np.asarray(sigma_sup)
    if u.ndim != 3 or u.shape[1] != 3 or sg.shape != u.shape:
        raise ValueError(f"u_sup and sigma_sup must be (P, 3, S) of the same shape, got {u.shape} and {sg.shape}")
    if u.dtype not in (np.float32, np.float64) or sg.dtype != u.dtype:
        u, sg = u.astype(np.float64), sg.astype(np.float64)
    n = op.L1.shape[0]
    n_s = u.shape[2]
    main = _fused_arrays(op, n)
    half = _fused_arrays(op_half, n) if op_half is not None else main
    dtype = np.dtype(dtype)
    if dtype not in (np.float32, np.float64):
        raise ValueError(f"dtype must be float32 or float64, got {dtype}")
    E = np.empty((n_s, n, 3), dtype)
    Es = np.empty((n_s, n, 3), dtype)
    Pr = np.empty((n_s, n, 2), dtype)
    Ps = np.empty((n_s, n, 2), dtype)
    if n and n_s:
        _fused_strain(*main, *half, op_half is not None, float(z) * float(z), np.ascontiguousarray(u),
                      np.ascontiguousarray(sg), E, Es, Pr, Ps)
    return {"E": E, "E_sigma": Es, "principal": Pr, "principal_sigma": Ps}


def _fused_arrays(op: GaugeOperator, n: int):
    """The CSR arrays, basis, validity and variance factor of an operator, as the fused kernel reads them."""
    L1, L2 = op.L1.tocsr(), op.L2.tocsr()
    if L1.shape[0] != n or L2.shape != L1.shape or not np.array_equal(L1.indptr, L2.indptr):
        raise ValueError("the operators' rows do not match")
    vf = np.full(n, np.nan) if op.variance_factor is None else np.asarray(op.variance_factor, np.float64)
    return (L1.indptr.astype(np.int64), L1.indices.astype(np.int64), np.asarray(L1.data, np.float64),
            np.asarray(L2.data, np.float64), np.ascontiguousarray(op.basis, dtype=np.float64),
            np.asarray(op.valid, bool), vf, op.variance_factor is not None)


def _nanmax0(x, floor):  # np.maximum(x, floor): NaN propagates
    return x if (x >= floor or x != x) else floor


def _fit_sums(indptr, cols, l1, l2, u, sg, i, g1, g2, s11, s22, s12):
    """Row ``i``'s sparse products for every state: ``L1 @ u``, ``L2 @ u`` and ``P @ sigma^2`` (SciPy's order)."""
    n_s = u.shape[2]
    for c in range(3):
        for s in range(n_s):
            g1[c, s] = 0.0
            g2[c, s] = 0.0
            s11[c, s] = 0.0
            s22[c, s] = 0.0
            s12[c, s] = 0.0
    for p in range(indptr[i], indptr[i + 1]):
        j = cols[p]
        a1 = l1[p]
        a2 = l2[p]
        p11 = a1 * a1
        p22 = a2 * a2
        p12 = a1 * a2
        for c in range(3):
            for s in range(n_s):
                x = np.float64(u[j, c, s])
                v = np.float64(sg[j, c, s])
                v = v * v
                g1[c, s] += a1 * x
                g2[c, s] += a2 * x
                s11[c, s] += p11 * v
                s22[c, s] += p22 * v
                s12[c, s] += p12 * v


def _fit_strain(b, g1, g2, s11, s22, s12, s, factor, use_factor, out):
    """E11, E22, E12 and the covariance (c00, c11, c22, c01, c02, c12) of one vertex and state.

    The operations of :func:`gauge_gradient`, :func:`strain_from_gradient` and
    :func:`_strain_covariance` in their order.
    """
    G00 = g1[0, s] / 1e6
    G10 = g1[1, s] / 1e6
    G20 = g1[2, s] / 1e6
    G01 = g2[0, s] / 1e6
    G11 = g2[1, s] / 1e6
    G21 = g2[2, s] / 1e6
    # B^T G and G^T G, sums over the world component in order
    btg00 = b[0, 0] * G00 + b[0, 1] * G10 + b[0, 2] * G20
    btg01 = b[0, 0] * G01 + b[0, 1] * G11 + b[0, 2] * G21
    btg10 = b[1, 0] * G00 + b[1, 1] * G10 + b[1, 2] * G20
    btg11 = b[1, 0] * G01 + b[1, 1] * G11 + b[1, 2] * G21
    gtg00 = G00 * G00 + G10 * G10 + G20 * G20
    gtg01 = G00 * G01 + G10 * G11 + G20 * G21
    gtg11 = G01 * G01 + G11 * G11 + G21 * G21
    out[0] = 0.5 * ((btg00 + btg00) + gtg00)
    out[1] = 0.5 * ((btg11 + btg11) + gtg11)
    out[2] = 0.5 * ((btg01 + btg10) + gtg01)
    c00 = 0.0
    c11 = 0.0
    c01 = 0.0
    c22 = 0.0
    c02 = 0.0
    c12 = 0.0
    for c in range(3):
        e1 = b[0, c]
        e2 = b[1, c]
        S11 = s11[c, s]
        S22 = s22[c, s]
        S12 = s12[c, s]
        if c == 0:
            c00 = e1 * e1 * S11
            c11 = e2 * e2 * S22
            c01 = e1 * e2 * S12
            c22 = e1 * e1 * S22 + 2.0 * e1 * e2 * S12 + e2 * e2 * S11
            c02 = e1 * (e1 * S12 + e2 * S11)
            c12 = e2 * (e1 * S22 + e2 * S12)
        else:
            c00 += e1 * e1 * S11
            c11 += e2 * e2 * S22
            c01 += e1 * e2 * S12
            c22 += e1 * e1 * S22 + 2.0 * e1 * e2 * S12 + e2 * e2 * S11
            c02 += e1 * (e1 * S12 + e2 * S11)
            c12 += e2 * (e1 * S22 + e2 * S12)
    c22 = 0.25 * c22
    c02 = 0.5 * c02
    c12 = 0.5 * c12
    out[3] = c00 / 1e12
    out[4] = c11 / 1e12
    out[5] = c22 / 1e12
    out[6] = c01 / 1e12
    out[7] = c02 / 1e12
    out[8] = c12 / 1e12
    if use_factor:
        for k in range(3, 9):
            out[k] = out[k] * factor


def _principal_sigma_one(E11, E22, E12, cov, out):
    """:func:`_principal_sigma`'s ``principal_sigma`` of one vertex (cov: c00, c11, c22, c01, c02, c12)."""
    d = 0.5 * (E11 - E22)
    R = _nanmax0(np.hypot(d, E12), 1e-300)
    c2 = d / R
    s2 = E12 / R
    C = ((cov[0], cov[3], cov[4]), (cov[3], cov[1], cov[5]), (cov[4], cov[5], cov[2]))
    for m in range(2):
        if m == 0:
            g = (0.5 + 0.5 * c2, 0.5 - 0.5 * c2, s2)
        else:
            g = (0.5 - 0.5 * c2, 0.5 + 0.5 * c2, -s2)
        q = 0.0
        first = True
        for a in range(3):
            for k in range(3):
                t = g[a] * C[a][k] * g[k]
                if first:
                    q = t
                    first = False
                else:
                    q += t
        out[m] = np.sqrt(_nanmax0(q, 0.0))


def _fused_strain_py(indptr, cols, l1, l2, basis, valid, vf, use_vf,
                     indptr_h, cols_h, l1_h, l2_h, basis_h, valid_h, vf_h, use_vf_h,
                     with_half, zz, u, sg, E, Es, Pr, Ps):  # pragma: no cover - numba
    """The body of :func:`gauge_strain_states` (rows in parallel; each row's states side by side)."""
    n = len(indptr) - 1
    for i in prange(n):
        _strain_row(i, indptr, cols, l1, l2, basis, valid, vf, use_vf, indptr_h, cols_h, l1_h, l2_h, basis_h,
                    valid_h, vf_h, use_vf_h, with_half, zz, u, sg, E, Es, Pr, Ps)


def _strain_row(i, indptr, cols, l1, l2, basis, valid, vf, use_vf, indptr_h, cols_h, l1_h, l2_h, basis_h,
                valid_h, vf_h, use_vf_h, with_half, zz, u, sg, E, Es, Pr, Ps):  # pragma: no cover - numba
    """Row ``i`` of :func:`_fused_strain_py`, every state."""
    n_s = u.shape[2]
    nan = np.nan
    if not valid[i]:
        for s in range(n_s):
            for k in range(3):
                E[s, i, k] = nan
                Es[s, i, k] = nan
            for k in range(2):
                Pr[s, i, k] = nan
                Ps[s, i, k] = nan
        return
    if True:
        acc = np.empty((10, 3, n_s))
        g1, g2, s11, s22, s12 = acc[0], acc[1], acc[2], acc[3], acc[4]
        h1, h2, t11, t22, t12 = acc[5], acc[6], acc[7], acc[8], acc[9]
        res = np.empty(9)
        res_h = np.empty(9)
        T = np.empty((3, 3))
        Mo = np.empty((2, 2))
        ps = np.empty(2)
        _fit_sums(indptr, cols, l1, l2, u, sg, i, g1, g2, s11, s22, s12)
        b = basis[i]
        if with_half:
            _fit_sums(indptr_h, cols_h, l1_h, l2_h, u, sg, i, h1, h2, t11, t22, t12)
            bh = basis_h[i]
        for s in range(n_s):
            _fit_strain(b, g1, g2, s11, s22, s12, s, vf[i], use_vf, res)
            E11, E22, E12 = res[0], res[1], res[2]
            E[s, i, 0] = E11
            E[s, i, 1] = E22
            E[s, i, 2] = E12
            m = 0.5 * (E11 + E22)
            d = 0.5 * (E11 - E22)
            R = np.hypot(d, E12)
            Pr[s, i, 0] = m + R
            Pr[s, i, 1] = m - R
            if with_half:
                if valid_h[i]:
                    _fit_strain(bh, h1, h2, t11, t22, t12, s, vf_h[i], use_vf_h, res_h)
                    # the half gauge's strain in this gauge's basis: B_h^T M B_h, then B (.) B^T
                    M = ((res_h[0], res_h[2]), (res_h[2], res_h[1]))
                    for a in range(3):
                        for c in range(3):
                            t = bh[0, a] * M[0][0] * bh[0, c]
                            t += bh[0, a] * M[0][1] * bh[1, c]
                            t += bh[1, a] * M[1][0] * bh[0, c]
                            t += bh[1, a] * M[1][1] * bh[1, c]
                            T[a, c] = t
                    for k in range(2):
                        for q in range(2):
                            t = 0.0
                            for a in range(3):
                                for c in range(3):
                                    if a == 0 and c == 0:
                                        t = b[k, a] * T[a, c] * b[q, c]
                                    else:
                                        t += b[k, a] * T[a, c] * b[q, c]
                            Mo[k, q] = t
                    Eh = (Mo[0, 0], Mo[1, 1], 0.5 * (Mo[0, 1] + Mo[1, 0]))
                    var_h = (res_h[3], res_h[4], res_h[5])
                else:
                    Eh = (nan, nan, nan)
                    var_h = (nan, nan, nan)
                for k in range(3):
                    dk = res[k] - Eh[k]
                    var_d = _nanmax0(var_h[k] - res[3 + k], 0.0)
                    if dk * dk > zz * var_d and np.isfinite(dk):
                        res[3 + k] = res[3 + k] + 4.0 * _nanmax0(dk * dk - var_d, 0.0)
                    else:
                        res[3 + k] = res[3 + k] + 0.0
            for k in range(3):
                Es[s, i, k] = np.sqrt(_nanmax0(res[3 + k], 0.0))
            _principal_sigma_one(E11, E22, E12, res[3:], ps)
            Ps[s, i, 0] = ps[0]
            Ps[s, i, 1] = ps[1]


try:
    from numba import njit as _njit

    _nanmax0 = _njit(cache=True, inline="always")(_nanmax0)
    _fit_sums = _njit(cache=True, nogil=True)(_fit_sums)
    _fit_strain = _njit(cache=True, nogil=True)(_fit_strain)
    _principal_sigma_one = _njit(cache=True, nogil=True)(_principal_sigma_one)
    _strain_row = _njit(cache=True, nogil=True)(_strain_row)
    _fused_strain = _njit(cache=True, nogil=True, parallel=True)(_fused_strain_py)
except ImportError:  # pragma: no cover - numba is a dependency
    _fused_strain = _fused_strain_py
