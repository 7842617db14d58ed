"""Surface strain on analytic fields, through the gauge fit the stage uses and the per-triangle route."""

from __future__ import annotations

import math

import numpy as np
import pytest

from espi3d.rig.specimens import Primitive, _grid_surface
from espi3d.strain import (
    build_gauge_operator,
    gauge_strain,
    remove_rigid_body,
    strain_from_gradient,
    tangent_basis,
    triangle_deformation,
)

NM = 1e6  # nm per mm: a field of x * eps mm is x * eps * NM nm
# a linear (affine) field is reproduced exactly by the fit: what remains is float64 rounding of
# gradients ~1e-3 summed over ~60 points with a condition number ~1e4
EXACT = 1e-11


def _plane(n=41, size=6.0, seed=0):
    """A jittered triangulated square in z = 0.3, mm; normals +z."""
    rng = np.random.default_rng(seed)
    x = np.linspace(-size / 2, size / 2, n)
    X, Y = np.meshgrid(x, x, indexing="ij")
    h = size / (n - 1)
    pts = np.stack([X.ravel(), Y.ravel(), np.full(X.size, 0.3)], 1)
    pts[:, :2] += rng.uniform(-0.25, 0.25, (len(pts), 2)) * h
    i, j = np.meshgrid(np.arange(n - 1), np.arange(n - 1), indexing="ij")
    a = (i * n + j).ravel()
    faces = np.concatenate([np.stack([a, a + n, a + 1], 1), np.stack([a + 1, a + n, a + n + 1], 1)])
    return pts, np.tile([0.0, 0.0, 1.0], (len(pts), 1)), faces


def _cap(spacing=0.1, R=12.0, half_deg=40.0):
    prim = Primitive("sphere", (0.0, 0.0, -R, R, -R + R * math.cos(math.radians(half_deg)), 1.0), 0, True)
    v, n, f = _grid_surface(prim, spacing)
    return v, n, f


def _cylinder(spacing=0.15, r=3.0, z0=-2.0, z1=2.0):
    v, n, f = _grid_surface(Primitive("cylinder", (0.0, 0.0, r, z0, z1), 0, True), spacing)
    return v, n, f


@pytest.fixture(scope="module")
def plane():
    pts, nrm, faces = _plane()
    return pts, nrm, faces, build_gauge_operator(pts, nrm, 0.6)


@pytest.fixture(scope="module")
def cap():
    v, n, f = _cap(0.2, half_deg=30.0)
    return v, n, f, build_gauge_operator(v, n, 0.8)


def _interior(pts, margin):
    return (np.abs(pts[:, 0]) < 3 - margin) & (np.abs(pts[:, 1]) < 3 - margin)


def test_tangent_basis_is_right_handed():
    n = np.random.default_rng(1).normal(size=(500, 3))
    b = tangent_basis(n)
    nn = n / np.linalg.norm(n, axis=1, keepdims=True)
    np.testing.assert_allclose(np.cross(b[:, 0], b[:, 1]), nn, atol=1e-12)
    np.testing.assert_allclose(np.einsum("ni,ni->n", b[:, 0], b[:, 1]), 0.0, atol=1e-12)


def test_plane_biaxial_stretch_exact(plane):
    pts, nrm, faces, op = plane
    e1, e2 = 3e-4, -1e-4
    u = np.stack([e1 * pts[:, 0], e2 * pts[:, 1], np.zeros(len(pts))], 1) * NM
    s = gauge_strain(op, u)
    m = op.valid
    assert m.mean() > 0.9
    # on a plane the basis is world X, Y: E11 = e1 + e1^2/2 exactly (Green-Lagrange)
    np.testing.assert_allclose(s["E"][m, 0], e1 + e1**2 / 2, atol=EXACT)
    np.testing.assert_allclose(s["E"][m, 1], e2 + e2**2 / 2, atol=EXACT)
    np.testing.assert_allclose(s["E"][m, 2], 0.0, atol=EXACT)
    np.testing.assert_allclose(s["principal"][m], [[e1 + e1**2 / 2, e2 + e2**2 / 2]] * m.sum(), atol=EXACT)
    np.testing.assert_allclose(np.abs(s["direction_max"][m, 0]), 1.0, atol=1e-6)
    np.testing.assert_allclose(s["area_change"][m], (1 + e1) * (1 + e2) - 1, atol=EXACT)
    E1, E2 = e1 + e1**2 / 2, e2 + e2**2 / 2
    np.testing.assert_allclose(s["equivalent"][m], 2 / math.sqrt(3) * math.sqrt(E1**2 + E1 * E2 + E2**2), atol=EXACT)
    np.testing.assert_allclose(s["max_shear"][m], (E1 - E2) / 2, atol=EXACT)
    tri = triangle_deformation(pts, faces, u, normals=nrm)
    # each triangle's basis runs along its first edge: compare the invariants
    np.testing.assert_allclose(tri["triangle"]["principal"], [[E1, E2]] * len(faces), atol=EXACT)
    np.testing.assert_allclose(tri["vertex"]["principal"], [[E1, E2]] * len(pts), atol=EXACT)
    np.testing.assert_allclose(tri["triangle"]["J"], (1 + e1) * (1 + e2), atol=EXACT)


