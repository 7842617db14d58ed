"""ParaView export: an XDMF time series that references the results' HDF5 files, one grid per state.

At full size a state is 1.2 M vertices and an experiment 60 states (2.3 GB of displacement and
uncertainty), so the XDMF file copies nothing: every array of a state is a ``HyperSlab`` DataItem
pointing into ``displacement.h5``/``strain.h5`` (``u_nm[s, :, :]``, ``E[s, :, 0]``, ...), and the
mesh is the same two datasets (``points_mm``, ``faces``) for every state. Only the quantities the
files do not hold are written, once, to ``derived.h5`` beside the XDMF file: ``|u|``, the normal
component and the in-plane magnitude (S, N) and, with strain, the principal directions
(S, N, 3) and the area change, equivalent strain and maximum shear (S, N), which ``strain.h5``
leaves to the results API (a file of an older strain stage that holds them is referenced
instead). They are rounded and compressed as the results are (:data:`espi3d.results.ROUNDING`,
shuffle + deflate, which every HDF5 reader decodes). XDMF's own ``Function`` DataItems could
compute them on the fly, but their expression syntax differs between readers
(``vtkXdmfReader`` evaluates ``sqrt`` and silently ignores ``SQRT``); a small file works in any
reader.

No library writes XDMF that references existing HDF5 datasets (meshio's and VTK's XDMF writers
copy the arrays into a file of their own), so the XML is built with :mod:`xml.etree` here. The
references are relative paths, so the results folder can be moved or shared as a whole.

Reading: ParaView's "XDMF Reader" (``vtkXdmfReader``, in the ``vtk`` wheel; the tests use it).
The file is plain XDMF 2 (HyperSlab and HDF DataItems only), which the Xdmf3 readers and VisIt
also read, but only the XDMF Reader is tested. Point data per state: ``displacement_nm`` (vector), ``sigma_nm`` (vector), ``abs_nm``,
``normal_nm``, ``inplane_nm``, ``tuple_size``, ``condition``, ``shell`` (1 = specimen, 0 = mount) and with strain ``E11``, ``E22``,
``E12``, ``E_max``, ``E_min``, ``E_max_sigma``, ``E_min_sigma``, ``direction_max``,
``direction_min``, ``area_change``, ``equivalent``, ``max_shear``; field data per state:
``time_s``, ``iop_mmhg``, ``state``; the time of each step is ``time_s``.
"""

from __future__ import annotations

import json
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from ..io import atomic_path, atomic_write_text
from ..results import DERIVED_STRAIN_FIELDS, create_compact, round_for_storage

__all__ = ["write_paraview", "POINT_ARRAYS", "STRAIN_POINT_ARRAYS"]

#: Point arrays of every state: name -> (source dataset, component or None for all).
POINT_ARRAYS = {
    "displacement_nm": ("u_nm", None),
    "sigma_nm": ("sigma_nm", None),
    "abs_nm": ("abs_nm", None),
    "normal_nm": ("normal_nm", None),
    "inplane_nm": ("inplane_nm", None),
}

#: Point arrays of the strain fields: name -> (strain.h5 dataset or derived, component or None).
STRAIN_POINT_ARRAYS = {
    "E11": ("E", 0),
    "E22": ("E", 1),
    "E12": ("E", 2),
    "E_max": ("principal", 0),
    "E_min": ("principal", 1),
    "E_max_sigma": ("principal_sigma", 0),
    "E_min_sigma": ("principal_sigma", 1),
    "direction_max": ("direction_max", None),
    "direction_min": ("direction_min", None),
    "area_change": ("area_change", None),
    "equivalent": ("equivalent", None),
    "max_shear": ("max_shear", None),
}

_DERIVED = ("abs_nm", "normal_nm", "inplane_nm")


