"""Results API: lazy, labelled access to a finished experiment's mesh, displacement and strain.

``load_results`` opens ``results/displacement.h5`` (and ``results/strain.h5``, ``cameras.json``,
``shape/mesh.ply`` where they exist) and returns one :class:`Results` object for scripts and
notebooks. The per-state arrays (``u_nm``, ``sigma_nm`` and the strain fields, 2.3 GB at full
size) stay in the files behind h5py handles: :meth:`Results.state` reads one state,
:meth:`Results.mean_curve` reads one state at a time, and :meth:`Results.to_xarray` wraps the
datasets in xarray's lazy indexing, so nothing is read until it is indexed or computed.
Per-vertex arrays (points, faces, normals, areas; tens of MB at full size) are read on first use
and kept.

Units: positions mm (world frame), displacements and their uncertainties nm, time s, pressure
mmHg, strain dimensionless (Green-Lagrange). The stored values are rounded to the precision the
measurement has and compressed with shuffle + deflate (:data:`ROUNDING`, docs/results-format.md);
the strain fields that are functions of ``E`` and the basis are derived on reading
(:func:`derive_strain`). The normal/in-plane split of a displacement uses
the unit vertex normals of ``displacement.h5``.

Examples
--------
>>> from espi3d.results import load_results  # doctest: +SKIP
>>> with load_results("my_experiment") as r:  # doctest: +SKIP
...     s = r.state(r.n_states - 1)
...     print(r.iop_mmhg[-1], s.normal_nm.max())
"""

from __future__ import annotations

import functools
import json
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import Espi3dError

__all__ = [
    "load_results",
    "resolve_results_dir",
    "Results",
    "StateResult",
    "split_normal",
    "STRAIN_STATE_FIELDS",
    "STORED_STRAIN_FIELDS",
    "DERIVED_STRAIN_FIELDS",
    "UNITS",
    "ROUNDING",
    "round_for_storage",
    "rounding_bound",
    "create_compact",
    "GZIP_LEVEL",
    "derive_strain",
]

#: Datasets ``displacement.h5`` must have for the API to work, with their rank.
_REQUIRED = {"points_mm": 2, "faces": 2, "normals": 2, "u_nm": 3, "sigma_nm": 3, "tuple_size": 1, "time_s": 1, "iop_mmhg": 1}

#: Per-state datasets of ``strain.h5`` (contract in notes/HELPERS-COMMON.md), in the order exported.
STRAIN_STATE_FIELDS = (
    "E",
    "E_sigma",
    "principal",
    "principal_sigma",
    "direction_max",
    "area_change",
    "equivalent",
    "max_shear",
)

#: The per-state datasets the strain stage stores; the others of ``STRAIN_STATE_FIELDS`` are
#: functions of ``E`` and ``basis`` (:func:`derive_strain`), computed on reading.
STORED_STRAIN_FIELDS = ("E", "E_sigma", "principal", "principal_sigma")

#: Strain fields computed from ``E`` and the basis on reading (not stored by the strain stage;
#: read from the file where an older one holds them).
DERIVED_STRAIN_FIELDS = ("direction_max", "area_change", "equivalent", "max_shear")

#: Unit of every array the API returns (``""`` is dimensionless).
UNITS = {
    "points_mm": "mm",
    "normals": "",
    "vertex_area_mm2": "mm^2",
    "u_nm": "nm",
    "sigma_nm": "nm",
    "abs_nm": "nm",
    "normal_nm": "nm",
    "inplane_nm": "nm",
    "tuple_size": "cameras",
    "condition": "",
    "time_s": "s",
    "iop_mmhg": "mmHg",
    "grey": "DN (0-255)",
    "E": "",
    "E_sigma": "",
    "principal": "",
    "principal_sigma": "",
    "direction_max": "",
    "direction_min": "",
    "area_change": "",
    "equivalent": "",
    "max_shear": "",
    "basis": "",
    "n_gauge": "points",
}

# xarray dims of the strain fields beyond (state, vertex).
_STRAIN_DIMS = {
    "E": ("strain_component",),
    "E_sigma": ("strain_component",),
    "principal": ("principal_axis",),
    "principal_sigma": ("principal_axis",),
    "direction_max": ("component",),
    "area_change": (),
    "equivalent": (),
    "max_shear": (),
}


