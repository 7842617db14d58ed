"""Shuffle + deflate chunks of an HDF5 dataset, compressed on a thread pool and written whole.

HDF5 runs a dataset's filters on the thread that calls ``H5Dwrite``, under h5py's lock, so one
writing thread compresses one chunk at a time. Here the chunks are shuffled with NumPy and
deflated on several threads (zlib and ISA-L release the GIL), then stored as they are with
``H5Dwrite_chunk`` (h5py's ``DatasetID.write_direct_chunk``). The dataset keeps its declared
filters (shuffle, then deflate at its level) and chunk shape, so every HDF5 reader decodes the
chunks as if HDF5 had written them:

* HDF5's shuffle filter stores the first byte of every element, then the second, and so on: the
  byte transposition done here;
* a chunk at the dataset's edge is padded with the dataset's fill value, as HDF5 pads it;
* with ``codec="zlib"`` the stored bytes are HDF5's own (its deflate filter calls zlib's
  ``compress2`` at the dataset's level, with the defaults that :func:`zlib.compress` uses);
  ``codec="isal"`` (the ``isal`` package, Intel's ISA-L) writes another valid zlib stream of the
  same data at a sixth to an eighth of zlib's CPU time for about 1 % more bytes, decoded to the
  same values.
"""

from __future__ import annotations

import itertools
import zlib
from concurrent.futures import ThreadPoolExecutor
from typing import Callable

import numpy as np

__all__ = ["ChunkWriter", "shuffle_deflate_level", "encode_chunk", "available_codec"]

_SHUFFLE = 2  # H5Z_FILTER_SHUFFLE
_DEFLATE = 1  # H5Z_FILTER_DEFLATE


def available_codec(codec: str = "auto") -> str:
    """The deflate encoder :class:`ChunkWriter` uses: ``"isal"`` when asked (or ``"auto"``) and installed,
    else ``"zlib"``."""
    if codec not in ("auto", "isal", "zlib"):
        raise ValueError(f"codec must be 'auto', 'isal' or 'zlib', got {codec!r}")
    if codec == "zlib":
        return "zlib"
    try:
        from isal import isal_zlib  # noqa: F401
    except ImportError:
        if codec == "isal":
            raise
        return "zlib"
    return "isal"


def _deflate(codec: str, level: int) -> Callable[[bytes], bytes]:
    if codec == "isal" and level > 0:
        from isal import isal_zlib

        # ISA-L has levels 0-3 (0 still compresses; zlib's 0 stores): 1-3 -> 1, 4-6 -> 2, 7-9 -> 3
        return lambda data: isal_zlib.compress(data, min((level + 2) // 3, 3))
    return lambda data: zlib.compress(data, level)


def shuffle_deflate_level(ds) -> int:
    """The deflate level of ``ds`` when its filters are exactly shuffle then deflate; else ValueError.

    Parameters
    ----------
    ds : h5py.Dataset
        A chunked dataset.
    """
    dcpl = ds.id.get_create_plist()
    filters = [dcpl.get_filter(i) for i in range(dcpl.get_nfilters())]
    codes = [f[0] for f in filters]
    if ds.chunks is None or codes != [_SHUFFLE, _DEFLATE]:
        raise ValueError(f"{ds.name}: direct chunk writing needs chunks with shuffle then deflate, has filters {codes}")
    return int(filters[1][2][0])


def encode_chunk(block: np.ndarray, level: int, codec: str = "zlib") -> bytes:
    """One chunk's stored bytes: ``block`` (the whole chunk) shuffled as HDF5 does, then deflated.

    Parameters
    ----------
    block : ndarray
        The chunk's values, of the dataset's dtype and chunk shape (C order).
    level : int
        The dataset's deflate level.
    codec : {"zlib", "isal"}, optional
    """
    return _deflate(codec, level)(_shuffled(block))


def _shuffled(block: np.ndarray) -> bytes:
    """HDF5's shuffle filter: the first byte of every element, then the second, ... (one-byte types as they are)."""
    raw = np.ascontiguousarray(block)
    size = raw.dtype.itemsize
    return raw.view(np.uint8).reshape(-1, size).T.tobytes() if size > 1 else raw.tobytes()


class ChunkWriter:
    """Writes blocks of whole chunks of shuffle + deflate datasets, compressing on ``threads`` threads.

    Parameters
    ----------
    threads : int, optional
        Compressing threads (each gets a core: the deflate encoders release the GIL).
    codec : {"auto", "isal", "zlib"}, optional
        Deflate encoder (:func:`available_codec`); the decoded values are the same with either.

    Notes
    -----
    :meth:`write` returns when its chunks are stored; HDF5 is called from the calling thread
    only. Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, threads: int = 2, codec: str = "auto"):
        self.codec = available_codec(codec)
        self._pool = ThreadPoolExecutor(max(int(threads), 1), thread_name_prefix="h5chunks")
        self._levels: dict[int, int] = {}

    def close(self) -> None:
        """Stops the compressing threads."""
        self._pool.shutdown(wait=True)

    def __enter__(self) -> "ChunkWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def write(self, ds, start: int, values: np.ndarray,
              convert: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        """``ds[start:start + len(values)] = convert(values)`` for a block that covers whole chunks.

        Parameters
        ----------
        ds : h5py.Dataset
            Chunked with shuffle and deflate (:func:`shuffle_deflate_level`).
        start : int
            First index along axis 0; a multiple of the chunk's length on that axis.
        values : ndarray
            ``(B, *ds.shape[1:])``; ``start + B`` is a multiple of the chunk's length on axis 0 or
            the dataset's end. Other axes are written whole.
        convert : callable, optional
            Element-wise conversion to the dataset's dtype (e.g. rounding), applied chunk by chunk on
            the compressing threads; without it ``values`` must have the dataset's dtype.
        """
        values = np.asarray(values)
        if values.shape[1:] != ds.shape[1:]:
            raise ValueError(f"{ds.name}: block of shape {values.shape}, dataset of {ds.shape}")
        if convert is None and values.dtype != ds.dtype:
            raise ValueError(f"{ds.name}: values of dtype {values.dtype}, dataset of {ds.dtype}")
        chunks = ds.chunks
        stop = start + len(values)
        if start % chunks[0] or (stop % chunks[0] and stop != ds.shape[0]) or stop > ds.shape[0]:
            raise ValueError(f"{ds.name}: rows {start}:{stop} do not cover whole chunks of {chunks[0]}")
        key = id(ds.id)
        if key not in self._levels:
            self._levels[key] = shuffle_deflate_level(ds)
        deflate = _deflate(self.codec, self._levels[key])
        dtype, fill = ds.dtype, ds.fillvalue

        def encode(origin):
            block = values[tuple(slice(o, o + c) for o, c in zip(origin, chunks))]
            if convert is not None:
                block = convert(block)
            if block.dtype != dtype:
                raise ValueError(f"{ds.name}: converted to {block.dtype}, dataset of {dtype}")
            if block.shape != tuple(chunks):  # at the dataset's edge: HDF5 pads with the fill value
                full = np.full(chunks, fill, dtype=dtype)
                full[tuple(slice(0, s) for s in block.shape)] = block
                block = full
            return deflate(_shuffled(block))

        origins = list(itertools.product(*(range(0, n, c) for n, c in zip(values.shape, chunks))))
        for origin, data in zip(origins, self._pool.map(encode, origins)):
            ds.id.write_direct_chunk((start + origin[0],) + tuple(origin[1:]), data)
