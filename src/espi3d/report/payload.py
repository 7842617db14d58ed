"""The report's data: the display mesh, every state's fields on it (quantised), and the curves.

One pass over the states reads each state's ``u_nm``, ``sigma_nm`` (and strain) once and makes
both the display arrays and the region curves, so the report of a full-size run reads
``displacement.h5`` once. Fields go to the page as uint16 codes with a per-field scale and
offset (``value = offset + scale * code``, code 65535 = no value): 0.002 % of the field's range
per step, far below its noise, at half the bytes of float32.
"""

from __future__ import annotations

import base64
from dataclasses import dataclass, field

import numpy as np

from ..figures import decimate
from ..figures.fields import component_values

__all__ = ["ReportData", "collect", "display_state_indices", "quantise", "region_curves_one_pass", "NO_VALUE"]

NO_VALUE = 65535
"""The uint16 code of a vertex without a value."""

# key: (label, unit, signed); display order of the field selector
FIELDS = {
    "abs": ("|u|", "nm", False),
    "normal": ("u normal", "nm", True),
    "inplane": ("|u in-plane|", "nm", False),
    "x": ("u x", "nm", True),
    "y": ("u y", "nm", True),
    "z": ("u z", "nm", True),
    "sigma": ("|sigma|", "nm", False),
    "strain_max": ("max principal strain", "microstrain", True),
    "strain_min": ("min principal strain", "microstrain", True),
    "area_change": ("area change J-1", "microstrain", True),
    "tuple_size": ("tuple size", "cameras", False),
    "texture": ("grey texture", "", False),
}


def quantise(values: np.ndarray) -> dict:
    """uint16 codes of a float array (NaN -> :data:`NO_VALUE`), as base64 with ``scale``, ``offset``."""
    v = np.asarray(values, np.float64)
    ok = np.isfinite(v)
    lo = float(v[ok].min()) if ok.any() else 0.0
    hi = float(v[ok].max()) if ok.any() else 1.0
    scale = (hi - lo) / (NO_VALUE - 1) if hi > lo else 1.0
    q = np.full(v.shape, NO_VALUE, np.uint16)
    q[ok] = np.round((v[ok] - lo) / scale).astype(np.uint16)
    return {"offset": lo, "scale": scale, "data": base64.b64encode(q.astype("<u2").tobytes()).decode("ascii")}


def dequantise(q: dict, shape) -> np.ndarray:
    """Inverse of :func:`quantise` (what the page decodes), float64 with NaN."""
    codes = np.frombuffer(base64.b64decode(q["data"]), "<u2").reshape(shape)
    return np.where(codes == NO_VALUE, np.nan, q["offset"] + q["scale"] * codes.astype(np.float64))


def _weighted(v, w, ok):
    """The area-weighted mean and std of Results.mean_curve over the vertices ``ok``."""
    if w[ok].sum() <= 0:
        return np.nan, np.nan
    m = np.average(v[ok], weights=w[ok])
    return m, np.sqrt(np.average((v[ok] - m) ** 2, weights=w[ok]))


@dataclass
class ReportData:
    """What :func:`collect` gathers: the display mesh, per-state display fields, curves, limits."""

    mesh: object
    time_s: np.ndarray
    iop_mmhg: np.ndarray
    arrays: dict = field(default_factory=dict)
    """name -> (K, n) or (n,) float arrays on the display vertices (u_x, u_y, u_z, sigma, strain...), one row
    per state of ``display_states``."""
    limits: dict = field(default_factory=dict)
    """field key -> (cmin, cmax) over the displayed states (fixed colour scale across the slider)."""
    curves: dict = field(default_factory=dict)
    """region name -> curve dict (``whole surface`` first), as ``Results.mean_curve(mask)``."""
    strain_curves: dict = field(default_factory=dict)
    """region name -> strain curve dict (empty without strain)."""
    display_states: np.ndarray | None = None
    """(K,) int: the states whose fields the page carries, ascending (None: every state)."""


def display_state_indices(n_states: int, max_states: int, keep=()) -> np.ndarray:
    """The states the page's slider steps through: at most ``max_states`` evenly spread over the test.

    The first and the last state and those in ``keep`` (the state shown first) are always among
    them, so a 2,250-state test gives a page (and a report's memory) the size of a short one's;
    the curves keep every state.

    Returns
    -------
    (K,) int ndarray, ascending, K <= max(max_states, 2 + len(keep)).
    """
    if n_states <= max_states:
        return np.arange(n_states)
    keep = [int(k) % n_states for k in keep]
    n_even = max(2, max_states - len(keep))
    picks = np.round(np.linspace(0, n_states - 1, n_even)).astype(np.int64)
    return np.unique(np.concatenate([picks, np.asarray(keep, np.int64)]))