def test_simple_shear(plane):
    pts, nrm, faces, op = plane
    g = 2e-3
    u = np.stack([g * pts[:, 1], np.zeros(len(pts)), np.zeros(len(pts))], 1) * NM
    s = gauge_strain(op, u)
    m = op.valid
    # F = [[1, g], [0, 1]]: E11 = 0, E22 = g^2/2, E12 = g/2; J = 1
    np.testing.assert_allclose(s["E"][m], [[0.0, g * g / 2, g / 2]] * m.sum(), atol=EXACT)
    np.testing.assert_allclose(s["area_change"][m], 0.0, atol=EXACT)
    # principal directions of simple shear: 45 deg off the shear plane (tilted by g/2... to first order)
    th = 0.5 * math.atan2(g, -g * g / 2)
    np.testing.assert_allclose(np.abs(s["direction_max"][m] @ [math.cos(th), math.sin(th), 0.0]), 1.0, atol=1e-9)
    tri = triangle_deformation(pts, faces, u, normals=nrm)
    np.testing.assert_allclose(tri["vertex"]["E"], [[0.0, g * g / 2, g / 2]] * len(pts), atol=EXACT)


def test_cylinder_biaxial_stretch_exact():
    v, n, f = _cylinder()
    op = build_gauge_operator(v, n, 0.5)
    et, ez = 2e-4, 5e-4
    u = np.stack([et * v[:, 0], et * v[:, 1], ez * v[:, 2]], 1) * NM
    s = gauge_strain(op, u)
    assert op.valid.mean() > 0.9
    # a gauge cut by the cylinder's ends fits a plane tilted off the tangent plane (a one-sided
    # patch of a curved surface): exact away from the ends, O(tilt^2) at them
    m = op.valid & (np.abs(v[:, 2]) < 2.0 - 0.5)
    end = op.valid & ~m
    np.testing.assert_allclose(s["principal"][end, 0], ez + ez**2 / 2, rtol=1e-4)
    # circumferential and axial stretches are exact; axial is the larger one
    np.testing.assert_allclose(s["principal"][m, 0], ez + ez**2 / 2, atol=EXACT)
    np.testing.assert_allclose(s["principal"][m, 1], et + et**2 / 2, atol=EXACT)
    np.testing.assert_allclose(np.abs(s["direction_max"][m, 2]), 1.0, atol=1e-6)


def test_sphere_inflation_both_principal_dR_over_R(cap):
    v, n, f, op = cap
    R, dR = 12.0, 3e-3  # mm: 250 microstrain
    u = (v - [0.0, 0.0, -R]) / R * dR * NM
    s = gauge_strain(op, u)
    m = op.valid
    assert m.mean() > 0.9
    eps = dR / R
    np.testing.assert_allclose(s["principal"][m], eps + eps**2 / 2, atol=EXACT)
    tri = triangle_deformation(v, f, u, normals=n)
    np.testing.assert_allclose(tri["triangle"]["principal"], eps + eps**2 / 2, atol=1e-12)