def _number_type(dtype: np.dtype) -> tuple[str, int]:
    dtype = np.dtype(dtype)
    if dtype.kind == "f":
        return "Float", dtype.itemsize
    if dtype.kind == "u":
        return ("UChar", 1) if dtype.itemsize == 1 else ("UInt", dtype.itemsize)
    if dtype.kind == "i":
        return ("Char", 1) if dtype.itemsize == 1 else ("Int", dtype.itemsize)
    raise ValueError(f"no XDMF number type for dtype {dtype}")


def _hdf_item(parent, ref: str, shape, dtype) -> ET.Element:
    kind, precision = _number_type(dtype)
    el = ET.SubElement(
        parent,
        "DataItem",
        Format="HDF",
        Dimensions=" ".join(map(str, shape)),
        NumberType=kind,
        Precision=str(precision),
    )
    el.text = ref
    return el


def _slab(parent, ref: str, shape, dtype, state: int, component: int | None) -> None:
    """A HyperSlab of state ``state`` (and one component) of an (S, N[, C]) dataset."""
    n = shape[1]
    if len(shape) == 2:
        start, count, dims = f"{state} 0", f"1 {n}", f"{n}"
    elif component is None:
        c = shape[2]
        start, count, dims = f"{state} 0 0", f"1 {n} {c}", f"{n} {c}"
    else:
        start, count, dims = f"{state} 0 {component}", f"1 {n} 1", f"{n}"
    rank = len(shape)
    slab = ET.SubElement(parent, "DataItem", ItemType="HyperSlab", Dimensions=dims, Type="HyperSlab")
    sel = ET.SubElement(slab, "DataItem", Dimensions=f"3 {rank}", Format="XML")
    sel.text = f"{start} {' '.join(['1'] * rank)} {count}"
    _hdf_item(slab, ref, shape, dtype)


def derived_fields(results) -> dict[str, tuple]:
    """The per-state fields ``derived.h5`` holds: name -> (shape, dtype).

    ``abs_nm``, ``normal_nm``, ``inplane_nm`` (S, N); with strain ``direction_min`` (S, N, 3) and
    each of ``direction_max``, ``area_change``, ``equivalent``, ``max_shear`` that ``strain.h5``
    does not hold.
    """
    s, n = results.n_states, results.n_vertices
    out = {k: ((s, n), np.dtype("f4")) for k in _DERIVED}
    if results.has_strain:
        out["direction_min"] = ((s, n, 3), np.dtype("f4"))
        for name in DERIVED_STRAIN_FIELDS:
            if not _has(results, name):
                out[name] = ((s, n, 3) if name == "direction_max" else (s, n), np.dtype("f4"))
    return out


def write_derived(results, path: Path, progress=None) -> Path:
    """Write ``derived.h5``: the fields of :func:`derived_fields`, one state at a time, compact.

    Parameters
    ----------
    results : espi3d.results.Results
    path : Path
        The file to write (atomically).
    progress : callable(fraction, message), optional
    """
    import h5py

    s, n = results.n_states, results.n_vertices
    fields = derived_fields(results)
    with atomic_path(path, suffix=".h5") as tmp:
        with h5py.File(tmp, "w") as f:
            out = {k: create_compact(f, k, shape, (1, 1 << 16) + shape[2:]) for k, (shape, _) in fields.items()}
            for i in range(s):
                st = results.state(i)
                for name, ds in out.items():
                    value = getattr(st, name) if name in _DERIVED else st.strain[name]
                    ds[i] = round_for_storage(value, name)
                if progress is not None:
                    progress((i + 1) / s, f"derived fields: state {i + 1}/{s}")
            units = {k: ("nm" if k in _DERIVED else "") for k in fields}
            f.attrs["units_json"] = json.dumps(units)
            f.attrs["complete"] = 1
    return path


