"""The rig's true strain (espi3d.rig.true_strain) against the gauge fit of its true displacement."""

from __future__ import annotations

import numpy as np
import pytest

from espi3d.rig import RigConfig, true_displacement, true_strain
from espi3d.rig.specimens import build_specimen, specimen_mesh
from espi3d.rig.strain_truth import true_surface
from espi3d.strain import build_gauge_operator, gauge_strain


@pytest.fixture(scope="module")
def ball():
    cfg = RigConfig.preset("ball", small=True)
    v, n, f = specimen_mesh(build_specimen("ball"), 0.2)
    keep = v[:, 2] > -8.0  # the upper cap, well inside the clamp
    return cfg, v[keep], n[keep]


def test_true_strain_matches_gauge_fit_of_true_field(ball):
    cfg, v, n = ball
    last = cfg.n_states - 1
    op = build_gauge_operator(v, n, 0.6)
    fit = gauge_strain(op, true_displacement(cfg, v, last))
    ts = true_strain(cfg, v, last, basis=op.basis)
    m = op.valid
    scale = np.max(np.abs(ts["principal"][m]))
    assert scale > 1e-6  # a real strain: the small rig peaks at 350 nm on a 12 mm ball
    # the gauge's smoothing of a field that varies over millimetres: well under 2 % of the scale
    assert np.max(np.abs(fit["principal"][m] - ts["principal"][m])) < 0.02 * scale
    # directions where the principal strains differ by > 10 % of the scale (a tenth of the cap)
    aniso = m & ((ts["principal"][:, 0] - ts["principal"][:, 1]) > 0.1 * scale)
    assert aniso.mean() > 0.05
    cosang = np.abs(np.sum(fit["direction_max"] * ts["direction_max"], axis=1))
    assert np.degrees(np.arccos(np.clip(cosang[aniso], 0, 1))).max() < 5.0


def test_true_strain_states_and_basis(ball):
    cfg, v, n = ball
    zero = true_strain(cfg, v[:50], 0)
    np.testing.assert_allclose(zero["E"], 0.0, atol=1e-15)  # the reference state
    many = true_strain(cfg, v[:50], np.arange(cfg.n_states))
    assert many["E"].shape == (cfg.n_states, 50, 3) and many["direction_max"].shape == (cfg.n_states, 50, 3)
    one = true_strain(cfg, v[:50], 5)
    np.testing.assert_allclose(many["E"][5], one["E"], rtol=1e-12)
    # principal values do not depend on the basis the tensor is expressed in
    rot = one["basis"][:, ::-1].copy()
    rot[:, 1] *= -1  # (e2, -e1): still right-handed
    other = true_strain(cfg, v[:50], 5, basis=rot)
    np.testing.assert_allclose(other["principal"], one["principal"], atol=1e-15)


def test_true_surface_projects_onto_the_primitives():
    spec = build_specimen("sclera")
    rng = np.random.default_rng(0)
    th = rng.uniform(0.2, 0.9, 200)
    ph = rng.uniform(0, 2 * np.pi, 200)
    on = np.stack([12 * np.sin(th) * np.cos(ph), 12 * np.sin(th) * np.sin(ph), -12 + 12 * np.cos(th)], 1)
    nrm = (on - [0, 0, -12]) / 12
    s, nn, d = true_surface(spec, on + 0.01 * nrm)
    np.testing.assert_allclose(s, on, atol=1e-9)
    np.testing.assert_allclose(nn, nrm, atol=1e-9)
    np.testing.assert_allclose(d, 0.01, atol=1e-9)
