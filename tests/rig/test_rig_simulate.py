"""Self-consistency of the virtual rig on the --small sclera experiment (ground truth vs data)."""

from __future__ import annotations

import json
import math

import cv2  # noqa: F401  (before anything that may import pycolmap)
import h5py
import numpy as np
import pytest

from espi3d.camera import load_cameras
from espi3d.experiment import load_experiment
from espi3d.rig import RigConfig, simulate, true_displacement, true_phase
from espi3d.rig.espi import pixel_geometry
from espi3d.rig.specimens import build_specimen, cast_rays


@pytest.fixture(scope="module")
def small_sclera(tmp_path_factory):
    out = tmp_path_factory.mktemp("rig") / "sclera"
    cfg = RigConfig.preset("sclera", small=True, seed=3)
    simulate(out, cfg)
    return out, cfg


def test_loads_as_an_experiment(small_sclera):
    root, cfg = small_sclera
    exp = load_experiment(root)
    assert exp.n_states == cfg.states
    assert exp.camera_names == ["cam1", "cam2", "cam3", "cam4"]
    assert len(exp.multiview_images("cam1")) == cfg.positions
    assert exp.table_angles_deg[-1] == 0.0
    with exp.espi_stack("cam2") as st:
        assert st.shape == (cfg.states, 4, cfg.height_px, cfg.width_px)


def test_pixel_points_project_onto_their_pixels(small_sclera):
    """Each pixel's surface point projects back onto that pixel's centre with the truth camera."""
    root, cfg = small_sclera
    cams = load_cameras(root / "truth" / "cameras.json")
    spec = build_specimen("sclera")
    for name, cam in cams.items():
        geo = pixel_geometry(cfg, spec, cam)
        rows, cols = np.nonzero(geo.specimen)
        assert len(rows) > 0.08 * cam.width * cam.height  # the specimen fills a good part of the view
        xy, _ = cam.project(geo.points_mm[rows, cols])
        err = np.abs(xy - np.stack([cols + 0.5, rows + 0.5], axis=1))
        assert err.max() < 1e-6  # px: same camera model for rendering and truth


def test_truth_points_are_seen_where_they_project(small_sclera):
    """A truth point's projection casts a ray that hits the point itself when it is visible."""
    root, cfg = small_sclera
    cams = load_cameras(root / "truth" / "cameras.json")
    spec = build_specimen("sclera")
    with h5py.File(root / "truth" / "displacement.h5") as f:
        pts = f["points_mm"][::7]
        nrm = f["normals"][::7]
    for cam in cams.values():
        xy, _ = cam.project(pts)
        inside = cam.in_image(xy)
        o, d = cam.pixel_to_ray(xy[inside])
        t, idx, _ = cast_rays(spec, o, d)
        hit = o + t[:, None] * d
        dist = np.linalg.norm(hit - pts[inside], axis=1)
        facing = np.sum(nrm[inside] * (o - pts[inside]), axis=1) > 0
        seen = dist < 1e-6  # mm
        # Visible points are hit exactly, never a few microns off; back-facing points are only
        # seen on the rim where the stump's side meets its top (a shared edge).
        assert seen.sum() > 0.4 * inside.sum()
        odd = pts[inside][seen & ~facing]
        onh = spec.features["onh"]
        r_edge = np.hypot(odd[:, 0] - onh["center_xy_mm"][0], odd[:, 1] - onh["center_xy_mm"][1])
        assert np.all(np.abs(r_edge - onh["radius_mm"]) < 0.1)  # mm: on the stump's top edge
        assert np.all(np.abs(odd[:, 2] - onh["top_z_mm"]) < 0.1)
        near_miss = (dist >= 1e-6) & (dist < 1e-2)  # only at occluding edges
        assert np.mean(near_miss) < 2e-3, np.mean(near_miss)


def _four_step(frames, step_rad):
    """Least-squares phase and modulation of N phase-stepped frames (N, H, W), docs convention."""
    d = np.arange(frames.shape[0]) * step_rad
    f = frames.astype(np.float64)
    s = np.tensordot(np.sin(d), f, axes=1)
    c = np.tensordot(np.cos(d), f, axes=1)
    return np.arctan2(-s, c), 2.0 / frames.shape[0] * np.hypot(s, c)


def _wrap(a):
    return np.angle(np.exp(1j * a))


