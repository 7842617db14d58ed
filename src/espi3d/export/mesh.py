"""Mesh exports: the measured shell for finite-element inverse analysis (Abaqus, Gmsh) and a PLY.

FE mesh: the reconstructed mesh cropped to the measured region (the triangles whose three
vertices have a tuple, ``tuple_size >= min_tuple``), unused vertices dropped and renumbered,
written by meshio as

* ``shell.inp`` (Abaqus): ``*NODE`` (mm), ``*ELEMENT, TYPE=S3`` (3-node shell; give it a
  ``*SHELL SECTION``), ``*NSET, NSET=MEASURED`` (every node: each is a measured vertex) and
  ``*NSET, NSET=BOUNDARY`` (nodes on the free edges of the cropped shell, where an FE model is
  usually clamped or given the measured displacement);
* ``shell.msh`` (Gmsh 4.1, binary), with ``boundary`` (1 on the free edges) and the measured
  displacement of each exported state (``u_mm_state_NNN``, mm) as node data.

The measured displacement of each exported state is a nodal table ``nodal_state_NNN.csv``
(``node`` = the 1-based node label of ``shell.inp``, ``vertex`` = the index in
``displacement.h5``, ``u_mm``, ``v_mm``, ``w_mm``, ``sigma_u_mm``, ...; mm, the mesh's length unit;
nodes without a displacement in that state are left out) — the target of an inverse fit — and
an Abaqus include ``boundary_state_NNN.inp`` with one ``*BOUNDARY`` line per node and degree of
freedom (``node, dof, dof, value``), to prescribe the measured field inside a ``*STEP``
(``*INCLUDE, INPUT=boundary_state_011.inp``). meshio writes meshes, not loads, so that include
is written here (three numbers a line).

PLY: the whole mesh with per-vertex scalars of one state (plyfile, via :func:`espi3d.io.write_ply`):
CloudCompare shows each as a scalar field, MeshLab the one named ``quality``.
"""

from __future__ import annotations

import unittest.mock
from pathlib import Path

import numpy as np

from ..errors import Espi3dError
from ..io import atomic_path, write_ply

__all__ = ["crop_measured", "boundary_vertices", "write_fe", "write_ply_state", "ply_scalars"]


