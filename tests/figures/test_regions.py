"""Named regions on a synthetic spherical cap with known geometry (pure functions, no files)."""

from __future__ import annotations

import numpy as np
import pytest

from espi3d import regions as R

R_MM = 12.0  # sphere radius, about a human sclera's
THETA_MAX = np.radians(60.0)


@pytest.fixture(scope="module")
def cap():
    """A triangulated cap of a sphere about +z, apex at (0, 0, R): points, faces, normals."""
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(0)
    # stratified points in the (theta, phi) disk, triangulated in the plane of the azimuthal map
    n = 6000
    t = THETA_MAX * np.sqrt(rng.uniform(0, 1, n))
    p = rng.uniform(0, 2 * np.pi, n)
    t[0] = 0.0
    xy = np.stack([t * np.cos(p), t * np.sin(p)], 1)
    faces = Delaunay(xy).simplices
    normals = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], 1)
    return R_MM * normals, faces, normals, t


def test_apex_is_the_pole_and_the_region_a_disc(cap):
    pts, faces, nrm, t = cap
    assert R.apex_index(pts, nrm) == 0
    # the mean normal of a (randomly sampled) cap is its axis, up to the sampling
    assert np.degrees(np.arccos(R.shell_axis(nrm) @ [0, 0, 1])) < 2.0
    m = R.apex(pts, nrm, radius_mm=3.0, axis=(0, 0, 1))
    r_axis = np.linalg.norm(pts[:, :2], axis=1)
    np.testing.assert_array_equal(m, r_axis <= 3.0)
    with pytest.raises(ValueError, match="radius_mm"):
        R.apex(pts, nrm, radius_mm=0)


def test_limbus_is_the_outer_ring(cap):
    pts, faces, nrm, t = cap
    m = R.limbus(pts, nrm, width_mm=1.0, axis=(0, 0, 1))
    r_axis = np.linalg.norm(pts[:, :2], axis=1)
    assert m.any() and np.all(r_axis[m] >= r_axis.max() - 1.0)
    # restricted to a smaller covered part, the ring moves inward with it
    inner = t < np.radians(40)
    m2 = R.limbus(pts, nrm, width_mm=1.0, within=inner, axis=(0, 0, 1))
    assert not (m2 & ~inner).any() and r_axis[m2].max() == pytest.approx(r_axis[inner].max())


def test_geodesic_distance_is_the_arc_length(cap):
    pts, faces, nrm, t = cap
    d = R.geodesic_distance(pts, faces, 0)
    arc = R_MM * t
    far = arc > 2.0
    ratio = d[far] / arc[far]
    # mesh-edge paths are longer than the great circle, by a few per cent on a random triangulation
    assert 1.0 - 1e-9 <= ratio.min() and np.median(ratio) < 1.08
    bands = R.geodesic_bands(pts, faces, 0, (0.0, 3.0, 6.0))
    assert list(bands) == ["0-3 mm", "3-6 mm"]
    assert not (bands["0-3 mm"] & bands["3-6 mm"]).any()
    assert np.all(arc[bands["0-3 mm"]] < 3.0)
    with pytest.raises(ValueError, match="increasing"):
        R.geodesic_bands(pts, faces, 0, (3.0, 1.0))


def test_largest_component_drops_an_island(cap):
    pts, faces, nrm, t = cap
    island = np.array([[0, 1, 2]]) + len(pts)
    keep = R.largest_component(np.concatenate([faces, island]), len(pts) + 3)
    assert keep[: len(pts)].all() and not keep[len(pts):].any()


def test_polygon_world_and_image(cap):
    pts, faces, nrm, t = cap
    square = np.array([[0, 0], [4, 0], [4, 4], [0, 4]], float)
    m = R.polygon_world(pts, square, normals=nrm)
    np.testing.assert_array_equal(m, (pts[:, 0] > 0) & (pts[:, 0] < 4) & (pts[:, 1] > 0) & (pts[:, 1] < 4))
    # a polygon given by 3D points is projected along the axis first
    m3 = R.polygon_world(pts, np.c_[square, np.full(4, 50.0)])
    np.testing.assert_array_equal(m, m3)
    # on a camera image: pixels are x = column, y = row; only vertices the camera sees count
    px = np.stack([100 + 10 * pts[:, 0], 80 - 10 * pts[:, 1]], 1)
    seen = pts[:, 0] < 2
    mi = R.polygon_image(px, seen, np.array([[100, 80], [140, 80], [140, 40], [100, 40]], float))
    np.testing.assert_array_equal(mi, m & seen)
    with pytest.raises(ValueError, match="polygon_xy"):
        R.polygon_image(px, seen, square[:2])


def test_standard_regions_are_inside_the_covered_part(cap):
    pts, faces, nrm, t = cap
    covered = t < np.radians(55)
    regs = R.standard_regions(pts, faces, nrm, covered, apex_radius_mm=2.0, limbus_width_mm=1.0,
                              band_edges_mm=(0.0, 4.0, 8.0))
    assert list(regs) == ["apex / ONH", "limbus", "band 0-4 mm", "band 4-8 mm"]
    for m in regs.values():
        assert m.any() and not (m & ~covered).any()


def test_bands_from_a_chosen_point(cap):
    pts, faces, nrm, t = cap
    origin = pts[np.argmax(pts[:, 0])]  # the rim at +x
    regs = R.standard_regions(pts, faces, nrm, np.ones(len(pts), bool), band_edges_mm=(0.0, 2.0), band_origin_mm=origin)
    near = regs["band 0-2 mm"]
    assert near.any() and np.all(np.linalg.norm(pts[near] - origin, axis=1) < 2.0)


def test_display_mesh_of_a_child_process_is_the_same(cap, caplog):
    # a large mesh is simplified by a child process (fast-simplification never frees its arrays):
    # the same call on the same arrays, so the same display mesh as in this process
    from espi3d.figures import decimate

    pts, faces, nrm, _ = cap
    here = decimate(pts, faces, nrm, 1500)
    with caplog.at_level("INFO", logger="espi3d.figures._common"):
        child = decimate(pts, faces, nrm, 1500, in_process_faces=0)
    assert "in this process" not in caplog.text  # the child did it (no fallback)
    assert abs(len(here.points_mm) - 1500) < 300
    np.testing.assert_array_equal(child.points_mm, here.points_mm)
    np.testing.assert_array_equal(child.faces, here.faces)
    np.testing.assert_array_equal(child.index, here.index)
