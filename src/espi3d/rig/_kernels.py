"""Compiled (numba) kernels of the virtual rig, all in one module.

numba's on-disk cache is keyed by the source file of each function, so kernels that inline one
another must live in the same file: an edit anywhere here then recompiles all of them, and no
stale inlined copy survives in another module's cache.
"""

from __future__ import annotations

import numba
import numpy as np

_BACKGROUND = 0.02  # radiance of rays that leave the scene (dark room)
_MARKER_RED = 0.30  # red marker disk seen by a monochrome sensor (a third of the white paint)
_MARKER_BLACK = 0.03  # black cross (and a dark disk, the black cells of a coded marker)
_MARKER_WHITE = 0.85  # white cross of a dark disk, white cells and quiet zone of a coded marker


def _rotation(a, b, c):
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    rz = np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1.0]])
    ry = np.array([[cb, 0, sb], [0, 1.0, 0], [-sb, 0, cb]])
    rx = np.array([[1.0, 0, 0], [0, cc, -sc], [0, sc, cc]])
    return rz @ ry @ rx


# One fixed rotation per octave (lattices misaligned with each other and with the specimen's
# axes), octave weights (finest first) and the std of the weighted sum (measured: one octave
# of this noise has std 0.27 over a large volume).
_ROT = np.stack([_rotation(0.3, 0.7, 0.2), _rotation(1.9, -0.4, 2.3), _rotation(-2.2, 1.1, -0.9)])
_OFFSET = np.array([[0.0, 0.0, 0.0], [17.31, -5.17, 11.9], [34.62, -10.34, 23.8]])
_PAINT_WEIGHTS = np.array([0.6, 0.3, 0.1])
_PAINT_STD = 0.27 * float(np.sqrt(np.sum(np.square(_PAINT_WEIGHTS))))







# --- from texture.py ---
@numba.njit(cache=True, inline="always")
def _hash(ix, iy, iz, seed):
    h = np.uint64(ix) * np.uint64(0x9E3779B185EBCA87)
    h ^= np.uint64(iy) * np.uint64(0xC2B2AE3D27D4EB4F)
    h ^= np.uint64(iz) * np.uint64(0x165667B19E3779F9)
    h ^= np.uint64(seed) * np.uint64(0x27D4EB2F165667C5)
    h ^= h >> np.uint64(33)
    h *= np.uint64(0xFF51AFD7ED558CCD)
    h ^= h >> np.uint64(33)
    h *= np.uint64(0xC4CEB9FE1A85EC53)
    h ^= h >> np.uint64(33)
    return h


@numba.njit(cache=True, inline="always")
def _grad(h, x, y, z):
    # Ken Perlin's improved-noise gradients: the 12 cube-edge directions (4 repeated).
    g = np.int64(h >> np.uint64(40)) & 15
    u = x if g < 8 else y
    if g < 4:
        v = y
    elif g == 12 or g == 14:
        v = x
    else:
        v = z
    return (u if (g & 1) == 0 else -u) + (v if (g & 2) == 0 else -v)


@numba.njit(cache=True, inline="always")
def _fade(t):
    return t * t * t * (t * (t * 6.0 - 15.0) + 10.0)


@numba.njit(cache=True, inline="always")
def _noise1(x, y, z, seed):
    fx = np.floor(x)
    fy = np.floor(y)
    fz = np.floor(z)
    ix = np.int64(fx)
    iy = np.int64(fy)
    iz = np.int64(fz)
    x -= fx
    y -= fy
    z -= fz
    u = _fade(x)
    v = _fade(y)
    w = _fade(z)
    n000 = _grad(_hash(ix, iy, iz, seed), x, y, z)
    n100 = _grad(_hash(ix + 1, iy, iz, seed), x - 1.0, y, z)
    n010 = _grad(_hash(ix, iy + 1, iz, seed), x, y - 1.0, z)
    n110 = _grad(_hash(ix + 1, iy + 1, iz, seed), x - 1.0, y - 1.0, z)
    n001 = _grad(_hash(ix, iy, iz + 1, seed), x, y, z - 1.0)
    n101 = _grad(_hash(ix + 1, iy, iz + 1, seed), x - 1.0, y, z - 1.0)
    n011 = _grad(_hash(ix, iy + 1, iz + 1, seed), x, y - 1.0, z - 1.0)
    n111 = _grad(_hash(ix + 1, iy + 1, iz + 1, seed), x - 1.0, y - 1.0, z - 1.0)
    x00 = n000 + u * (n100 - n000)
    x10 = n010 + u * (n110 - n010)
    x01 = n001 + u * (n101 - n001)
    x11 = n011 + u * (n111 - n011)
    y0 = x00 + v * (x10 - x00)
    y1 = x01 + v * (x11 - x01)
    return y0 + w * (y1 - y0)