def _rotation(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def test_finite_rigid_motion_zero_strain(cap):
    v, n, f, op = cap
    Q = _rotation([0.3, -0.5, 0.8], 0.4)  # 23 deg: a finite rotation
    t = np.array([0.2, -1.0, 3.0])  # mm
    u = (v @ Q.T + t - v) * NM
    s = gauge_strain(op, u)
    m = op.valid
    # displacements of millimetres, gradients ~0.4: zero to float64 rounding of the fit
    assert np.nanmax(np.abs(s["E"][m])) < 1e-10
    assert np.nanmax(np.abs(s["area_change"][m])) < 1e-10
    tri = triangle_deformation(v, f, u)
    assert np.nanmax(np.abs(tri["triangle"]["E"])) < 1e-12


def test_rigid_body_removal_leaves_strain_unchanged(cap):
    v, n, f, op = cap
    rng = np.random.default_rng(3)
    R = 12.0
    # a deformation (inflation with a meridional gradient) followed by a rigid motion
    w = 400.0 * (1 + 0.3 * v[:, 0] / R)  # nm
    u_def = w[:, None] * (v - [0.0, 0.0, -R]) / R + rng.normal(0, 2.0, v.shape)
    Q = _rotation([1.0, 0.2, 0.1], 2e-4)
    t_nm = np.array([150.0, -80.0, 40.0])
    u = ((v + u_def / NM) @ Q.T - v) * NM + t_nm
    u_back, Rf, tf = remove_rigid_body(v, u)
    s0 = gauge_strain(op, u)
    s1 = gauge_strain(op, u_back)
    m = op.valid
    np.testing.assert_allclose(s1["E"][m], s0["E"][m], atol=1e-13)  # strain ~1e-5: to rounding
    # what is removed is a rigid motion: applying the fit's inverse recovers u_def up to the
    # rigid part the deformation itself carries (fit on u_def alone gives the same residual)
    u_def_back, _, _ = remove_rigid_body(v, u_def)
    np.testing.assert_allclose(u_back, u_def_back, atol=1e-6)  # nm
    np.testing.assert_allclose(Rf @ Rf.T, np.eye(3), atol=1e-14)


def test_coarse_and_fine_mesh_same_strain():
    # a non-affine field on the same cap meshed at 0.2 and 0.05 mm: same gauge -> same strain
    # within the discretisation error (the gauge's sampling of a field varying over ~3 mm)
    def field(p):
        R = 12.0
        nrm = (p - [0.0, 0.0, -R]) / R
        w = 500.0 * np.cos(p[:, 0] / 3.0) * np.cos(p[:, 1] / 4.0)
        v = 60.0 * np.sin(p[:, 1] / 2.5)
        return w[:, None] * nrm + np.stack([v, 0.5 * v, np.zeros(len(p))], 1)

    out = []
    for h in (0.25, 0.08):
        v, n, _ = _cap(h, half_deg=20.0)
        op = build_gauge_operator(v, n, 0.6)
        s = gauge_strain(op, field(v))
        out.append((v, s, op))
    (vc, sc, opc), (vf, sf, opf) = out
    from scipy.spatial import cKDTree

    d, j = cKDTree(vf).query(vc)
    m = opc.valid & opf.valid[j] & (np.hypot(vc[:, 0], vc[:, 1]) < 4.0)
    scale = np.max(np.abs(sc["principal"][m]))
    diff = np.abs(sc["principal"][m] - sf["principal"][j[m]])
    # 2 % of the strain scale: the fine mesh's vertex is up to 0.05 mm off (gradient ~ 1 %)
    # and the two gauges sample the field at different points
    assert diff.max() < 0.02 * scale, (diff.max(), scale)


def test_sigma_propagation_matches_monte_carlo(plane):
    pts, nrm, faces, op = plane
    rng = np.random.default_rng(7)
    sig = np.array([3.0, 2.0, 5.0])  # nm per component
    u0 = np.stack([2e-4 * pts[:, 0], 1e-4 * pts[:, 1], np.zeros(len(pts))], 1) * NM
    trials = np.stack([gauge_strain(op, u0 + rng.normal(0, 1, u0.shape) * sig)["E"] for _ in range(300)])
    pred = gauge_strain(op, u0, np.broadcast_to(sig, u0.shape))["E_sigma"]
    m = op.valid & _interior(pts, 0.7)
    ratio = trials.std(axis=0)[m] / pred[m]
    # 300 trials: the sample std scatters by 1/sqrt(600) = 4 %; 12 % bounds it at ~3 sigma
    np.testing.assert_allclose(np.median(ratio, axis=0), 1.0, atol=0.12)
    ps = gauge_strain(op, u0, np.broadcast_to(sig, u0.shape))["principal_sigma"]
    E1 = np.stack([gauge_strain(op, u0 + rng.normal(0, 1, u0.shape) * sig)["principal"][:, 0] for _ in range(200)])
    np.testing.assert_allclose(np.median(E1.std(axis=0)[m] / ps[m, 0]), 1.0, atol=0.12)


def test_nan_support_and_strip_rejected():
    pts, nrm, faces = _plane()
    strip = np.abs(pts[:, 1]) < 0.1  # a 0.2 mm wide band: cannot fix d/dy
    op = build_gauge_operator(pts, nrm, 0.6, support_mask=strip, centre_mask=strip)
    assert not op.valid.any()
    s = gauge_strain(op, np.zeros((len(pts), 3)))
    assert np.isnan(s["E"]).all()


def test_strain_from_gradient_almansi_identity():
    rng = np.random.default_rng(2)
    basis = tangent_basis(rng.normal(size=(50, 3)))
    G = rng.normal(0, 0.05, (50, 3, 2))
    r = strain_from_gradient(G, basis, almansi=True)
    F = r["F"]
    Em = np.zeros((50, 2, 2))
    Em[:, 0, 0], Em[:, 1, 1], Em[:, 0, 1], Em[:, 1, 0] = r["E"][:, 0], r["E"][:, 1], r["E"][:, 2], r["E"][:, 2]
    np.testing.assert_allclose(Em, 0.5 * (r["C"] - np.eye(2)), atol=1e-14)
    # e = 1/2 (I - b^-1) in the deformed basis, b = F F^T restricted to it
    Fd = np.einsum("nki,nil->nkl", r["basis_deformed"], F)  # (2x2) F in the deformed basis
    b = Fd @ np.swapaxes(Fd, 1, 2)
    e = 0.5 * (np.eye(2) - np.linalg.inv(b))
    np.testing.assert_allclose(r["e"], np.stack([e[:, 0, 0], e[:, 1, 1], e[:, 0, 1]], -1), atol=1e-12)
    np.testing.assert_allclose(r["principal_almansi"], np.sort(np.linalg.eigvalsh(e), axis=1)[:, ::-1], atol=1e-12)
    np.testing.assert_allclose(r["J"], np.sqrt(np.linalg.det(r["C"])), atol=1e-13)
