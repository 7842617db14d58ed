"""Analytic specimens of the virtual rig: ray casting, surface sampling and meshing.

A scene is a list of :class:`Primitive` surfaces in the *specimen frame* (the world frame at
the measuring position, table angle 0): spherical zones, vertical cylinders, horizontal annuli
and the rectangular target plate. Rays are cast against all of them and the nearest hit wins,
so a specimen is simply the union of its outer surfaces. Only the outer side of each surface is
ever seen (the cameras look down on shells that sit on a mount).

Specimens (all with the apex near the origin):

* ``sclera``: a posterior scleral shell, a spherical cap of radius 12 mm and half-angle 68 deg,
  with an optic-nerve-head stump (a cylinder 1.5 mm in radius, 1.2 mm high) 1.3 mm off the apex.
* ``cornea``: a corneal cap of radius 7.8 mm (limbus diameter 11.5 mm) meeting a scleral band of
  radius 12 mm at the limbal ring (a crease), down to 60 deg on the scleral sphere.
* ``ball``: the 23.90 mm ball bearing, seen down to 20 deg below its equator, in a cup.
* ``pyramid``: a step pyramid, four stacked cylinders (radii 12, 9, 6, 3 mm, 2.5 mm each).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ._kernels import _cast_many

__all__ = ["Primitive", "Specimen", "build_specimen", "cast_rays", "MATERIAL_PAINT", "MATERIAL_MOUNT", "MATERIAL_PLATE",
           "scene_mesh"]

MATERIAL_PAINT = 0  # specimen surface, TiO2 paint
MATERIAL_MOUNT = 1  # chamber and clamp ring
MATERIAL_PLATE = 2  # target plate with its printed pattern and the markers

_KINDS = ("sphere", "cylinder", "disk", "rect", "cone", "tdisk")


@dataclass(frozen=True)
class Primitive:
    """One outer surface of the scene.

    kind ``sphere``: params (cx, cy, cz, R, zmin, zmax), the zone of the sphere with z in range.
    kind ``cylinder``: params (ax, ay, r, z0, z1), a vertical cylinder's side.
    kind ``disk``: params (ax, ay, z, r_in, r_out), a horizontal annulus facing up.
    kind ``rect``: params (z, hx, hy), a horizontal rectangle centred on the Z axis facing up.
    kind ``cone``: params (tx, ty, tz, ax, ay, az, r, k, L), a truncated cone's side about any
    axis: top centre T, unit axis a (out of the top), radius ``r + k s`` at ``s`` in [0, L] mm
    down the axis from T (k = tan of the flank's angle to the axis; 0: a cylinder).
    kind ``tdisk``: params (tx, ty, tz, ax, ay, az, r), a disk of radius r centred on T facing a.
    """

    kind: str
    params: tuple[float, ...]
    material: int
    specimen: bool


@dataclass(frozen=True)
class Specimen:
    """A specimen, its mount and the target plate, in the specimen frame (mm)."""

    name: str
    primitives: tuple[Primitive, ...]
    plate_z_mm: float  # height of the target plate's top
    markers_mm: dict  # marker id -> (3,) centre of the marker, on the plate
    marker_radius_mm: float  # radius of the red disk
    cross_half_width_mm: float  # half width of the black cross's arms
    aim_z_mm: float  # default height of the cameras' aim point
    # Shell model of the displacement field: polar angle theta measured at ``shell_center``
    # from +Z, clamped edge at ``base_angle_rad``.
    shell_center_mm: tuple[float, float, float]
    shell_radius_mm: float
    base_angle_rad: float
    features: dict = field(default_factory=dict)  # local high-gradient features (ONH, limbus)

    @property
    def specimen_primitives(self) -> tuple[Primitive, ...]:
        return tuple(p for p in self.primitives if p.specimen)


def _cap_z(R: float, cz: float, angle_deg: float) -> float:
    return cz + R * math.cos(math.radians(angle_deg))


def build_specimen(name) -> Specimen:
    """The scene of specimen ``name`` (one of ``sclera``, ``cornea``, ``ball``, ``pyramid``).

    ``name`` may also be a :class:`~espi3d.rig.config.RigConfig`: its specimen with the
    geometry options of the rig family (``rim_angle_deg``, ``field_base_angle_deg`` and the
    ``stump_*`` fields); a plain name gives the default geometry.
    """
    geo = _geometry(name)
    name = geo["specimen"]
    marker_xy = 13.0
    plate_half = 18.0
    prims: list[Primitive] = []
    features: dict = {}
    if name == "sclera":
        # The conical washer clamps the shell 60 deg from the posterior pole: what lies
        # below is inside the chamber and seen by no camera.
        R, cz, half = 12.0, -12.0, _or(geo["rim_angle_deg"], 60.0)
        zb = _cap_z(R, cz, half)
        rb = R * math.sin(math.radians(half))
        prims.append(Primitive("sphere", (0.0, 0.0, cz, R, zb, cz + R + 1.0), MATERIAL_PAINT, True))
        # ONH stump: a cut nerve, slightly off the apex (nasal), its axis vertical by default.
        _stump(prims, features, geo, (0.0, 0.0, cz, R), 1.2)
        plate_z = zb - 4.5
        _mount(prims, rb, zb, plate_z)
        shell = ((0.0, 0.0, cz), R, math.radians(_or(geo["field_base_angle_deg"], half)))
    elif name == "cornea":
        Rc, Rs, rl = 7.8, 12.0, 5.75
        czc = -Rc
        zl = czc + math.sqrt(Rc * Rc - rl * rl)
        czs = zl - math.sqrt(Rs * Rs - rl * rl)
        band = _or(geo["rim_angle_deg"], 60.0)
        zb = _cap_z(Rs, czs, band)
        rb = Rs * math.sin(math.radians(band))
        prims.append(Primitive("sphere", (0.0, 0.0, czc, Rc, zl, 1.0), MATERIAL_PAINT, True))
        prims.append(Primitive("sphere", (0.0, 0.0, czs, Rs, zb, zl), MATERIAL_PAINT, True))
        features["limbus"] = {"radius_mm": rl, "z_mm": zl, "muscle_azimuth_deg": 200.0}
        _stump(prims, features, geo, (0.0, 0.0, czc, Rc), 0.0)
        plate_z = zb - 6.0
        _mount(prims, rb, zb, plate_z)
        shell = ((0.0, 0.0, czs), Rs, math.radians(_or(geo["field_base_angle_deg"], band)))
    elif name == "ball":
        R = 23.90 / 2
        cz = -R
        below = _or(geo["rim_angle_deg"], 110.0)  # polar angle of the cup's rim
        zb = _cap_z(R, cz, below)
        rb = R * math.sin(math.radians(below))
        prims.append(Primitive("sphere", (0.0, 0.0, cz, R, zb, 1.0), MATERIAL_PAINT, True))
        _stump(prims, features, geo, (0.0, 0.0, cz, R), 0.0)
        plate_z = zb - 3.0
        prims.append(Primitive("cylinder", (0.0, 0.0, rb, plate_z, zb), MATERIAL_MOUNT, False))
        shell = ((0.0, 0.0, cz), R, math.radians(_or(geo["field_base_angle_deg"], below)))
        # Farther out: the ball (19 mm above the plate) would hide part of the far marker.
        marker_xy, plate_half = 15.5, 20.5
    elif name == "pyramid":
        if any(geo[k] is not None for k in ("rim_angle_deg", "field_base_angle_deg")) or geo["stump_height_mm"]:
            raise ValueError("the pyramid has no shell rim or stump options")
        radii, step = (12.0, 9.0, 6.0, 3.0), 2.5
        plate_z = -step * len(radii)
        for i, r in enumerate(radii):
            z0 = plate_z + i * step
            z1 = z0 + step
            prims.append(Primitive("cylinder", (0.0, 0.0, r, z0, z1), MATERIAL_PAINT, True))
            r_in = radii[i + 1] if i + 1 < len(radii) else 0.0
            prims.append(Primitive("disk", (0.0, 0.0, z1, r_in, r), MATERIAL_PAINT, True))
        shell = ((0.0, 0.0, -14.0), 14.0, math.radians(70.0))
        marker_xy = 13.5
    else:
        raise ValueError(f"unknown specimen {name!r}; allowed: sclera, cornea, ball, pyramid")
    prims.append(Primitive("rect", (plate_z, plate_half, plate_half), MATERIAL_PLATE, False))
    # Near the plate's corners but not 90 deg apart: a square layout would leave the GCP
    # assignment (Eq. 4) four-fold ambiguous, as four identical markers are (unless coded, or
    # the experiment names the marker nearest the first camera).
    r_marker = math.sqrt(2.0) * marker_xy
    layout = (225.0, 315.0, 45.0, 135.0) if geo["marker_layout"] == "square" else (225.0, 308.0, 45.0, 143.0)
    markers = {
        f"M{i + 1}": np.array([r_marker * math.cos(math.radians(a)), r_marker * math.sin(math.radians(a)), plate_z])
        for i, a in enumerate(layout)
    }
    return Specimen(
        name=name,
        primitives=tuple(prims),
        plate_z_mm=plate_z,
        markers_mm=markers,
        marker_radius_mm=2.5,
        cross_half_width_mm=0.2,
        aim_z_mm=plate_z + 1.5,  # centres the four markers in the image
        shell_center_mm=shell[0],
        shell_radius_mm=shell[1],
        base_angle_rad=shell[2],
        features=features,
    )


_GEOMETRY_FIELDS = ("rim_angle_deg", "field_base_angle_deg", "stump_height_mm", "stump_radius_mm", "stump_tilt_deg",
                    "stump_tilt_azimuth_deg", "stump_flank_deg", "marker_layout")


def _geometry(spec) -> dict:
    """The specimen's name and its geometry options (None: the specimen's default) of a name or a config."""
    if isinstance(spec, str):
        return {"specimen": spec, **{k: None for k in _GEOMETRY_FIELDS}}
    return {"specimen": spec.specimen, **{k: getattr(spec, k) for k in _GEOMETRY_FIELDS}}


def geometry_key(spec) -> tuple:
    """Hashable key of a specimen's geometry (name or config): equal keys build equal scenes."""
    g = _geometry(spec)
    return (g["specimen"],) + tuple(g[k] for k in _GEOMETRY_FIELDS)