def region_curves_one_pass(results, masks: dict, *, on_state=None, progress=None) -> tuple[dict, dict]:
    """``Results.mean_curve(mask)`` for every mask (and the strain curves) reading each state once.

    The same definitions as :meth:`espi3d.results.Results.mean_curve` (area weights over the
    vertices with a finite displacement); ``on_state(i, state)`` sees each state as it is read.
    """
    area = np.asarray(results.vertex_area_mm2, float)
    S = results.n_states
    keys = ("mean_abs_nm", "std_abs_nm", "mean_normal_nm", "std_normal_nm", "mean_inplane_nm",
            "mean_sigma_nm", "covered_area_mm2")
    curves = {k: {q: np.full(S, np.nan) for q in keys} for k in masks}
    skeys = ("mean_max_principal", "mean_min_principal", "mean_area_change")
    strain = {k: {q: np.full(S, np.nan) for q in skeys} for k in masks} if results.has_strain else {}
    for i in range(S):
        st = results.state(i)
        if on_state is not None:
            on_state(i, st)
        fin = np.isfinite(st.u_nm).all(axis=1)
        sig = np.sqrt(np.nansum(st.sigma_nm.astype(np.float64) ** 2, axis=1))
        for name, m in masks.items():
            ok = m & fin
            c = curves[name]
            c["covered_area_mm2"][i] = area[ok].sum()
            if c["covered_area_mm2"][i] > 0:
                c["mean_abs_nm"][i], c["std_abs_nm"][i] = _weighted(st.abs_nm, area, ok)
                c["mean_normal_nm"][i], c["std_normal_nm"][i] = _weighted(st.normal_nm, area, ok)
                c["mean_inplane_nm"][i] = np.average(st.inplane_nm[ok], weights=area[ok])
                c["mean_sigma_nm"][i] = np.average(sig[ok], weights=area[ok])
            if strain:
                for q, v in (("mean_max_principal", st.strain["principal"][:, 0]),
                             ("mean_min_principal", st.strain["principal"][:, 1]),
                             ("mean_area_change", st.strain["area_change"])):
                    sok = m & np.isfinite(v)
                    strain[name][q][i] = np.average(v[sok], weights=area[sok]) if area[sok].sum() > 0 else np.nan
        if progress:
            progress((i + 1) / S, f"state {i + 1}/{S}")
    iop = np.asarray(results.iop_mmhg, float)
    step = np.diff(iop)
    loading = np.concatenate([[step[0] > 0 if len(step) else False], step > 0])  # as Results.mean_curve
    common = {"time_s": np.asarray(results.time_s, float), "iop_mmhg": iop, "loading": loading}
    return ({k: {**common, **c} for k, c in curves.items()},
            {k: {**common, **c} for k, c in strain.items()})


def _limits(values, signed: bool, percentile: float = 99.5):
    v = np.abs(values[np.isfinite(values)]) if signed else values[np.isfinite(values)]
    if not v.size:
        return (-1.0, 1.0) if signed else (0.0, 1.0)
    m = float(np.percentile(v, percentile)) or 1.0
    return (-m, m) if signed else (0.0, m)


def collect(results, regions: dict, *, display_vertices: int = 20000, display_states: int | None = None, keep_states=(),
            progress=None) -> ReportData:
    """Read the results once: the display mesh, its per-state fields, the colour limits and curves.

    Parameters
    ----------
    results : espi3d.results.Results
    regions : dict of str -> (N,) bool
        Named vertex masks (``whole surface`` is added first).
    display_vertices : int
        Vertex count of the simplified display mesh (fast-simplification).
    display_states : int, optional
        At most this many states carry display fields (:func:`display_state_indices`); None: all.
    keep_states : sequence of int
        States always among the displayed ones.
    """
    mesh = decimate(results.points_mm, results.faces, results.normals, display_vertices)
    S, n = results.n_states, len(mesh.points_mm)
    shown = display_state_indices(S, S if display_states is None else display_states, keep_states)
    row_of = {int(s): r for r, s in enumerate(shown)}
    names = ["u_x", "u_y", "u_z", "sigma"] + (["strain_max", "strain_min", "area_change"] if results.has_strain else [])
    arrays = {k: np.full((len(shown), n), np.nan, np.float32) for k in names}

    def on_state(s, st):
        i = row_of.get(s)
        if i is None:
            return
        u = mesh.sample(st.u_nm)
        for c, k in enumerate(("u_x", "u_y", "u_z")):
            arrays[k][i] = u[:, c]
        arrays["sigma"][i] = np.linalg.norm(mesh.sample(st.sigma_nm).astype(np.float64), axis=1)
        if st.strain is not None:
            p = mesh.sample(st.strain["principal"]).astype(np.float64) * 1e6
            arrays["strain_max"][i], arrays["strain_min"][i] = p[:, 0], p[:, 1]
            arrays["area_change"][i] = mesh.sample(st.strain["area_change"]) * 1e6

    masks = {"whole surface": results.shell, **regions}  # the whole specimen (its mount left out)
    curves, strain_curves = region_curves_one_pass(results, masks, on_state=on_state, progress=progress)
    arrays["tuple_size"] = mesh.sample(results.tuple_size).astype(np.float32)
    u = np.stack([arrays["u_x"], arrays["u_y"], arrays["u_z"]], -1)
    limits = {}
    for key in ("abs", "normal", "inplane", "x", "y", "z"):
        vals = np.stack([component_values(u[i], mesh.normals, key) for i in range(len(shown))])
        limits[key] = _limits(vals, FIELDS[key][2])
    for key in names[3:]:
        # strain peaks at geometric steps (the optic-nerve head) would wash out the shell
        limits[key] = _limits(arrays[key], FIELDS[key][2], 98.0 if key != "sigma" else 99.5)
    limits["tuple_size"] = (0.0, 4.0)
    return ReportData(mesh, np.asarray(results.time_s, float), np.asarray(results.iop_mmhg, float),
                      arrays, limits, curves, strain_curves, shown)