@numba.njit(cache=True, inline="always")
def _fbm(x, y, z, inv_scale, seed, rot, offset, weights):
    n = 0.0
    s = inv_scale
    for o in range(weights.shape[0]):
        X = x * s
        Y = y * s
        Z = z * s
        rx = rot[o, 0, 0] * X + rot[o, 0, 1] * Y + rot[o, 0, 2] * Z + offset[o, 0]
        ry = rot[o, 1, 0] * X + rot[o, 1, 1] * Y + rot[o, 1, 2] * Z + offset[o, 1]
        rz = rot[o, 2, 0] * X + rot[o, 2, 1] * Y + rot[o, 2, 2] * Z + offset[o, 2]
        n += weights[o] * _noise1(rx, ry, rz, seed + 7919 * o)
        s *= 0.5
    return n


@numba.njit(cache=True, parallel=True)
def _fbm_many(points, inv_scale, seed, rot, offset, weights):
    out = np.empty(points.shape[0])
    for i in numba.prange(points.shape[0]):
        out[i] = _fbm(points[i, 0], points[i, 1], points[i, 2], inv_scale, seed, rot, offset, weights)
    return out


@numba.njit(cache=True, inline="always")
def paint1(x, y, z, feature_mm, seed, low, high, contrast):
    """Paint albedo at one point (see :func:`paint_albedo`)."""
    n = _fbm(x, y, z, 1.0 / feature_mm, seed, _ROT, _OFFSET, _PAINT_WEIGHTS)
    return low + (high - low) * (0.5 + 0.5 * np.tanh(contrast * n / _PAINT_STD))


@numba.njit(cache=True, parallel=True)
def _paint_many(points, feature_mm, seed, low, high, contrast):
    out = np.empty(points.shape[0])
    for i in numba.prange(points.shape[0]):
        out[i] = paint1(points[i, 0], points[i, 1], points[i, 2], feature_mm, seed, low, high, contrast)
    return out


# --- from specimens.py ---
@numba.njit(cache=True, inline="always")
def _cone_hit(ox, oy, oz, dx, dy, dz, p, eps):
    """Nearest front-facing hit of a ray on a truncated cone, inf if none.

    ``p``: top centre T (3), unit axis a (3, out of the top), top radius r, flank slope k (the
    radius grows by k per mm down the axis), length L: the side ``|X_perp| = r + k s`` for
    ``s = (T - X) . a`` in [0, L]. With w = O - T and the ray X = O + t D, the side is the
    quadratic ``|w_perp + t D_perp|^2 = (c0 - c1 t)^2`` with ``c0 = r - k w.a``, ``c1 = k D.a``.
    """
    wx, wy, wz = ox - p[0], oy - p[1], oz - p[2]
    ax, ay, az = p[3], p[4], p[5]
    wa = wx * ax + wy * ay + wz * az
    da = dx * ax + dy * ay + dz * az
    wpx, wpy, wpz = wx - wa * ax, wy - wa * ay, wz - wa * az
    dpx, dpy, dpz = dx - da * ax, dy - da * ay, dz - da * az
    c0 = p[6] - p[7] * wa
    c1 = p[7] * da
    A = dpx * dpx + dpy * dpy + dpz * dpz - c1 * c1
    B = wpx * dpx + wpy * dpy + wpz * dpz + c0 * c1
    C = wpx * wpx + wpy * wpy + wpz * wpz - c0 * c0
    roots = (np.inf, np.inf)
    if abs(A) > 1e-15:
        disc = B * B - A * C
        if disc >= 0.0:
            q = np.sqrt(disc)
            r1 = (-B - q) / A
            r2 = (-B + q) / A
            roots = (min(r1, r2), max(r1, r2))
    elif abs(B) > 1e-15:
        roots = (-C / (2.0 * B), np.inf)
    for tt in roots:
        if not (tt > eps and tt < np.inf):
            continue
        s = -(wa + tt * da)
        rad = c0 - c1 * tt
        if s < -eps or s > p[8] + eps or rad <= 0.0:
            continue
        # front-facing: the ray enters the cone here (D . n < 0, n ~ radial + k a)
        px, py, pz = wpx + tt * dpx, wpy + tt * dpy, wpz + tt * dpz
        if (dx * px + dy * py + dz * pz) / rad + p[7] * da < 0.0:
            return tt
    return np.inf