# --- compact storage ----------------------------------------------------------------------
#: How the per-state datasets are rounded before they are compressed (docs/results-format.md):
#: ``("absolute", q)`` rounds to the nearest multiple of the power of two ``q`` (error <= q / 2),
#: ``("relative", b)`` keeps ``b`` mantissa bits of the float32 (error <= 2^-(b+1) of the value).
#: Either way the stored value is a float32 whose low mantissa bits are zero, which the shuffle
#: filter gathers into runs of zero bytes for deflate; every HDF5 reader gets physical values.
#: The quanta are far below the noise: 2-6 nm for ``u_nm``, ~1e-5 for the strain sigma (the
#: displacement's 2^-7 nm over a 1 mm gauge is 8e-9 of strain: storing strain finer is noise).
ROUNDING = {
    "u_nm": ("absolute", 2.0**-7),
    "abs_nm": ("absolute", 2.0**-7),
    "normal_nm": ("absolute", 2.0**-7),
    "inplane_nm": ("absolute", 2.0**-7),
    "sigma_nm": ("relative", 7),
    "residual_chi2": ("relative", 7),
    "E": ("absolute", 2.0**-27),
    "principal": ("absolute", 2.0**-27),
    "area_change": ("absolute", 2.0**-27),
    "equivalent": ("absolute", 2.0**-27),
    "max_shear": ("absolute", 2.0**-27),
    "E_sigma": ("relative", 7),
    "principal_sigma": ("relative", 7),
    "direction_max": ("absolute", 2.0**-10),
    "direction_min": ("absolute", 2.0**-10),
}

#: Deflate level of the compact datasets (level 4 packs only 1-3 % of the raw size better than
#: level 1, at 1.5x the time; measured on the 60-state --small sclera).
GZIP_LEVEL = 1


def round_for_storage(values, name: str) -> np.ndarray:
    """``values`` as float32, rounded by the rule of ``ROUNDING[name]`` (NaN and inf kept).

    The rounding is applied to the float32 value, so the stored number differs from
    ``values.astype(np.float32)`` by at most the rule's bound.

    Parameters
    ----------
    values : array_like
        Any float array.
    name : str
        A key of :data:`ROUNDING`.

    Returns
    -------
    ndarray of float32, the shape of ``values``
    """
    kind, amount = ROUNDING[name]
    x = np.asarray(values, dtype=np.float32)
    if kind == "absolute":
        # x / q and k * q are exact for a power of two q; k * q is a float32 wherever the
        # float32 spacing is finer than q, and x itself is a multiple of q wherever it is not
        q = float(amount)
        with np.errstate(invalid="ignore"):
            return (np.rint(x.astype(np.float64) / q) * q).astype(np.float32)
    drop = 23 - int(amount)
    bits = np.ascontiguousarray(x).view(np.uint32)
    # round half up in magnitude: a carry out of the mantissa moves to the next binade, as it should
    rounded = ((bits + np.uint32(1 << (drop - 1))) & np.uint32((0xFFFFFFFF << drop) & 0xFFFFFFFF)).view(np.float32)
    # next to the float32 maximum the carry would make inf: such a value is kept as it is
    return np.where(np.isfinite(x) & np.isfinite(rounded), rounded, x)


def rounding_bound(values, name: str) -> np.ndarray:
    """The largest difference :func:`round_for_storage` may make to each of ``values`` (float32)."""
    kind, amount = ROUNDING[name]
    x = np.abs(np.asarray(values, dtype=np.float64))
    if kind == "absolute":
        return np.full_like(x, float(amount) / 2)
    # below the smallest normal float32 (1.2e-38) the spacing is fixed: the bound is absolute there
    return np.maximum(x, 2.0**-126) * 2.0 ** -(int(amount) + 1)


def create_compact(group, name: str, shape: tuple, chunks: tuple, *, rounding: str | None = None,
                   fillvalue=np.nan):
    """An empty float32 dataset with shuffle and deflate, its rounding in its attributes.

    Write it with ``ds[...] = round_for_storage(values, rounding)``. Attributes: ``rounding``
    (``absolute`` or ``relative``) and ``quantum`` (the absolute step) or ``mantissa_bits``, and
    ``max_rounding_error`` (absolute, or relative to the value), so any reader can state the
    rounding without this package.

    Parameters
    ----------
    group : h5py.Group
    name : str
        Dataset name.
    shape, chunks : tuple of int
    rounding : str, optional
        Key of :data:`ROUNDING` (default ``name``).
    fillvalue : float, optional
    """
    kind, amount = ROUNDING[rounding or name]
    chunks = tuple(max(1, min(int(c), int(n))) for c, n in zip(chunks, shape))
    ds = group.create_dataset(name, shape, np.float32, chunks=chunks, fillvalue=fillvalue, shuffle=True,
                              compression="gzip", compression_opts=GZIP_LEVEL)
    ds.attrs["rounding"] = kind
    if kind == "absolute":
        ds.attrs["quantum"] = float(amount)
        ds.attrs["max_rounding_error"] = float(amount) / 2
    else:
        ds.attrs["mantissa_bits"] = int(amount)
        ds.attrs["max_rounding_error"] = 2.0 ** -(int(amount) + 1)
    return ds