def _or(value, default):
    return default if value is None else value


def _stump(prims: list, features: dict, geo: dict, sphere: tuple, default_height_mm: float) -> None:
    """The optic-nerve-head stump on the sphere ``(cx, cy, cz, R)``, 1.3 mm off the apex (nasal).

    A vertical cylinder with a flat top (the default sclera) or, tilted or with sloping flanks,
    a truncated cone about its axis with a disk on top. ``stump_radius_mm`` is the radius where
    the axis meets the sphere; ``stump_flank_deg`` the flank's angle to the axis (the radius
    shrinks towards the top); the cone continues into the sphere until its bottom circle is
    buried (the part inside is hidden).
    """
    h = _or(geo["stump_height_mm"], default_height_mm)
    if h <= 0:
        return
    cx, cy, cz, R = sphere
    ox, oy, orad = 1.3, 0.4, _or(geo["stump_radius_mm"], 1.5)
    tilt, flank = _or(geo["stump_tilt_deg"], 0.0), _or(geo["stump_flank_deg"], 0.0)
    if tilt == 0.0 and flank == 0.0:
        zs = cz + math.sqrt(R * R - (math.hypot(ox, oy) + orad) ** 2)  # lowest sphere point under it
        ztop = cz + math.sqrt(R * R - ox * ox - oy * oy) + h
        prims.append(Primitive("cylinder", (ox, oy, orad, zs - 0.05, ztop), MATERIAL_PAINT, True))
        prims.append(Primitive("disk", (ox, oy, ztop, 0.0, orad), MATERIAL_PAINT, True))
        features["onh"] = {"center_xy_mm": [ox, oy], "radius_mm": orad, "top_z_mm": ztop}
        return
    if not 0.0 <= flank < 60.0 or abs(tilt) >= 60.0:
        raise ValueError(f"stump_flank_deg must be in [0, 60) and |stump_tilt_deg| < 60, got {flank}, {tilt}")
    az = math.radians(_or(geo["stump_tilt_azimuth_deg"], 0.0))
    a = np.array([math.sin(math.radians(tilt)) * math.cos(az), math.sin(math.radians(tilt)) * math.sin(az),
                  math.cos(math.radians(tilt))])
    base = np.array([ox, oy, cz + math.sqrt(R * R - (ox - cx) ** 2 - (oy - cy) ** 2)])
    k = math.tan(math.radians(flank))
    top = base + h * a
    r_top = orad - k * h
    if r_top < 0.2:
        raise ValueError(f"the stump's top radius {r_top:.2f} mm is < 0.2 mm: lower stump_flank_deg or the height")
    e1, e2 = _perp_basis(a)
    ring = np.linspace(0.0, 2 * math.pi, 72, endpoint=False)
    L = h + 0.2
    while True:  # deep enough that the cone's bottom circle lies inside the sphere
        r_b = r_top + k * L
        circle = top - L * a + r_b * (np.cos(ring)[:, None] * e1 + np.sin(ring)[:, None] * e2)
        if np.all(np.linalg.norm(circle - [cx, cy, cz], axis=1) < R - 0.02) or L > 10 * h + 5:
            break
        L += 0.1
    params = tuple(float(x) for x in (*top, *a))
    prims.append(Primitive("cone", params + (float(r_top), float(k), float(L)), MATERIAL_PAINT, True))
    prims.append(Primitive("tdisk", params + (float(r_top),), MATERIAL_PAINT, True))
    features["onh"] = {"center_xy_mm": [ox, oy], "radius_mm": orad, "top_z_mm": float(top[2]),
                       "top_mm": top.tolist(), "axis": a.tolist(), "height_mm": h, "top_radius_mm": r_top,
                       "tilt_deg": tilt, "flank_deg": flank}