@numba.njit(cache=True, inline="always")
def _cone_normal(p, x, y, z):
    wx, wy, wz = x - p[0], y - p[1], z - p[2]
    wa = wx * p[3] + wy * p[4] + wz * p[5]
    px, py, pz = wx - wa * p[3], wy - wa * p[4], wz - wa * p[5]
    rr = max(np.sqrt(px * px + py * py + pz * pz), 1e-12)
    nx, ny, nz = px / rr + p[7] * p[3], py / rr + p[7] * p[4], pz / rr + p[7] * p[5]
    nn = np.sqrt(nx * nx + ny * ny + nz * nz)
    return nx / nn, ny / nn, nz / nn


@numba.njit(cache=True, inline="always")
def cast1(ox, oy, oz, dx, dy, dz, kinds, params):
    """Nearest outer-side hit of one ray: (t, primitive index), (inf, -1) if none."""
    best = np.inf
    kbest = -1
    eps = 1e-9
    for k in range(kinds.shape[0]):
        p = params[k]
        kind = kinds[k]
        t = np.inf
        if kind == 0:  # sphere zone: first root only (the outer side)
            px, py, pz = ox - p[0], oy - p[1], oz - p[2]
            b = dx * px + dy * py + dz * pz
            c = px * px + py * py + pz * pz - p[3] * p[3]
            disc = b * b - c
            if disc >= 0.0:
                tt = -b - np.sqrt(disc)
                z = oz + tt * dz
                if tt > eps and z >= p[4] - eps and z <= p[5] + eps:
                    t = tt
        elif kind == 1:  # vertical cylinder side
            px, py = ox - p[0], oy - p[1]
            a = dx * dx + dy * dy
            if a > 1e-15:
                b = dx * px + dy * py
                c = px * px + py * py - p[2] * p[2]
                disc = b * b - a * c
                if disc >= 0.0:
                    tt = (-b - np.sqrt(disc)) / a
                    z = oz + tt * dz
                    if tt > eps and z >= p[3] - eps and z <= p[4] + eps:
                        t = tt
        elif kind == 2:  # horizontal annulus facing up
            if dz < 0.0:
                tt = (p[2] - oz) / dz
                x = ox + tt * dx - p[0]
                y = oy + tt * dy - p[1]
                rr = x * x + y * y
                r_in = max(p[3] - eps, 0.0)
                if tt > eps and rr <= (p[4] + eps) * (p[4] + eps) and rr >= r_in * r_in:
                    t = tt
        elif kind == 3:  # rectangle facing up, centred on the Z axis
            if dz < 0.0:
                tt = (p[0] - oz) / dz
                x = ox + tt * dx
                y = oy + tt * dy
                if tt > eps and abs(x) <= p[1] and abs(y) <= p[2]:
                    t = tt
        elif kind == 4:  # truncated cone about any axis (a tilted stump): the front-facing root
            t = _cone_hit(ox, oy, oz, dx, dy, dz, p, eps)
        else:  # disk facing along any axis (the tilted stump's top)
            dn = dx * p[3] + dy * p[4] + dz * p[5]
            if dn < 0.0:
                tt = ((p[0] - ox) * p[3] + (p[1] - oy) * p[4] + (p[2] - oz) * p[5]) / dn
                x = ox + tt * dx - p[0]
                y = oy + tt * dy - p[1]
                z = oz + tt * dz - p[2]
                if tt > eps and x * x + y * y + z * z <= (p[6] + eps) * (p[6] + eps):
                    t = tt
        if t < best:
            best = t
            kbest = k
    return best, kbest