def derive_strain(E: np.ndarray, basis: np.ndarray) -> dict[str, np.ndarray]:
    """The strain fields that are functions of ``E`` and the basis (not stored in ``strain.h5``).

    Parameters
    ----------
    E : (..., N, 3) ndarray
        Green-Lagrange E11, E22, E12 in ``basis`` (NaN where no fit).
    basis : (N, 2, 3) ndarray
        Tangent vectors e1, e2 of every vertex.

    Returns
    -------
    dict of str -> float32 ndarray
        ``direction_max`` (..., N, 3), unit 3D direction of the max principal strain;
        ``area_change`` (J - 1), ``equivalent`` (von Mises, incompressible membrane) and
        ``max_shear`` ((E1 - E2) / 2), (..., N), by :func:`espi3d.strain.core.strain_from_components`.
    """
    from .strain.core import strain_from_components

    res = strain_from_components(np.asarray(E, dtype=np.float64), np.asarray(basis, dtype=np.float64))
    return {k: res[k].astype(np.float32) for k in DERIVED_STRAIN_FIELDS}


@dataclass(frozen=True)
class StateResult:
    """One state of an experiment, read from the results files.

    Attributes
    ----------
    index : int
        State number (0 is the reference state).
    time_s, iop_mmhg : float
        Time stamp (s) and intra-ocular pressure (mmHg) of the state.
    u_nm : (N, 3) float32 ndarray
        Displacement u, v, w in the world frame, nm; NaN where the vertex has no tuple.
    sigma_nm : (N, 3) float32 ndarray
        Standard uncertainty of each component, nm.
    abs_nm : (N,) float32 ndarray
        Magnitude ``|u|``, nm.
    normal_nm : (N,) float32 ndarray
        Normal component ``u . n`` (n the unit vertex normal, outward), nm.
    inplane_nm : (N,) float32 ndarray
        Magnitude of the in-plane (tangential) part ``|u - (u . n) n|``, nm.
    strain : dict of str -> ndarray, or None
        The state's strain fields: ``E`` (N, 3), ``E_sigma`` (N, 3), ``principal`` (N, 2),
        ``principal_sigma`` (N, 2) as stored in ``strain.h5``; ``direction_max`` (N, 3),
        ``area_change``, ``equivalent``, ``max_shear`` (N,) derived from ``E`` and the basis
        (:func:`derive_strain`; read where an older file stores them); ``direction_min`` (N, 3) =
        ``n x direction_max``. None when the experiment has no ``strain.h5``.
    """

    index: int
    time_s: float
    iop_mmhg: float
    u_nm: np.ndarray
    sigma_nm: np.ndarray
    abs_nm: np.ndarray
    normal_nm: np.ndarray
    inplane_nm: np.ndarray
    strain: dict | None

    @property
    def covered(self) -> np.ndarray:
        """(N,) bool: vertices with a displacement in this state."""
        return np.isfinite(self.u_nm).all(axis=1)


