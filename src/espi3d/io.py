"""Small I/O helpers shared by all stages: atomic writes and PLY meshes/clouds.

Every result file is written to a temporary name in the same folder and renamed into place
(``os.replace`` is atomic on POSIX), so an interrupted run never leaves a half file under the
final name and a later run can tell finished outputs from unfinished ones.
"""

from __future__ import annotations

import contextlib
import errno
import os
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["atomic_path", "atomic_write_text", "ensure_results_dir", "write_ply", "read_ply"]


@contextlib.contextmanager
def atomic_path(path: str | Path, suffix: str | None = None):
    """Yield a temporary path beside ``path``; rename it to ``path`` on success.

    On an exception the temporary file is removed and ``path`` is left as it was.

    Examples
    --------
    >>> import h5py  # doctest: +SKIP
    >>> with atomic_path("out.h5") as tmp:  # doctest: +SKIP
    ...     with h5py.File(tmp, "w") as f:
    ...         f["x"] = 1
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or ".part", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        if tmp.exists():
            os.chmod(tmp, 0o644)  # mkstemp makes 0600; results are for everyone to read
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def ensure_results_dir(path: str | Path) -> Path:
    """Create the results folder if needed and make sure a file can be written in it.

    Called where a command first needs its results folder, so that a read-only experiment, or a
    regular file where the folder should be, is one line before any work rather than a
    ``PermissionError`` traceback after it.

    Returns
    -------
    Path
        ``path``, an existing writable folder.

    Raises
    ------
    StageError
        One line naming the folder: a file in its place, or read-only (pass ``--out``).
    """
    from .errors import StageError

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise StageError("is a file, not a folder for the results; move it away or pass --out FOLDER", path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
            where = next((p for p in (path, *path.parents) if p.exists()), path)
            raise StageError(
                f"cannot write the results: {where} is read-only; pass --out FOLDER to write them elsewhere", path
            ) from None
        raise StageError(f"cannot create the results folder: {exc.strerror or exc}", path) from None
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically and return ``path``."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)
    return Path(path)


def write_ply(
    path: str | Path,
    vertices: np.ndarray,
    faces: np.ndarray | None = None,
    *,
    normals: np.ndarray | None = None,
    grey: np.ndarray | None = None,
    extra: dict[str, np.ndarray] | None = None,
    binary: bool = True,
) -> Path:
    """Write a point cloud or triangle mesh as PLY, atomically.

    Parameters
    ----------
    vertices : (N, 3) ndarray
        Vertex positions, mm.
    faces : (M, 3) int ndarray, optional
        Triangles (vertex indices).
    normals : (N, 3) ndarray, optional
        Unit normals, written as ``nx, ny, nz``.
    grey : (N,) uint8 ndarray, optional
        Grey level, written as ``red, green, blue`` (equal) so viewers show it.
    extra : dict of str -> (N,) ndarray, optional
        More per-vertex scalar properties.
    """
    from plyfile import PlyData, PlyElement

    v = np.asarray(vertices, dtype=np.float64)
    cols = [("x", "f8"), ("y", "f8"), ("z", "f8")]
    data = {"x": v[:, 0], "y": v[:, 1], "z": v[:, 2]}
    if normals is not None:
        n = np.asarray(normals, dtype=np.float32)
        cols += [("nx", "f4"), ("ny", "f4"), ("nz", "f4")]
        data.update(nx=n[:, 0], ny=n[:, 1], nz=n[:, 2])
    if grey is not None:
        g = np.asarray(grey).astype(np.uint8)
        cols += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
        data.update(red=g, green=g, blue=g)
    for k, a in (extra or {}).items():
        a = np.asarray(a)
        cols.append((k, a.dtype.str))
        data[k] = a
    arr = np.empty(len(v), dtype=cols)
    for k, a in data.items():
        arr[k] = a
    elements = [PlyElement.describe(arr, "vertex")]
    if faces is not None:
        f = np.asarray(faces, dtype=np.int32)
        fa = np.empty(len(f), dtype=[("vertex_indices", "i4", (3,))])
        fa["vertex_indices"] = f
        elements.append(PlyElement.describe(fa, "face"))
    with atomic_path(path, suffix=".ply") as tmp:
        PlyData(elements, text=not binary).write(str(tmp))
    return Path(path)


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """Read a PLY cloud or mesh.

    Returns
    -------
    dict
        ``vertices`` (N, 3) float64; ``faces`` (M, 3) int64 if present; ``normals`` (N, 3) and
        ``grey`` (N,) if present; every other vertex property under its own name.
    """
    from plyfile import PlyData

    from .errors import Espi3dError

    path = Path(path)
    try:
        try:
            # Telling plyfile that faces are triangles reads a large mesh ~1000x faster.
            ply = PlyData.read(str(path), known_list_len={"face": {"vertex_indices": 3}})
        except FileNotFoundError:
            raise
        except Exception:
            ply = PlyData.read(str(path))
    except FileNotFoundError:
        raise Espi3dError("file not found (expected a PLY mesh or cloud)", path) from None
    except Exception as exc:  # plyfile raises several types on malformed files
        raise Espi3dError(f"not a readable PLY file: {exc}", path) from None
    vert = ply["vertex"].data
    names = vert.dtype.names
    out: dict[str, np.ndarray] = {
        "vertices": np.stack([vert["x"], vert["y"], vert["z"]], axis=1).astype(np.float64)
    }
    if {"nx", "ny", "nz"} <= set(names):
        out["normals"] = np.stack([vert["nx"], vert["ny"], vert["nz"]], axis=1).astype(np.float64)
    if "red" in names:
        out["grey"] = np.asarray(vert["red"], dtype=np.uint8)
    for k in names:
        if k not in ("x", "y", "z", "nx", "ny", "nz", "red", "green", "blue"):
            out[k] = np.asarray(vert[k])
    if "face" in ply:
        fd = ply["face"].data
        key = "vertex_indices" if "vertex_indices" in fd.dtype.names else fd.dtype.names[0]
        col = fd[key]
        if len(fd) and getattr(col, "ndim", 1) == 2:  # read as triangles (known_list_len): one (M, 3) array
            out["faces"] = np.asarray(col, dtype=np.int64)
        else:
            out["faces"] = np.stack([np.asarray(f, dtype=np.int64) for f in col]) if len(fd) else np.zeros((0, 3), np.int64)
    return out


def read_ply_vertex_property(path: str | Path, name: str) -> np.ndarray | None:
    """One vertex property of a binary PLY (a copy), or None when the file has no such property.

    The file is memory-mapped and only that column is copied, so the grey level of a
    million-vertex mesh costs its own bytes, not a parse of the whole mesh.
    """
    from plyfile import PlyData

    from .errors import Espi3dError

    path = Path(path)
    try:
        ply = PlyData.read(str(path), mmap="r", known_list_len={"face": {"vertex_indices": 3}})
        vert = ply["vertex"].data
    except FileNotFoundError:
        raise Espi3dError("file not found (expected a PLY mesh or cloud)", path) from None
    except Exception as exc:  # plyfile raises several types on malformed files
        raise Espi3dError(f"not a readable PLY file: {exc}", path) from None
    return np.array(vert[name]) if name in vert.dtype.names else None