@numba.njit(cache=True, inline="always")
def normal1(kind, p, x, y, z):
    """Outward unit normal of primitive ``kind`` with params ``p`` at the point (x, y, z)."""
    if kind == 0:
        return (x - p[0]) / p[3], (y - p[1]) / p[3], (z - p[2]) / p[3]
    if kind == 1:
        return (x - p[0]) / p[2], (y - p[1]) / p[2], 0.0
    if kind == 4:
        return _cone_normal(p, x, y, z)
    if kind == 5:
        return p[3], p[4], p[5]
    return 0.0, 0.0, 1.0


@numba.njit(cache=True, parallel=True)
def _cast_many(o, d, kinds, params, t_out, k_out, n_out):
    for i in numba.prange(d.shape[0]):
        t, k = cast1(o[0], o[1], o[2], d[i, 0], d[i, 1], d[i, 2], kinds, params)
        t_out[i] = t
        k_out[i] = k
        if k >= 0:
            nx, ny, nz = normal1(kinds[k], params[k], o[0] + t * d[i, 0], o[1] + t * d[i, 1], o[2] + t * d[i, 2])
            n_out[i, 0] = nx
            n_out[i, 1] = ny
            n_out[i, 2] = nz
        else:
            n_out[i, 0] = 0.0
            n_out[i, 1] = 0.0
            n_out[i, 2] = 0.0


# --- from render.py ---
@numba.njit(cache=True, parallel=True)
def _undistort_opencv(uvd, k1, k2, p1, p2, out):
    # Newton on COLMAP's OPENCV model (the forward model of espi3d.camera.distort) with the
    # analytic Jacobian, to machine precision.
    for i in numba.prange(uvd.shape[0]):
        ud = uvd[i, 0]
        vd = uvd[i, 1]
        u = ud
        v = vd
        for _ in range(50):
            r2 = u * u + v * v
            rad = 1.0 + r2 * (k1 + r2 * k2)
            fu = u * rad + 2.0 * p1 * u * v + p2 * (r2 + 2.0 * u * u) - ud
            fv = v * rad + 2.0 * p2 * u * v + p1 * (r2 + 2.0 * v * v) - vd
            drad = k1 + 2.0 * k2 * r2  # d rad / d r2
            a = rad + 2.0 * u * u * drad + 2.0 * p1 * v + 6.0 * p2 * u
            b = 2.0 * u * v * drad + 2.0 * p1 * u + 2.0 * p2 * v
            c = 2.0 * u * v * drad + 2.0 * p2 * v + 2.0 * p1 * u
            d = rad + 2.0 * v * v * drad + 2.0 * p2 * u + 6.0 * p1 * v
            det = a * d - b * c
            su = (d * fu - b * fv) / det
            sv = (-c * fu + a * fv) / det
            u -= su
            v -= sv
            if abs(su) < 1e-16 and abs(sv) < 1e-16:
                break
        out[i, 0] = u
        out[i, 1] = v