def split_normal(u_nm: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Magnitude, normal component and in-plane magnitude of displacement vectors.

    Parameters
    ----------
    u_nm : (N, 3) ndarray
        Displacements, nm (NaN propagates).
    normals : (N, 3) ndarray
        Unit vertex normals.

    Returns
    -------
    abs_nm, normal_nm, inplane_nm : (N,) float32 ndarray
        ``|u|``, ``u . n`` and ``|u - (u . n) n|``, nm.
    """
    u = np.asarray(u_nm)
    n = np.asarray(normals)
    # Sums of products in float64 without a float64 copy of the arrays (4x faster at 1.2 M
    # vertices); |u - (u . n) n|^2 = |u|^2 - (u . n)^2 for a unit n.
    uu = np.einsum("ij,ij->i", u, u, dtype=np.float64)
    un = np.einsum("ij,ij->i", u, n, dtype=np.float64)
    inplane = np.sqrt(np.maximum(uu - un * un, 0.0))
    return np.sqrt(uu).astype(np.float32), un.astype(np.float32), inplane.astype(np.float32)


@functools.cache
def _backend_array_class():
    """The xarray backend-array class over an h5py dataset (built on first use: xarray loads late)."""
    from xarray.backends import BackendArray
    from xarray.core import indexing

    class H5BackendArray(BackendArray):
        """An h5py dataset seen by xarray as a lazily indexed array: read only when indexed."""

        def __init__(self, dataset, lock: threading.Lock):
            self._ds = dataset
            self._lock = lock
            self.shape = tuple(dataset.shape)
            self.dtype = np.dtype(dataset.dtype)

        def __getitem__(self, key):
            return indexing.explicit_indexing_adapter(key, self.shape, indexing.IndexingSupport.OUTER_1VECTOR, self._raw)

        def _raw(self, key: tuple):
            # h5py reads basic slices and at most one *increasing, unique* integer list per call
            # (OUTER_1VECTOR); any other list is read sorted and put back in the order asked.
            key = tuple(key)
            reorder = None
            for axis, k in enumerate(key):
                if isinstance(k, np.ndarray) and k.ndim == 1:
                    uniq, inverse = np.unique(k, return_inverse=True)
                    if len(uniq) != len(k) or np.any(uniq != k):
                        key = key[:axis] + (uniq,) + key[axis + 1 :]
                        reorder = (axis, inverse)
            with self._lock:
                if not self._ds.id.valid:
                    raise Espi3dError(
                        "read after Results.close(): index the xarray Dataset (or .load() it) while the results are open"
                    )
                out = np.asarray(self._ds[key])
            if reorder is not None:
                axis = reorder[0] - sum(1 for k in key[: reorder[0]] if isinstance(k, (int, np.integer)))
                out = np.take(out, reorder[1], axis=axis)
            return out

    return H5BackendArray


@functools.cache
def _derived_array_class():
    """The xarray backend-array class of a derived strain field: ``E`` read where indexed, then derived."""
    from xarray.backends import BackendArray
    from xarray.core import indexing

    class DerivedStrainArray(BackendArray):
        """A field of :func:`derive_strain` as a lazily indexed (state, vertex[, component]) array."""

        def __init__(self, E_dataset, basis: np.ndarray, name: str, lock: threading.Lock):
            self._E = _backend_array_class()(E_dataset, lock)
            self._basis = basis
            self._name = name
            self.shape = tuple(E_dataset.shape[:2]) + ((3,) if name == "direction_max" else ())
            self.dtype = np.dtype(np.float32)

        def __getitem__(self, key):
            return indexing.explicit_indexing_adapter(key, self.shape, indexing.IndexingSupport.OUTER_1VECTOR, self._raw)

        def _raw(self, key: tuple):
            key = tuple(key)
            E = self._E._raw((key[0], key[1], slice(None)))
            out = derive_strain(E, self._basis[key[1]])[self._name]
            return out[..., key[2]] if len(key) > 2 else out

    return DerivedStrainArray


def _lazy(dataset, lock: threading.Lock):
    from xarray.core import indexing

    return indexing.LazilyIndexedArray(_backend_array_class()(dataset, lock))


def _open_h5(path: Path, what: str):
    import h5py

    if not path.is_file():
        raise Espi3dError(f"file not found (expected {what})", path)
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise Espi3dError(f"not a readable HDF5 file ({what}): {exc}", path) from None
    if int(f.attrs.get("complete", 0)) != 1:
        f.close()
        raise Espi3dError(f"incomplete {what} (no complete = 1 attribute); rerun the stage that writes it", path)
    return f


def resolve_results_dir(path: str | Path) -> Path:
    """The results folder meant by ``path``: a results folder, its ``displacement.h5``, or an experiment.

    Raises
    ------
    Espi3dError
        Nothing there, or no ``displacement.h5`` in it or in its ``results/``.
    """
    path = Path(path)
    if not path.exists():
        raise Espi3dError("not found (expected an experiment folder or its results folder)", path)
    if path.is_file():
        if path.name == "displacement.h5":
            return path.parent
        raise Espi3dError("not a folder (expected an experiment folder or its results folder)", path)
    if (path / "displacement.h5").exists():
        return path
    if (path / "experiment.toml").exists():
        return path / "results"
    if (path / "results").is_dir():
        return path / "results"
    raise Espi3dError("no displacement.h5 here or in results/ (expected an experiment or results folder)", path)


class Results:
    """The results of one experiment, read lazily from its results folder.

    Build it with :func:`load_results`. Per-vertex arrays are read on first use and kept;
    per-state arrays are read only by :meth:`state`, :meth:`mean_curve` and indexing of
    :meth:`to_xarray`'s variables. Close it (or use it as a context manager) to release the files;
    arrays already returned stay valid, lazy xarray variables do not.

    Attributes
    ----------
    results_dir : Path
        The results folder.
    paths : dict of str -> Path
        The files read: ``displacement`` always; ``strain``, ``cameras``, ``mesh`` where present.
    n_states, n_vertices : int
        S and N.
    camera_names : list of str
        The ESPI cameras, in the order of ``matched``/``pixels_xy``.
    wavelength_nm : float
        Laser wavelength.
    """

    def __init__(self, results_dir: str | Path):
        self.results_dir = Path(results_dir)
        disp_path = self.results_dir / "displacement.h5"
        self._lock = threading.Lock()
        self._disp = _open_h5(disp_path, "a displacement.h5 from espi3d displacement")
        self._strain = None
        self.paths: dict[str, Path] = {"displacement": disp_path}
        try:
            self._check_displacement(disp_path)
            strain_path = self.results_dir / "strain.h5"
            if strain_path.exists():
                self._strain = _open_h5(strain_path, "a strain.h5 from espi3d strain")
                self.paths["strain"] = strain_path
                self._check_strain(strain_path)
        except BaseException:
            self.close()
            raise
        for name, rel in (("cameras", "cameras.json"), ("mesh", "shape/mesh.ply")):
            if (self.results_dir / rel).is_file():
                self.paths[name] = self.results_dir / rel
        a = self._disp.attrs
        self.camera_names: list[str] = list(json.loads(a["camera_names"])) if "camera_names" in a else []
        self.wavelength_nm = float(a["wavelength_nm"]) if "wavelength_nm" in a else float("nan")

    # --- validation -----------------------------------------------------------------------
    def _check_displacement(self, path: Path) -> None:
        f = self._disp
        for name, ndim in _REQUIRED.items():
            if name not in f:
                raise Espi3dError(f"missing dataset '{name}' (not a displacement.h5 of espi3d)", path)
            if f[name].ndim != ndim:
                raise Espi3dError(f"dataset '{name}' has {f[name].ndim} dimensions, expected {ndim}", path)
        s, n, c = f["u_nm"].shape
        expected = {"points_mm": (n, 3), "normals": (n, 3), "sigma_nm": (s, n, 3), "tuple_size": (n,), "time_s": (s,), "iop_mmhg": (s,)}
        for name, shape in expected.items():
            if f[name].shape != shape or c != 3:
                raise Espi3dError(f"dataset '{name}' has shape {f[name].shape}, expected {shape} (u_nm is {f['u_nm'].shape})", path)
        if f["faces"].shape[1] != 3:
            raise Espi3dError(f"dataset 'faces' has shape {f['faces'].shape}, expected (M, 3)", path)

    def _check_strain(self, path: Path) -> None:
        g = self._strain
        s, n = self.n_states, self.n_vertices
        for name in STORED_STRAIN_FIELDS + ("basis",):
            if name not in g:
                raise Espi3dError(f"missing dataset '{name}' (not a strain.h5 of espi3d)", path)
        for name in STRAIN_STATE_FIELDS:
            if name in g and g[name].shape[:2] != (s, n):
                raise Espi3dError(
                    f"dataset '{name}' has shape {g[name].shape}, expected ({s}, {n}, ...) as in displacement.h5", path
                )
        if g["basis"].shape != (n, 2, 3):
            raise Espi3dError(f"dataset 'basis' has shape {g['basis'].shape}, expected ({n}, 2, 3)", path)

    # --- per-vertex arrays ----------------------------------------------------------------
    @property
    def n_states(self) -> int:
        """S, the number of states (state 0 is the reference)."""
        return int(self._disp["u_nm"].shape[0])

    @property
    def n_vertices(self) -> int:
        """N, the number of mesh vertices."""
        return int(self._disp["u_nm"].shape[1])

    @property
    def has_strain(self) -> bool:
        """Whether ``strain.h5`` was found (then :meth:`state` gives ``strain``)."""
        return self._strain is not None

    def _read(self, name: str, dtype=None) -> np.ndarray:
        with self._lock:
            a = self._disp[name][...]
        return a if dtype is None else a.astype(dtype, copy=False)

    @functools.cached_property
    def points_mm(self) -> np.ndarray:
        """(N, 3) float64: mesh vertices, world frame, mm."""
        return self._read("points_mm", np.float64)

    @functools.cached_property
    def faces(self) -> np.ndarray:
        """(M, 3) int32: the mesh triangles (vertex indices)."""
        return self._read("faces", np.int32)

    @functools.cached_property
    def normals(self) -> np.ndarray:
        """(N, 3) float32: unit vertex normals (outward), as used by the displacement stage."""
        n = self._read("normals", np.float64)
        length = np.linalg.norm(n, axis=1, keepdims=True)
        return (n / np.where(length > 0, length, 1.0)).astype(np.float32)

    @functools.cached_property
    def vertex_area_mm2(self) -> np.ndarray:
        """(N,) float64: surface area of each vertex (a third of its triangles), mm^2."""
        if "vertex_area_mm2" in self._disp:
            return self._read("vertex_area_mm2", np.float64)
        from .visibility import vertex_areas

        return np.asarray(vertex_areas(self.points_mm, self.faces), dtype=np.float64)

    @functools.cached_property
    def tuple_size(self) -> np.ndarray:
        """(N,) uint8: cameras whose phase the vertex's displacement uses (0 to K, the number of cameras; 3 or more give a displacement)."""
        return self._read("tuple_size", np.uint8)

    @functools.cached_property
    def shell(self) -> np.ndarray:
        """(N,) bool: the specimen's vertices, not its mount (``displacement.h5`` ``shell``, from
        the shape stage's region and ``[shell]`` of experiment.toml; all True in older files)."""
        if "shell" in self._disp:
            return self._read("shell", np.uint8) > 0
        return np.ones(self.n_vertices, bool)

    @functools.cached_property
    def condition(self) -> np.ndarray:
        """(N,) float32: condition number of the sensitivity matrix (NaN if the file has none)."""
        if "condition" in self._disp:
            return self._read("condition", np.float32)
        return np.full(self.n_vertices, np.nan, np.float32)

    @functools.cached_property
    def time_s(self) -> np.ndarray:
        """(S,) float64: state time stamps, s."""
        return self._read("time_s", np.float64)

    @functools.cached_property
    def iop_mmhg(self) -> np.ndarray:
        """(S,) float64: intra-ocular pressure of each state, mmHg."""
        return self._read("iop_mmhg", np.float64)

    @functools.cached_property
    def grey(self) -> np.ndarray | None:
        """(N,) uint8 grey level of the shape mesh's vertices, or None (no mesh.ply, or other vertices)."""
        if "mesh" not in self.paths:
            return None
        from .io import read_ply_vertex_property

        g = read_ply_vertex_property(self.paths["mesh"], "red")  # write_ply stores grey as red = green = blue
        if g is None or len(g) != self.n_vertices:
            return None
        return np.asarray(g, dtype=np.uint8)

    @functools.cached_property
    def cameras(self) -> dict:
        """dict of name -> :class:`espi3d.camera.Camera` from ``cameras.json`` ({} when absent)."""
        if "cameras" not in self.paths:
            return {}
        from .camera import load_cameras

        return load_cameras(self.paths["cameras"])

    @functools.cached_property
    def strain_basis(self) -> np.ndarray | None:
        """(N, 2, 3) float32 tangent basis e1, e2 of the strain tensors, or None without strain."""
        if self._strain is None:
            return None
        with self._lock:
            return self._strain["basis"][...]

    @property
    def attrs(self) -> dict:
        """The attributes of ``displacement.h5`` (``*_json`` ones decoded)."""
        out = {}
        for k, v in self._disp.attrs.items():
            if k.endswith("_json"):
                try:
                    v = json.loads(v)
                except (TypeError, ValueError):
                    pass
            elif isinstance(v, np.generic):
                v = v.item()
            out[k] = v
        return out

    @property
    def strain_attrs(self) -> dict | None:
        """The attributes of ``strain.h5`` (``gauge_mm``, ...), or None without strain."""
        if self._strain is None:
            return None
        return {k: (v.item() if isinstance(v, np.generic) else v) for k, v in self._strain.attrs.items()}

    def source(self, name: str) -> tuple[Path, str, tuple[int, ...], np.dtype]:
        """Where a dataset lives, for writers that reference the files rather than copy them (XDMF).

        Parameters
        ----------
        name : str
            A dataset of ``displacement.h5`` or ``strain.h5``.

        Returns
        -------
        path : Path
            The HDF5 file.
        h5path : str
            The dataset's path inside it (``/u_nm``).
        shape : tuple of int
        dtype : numpy.dtype

        Raises
        ------
        KeyError
            Neither file has the dataset.
        """
        for key, f in (("displacement", self._disp), ("strain", self._strain)):
            if f is not None and name in f:
                ds = f[name]
                return self.paths[key], ds.name, tuple(ds.shape), np.dtype(ds.dtype)
        raise KeyError(f"no dataset '{name}' in {sorted(self.paths)}")

    # --- per-state reads ------------------------------------------------------------------
    def _state_index(self, i) -> int:
        s = self.n_states
        try:
            i = int(i)
        except (TypeError, ValueError):
            raise ValueError(f"state must be an integer, got {i!r}") from None
        if not -s <= i < s:
            raise IndexError(f"state {i} out of range: the experiment has {s} states (0..{s - 1})")
        return i % s

    def read_state_field(self, name: str, i: int, rows: slice | None = None) -> np.ndarray:
        """Read one state of one per-state dataset (``u_nm``, ``sigma_nm``, ``residual_chi2`` or a strain field).

        Parameters
        ----------
        name : str
            Dataset name in ``displacement.h5`` or ``strain.h5``.
        i : int
            State.
        rows : slice, optional
            A block of vertices (default all).
        """
        i = self._state_index(i)
        rows = slice(None) if rows is None else rows
        with self._lock:
            if name in self._disp and self._disp[name].ndim >= 2 and self._disp[name].shape[0] == self.n_states:
                return self._disp[name][i, rows]
            if self._strain is not None and name in STRAIN_STATE_FIELDS and name in self._strain:
                return self._strain[name][i, rows]
            derived = self._strain is not None and name in DERIVED_STRAIN_FIELDS
            if derived:
                E = self._strain["E"][i, rows]
        if derived:
            return derive_strain(E, self.strain_basis[rows])[name]
        raise KeyError(f"no per-state dataset '{name}' in {sorted(self.paths)}")

    def _strain_state(self, i: int) -> dict[str, np.ndarray]:
        """Every field of ``STRAIN_STATE_FIELDS`` of state ``i``: stored ones read, the others derived."""
        with self._lock:
            out = {name: self._strain[name][i] for name in STRAIN_STATE_FIELDS if name in self._strain}
        missing = [name for name in DERIVED_STRAIN_FIELDS if name not in out]
        if missing:
            derived = derive_strain(out["E"], self.strain_basis)
            out.update({name: derived[name] for name in missing})
        return {name: out[name] for name in STRAIN_STATE_FIELDS}

    def state(self, i: int) -> StateResult:
        """Read one state: displacement, uncertainty, its normal/in-plane split and strain.

        Parameters
        ----------
        i : int
            State index (negative counts from the end).

        Returns
        -------
        StateResult
        """
        i = self._state_index(i)
        u = self.read_state_field("u_nm", i)
        sig = self.read_state_field("sigma_nm", i)
        abs_nm, normal_nm, inplane_nm = split_normal(u, self.normals)
        strain = None
        if self._strain is not None:
            strain = self._strain_state(i)
            n = self.normals.astype(np.float64)
            strain["direction_min"] = np.cross(n, strain["direction_max"].astype(np.float64)).astype(np.float32)
        return StateResult(
            index=i,
            time_s=float(self.time_s[i]),
            iop_mmhg=float(self.iop_mmhg[i]),
            u_nm=u,
            sigma_nm=sig,
            abs_nm=abs_nm,
            normal_nm=normal_nm,
            inplane_nm=inplane_nm,
            strain=strain,
        )

    def mean_curve(self, mask: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Area-weighted means of every state over the covered vertices (the paper's Fig. 9).

        A vertex counts in a state when its displacement is finite there (and ``mask`` is True);
        the weight is its area, so that a dense patch of the mesh does not outweigh a coarse one.
        States are read one at a time.

        Parameters
        ----------
        mask : (N,) bool ndarray, optional
            A region of vertices to average over (default :attr:`shell`, the specimen).

        Returns
        -------
        dict of str -> (S,) ndarray
            ``time_s``, ``iop_mmhg``; ``mean_abs_nm``, ``std_abs_nm`` (``|u|``), ``mean_normal_nm``,
            ``std_normal_nm`` (``u . n``), ``mean_inplane_nm``; ``mean_sigma_nm`` (mean of
            ``sqrt(sigma_u^2 + sigma_v^2 + sigma_w^2)``, the uncertainty of the vector), all nm;
            ``covered_area_mm2``; ``loading`` (bool: the pressure rose into this state; state 0
            takes the sign of the first step). NaN where no vertex is covered.
        """
        n = self.n_vertices
        if mask is None:
            region = self.shell
        else:
            region = np.asarray(mask, dtype=bool)
            if region.shape != (n,):
                raise ValueError(f"mask must have shape ({n},), got {region.shape}")
        area = self.vertex_area_mm2
        keys = ("mean_abs_nm", "std_abs_nm", "mean_normal_nm", "std_normal_nm", "mean_inplane_nm", "mean_sigma_nm", "covered_area_mm2")
        out = {k: np.full(self.n_states, np.nan) for k in keys}
        for i in range(self.n_states):
            u = self.read_state_field("u_nm", i)
            sig = self.read_state_field("sigma_nm", i)
            abs_nm, normal_nm, inplane_nm = split_normal(u, self.normals)
            ok = region & np.isfinite(u).all(axis=1)
            w = area[ok]
            total = w.sum()
            out["covered_area_mm2"][i] = total
            if total <= 0:
                continue
            for key, v in (("abs", abs_nm), ("normal", normal_nm)):
                m = np.average(v[ok], weights=w)
                out[f"mean_{key}_nm"][i] = m
                out[f"std_{key}_nm"][i] = np.sqrt(np.average((v[ok] - m) ** 2, weights=w))
            out["mean_inplane_nm"][i] = np.average(inplane_nm[ok], weights=w)
            sig_vec = np.sqrt(np.nansum(sig[ok].astype(np.float64) ** 2, axis=1))
            out["mean_sigma_nm"][i] = np.average(sig_vec, weights=w)
        iop = self.iop_mmhg
        step = np.diff(iop)
        loading = np.concatenate([[step[0] > 0 if len(step) else False], step > 0])
        return {"time_s": self.time_s.copy(), "iop_mmhg": iop.copy(), **out, "loading": loading}

    def to_xarray(self):
        """The results as an :class:`xarray.Dataset`, per-state variables lazy (no dask).

        Dims: ``state`` (coords ``time_s``, ``iop_mmhg``), ``vertex``, ``component`` (x, y, z),
        ``strain_component`` (E11, E22, E12), ``principal_axis`` (max, min), ``basis_vector`` (e1, e2).
        Variables: ``points_mm``, ``normals``, ``vertex_area_mm2``, ``tuple_size``, ``condition``
        (vertex), ``u_nm``, ``sigma_nm`` (state, vertex, component) and, with strain, the fields
        of ``strain.h5``. Each variable has a ``units`` attribute. ``u_nm``, ``sigma_nm`` and the
        strain fields are read from the files only when indexed or loaded (``.isel(state=3)``,
        ``.values``), so the Dataset is valid only while this object is open. The triangles are the
        variable ``faces`` (dims ``face``, ``corner``).

        Returns
        -------
        xarray.Dataset
        """
        import xarray as xr

        def var(dims, data, name, **attrs):
            return xr.Variable(dims, data, attrs={"units": UNITS.get(name, ""), **attrs})

        v = {
            "points_mm": var(("vertex", "component"), self.points_mm, "points_mm", long_name="vertex position, world frame"),
            "normals": var(("vertex", "component"), self.normals, "normals", long_name="unit vertex normal"),
            "vertex_area_mm2": var(("vertex",), self.vertex_area_mm2, "vertex_area_mm2", long_name="vertex area"),
            "tuple_size": var(("vertex",), self.tuple_size, "tuple_size", long_name="cameras in the tuple"),
            "condition": var(("vertex",), self.condition, "condition", long_name="condition number of the sensitivity matrix"),
            "faces": xr.Variable(("face", "corner"), self.faces, attrs={"long_name": "mesh triangles (vertex indices)"}),
            "u_nm": var(("state", "vertex", "component"), _lazy(self._disp["u_nm"], self._lock), "u_nm", long_name="displacement, world frame"),
            "sigma_nm": var(("state", "vertex", "component"), _lazy(self._disp["sigma_nm"], self._lock), "sigma_nm", long_name="standard uncertainty of the displacement"),
        }
        if self._strain is not None:
            from xarray.core import indexing

            for name in STRAIN_STATE_FIELDS:
                if name in self._strain:
                    data = _lazy(self._strain[name], self._lock)
                else:
                    data = indexing.LazilyIndexedArray(
                        _derived_array_class()(self._strain["E"], self.strain_basis, name, self._lock))
                v[name] = var(("state", "vertex") + _STRAIN_DIMS[name], data, name)
            v["strain_basis"] = var(("vertex", "basis_vector", "component"), self.strain_basis, "basis", long_name="tangent basis of E")
        coords = {
            "state": np.arange(self.n_states),
            "time_s": xr.Variable(("state",), self.time_s, attrs={"units": "s"}),
            "iop_mmhg": xr.Variable(("state",), self.iop_mmhg, attrs={"units": "mmHg"}),
            "component": ["x", "y", "z"],
        }
        if self._strain is not None:
            coords.update(strain_component=["E11", "E22", "E12"], principal_axis=["max", "min"], basis_vector=["e1", "e2"])
        attrs = {
            "results_dir": str(self.results_dir),
            "camera_names": ",".join(self.camera_names),
            "wavelength_nm": self.wavelength_nm,
            "strain": "Green-Lagrange, in the tangent basis strain_basis" if self._strain is not None else "none",
        }
        return xr.Dataset(v, coords=coords, attrs=attrs)

    # --- lifetime -------------------------------------------------------------------------
    def close(self) -> None:
        """Close the HDF5 files (arrays already read stay valid)."""
        for f in (self._disp, self._strain):
            if f is not None:
                try:
                    f.close()
                except Exception:  # closing twice or after interpreter shutdown
                    pass

    def __enter__(self) -> "Results":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return (
            f"Results({str(self.results_dir)!r}, states={self.n_states}, vertices={self.n_vertices}, "
            f"strain={self.has_strain})"
        )


def load_results(path: str | Path) -> Results:
    """Open the results of an experiment for reading.

    Parameters
    ----------
    path : str or Path
        An experiment folder (its ``results/`` is read), a results folder, or its
        ``displacement.h5``.

    Returns
    -------
    Results
        Lazy: opens the files and reads no per-state array.

    Raises
    ------
    Espi3dError
        One line naming the file: missing, not HDF5, incomplete, or not in the documented layout
        (docs/results-format.md).
    """
    return Results(resolve_results_dir(Path(path)))
