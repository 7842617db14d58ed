"""CSV and MATLAB exports: per-state point tables, the per-state means (Fig. 9) and a ``.mat`` file.

The point table of a state has one row per *covered* vertex (finite displacement in that state);
the ``vertex`` column is its index in ``displacement.h5``, so tables of different states can be
joined. At full size a state is ~1 M rows (~150 MB), so tables are written in blocks of rows and
only for the states asked for (``ExportConfig.states``, default the last state).

The MATLAB file holds the arrays in MATLAB's order: one row per vertex and the state last
(``u_nm`` is N x 3 x S, so ``u_nm(:, :, k)`` is state k-1), triangles 1-based
(``trisurf(faces, points_mm(:,1), points_mm(:,2), points_mm(:,3), abs_nm(:, end))``), and a
``README`` character variable listing every variable with its unit. Up to
``ExportConfig.matlab_v5_max_mb`` of per-state data it is MAT v5 (:func:`scipy.io.savemat`, which
needs the arrays in memory); above, MAT v7.3, the HDF5-based form that MATLAB's ``load`` reads as
well, written by h5py one state at a time (an HDF5 file with MATLAB's 512-byte header and a
``MATLAB_class`` attribute on every dataset; no PyPI package here writes it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..io import atomic_path
from ..results import GZIP_LEVEL, round_for_storage

__all__ = ["state_columns", "write_state_csv", "write_means_csv", "write_matlab", "mat_size_bytes", "MAT_V5_LIMIT_BYTES"]

#: scipy.io.savemat (MAT v5) stores a variable's size in 32 bits.
MAT_V5_LIMIT_BYTES = 2**31 - 1


def state_columns(results, state) -> dict[str, tuple[np.ndarray, str]]:
    """The columns of a state's point table, covered vertices only (pure: arrays in, arrays out).

    Parameters
    ----------
    results : espi3d.results.Results
        For the per-vertex arrays (points, tuple size, condition).
    state : espi3d.results.StateResult

    Returns
    -------
    dict of str -> ((R,) ndarray, printf format)
        ``vertex``, ``x_mm``, ``y_mm``, ``z_mm``, ``u_nm``, ``v_nm``, ``w_nm``, ``abs_nm``,
        ``normal_nm``, ``inplane_nm``, ``sigma_u_nm``, ``sigma_v_nm``, ``sigma_w_nm``,
        ``tuple_size``, ``condition`` and, with strain, ``E_max``, ``E_min``, ``E_max_sigma``,
        ``E_min_sigma`` (dimensionless Green-Lagrange principal strains).
    """
    ok = np.flatnonzero(state.covered)
    p = results.points_mm[ok]
    u = state.u_nm[ok]
    sig = state.sigma_nm[ok]
    cols = {"vertex": (ok, "%d")}
    for k, name in enumerate("xyz"):
        cols[f"{name}_mm"] = (p[:, k], "%.5f")
    for k, name in enumerate("uvw"):
        cols[f"{name}_nm"] = (u[:, k], "%.3f")
    cols["abs_nm"] = (state.abs_nm[ok], "%.3f")
    cols["normal_nm"] = (state.normal_nm[ok], "%.3f")
    cols["inplane_nm"] = (state.inplane_nm[ok], "%.3f")
    for k, name in enumerate("uvw"):
        cols[f"sigma_{name}_nm"] = (sig[:, k], "%.3f")
    cols["tuple_size"] = (results.tuple_size[ok], "%d")
    cols["condition"] = (results.condition[ok], "%.4g")
    if state.strain is not None:
        for k, name in enumerate(("max", "min")):
            cols[f"E_{name}"] = (state.strain["principal"][ok, k], "%.6e")
        for k, name in enumerate(("max", "min")):
            cols[f"E_{name}_sigma"] = (state.strain["principal_sigma"][ok, k], "%.6e")
    return cols


def _write_table(path: Path, cols: dict[str, tuple[np.ndarray, str]], chunk_rows: int, header_lines=()) -> Path:
    names = list(cols)
    fmt = ",".join(f for _, f in cols.values())
    n = len(next(iter(cols.values()))[0]) if cols else 0
    with atomic_path(path, suffix=".csv") as tmp:
        with open(tmp, "w", newline="") as fh:
            for line in header_lines:
                fh.write(f"# {line}\n")
            fh.write(",".join(names) + "\n")
            for start in range(0, n, chunk_rows):
                block = np.column_stack([np.asarray(a[start : start + chunk_rows], dtype=np.float64) for a, _ in cols.values()])
                np.savetxt(fh, block, fmt=fmt, delimiter=",")
    return path


def write_state_csv(results, state_index: int, path: Path, *, chunk_rows: int = 200_000) -> Path:
    """Write the point table of one state (covered vertices) to ``path``, in blocks of rows.

    Lines starting with ``#`` give the state, time and pressure; then one header line.
    """
    st = results.state(state_index)
    header = [f"espi3d state {st.index}: time_s={st.time_s:.6g}, iop_mmhg={st.iop_mmhg:.6g}; rows = covered vertices"]
    return _write_table(Path(path), state_columns(results, st), chunk_rows, header)


def write_means_csv(results, path: Path, *, mask=None) -> Path:
    """Write the per-state area-weighted means (the paper's Fig. 9) to ``path``.

    Columns: ``state``, ``time_s``, ``iop_mmhg``, ``loading`` (1 while the pressure rises),
    ``mean_abs_nm``, ``std_abs_nm``, ``mean_normal_nm``, ``std_normal_nm``, ``mean_inplane_nm``,
    ``mean_sigma_nm``, ``covered_area_mm2`` (:meth:`espi3d.results.Results.mean_curve`).
    """
    m = results.mean_curve(mask)
    cols = {"state": (np.arange(results.n_states), "%d"), "time_s": (m["time_s"], "%.6g"), "iop_mmhg": (m["iop_mmhg"], "%.6g"),
            "loading": (m["loading"].astype(int), "%d")}
    for key in ("mean_abs_nm", "std_abs_nm", "mean_normal_nm", "std_normal_nm", "mean_inplane_nm", "mean_sigma_nm"):
        cols[key] = (m[key], "%.4f")
    cols["covered_area_mm2"] = (m["covered_area_mm2"], "%.5g")
    return _write_table(Path(path), cols, chunk_rows=max(1, results.n_states), header_lines=["espi3d per-state means, area-weighted over covered vertices"])


def _mat_per_state_fields(results) -> dict[str, int]:
    """Per-state MATLAB variables and their component counts (1: an N x S matrix)."""
    need = {"u_nm": 3, "sigma_nm": 3, "abs_nm": 1, "normal_nm": 1, "inplane_nm": 1}
    if results.has_strain:
        need.update(E=3, E_sigma=3, principal=2, principal_sigma=2, direction_max=3, direction_min=3,
                    area_change=1, equivalent=1, max_shear=1)
    return need


def _state_value(st, name: str) -> np.ndarray:
    return getattr(st, name) if hasattr(st, name) else st.strain[name]


def mat_size_bytes(results) -> int:
    """Bytes of the per-state MATLAB variables (the bulk of the file)."""
    return sum(results.n_vertices * c * results.n_states * 4 for c in _mat_per_state_fields(results).values())


def mat_readme(results, version: str) -> str:
    """The ``README`` variable: what every variable is, its size and unit."""
    n, n_states = results.n_vertices, results.n_states
    lines = [
        f"espi3d results, MAT {version} (MATLAB order: one row per vertex, state last; faces 1-based).",
        f"N = {n} vertices, M = {len(results.faces)} triangles, S = {n_states} states (state 1 is the reference).",
        "points_mm N x 3 (mm, world frame); faces M x 3; normals N x 3 (unit, outward); vertex_area_mm2 N x 1 (mm^2);",
        "tuple_size N x 1 (cameras); condition N x 1; time_s S x 1 (s); iop_mmhg S x 1 (mmHg);",
        "u_nm, sigma_nm N x 3 x S (nm; u, v, w in the world frame; NaN where no tuple);",
        "abs_nm, normal_nm, inplane_nm N x S (nm; |u|, u . n, |u - (u . n) n|); camera_names (comma-separated).",
    ]
    if results.has_strain:
        lines += [
            "Strain (Green-Lagrange, dimensionless): E, E_sigma N x 3 x S (E11, E22, E12 in the tangent basis e1, e2);",
            "principal, principal_sigma N x 2 x S (max, min); direction_max, direction_min N x 3 x S (unit, world frame);",
            "area_change (J - 1), equivalent (von Mises), max_shear N x S.",
        ]
    else:
        lines.append("No strain (no strain.h5 when exported).")
    lines.append("Rounding (docs/results-format.md): displacements to 2^-7 nm (error <= 0.004 nm), sigmas to 8 "
                 "significant bits (<= 0.4 %), strains to 2^-27 (<= 4e-9), directions to 2^-10.")
    return "\n".join(lines)


def mat_small_variables(results) -> dict[str, np.ndarray]:
    """The per-vertex and per-state-scalar MATLAB variables (2-D, MATLAB's shapes)."""
    return {
        "points_mm": results.points_mm,
        "faces": results.faces.astype(np.float64) + 1.0,
        "normals": results.normals,
        "vertex_area_mm2": results.vertex_area_mm2[:, None],
        "tuple_size": results.tuple_size.astype(np.float64)[:, None],
        "condition": results.condition[:, None],
        "time_s": results.time_s[:, None],
        "iop_mmhg": results.iop_mmhg[:, None],
    }


def _write_mat_v5(results, tmp: Path) -> None:
    from scipy.io import savemat

    n, n_states = results.n_vertices, results.n_states
    need = _mat_per_state_fields(results)
    v = mat_small_variables(results)
    # Filled one state at a time (the results are never read whole), Fortran-ordered so that
    # savemat writes each array as it is; scipy.io.savemat takes whole arrays, so the file is
    # built in memory: the caller keeps v5 for data of bounded size.
    for name, c in need.items():
        v[name] = np.empty((n, n_states) if c == 1 else (n, c, n_states), np.float32, order="F")
    for i in range(n_states):
        st = results.state(i)
        for name in need:
            v[name][..., i] = round_for_storage(_state_value(st, name), name)
    v["camera_names"] = ",".join(results.camera_names)
    v["README"] = mat_readme(results, "v5")
    # compressed v5 (MATLAB's own default "-v7" format): the rounded values pack tightly
    savemat(tmp, v, format="5", do_compression=True, oned_as="column")


def _mat73_header() -> bytes:
    """The 512-byte user block MATLAB expects at the start of a v7.3 (HDF5) MAT-file."""
    import time as _time

    text = f"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: {_time.strftime('%a %b %d %H:%M:%S %Y')} HDF5 schema 1.00 ."
    head = text.encode("ascii").ljust(116, b" ") + b"\x00" * 8 + b"\x00\x02" + b"IM"
    return head.ljust(512, b"\x00")


def _write_mat_v73(results, tmp: Path) -> None:
    import h5py

    n, n_states = results.n_vertices, results.n_states
    classes = {np.dtype("f8"): "double", np.dtype("f4"): "single"}

    def tag(ds, cls):
        ds.attrs.create("MATLAB_class", np.bytes_(cls))

    # MATLAB reads an HDF5 dataset with its axes reversed: a MATLAB N x 3 x S array is stored as
    # (S, 3, N), so every state is one contiguous (3, N) block, written as it is read.
    with h5py.File(tmp, "w", userblock_size=512, libver="earliest") as f:
        for name, a in mat_small_variables(results).items():
            a = np.asarray(a)
            tag(f.create_dataset(name, data=np.ascontiguousarray(a.T)), classes[a.dtype])
        dsets = {}
        for name, c in _mat_per_state_fields(results).items():
            shape = (n_states, n) if c == 1 else (n_states, c, n)
            chunks = (1, min(n, 1 << 18)) if c == 1 else (1, c, min(n, 1 << 16))
            # deflate + shuffle, as MATLAB's own v7.3 files use; rounded as the results are (no
            # attributes beyond MATLAB's own: the README variable states the rounding)
            dsets[name] = f.create_dataset(name, shape, "f4", chunks=chunks, shuffle=True, compression="gzip",
                                           compression_opts=GZIP_LEVEL)
            tag(dsets[name], "single")
        for i in range(n_states):
            st = results.state(i)
            for name, ds in dsets.items():
                ds[i] = round_for_storage(_state_value(st, name), name).T
        for name, text in (("camera_names", ",".join(results.camera_names)), ("README", mat_readme(results, "v7.3"))):
            chars = np.frombuffer(text.encode("utf-16-le"), "<u2").reshape(-1, 1)  # MATLAB 1 x L char
            ds = f.create_dataset(name, data=chars)
            tag(ds, "char")
            ds.attrs.create("MATLAB_int_decode", np.int32(2))
    with open(tmp, "r+b") as fh:
        fh.write(_mat73_header())


def write_matlab(results, path: Path, *, v5_max_bytes: int = 1 << 30) -> Path:
    """Write the experiment to a MATLAB ``.mat`` file with a ``README`` variable, atomically.

    Parameters
    ----------
    results : espi3d.results.Results
    path : Path
    v5_max_bytes : int
        Per-state data up to this size is written as MAT v5 (:func:`scipy.io.savemat`, built in
        memory; ``scipy.io.loadmat`` reads it); larger data as MAT v7.3, the HDF5 form MATLAB
        reads with ``load`` too, written one state at a time (read it in Python with h5py).
        MAT v5 cannot hold a variable over 2 GB in any case.
    """
    big = mat_size_bytes(results)
    largest = max(results.n_vertices * c * results.n_states * 4 for c in _mat_per_state_fields(results).values())
    with atomic_path(path, suffix=".mat") as tmp:
        if big <= v5_max_bytes and largest <= MAT_V5_LIMIT_BYTES:
            _write_mat_v5(results, tmp)
        else:
            _write_mat_v73(results, tmp)
    return Path(path)