def xdmf_tree(results, xdmf_path: Path, derived_path: Path) -> ET.ElementTree:
    """The XDMF document of the time series (pure: reads only the datasets' shapes).

    Parameters
    ----------
    results : espi3d.results.Results
    xdmf_path : Path
        Where the XDMF file will be; HDF5 references are relative to its folder.
    derived_path : Path
        The ``derived.h5`` written by :func:`write_derived`.
    """
    folder = Path(xdmf_path).parent

    def ref(path: Path, h5path: str) -> str:
        return f"{os.path.relpath(path, folder)}:{h5path}"

    s = results.n_states
    derived_shapes = derived_fields(results)

    def source(name):
        if name in derived_shapes:
            shape, dtype = derived_shapes[name]
            return ref(derived_path, f"/{name}"), shape, dtype
        path, h5path, shape, dtype = results.source(name)
        return ref(path, h5path), shape, dtype

    arrays = dict(POINT_ARRAYS)
    if results.has_strain:
        arrays.update(STRAIN_POINT_ARRAYS)
    pts_ref, pts_shape, pts_dtype = source("points_mm")
    faces_ref, faces_shape, faces_dtype = source("faces")
    per_vertex = [(name, *source(name)) for name in ("tuple_size", "condition", "shell") if _has(results, name)]

    root = ET.Element("Xdmf", Version="2.0")
    domain = ET.SubElement(root, "Domain")
    series = ET.SubElement(domain, "Grid", Name="espi3d", GridType="Collection", CollectionType="Temporal")
    for i in range(s):
        grid = ET.SubElement(series, "Grid", Name=f"state_{i:03d}", GridType="Uniform")
        ET.SubElement(grid, "Time", Value=repr(float(results.time_s[i])))
        topo = ET.SubElement(grid, "Topology", TopologyType="Triangle", NumberOfElements=str(faces_shape[0]))
        _hdf_item(topo, faces_ref, faces_shape, faces_dtype)
        geom = ET.SubElement(grid, "Geometry", GeometryType="XYZ")
        _hdf_item(geom, pts_ref, pts_shape, pts_dtype)
        for name, (src, comp) in arrays.items():
            r, shape, dtype = source(src)
            vector = len(shape) == 3 and comp is None
            att = ET.SubElement(grid, "Attribute", Name=name, AttributeType="Vector" if vector else "Scalar", Center="Node")
            _slab(att, r, shape, dtype, i, comp)
        for name, r, shape, dtype in per_vertex:
            att = ET.SubElement(grid, "Attribute", Name=name, AttributeType="Scalar", Center="Node")
            _hdf_item(att, r, shape, dtype)
        for name, value in (("time_s", results.time_s[i]), ("iop_mmhg", results.iop_mmhg[i]), ("state", i)):
            att = ET.SubElement(grid, "Attribute", Name=name, AttributeType="Scalar", Center="Grid")
            item = ET.SubElement(att, "DataItem", Dimensions="1", Format="XML", NumberType="Float", Precision="8")
            item.text = repr(float(value))
    ET.indent(root)
    return ET.ElementTree(root)


def _has(results, name: str) -> bool:
    try:
        results.source(name)
    except KeyError:
        return False
    return True


def write_paraview(results, out_dir: Path, *, progress=None) -> list[Path]:
    """Write the ParaView time series into ``out_dir``: ``displacement.xdmf`` and ``derived.h5``.

    Parameters
    ----------
    results : espi3d.results.Results
    out_dir : Path
        Normally ``results/exports/paraview/``.
    progress : callable(fraction, message), optional

    Returns
    -------
    list of Path
        ``[displacement.xdmf, derived.h5]``: open the first in ParaView (XDMF Reader).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    derived = write_derived(results, out_dir / "derived.h5", progress=progress)
    xdmf = out_dir / "displacement.xdmf"
    tree = xdmf_tree(results, xdmf, derived)
    text = '<?xml version="1.0" ?>\n<!DOCTYPE Xdmf SYSTEM "Xdmf.dtd" []>\n' + ET.tostring(tree.getroot(), encoding="unicode") + "\n"
    atomic_write_text(xdmf, text)
    return [xdmf, derived]