def _perp_basis(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors completing the unit vector ``a`` to a right-handed orthonormal basis."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(a, ref)
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(a, e1)


def _mount(prims: list, rb: float, zb: float, plate_z: float) -> None:
    """Clamp ring (annulus) at the shell's base and the chamber (cylinder) down to the plate."""
    rc = rb + 1.0
    prims.append(Primitive("disk", (0.0, 0.0, zb, rb, rc), MATERIAL_MOUNT, False))
    prims.append(Primitive("cylinder", (0.0, 0.0, rc, plate_z, zb), MATERIAL_MOUNT, False))


# --- ray casting -------------------------------------------------------------------------------
_KIND_CODE = {k: i for i, k in enumerate(_KINDS)}


def scene_arrays(specimen: Specimen) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The primitives as arrays for the compiled ray caster: kinds (K,), params (K, 6), materials (K,)."""
    kinds = np.array([_KIND_CODE[p.kind] for p in specimen.primitives], dtype=np.int64)
    params = np.zeros((len(kinds), max(6, max(len(p.params) for p in specimen.primitives))))
    for i, p in enumerate(specimen.primitives):
        params[i, : len(p.params)] = p.params
    mats = np.array([p.material for p in specimen.primitives], dtype=np.int64)
    return kinds, params, mats








def cast_rays(specimen: Specimen, origin_mm: np.ndarray, directions: np.ndarray):
    """Nearest hit of rays from one origin against the scene (specimen frame).

    Parameters
    ----------
    specimen : Specimen
    origin_mm : (3,) ndarray
        Common ray origin (a camera centre), mm.
    directions : (N, 3) ndarray
        Unit ray directions.

    Returns
    -------
    t_mm : (N,) ndarray
        Distance to the hit, inf where the ray meets nothing.
    index : (N,) int ndarray
        Index of the primitive hit in ``specimen.primitives``, -1 for none.
    normals : (N, 3) ndarray
        Outward unit normals at the hits (0 where nothing is hit).
    """
    o = np.ascontiguousarray(origin_mm, dtype=np.float64).reshape(3)
    d = np.ascontiguousarray(directions, dtype=np.float64).reshape(-1, 3)
    kinds, params, _ = scene_arrays(specimen)
    t = np.empty(len(d))
    k = np.empty(len(d), dtype=np.int64)
    n = np.empty((len(d), 3))
    _cast_many(o, d, kinds, params, t, k, n)
    return t, k, n


# --- surface sampling and meshing --------------------------------------------------------------
def _hidden(specimen: Specimen, k: int, pts: np.ndarray) -> np.ndarray:
    """Points of primitive ``k`` that lie inside another specimen part (never visible)."""
    hidden = np.zeros(len(pts), dtype=bool)
    onh = specimen.features.get("onh")
    if onh is None:
        return hidden
    prim = specimen.primitives[k]
    ox, oy = onh["center_xy_mm"]
    cone = next((p for p in specimen.primitives if p.kind == "cone"), None)
    if prim.kind == "sphere" and cone is not None:
        hidden |= _inside_cone(cone.params, pts)
    elif prim.kind == "sphere":
        hidden |= (pts[:, 0] - ox) ** 2 + (pts[:, 1] - oy) ** 2 < onh["radius_mm"] ** 2
    elif prim.kind in ("cylinder", "cone") and prim.specimen:
        sph = next(p for p in specimen.primitives if p.kind == "sphere")
        cx, cy, cz, R = sph.params[:4]
        hidden |= np.sum((pts - [cx, cy, cz]) ** 2, axis=1) < R * R
    return hidden


def _inside_cone(p, pts: np.ndarray) -> np.ndarray:
    """(N,) bool: the points lie inside the truncated cone of params ``p`` (kind ``cone``)."""
    top, a, r, k, L = np.asarray(p[:3]), np.asarray(p[3:6]), p[6], p[7], p[8]
    w = pts - top
    s = -(w @ a)
    perp = np.linalg.norm(w + s[:, None] * a, axis=1)
    return (s >= 0) & (s <= L) & (perp < r + k * s)


def _cone_surface(p, h: float, stations=None):
    """Vertices (N,3) and outward normals (N,3) of a cone's side on rings, and the ring counts."""
    top, a, r, k, L = np.asarray(p[:3]), np.asarray(p[3:6]), p[6], p[7], p[8]
    e1, e2 = _perp_basis(a)
    s = np.linspace(0.0, L, max(2, int(math.ceil(L / h)) + 1)) if stations is None else stations
    nph = max(8, int(math.ceil(2 * math.pi * (r + k * L) / h)))
    ph = np.linspace(0, 2 * math.pi, nph, endpoint=False)
    S, P = np.meshgrid(s, ph, indexing="ij")
    radial = np.cos(P)[..., None] * e1 + np.sin(P)[..., None] * e2
    v = top - S[..., None] * a + (r + k * S)[..., None] * radial
    n = (radial + k * a) / math.sqrt(1.0 + k * k)
    return v.reshape(-1, 3), n.reshape(-1, 3), len(s), nph


def _tdisk_rings(p, h: float):
    """Rings of a tilted disk: [(points (m,3), normals (m,3)), ...] from the centre outwards."""
    top, a, r = np.asarray(p[:3]), np.asarray(p[3:6]), p[6]
    e1, e2 = _perp_basis(a)
    out = []
    for rr in np.linspace(0.0, r, max(2, int(math.ceil(r / h)) + 1)):
        m = max(1, int(math.ceil(2 * math.pi * rr / h)))
        ph = np.arange(m) * 2 * math.pi / m
        out.append((top + rr * (np.cos(ph)[:, None] * e1 + np.sin(ph)[:, None] * e2), np.tile(a, (m, 1))))
    return out


def _grid_surface(prim: Primitive, h: float):
    """Vertices (N,3), normals (N,3) and triangles (M,3) of a primitive, spacing about ``h``."""
    p = prim.params
    if prim.kind == "sphere":
        cx, cy, cz, R, zmin, zmax = p
        th0 = math.acos(np.clip((min(zmax, cz + R) - cz) / R, -1, 1))
        th1 = math.acos(np.clip((max(zmin, cz - R) - cz) / R, -1, 1))
        nth = max(2, int(math.ceil((th1 - th0) * R / h)) + 1)
        smax = 1.0 if th0 <= math.pi / 2 <= th1 else max(math.sin(th0), math.sin(th1))
        nph = max(8, int(math.ceil(2 * math.pi * R * smax / h)))
        th = np.linspace(th0, th1, nth)
        pole = th0 < 1e-9
        if pole:  # one vertex at the pole and a fan, not a ring of coincident vertices
            th = th[1:]
        ph = np.linspace(0, 2 * math.pi, nph, endpoint=False)
        T, P = np.meshgrid(th, ph, indexing="ij")
        n = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], axis=-1).reshape(-1, 3)
        faces = _wrap_faces(len(th), nph)
        if pole:
            n = np.concatenate([[[0.0, 0.0, 1.0]], n])
            j = np.arange(nph)
            fan = np.stack([np.zeros(nph, dtype=np.int64), 1 + j, 1 + (j + 1) % nph], axis=1)
            faces = np.concatenate([fan, faces + 1])
        v = n * R + [cx, cy, cz]
    elif prim.kind == "cylinder":
        ax, ay, r, z0, z1 = p
        nz = max(2, int(math.ceil((z1 - z0) / h)) + 1)
        nph = max(8, int(math.ceil(2 * math.pi * r / h)))
        z = np.linspace(z1, z0, nz)
        ph = np.linspace(0, 2 * math.pi, nph, endpoint=False)
        Z, P = np.meshgrid(z, ph, indexing="ij")
        n = np.stack([np.cos(P), np.sin(P), np.zeros_like(P)], axis=-1).reshape(-1, 3)
        v = np.stack([ax + r * np.cos(P), ay + r * np.sin(P), Z], axis=-1).reshape(-1, 3)
        faces = _wrap_faces(nz, nph)
    elif prim.kind == "disk":
        ax, ay, z, r_in, r_out = p
        nr = max(2, int(math.ceil((r_out - r_in) / h)) + 1)
        nph = max(8, int(math.ceil(2 * math.pi * r_out / h)))
        rr = np.linspace(r_in, r_out, nr)
        centre = r_in < 1e-9
        if centre:
            rr = rr[1:]
        ph = np.linspace(0, 2 * math.pi, nph, endpoint=False)
        Rr, P = np.meshgrid(rr, ph, indexing="ij")
        v = np.stack([ax + Rr * np.cos(P), ay + Rr * np.sin(P), np.full_like(P, z)], axis=-1).reshape(-1, 3)
        faces = _wrap_faces(len(rr), nph)
        if centre:
            v = np.concatenate([[[ax, ay, z]], v])
            j = np.arange(nph)
            fan = np.stack([np.zeros(nph, dtype=np.int64), 1 + j, 1 + (j + 1) % nph], axis=1)
            faces = np.concatenate([fan, faces + 1])
        n = np.tile([0.0, 0.0, 1.0], (len(v), 1))
    elif prim.kind == "cone":
        v, n, ns, nph = _cone_surface(p, h)
        faces = _wrap_faces(ns, nph)
    elif prim.kind == "tdisk":
        top, a, r = np.asarray(p[:3]), np.asarray(p[3:6]), p[6]
        e1, e2 = _perp_basis(a)
        nr = max(2, int(math.ceil(r / h)) + 1)
        nph = max(8, int(math.ceil(2 * math.pi * r / h)))
        rr = np.linspace(0.0, r, nr)[1:]
        ph = np.linspace(0, 2 * math.pi, nph, endpoint=False)
        Rr, P = np.meshgrid(rr, ph, indexing="ij")
        v = top + Rr[..., None] * (np.cos(P)[..., None] * e1 + np.sin(P)[..., None] * e2)
        v = np.concatenate([top[None], v.reshape(-1, 3)])
        faces = _wrap_faces(len(rr), nph)
        j = np.arange(nph)
        fan = np.stack([np.zeros(nph, dtype=np.int64), 1 + j, 1 + (j + 1) % nph], axis=1)
        faces = np.concatenate([fan, faces + 1])
        n = np.tile(a, (len(v), 1))
    elif prim.kind == "rect":
        z, hx, hy = p[:3]
        x = np.linspace(-hx, hx, max(2, int(math.ceil(2 * hx / h)) + 1))
        y = np.linspace(-hy, hy, max(2, int(math.ceil(2 * hy / h)) + 1))
        X, Y = np.meshgrid(x, y, indexing="ij")
        v = np.stack([X, Y, np.full_like(X, z)], axis=-1).reshape(-1, 3)
        n = np.tile([0.0, 0.0, 1.0], (len(v), 1))
        i, j = np.meshgrid(np.arange(len(x) - 1), np.arange(len(y) - 1), indexing="ij")
        a = (i * len(y) + j).ravel()
        faces = np.concatenate([np.stack([a, a + len(y), a + 1], 1), np.stack([a + 1, a + len(y), a + len(y) + 1], 1)])
    else:
        raise ValueError(f"no mesh for primitive kind {prim.kind!r}")
    return v, n, faces