@numba.njit(cache=True, inline="always")
def _albedo1(mat, x, y, z, mtab, markers, mpar, patterns):
    """Albedo at a scene point; on the plate (material 2) the markers of ``mpar``'s design.

    ``mpar``: disk radius^2, cross half width, disk albedo, cross albedo, half side of a coded
    marker's square (quiet zone included), 1 for coded squares (``patterns`` (M, G, G): albedo
    of each cell, row 0 at +Y so that the code reads unmirrored from above) else 0.
    """
    a = paint1(x, y, z, mtab[mat, 0], np.int64(mtab[mat, 1]), mtab[mat, 2], mtab[mat, 3], mtab[mat, 4])
    if mat == 2:
        coded = mpar[5] > 0.5
        half = mpar[4]
        for m in range(markers.shape[0]):
            dx = x - markers[m, 0]
            dy = y - markers[m, 1]
            if coded:
                if abs(dx) < half and abs(dy) < half:
                    g = patterns.shape[1]
                    ix = min(g - 1, max(0, int((dx + half) / (2.0 * half) * g)))
                    iy = min(g - 1, max(0, int((half - dy) / (2.0 * half) * g)))
                    a = patterns[m, iy, ix]
            elif dx * dx + dy * dy <= mpar[0]:
                if abs(dx) <= mpar[1] or abs(dy) <= mpar[1]:
                    a = mpar[3]
                else:
                    a = mpar[2]
    return a


@numba.njit(cache=True, parallel=True)
def _render_kernel(o, R, dirs, kinds, params, mats, mtab, markers, mpar, patterns, out):
    n, ns = dirs.shape[0], dirs.shape[1]
    for i in numba.prange(n):
        acc = 0.0
        for j in range(ns):
            a0 = np.float64(dirs[i, j, 0])
            a1 = np.float64(dirs[i, j, 1])
            a2 = np.float64(dirs[i, j, 2])
            # camera frame -> specimen frame: d_w = R^T d_c
            dx = R[0, 0] * a0 + R[1, 0] * a1 + R[2, 0] * a2
            dy = R[0, 1] * a0 + R[1, 1] * a1 + R[2, 1] * a2
            dz = R[0, 2] * a0 + R[1, 2] * a1 + R[2, 2] * a2
            nn = np.sqrt(dx * dx + dy * dy + dz * dz)
            dx /= nn
            dy /= nn
            dz /= nn
            t, k = cast1(o[0], o[1], o[2], dx, dy, dz, kinds, params)
            if k < 0:
                acc += _BACKGROUND
                continue
            x = o[0] + t * dx
            y = o[1] + t * dy
            z = o[2] + t * dz
            _, _, nz = normal1(kinds[k], params[k], x, y, z)
            nz = min(1.0, max(-1.0, nz))
            sh = 0.55 + 0.45 * np.sqrt(1.0 - nz * nz)  # shade(): dark-field ring light
            acc += _albedo1(mats[k], x, y, z, mtab, markers, mpar, patterns) * sh
        out[i] = acc / ns


@numba.njit(cache=True)
def _albedo_many(mat, pts, mtab, markers, mpar, patterns):
    out = np.empty(pts.shape[0])
    for i in range(pts.shape[0]):
        out[i] = _albedo1(mat[i], pts[i, 0], pts[i, 1], pts[i, 2], mtab, markers, mpar, patterns)
    return out


# --- from espi.py ---
@numba.njit(cache=True, parallel=True)
def _frames_kernel(g, dec_per_nm, amp, phase_unit, u_mag, fields, ref, noise, sigma, out):
    H, W = amp.shape
    nsteps = ref.shape[0]
    for r in numba.prange(H):
        for c in range(W):
            d = dec_per_nm * abs(g) * u_mag[r, c]
            j = int(np.floor(d))
            f = d - j
            a = np.cos(0.5 * np.pi * f)
            b = np.sin(0.5 * np.pi * f)
            o = a * fields[j, r, c] + b * fields[j + 1, r, c]
            ph = g * phase_unit[r, c]
            e = amp[r, c] * o * (np.cos(ph) + 1j * np.sin(ph))
            for h in range(nsteps):
                z = ref[h, r, c] + e
                val = z.real * z.real + z.imag * z.imag + sigma * noise[h, r, c]
                val = np.rint(val)
                if val < 0.0:
                    val = 0.0
                elif val > 255.0:
                    val = 255.0
                out[h, r, c] = np.uint8(val)