def crop_measured(faces: np.ndarray, measured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The sub-mesh of the triangles whose three vertices are measured.

    Parameters
    ----------
    faces : (M, 3) int ndarray
    measured : (N,) bool ndarray

    Returns
    -------
    vertex : (n,) int ndarray
        The kept vertices (indices into the full mesh), increasing; node ``k`` of the crop is
        vertex ``vertex[k]``.
    faces : (m, 3) int ndarray
        The kept triangles, renumbered to the crop's nodes.
    """
    faces = np.asarray(faces)
    keep = np.asarray(measured, bool)[faces].all(axis=1)
    kept = faces[keep]
    vertex = np.unique(kept)
    renumber = np.full(len(measured), -1, np.int64)
    renumber[vertex] = np.arange(len(vertex))
    return vertex, renumber[kept]


def boundary_vertices(faces: np.ndarray) -> np.ndarray:
    """(k,) sorted indices of the vertices on free edges (edges of exactly one triangle)."""
    f = np.asarray(faces, np.int64)
    if len(f) == 0:
        return np.zeros(0, np.int64)
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, count = np.unique(edges, axis=0, return_counts=True)
    return np.unique(uniq[count == 1])


def _write_abaqus(path: Path, mesh) -> None:
    import meshio
    import meshio.abaqus._abaqus as abaqus

    # meshio maps its "triangle" to the last Abaqus name it reads as one (R3D3, a rigid element);
    # a measured shell is a deformable 3-node shell, S3.
    with unittest.mock.patch.dict(abaqus.meshio_to_abaqus_type, {"triangle": "S3"}):
        meshio.write(path, mesh, file_format="abaqus", float_fmt=".9e")


def write_fe(results, out_dir: Path, states: list[int], *, min_tuple: int = 3) -> list[Path]:
    """Write the cropped shell (``shell.inp``, ``shell.msh``) and the nodal tables of ``states``.

    Parameters
    ----------
    results : espi3d.results.Results
    out_dir : Path
        Normally ``results/exports/fe/``.
    states : list of int
        States whose displacement is written (tables, ``*BOUNDARY`` includes, Gmsh node data).
    min_tuple : int
        A vertex is measured when its tuple has at least this many cameras.

    Returns
    -------
    list of Path
    """
    import meshio

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    vertex, tri = crop_measured(results.faces, results.tuple_size >= min_tuple)
    if len(tri) == 0:
        raise Espi3dError(f"no triangle has three measured vertices (tuple_size >= {min_tuple}); nothing to export", results.paths["displacement"])
    pts = results.points_mm[vertex]
    boundary = boundary_vertices(tri)
    written = []
    inp = out_dir / "shell.inp"
    with atomic_path(inp, suffix=".inp") as tmp:
        mesh = meshio.Mesh(pts, [("triangle", tri)], point_sets={"MEASURED": np.arange(len(vertex)), "BOUNDARY": boundary})
        _write_abaqus(tmp, mesh)
    written.append(inp)
    flag = np.zeros(len(vertex), np.float64)
    flag[boundary] = 1.0
    point_data = {"boundary": flag, "vertex": vertex.astype(np.float64)}
    for i in states:
        st = results.state(i)
        u_mm = st.u_nm[vertex].astype(np.float64) * 1e-6
        s_mm = st.sigma_nm[vertex].astype(np.float64) * 1e-6
        point_data[f"u_mm_state_{st.index:03d}"] = u_mm
        ok = np.flatnonzero(np.isfinite(u_mm).all(axis=1))
        table = out_dir / f"nodal_state_{st.index:03d}.csv"
        with atomic_path(table, suffix=".csv") as tmp:
            with open(tmp, "w") as fh:
                fh.write(f"# espi3d state {st.index}: time_s={st.time_s:.6g}, iop_mmhg={st.iop_mmhg:.6g}; displacement in mm\n")
                fh.write("node,vertex,u_mm,v_mm,w_mm,sigma_u_mm,sigma_v_mm,sigma_w_mm\n")
                block = np.column_stack([ok + 1, vertex[ok], u_mm[ok], s_mm[ok]])
                np.savetxt(fh, block, fmt=["%d", "%d"] + ["%.9e"] * 6, delimiter=",")
        bc = out_dir / f"boundary_state_{st.index:03d}.inp"
        with atomic_path(bc, suffix=".inp") as tmp:
            with open(tmp, "w") as fh:
                fh.write(f"** espi3d measured displacement, state {st.index} (iop {st.iop_mmhg:.6g} mmHg), mm; nodes of shell.inp\n")
                fh.write("*BOUNDARY\n")
                rows = np.column_stack([np.repeat(ok + 1, 3), np.tile([1, 2, 3], len(ok)), np.tile([1, 2, 3], len(ok)), u_mm[ok].ravel()])
                np.savetxt(fh, rows, fmt=["%d", "%d", "%d", "%.9e"], delimiter=", ")
        written += [table, bc]
    msh = out_dir / "shell.msh"
    with atomic_path(msh, suffix=".msh") as tmp:
        # Gmsh's binary form: meshio's ASCII writer prints NumPy 2 scalars by their repr.
        meshio.write(tmp, meshio.Mesh(pts, [("triangle", tri)], point_data=point_data), file_format="gmsh", binary=True)
    written.append(msh)
    return written


def ply_scalars(results, state) -> dict[str, np.ndarray]:
    """Per-vertex float32 scalars of a state for the PLY (NaN where not covered).

    ``u_nm``, ``v_nm``, ``w_nm``, ``abs_nm``, ``normal_nm``, ``inplane_nm``, ``sigma_u_nm`` ...,
    ``tuple_size``, ``condition``, with strain ``E_max``, ``E_min``, ``area_change``,
    ``equivalent``, and ``quality`` (= ``normal_nm``: MeshLab colours by vertex quality).
    """
    out = {}
    for k, name in enumerate("uvw"):
        out[f"{name}_nm"] = state.u_nm[:, k]
    out.update(abs_nm=state.abs_nm, normal_nm=state.normal_nm, inplane_nm=state.inplane_nm)
    for k, name in enumerate("uvw"):
        out[f"sigma_{name}_nm"] = state.sigma_nm[:, k]
    out["tuple_size"] = results.tuple_size
    out["condition"] = results.condition
    if state.strain is not None:
        out["E_max"] = state.strain["principal"][:, 0]
        out["E_min"] = state.strain["principal"][:, 1]
        for key in ("area_change", "equivalent"):
            out[key] = state.strain[key]
    out["quality"] = state.normal_nm  # the property MeshLab reads as vertex quality
    return {k: np.asarray(v, np.float32) for k, v in out.items()}


def write_ply_state(results, state_index: int, path: Path) -> Path:
    """Write the mesh with the scalars of one state (:func:`ply_scalars`) as a binary PLY."""
    st = results.state(state_index)
    return write_ply(path, results.points_mm, results.faces, normals=results.normals, grey=results.grey, extra=ply_scalars(results, st))