def _wrap_faces(nu: int, nv: int) -> np.ndarray:
    """Triangles of a (nu, nv) grid that wraps around in v, consistently wound."""
    i, j = np.meshgrid(np.arange(nu - 1), np.arange(nv), indexing="ij")
    a = i * nv + j
    b = i * nv + (j + 1) % nv
    c = (i + 1) * nv + j
    d = (i + 1) * nv + (j + 1) % nv
    return np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])


def specimen_mesh(specimen: Specimen, spacing_mm: float = 0.1):
    """Triangle mesh of the specimen's visible surface (no mount, no plate).

    Returns
    -------
    vertices : (N, 3) ndarray, mm
    normals : (N, 3) ndarray, outward unit normals
    faces : (M, 3) int ndarray
    """
    v, n, f, _ = _primitives_mesh(specimen, spacing_mm, specimen_only=True)
    return v, n, f


def scene_mesh(specimen: Specimen, spacing_mm: float = 0.1):
    """Triangle mesh of every surface of the scene (specimen, mount, plate) with its material.

    The truth of the specimen region (``truth/scene.ply``): a reconstructed vertex takes the
    label of the nearest scene vertex, so the shell/mount cut of the shape stage can be scored.

    Returns
    -------
    vertices : (N, 3) ndarray, mm
    normals : (N, 3) ndarray, outward unit normals
    faces : (M, 3) int ndarray
    material : (N,) uint8 ndarray
        ``MATERIAL_PAINT`` (the specimen), ``MATERIAL_MOUNT`` (clamp ring, chamber, cup) or
        ``MATERIAL_PLATE`` (target plate), per vertex.
    """
    return _primitives_mesh(specimen, spacing_mm, specimen_only=False)