def test_espi_phase_matches_truth(small_sclera):
    """Eq. (1) on the frames, minus state 0, equals (2 pi / lambda) e_k . u within the noise."""
    root, cfg = small_sclera
    exp = load_experiment(root)
    cams = load_cameras(root / "truth" / "cameras.json")
    spec = build_specimen("sclera")
    rig = json.loads((root / "truth" / "rig.json").read_text())
    for name in exp.camera_names:
        cam = cams[name]
        geo = pixel_geometry(cfg, spec, cam)
        m = geo.specimen
        pts = geo.points_mm[m]
        e = geo.sensitivity[m]
        with exp.espi_stack(name) as st:
            f0 = st.read(0)
            phi0, b0 = _four_step(f0, exp.phase_step_rad)
            for s in (1, exp.n_states // 2, exp.n_states - 1):
                fs = st.read(s)
                phis, bs = _four_step(fs, exp.phase_step_rad)
                u = true_displacement(rig, pts, s)
                truth = exp.phase_sign * 2 * math.pi / exp.wavelength_nm * np.sum(e * u, axis=1)
                # Well-modulated: fringe amplitude >= 15 DN in both states, no clipped frame.
                good = (b0[m] > 15) & (bs[m] > 15)
                for fr in (f0, fs):
                    good &= (fr.max(axis=0)[m] < 255) & (fr.min(axis=0)[m] > 0)
                assert good.mean() > 0.3
                err = np.abs(_wrap(phis[m] - phi0[m] - truth))[good]
                # 2 DN noise on >= 15 DN fringes: <= 0.13 rad per pixel (difference of two
                # states); decorrelation adds a little at the last state.
                assert np.median(err) < 0.06, (name, s, np.median(err))
                assert np.percentile(err, 95) < 0.3, (name, s, np.percentile(err, 95))
        # The public per-pixel truth agrees with the one computed here.
        tp = true_phase(root, name, exp.n_states - 1)
        np.testing.assert_allclose(tp[m], truth, rtol=1e-9, atol=1e-9)
        assert np.all(np.isnan(tp[~m]))
        # Pixels that see no specimen carry no fringes: the phase does not move there.
        bg = ~m & (b0 < 2)
        assert bg.mean() > 0.3


def test_displacement_wraps_but_increments_stay_small(small_sclera):
    root, cfg = small_sclera
    with h5py.File(root / "truth" / "displacement.h5") as f:
        u = f["u_nm"][:]
        pts = f["points_mm"][:]
        iop = f["iop_mmhg"][:]
        assert np.all(np.diff(f["time_s"][:]) > 0)
    assert iop[0] == cfg.iop_start_mmhg and iop[-1] > 29.0
    assert np.all(u[0] == 0)
    lam = cfg.wavelength_nm
    assert np.linalg.norm(u[-1], axis=1).max() > lam / 2
    # Temporal unwrapping is possible: per-state increments along every sensitivity vector
    # stay below lambda / 4 (|e| < 2, so |du| < lambda / 8 is sufficient).
    assert np.abs(np.diff(u, axis=0)).sum(axis=2).max() * 2 < lam / 4 * 2
    cams = load_cameras(root / "truth" / "cameras.json")
    for cam in cams.values():
        o = cam.center_mm - pts
        e = o / np.linalg.norm(o, axis=1, keepdims=True) - np.array(cfg.illumination_direction)
        de = np.abs(np.diff(np.einsum("snk,nk->sn", u, e), axis=0))
        assert de.max() < lam / 4
    # The public evaluator agrees with the stored truth.
    np.testing.assert_allclose(true_displacement(root, pts[:500], len(u) - 1), u[-1, :500], rtol=1e-5, atol=1e-3)


def _cross_centre(img, xy0, radius_px):
    """Sub-pixel centre of the dark cross of a marker near ``xy0`` (darkness-weighted centroid)."""
    rows, cols = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    xc, yc = cols + 0.5, rows + 0.5
    c = np.asarray(xy0, dtype=np.float64)
    for _ in range(5):
        win = (xc - c[0]) ** 2 + (yc - c[1]) ** 2 < radius_px**2
        level = np.median(img[win])  # the red disk dominates the window
        w = np.clip(level - img.astype(np.float64) - 6.0, 0, None) * win
        c = np.array([np.sum(w * xc), np.sum(w * yc)]) / np.sum(w)
    return c


def test_markers_project_where_they_are_drawn(small_sclera):
    root, cfg = small_sclera
    exp = load_experiment(root)
    cams = load_cameras(root / "truth" / "cameras.json")
    for name, cam in cams.items():
        img = cv2.imread(str(exp.multiview_images(name)[-1]), cv2.IMREAD_GRAYSCALE)
        for mid, X in exp.gcp_mm.items():
            xy, z = cam.project(X[None])
            r_px = 2.5 * cam.intrinsics["fx"] / z[0]
            found = _cross_centre(img, xy[0], 0.75 * r_px)
            assert np.linalg.norm(found - xy[0]) < 0.5, (name, mid, found, xy[0])  # px


def _tiny(seed, **kw):
    kw = {"positions": 3, "states": 3, **kw}
    return RigConfig.preset("ball", small=True, seed=seed, width_px=160, height_px=128, pixel_size_um=38.4, **kw)


def _tree_bytes(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_same_seed_same_bytes_different_seed_differs(tmp_path):
    a = _tree_bytes(simulate(tmp_path / "a", _tiny(5)))
    b = _tree_bytes(simulate(tmp_path / "b", _tiny(5)))
    c = _tree_bytes(simulate(tmp_path / "c", _tiny(6)))
    assert a.keys() == b.keys() == c.keys()
    assert all(a[k] == b[k] for k in a)
    assert a["multiview/cam1/0000.png"] != c["multiview/cam1/0000.png"]
    assert a["espi/cam1.h5"] != c["espi/cam1.h5"]


def test_png_frames_and_refusing_a_non_empty_folder(tmp_path):
    from espi3d.cli import main

    root = simulate(tmp_path / "png", _tiny(1, espi_format="png"))
    exp = load_experiment(root)
    with exp.espi_stack("cam3") as st:
        assert st.shape == (3, 4, 128, 160)
    assert main(["simulate", "--specimen", "ball", "--small", "--out", str(root)]) == 2


def test_force_replaces_a_previous_simulation(tmp_path):
    root = simulate(tmp_path / "f", _tiny(2))
    simulate(root, _tiny(2, positions=4, states=2), force=True)
    exp = load_experiment(root)
    assert len(exp.multiview_images("cam1")) == 4 and exp.n_states == 2