def _primitives_mesh(specimen: Specimen, spacing_mm: float, *, specimen_only: bool):
    """Vertices, normals, faces and per-vertex material of the (specimen) primitives, one mesh."""
    vs, ns, fs, ms = [], [], [], []
    offset = 0
    for k, prim in enumerate(specimen.primitives):
        if specimen_only and not prim.specimen:
            continue
        v, n, f = _grid_surface(prim, spacing_mm)
        keep = ~_hidden(specimen, k, v)
        remap = np.cumsum(keep) - 1
        f = f[np.all(keep[f], axis=1)]
        v, n, f = v[keep], n[keep], remap[f]
        # Orient each triangle with its normal outward.
        cr = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        flip = np.sum(cr * n[f[:, 0]], axis=1) < 0
        f[flip] = f[flip][:, [0, 2, 1]]
        vs.append(v)
        ns.append(n)
        fs.append(f + offset)
        ms.append(np.full(len(v), prim.material, dtype=np.uint8))
        offset += len(v)
    return np.concatenate(vs), np.concatenate(ns), np.concatenate(fs).astype(np.int64), np.concatenate(ms)


def sample_surface(specimen: Specimen, spacing_mm: float = 0.09):
    """Quasi-uniform sample of the specimen's visible surface, spacing ``spacing_mm``.

    Points on rings (latitude, height or radius steps of ``spacing_mm``, each ring with points
    ``spacing_mm`` apart), so no two neighbours are farther than about ``spacing_mm``.

    Returns
    -------
    points_mm : (N, 3) ndarray
    normals : (N, 3) ndarray, outward unit normals
    """
    h = spacing_mm
    pts, nrm = [], []
    for k, prim in enumerate(specimen.primitives):
        if not prim.specimen:
            continue
        p = prim.params
        if prim.kind == "sphere":
            cx, cy, cz, R, zmin, zmax = p
            th0 = math.acos(np.clip((min(zmax, cz + R) - cz) / R, -1, 1))
            th1 = math.acos(np.clip((max(zmin, cz - R) - cz) / R, -1, 1))
            rings = np.linspace(th0, th1, max(2, int(math.ceil((th1 - th0) * R / h)) + 1))
            for th in rings:
                m = max(1, int(math.ceil(2 * math.pi * R * math.sin(th) / h)))
                ph = (np.arange(m) + 0.5 * (len(pts) % 2)) * 2 * math.pi / m
                n = np.stack([np.full(m, math.sin(th)) * np.cos(ph), math.sin(th) * np.sin(ph), np.full(m, math.cos(th))], 1)
                pts.append(n * R + [cx, cy, cz])
                nrm.append(n)
                _drop_hidden(specimen, k, pts, nrm)
        elif prim.kind == "cylinder":
            ax, ay, r, z0, z1 = p
            m = max(8, int(math.ceil(2 * math.pi * r / h)))
            for z in np.linspace(z1, z0, max(2, int(math.ceil((z1 - z0) / h)) + 1)):
                ph = np.arange(m) * 2 * math.pi / m
                n = np.stack([np.cos(ph), np.sin(ph), np.zeros(m)], 1)
                pts.append(np.stack([ax + r * np.cos(ph), ay + r * np.sin(ph), np.full(m, z)], 1))
                nrm.append(n)
                _drop_hidden(specimen, k, pts, nrm)
        elif prim.kind == "disk":
            ax, ay, z, r_in, r_out = p
            for r in np.linspace(r_in, r_out, max(2, int(math.ceil((r_out - r_in) / h)) + 1)):
                m = max(1, int(math.ceil(2 * math.pi * r / h)))
                ph = np.arange(m) * 2 * math.pi / m
                pts.append(np.stack([ax + r * np.cos(ph), ay + r * np.sin(ph), np.full(m, z)], 1))
                nrm.append(np.tile([0.0, 0.0, 1.0], (m, 1)))
        elif prim.kind == "cone":
            L = p[8]
            for st in np.linspace(0.0, L, max(2, int(math.ceil(L / h)) + 1)):
                v, n, _, _ = _cone_surface(p, h, np.array([st]))
                pts.append(v)
                nrm.append(n)
                _drop_hidden(specimen, k, pts, nrm)
        elif prim.kind == "tdisk":
            for v, n in _tdisk_rings(p, h):
                pts.append(v)
                nrm.append(n)
    pts, nrm = np.concatenate(pts), np.concatenate(nrm)
    # Edges shared by two surfaces (the limbus, the stump's rim) were sampled twice.
    _, first = np.unique(np.round(pts, 7), axis=0, return_index=True)
    first.sort()
    return pts[first], nrm[first]


def _drop_hidden(specimen, k, pts, nrm):
    keep = ~_hidden(specimen, k, pts[-1])
    pts[-1] = pts[-1][keep]
    nrm[-1] = nrm[-1][keep]
