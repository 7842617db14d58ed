"""Streaming storage of phase maps: blocks of maps written behind the computation, by direct I/O.

The phase stage makes 6.5 MB of results per 1280x1024 map (float32 phase and uint8 mask), 1.2
GB/s at twice the paper's rig rate. Written through the page cache (h5py, or any buffered
``write``) every byte is copied by the CPU into a page-cache page, and each new page is a fresh
page of memory. On the development VM a fresh page is slow to first touch (0.33 GB/s, against
9 GB/s for memory already touched), so the copy cost 2-8 ms per map, as much as the phase
kernel itself, and it ran on the same two cores. Here the maps go from a small pool of reused,
4096-byte aligned buffers straight to the file with ``O_DIRECT`` (no page cache, no CPU copy:
1.5 GB/s for 0.02 CPU-seconds per 630 MB, against 0.31 GB/s and 2 CPU-seconds buffered, measured
on that VM), from a background thread, so that the next maps are computed while one is written.
The buffers come from the heap, which the process reuses: a fresh anonymous mapping per camera
was itself fresh memory (1.6-1.7 against 2.2-2.6 x real time, four cameras on two processes).
In ``benchmarks/bench_phase.py`` the stage runs 2.05-3.15 x faster this way than through the page
cache, in the same runs (every run of two sessions but one, which followed a 4 GB disk probe).

HDF5 has no direct-I/O driver in the PyPI wheels, so the file stays an ordinary HDF5 file made by
h5py: the map datasets are contiguous and allocated when created (:func:`create_map_dataset`),
and the writer puts the raw bytes of each block at the dataset's own offset. HDF5 never touches
a contiguous dataset's data after that, so h5py keeps the file open for everything else.

Where direct I/O is not possible (no ``O_DIRECT`` on the platform, a file system without it such
as tmpfs before Linux 6.6, a map size that is not a multiple of 4096 bytes) the same thread
writes with plain ``pwrite``: still behind the computation, through the page cache.
"""

from __future__ import annotations

import math
import os
import queue
import threading
import time

import numba as nb
import numpy as np

__all__ = ["ALIGN", "MAP_FORMATS", "INVALID_Q", "create_map_dataset", "is_map_dataset", "MapWriter", "MapWriteError",
           "file_access_kwargs", "quantise_map", "decode_maps", "read_maps", "map_format", "map_shape"]

ALIGN = 4096
"""Byte alignment of direct I/O: offsets, lengths and buffer addresses (the page size, a
multiple of every common device's logical block)."""


class MapWriteError(OSError):
    """The writer thread could not write a block (a full disk, say); ``reason`` says why."""

    def __init__(self, path, reason):
        super().__init__(f"{path}: writing the maps failed: {reason}")
        self.reason = f"writing the maps failed: {reason}"


def file_access_kwargs() -> dict:
    """``h5py.File`` keywords that put every object of 64 KiB or more at a 4096-byte offset,
    so that the map datasets can be written by direct I/O."""
    return {"alignment_threshold": 65536, "alignment_interval": ALIGN}


def create_map_dataset(f, name: str, shape: tuple, dtype):
    """A contiguous dataset, its file space allocated now and never filled by HDF5.

    Parameters
    ----------
    f : h5py.File
        Open for writing (made with :func:`file_access_kwargs` for aligned offsets).
    name : str
    shape : tuple of int
        ``(n_maps, H, W)``.
    dtype : numpy dtype

    Returns
    -------
    h5py.Dataset
        Maps not yet written read as zeros (unwritten file space).
    """
    import h5py

    dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
    dcpl.set_layout(h5py.h5d.CONTIGUOUS)
    dcpl.set_alloc_time(h5py.h5d.ALLOC_TIME_EARLY)
    dcpl.set_fill_time(h5py.h5d.FILL_TIME_NEVER)
    dcpl.set_obj_track_times(False)  # no creation time stamp: the same maps give the same bytes
    space = h5py.h5s.create_simple(tuple(int(x) for x in shape))
    tid = h5py.h5t.py_create(np.dtype(dtype), logical=True)
    dsid = h5py.h5d.create(f.id, name.encode(), tid, space, dcpl=dcpl)
    return h5py.Dataset(dsid)


def is_map_dataset(ds) -> bool:
    """Whether :class:`MapWriter` can write into ``ds``: contiguous, its file space allocated
    (:func:`create_map_dataset`)."""
    return ds.id.get_offset() is not None


def _aligned_empty(shape, dtype) -> np.ndarray:
    """An uninitialised array whose data starts on an :data:`ALIGN`-byte boundary."""
    n = int(np.prod(shape)) * np.dtype(dtype).itemsize
    raw = np.empty(n + ALIGN, np.uint8)
    off = (-raw.ctypes.data) % ALIGN
    return raw[off:off + n].view(dtype).reshape(shape)


class MapWriter:
    """Writes blocks of maps into contiguous datasets of a file, behind the computation.

    Use: ``bufs = w.acquire()`` gives one ``(block, H, W)`` array per dataset to fill;
    ``w.submit(bufs, m0, k)`` queues maps ``m0 .. m0 + k - 1`` (the first ``k`` of each array)
    and hands the arrays to the writer thread, which returns them to the pool when written;
    ``w.wait()`` returns when everything queued is in the file; ``w.close()`` waits and stops
    the thread. An error of the writer (a full disk, say) is raised by the next call, as a
    :class:`MapWriteError`.

    Parameters
    ----------
    path : str or Path
        The HDF5 file (open in h5py too, for the rest of its content).
    datasets : sequence of h5py.Dataset
        Contiguous datasets of shape ``(n_maps, H, W)``, all with the same ``n_maps, H, W``.
    block : int
        Maps per buffer.
    buffers : int
        Buffer sets in the pool (2: one filled while the other is written).
    direct : bool
        Try ``O_DIRECT`` (False: plain ``pwrite`` always).

    Attributes
    ----------
    wait_s : float
        Seconds the caller has spent waiting for the writer (no free buffer, :meth:`wait`):
        above zero, the storage is what limits the rate.
    direct : bool
        Whether blocks go by direct I/O (those of datasets whose map size is a multiple of
        :data:`ALIGN`; False after a fallback).
    """

    def __init__(self, path, datasets, block: int, buffers: int = 2, direct: bool = True):
        self.path = os.fspath(path)
        self.block = int(block)
        self._offsets = []
        self._map_bytes = []
        self._shapes = []
        self._dtypes = []
        for ds in datasets:
            if not is_map_dataset(ds):
                raise ValueError(f"{self.path}: dataset {ds.name} is not contiguous and allocated")
            self._offsets.append(int(ds.id.get_offset()))
            self._map_bytes.append(int(np.prod(ds.shape[1:])) * ds.dtype.itemsize)
            self._shapes.append(tuple(ds.shape[1:]))
            self._dtypes.append(ds.dtype)
        self._fd = os.open(self.path, os.O_WRONLY | getattr(os, "O_BINARY", 0))
        self._dfd = None
        o_direct = getattr(os, "O_DIRECT", 0)
        # per dataset: direct only where every block's offset and length are aligned
        self._aligned = [o % ALIGN == 0 and b % ALIGN == 0 for o, b in zip(self._offsets, self._map_bytes)]
        if direct and o_direct and any(self._aligned):
            try:
                self._dfd = os.open(self.path, os.O_WRONLY | o_direct)
            except OSError:
                self._dfd = None
        self.direct = self._dfd is not None
        self._free: queue.Queue = queue.Queue()
        for _ in range(max(int(buffers), 1)):
            self._free.put(tuple(_aligned_empty((self.block,) + s, d) for s, d in zip(self._shapes, self._dtypes)))
        self._jobs: queue.Queue = queue.Queue()
        self._error: BaseException | None = None
        self.wait_s = 0.0
        self._thread = threading.Thread(target=self._run, name="espi3d-map-writer", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ writer thread

    def _write(self, fd, data, offset):
        view = memoryview(data).cast("B")
        if not hasattr(os, "pwrite"):  # Windows: only this thread writes, so seek + write is safe
            os.lseek(fd, offset, os.SEEK_SET)
            done = 0
            while done < len(view):
                done += os.write(fd, view[done:])
            return
        done = 0
        while done < len(view):
            done += os.pwrite(fd, view[done:], offset + done)

    def _run(self):
        while True:
            job = self._jobs.get()
            if job is None:
                self._jobs.task_done()
                return
            bufs, m0, k = job
            try:
                if self._error is None:
                    for arr, off, nb, al in zip(bufs, self._offsets, self._map_bytes, self._aligned):
                        data = arr[:k]
                        where = off + m0 * nb
                        if self._dfd is not None and al:
                            try:
                                self._write(self._dfd, data, where)
                                continue
                            except OSError as e:
                                import errno

                                if e.errno != errno.EINVAL:
                                    raise
                                # the file system refuses direct I/O: page cache from here on
                                os.close(self._dfd)
                                self._dfd = None
                                self.direct = False
                        self._write(self._fd, data, where)
            except BaseException as e:  # raised in the caller's thread by the next call
                self._error = e
            finally:
                self._free.put(bufs)
                self._jobs.task_done()

    # ------------------------------------------------------------------ caller's side

    def _check(self):
        if self._error is not None:
            e, self._error = self._error, None
            raise MapWriteError(self.path, e) from e

    def acquire(self):
        """A set of free buffers, one ``(block, H, W)`` array per dataset (waits for one)."""
        try:
            bufs = self._free.get_nowait()
        except queue.Empty:
            t = time.perf_counter()
            bufs = self._free.get()
            self.wait_s += time.perf_counter() - t
        self._check()
        return bufs

    def submit(self, bufs, m0: int, k: int) -> None:
        """Queue the first ``k`` maps of ``bufs`` as maps ``m0 .. m0 + k - 1``; ``bufs`` go back
        to the pool once written (do not touch them after this call)."""
        self._check()
        if k <= 0:
            self._free.put(bufs)
            return
        self._jobs.put((bufs, int(m0), int(k)))

    def wait(self) -> None:
        """Return once every queued block is in the file."""
        t = time.perf_counter()
        self._jobs.join()
        self.wait_s += time.perf_counter() - t
        self._check()

    def close(self) -> None:
        """Write what is queued, stop the thread, close the descriptors."""
        if self._thread.is_alive():
            self._jobs.put(None)
            self._thread.join()
        for fd in (self._fd, self._dfd):
            if fd is not None:
                os.close(fd)
        self._fd = self._dfd = None
        self._check()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# --------------------------------------------------------------------------- compact maps

MAP_FORMATS = ("float32", "int16")
"""Stored forms of the maps: ``float32`` (``phase_rad`` and a uint8 ``mask``, 5 bytes per pixel)
or ``int16`` (``phase_q``: fixed point with a per-map offset and step, invalid pixels
:data:`INVALID_Q`, 2 bytes per pixel and no mask dataset)."""

INVALID_Q = -32768
"""The ``phase_q`` value of an invalid pixel (its mask is 0, its phase NaN)."""

_Q_MAX = 32766
"""Largest |code| used for valid pixels (one short of the int16 range, so that rounding the
end points of a map's span never reaches :data:`INVALID_Q`)."""


KEY_EMPTY = (2147483647, -2147483647)
"""(lo, hi) of :func:`key_range_row` before any value: no finite value seen."""


@nb.njit(cache=True, nogil=True, _nrt=False)
def key_range_row(bits, lo, hi):
    """Running min and max, as order keys (:func:`_key_value`), of the non-NaN float32 values
    whose bits are the int32 row ``bits``; ``lo, hi`` (int32) are the values so far
    (:data:`KEY_EMPTY` at first). On the integer keys the loop vectorises; a NaN-aware float
    min/max does not (about ten times slower)."""
    for j in range(bits.shape[0]):
        b = bits[j]
        k = b ^ ((b >> 31) & np.int32(0x7FFFFFFF))  # increasing with the float's value
        nan = (b & np.int32(0x7FFFFFFF)) > np.int32(0x7F800000)
        lo = min(lo, np.int32(2147483647) if nan else k)
        hi = max(hi, np.int32(-2147483647) if nan else k)
    return lo, hi


@nb.njit(cache=True, nogil=True)
def _finite_range(bits, r0, r1, c0, c1, stride):
    """:func:`key_range_row` over every ``stride``-th row of a block."""
    lo, hi = np.int32(KEY_EMPTY[0]), np.int32(KEY_EMPTY[1])
    for i in range(r0, r1, stride):
        lo, hi = key_range_row(bits[i, c0:c1], lo, hi)  # a slice from 0: its loop vectorises
    return lo, hi


def _key_value(k) -> float:
    b = np.int32(k) ^ ((np.int32(k) >> 31) & np.int32(0x7FFFFFFF))
    return float(np.array([b], np.int32).view(np.float32)[0])


@nb.njit(inline="always")
def _code(v, off, iq):
    """The code of one float32 value (float32 arithmetic, no branches); beyond the range it
    saturates at +-(_Q_MAX + 1), NaN gives :data:`INVALID_Q`."""
    lo = np.float32(-(_Q_MAX + 1))
    hi = np.float32(_Q_MAX + 1)
    x = (v - off) * iq + np.float32(0.5)
    x = x if x > lo else lo
    x = x if x < hi else hi
    x = x if v == v else np.float32(-32768.0)
    return np.int16(np.int32(math.floor(x)))


@nb.njit(cache=True, nogil=True)
def _encode(phase, r0, r1, c0, c1, offset, inv_q, out):
    """Code of the rows and columns given (:func:`_code`: the loop vectorises)."""
    off = np.float32(offset)
    iq = np.float32(inv_q)
    for i in range(r0, r1):
        row, orow = phase[i, c0:c1], out[i, c0:c1]
        for j in range(row.shape[0]):
            orow[j] = _code(row[j], off, iq)


@nb.njit(cache=True, nogil=True)
def _extremes_saturate(vmin, vmax, offset, inv_q):
    """Whether the codes of a map whose finite values span ``vmin .. vmax`` saturate: the code
    is non-decreasing in the value (each float32 step is), so its extremes are those of the
    extreme values; the same answer as :func:`_saturated` over the whole code."""
    off = np.float32(offset)
    iq = np.float32(inv_q)
    return _code(np.float32(vmax), off, iq) > _Q_MAX or _code(np.float32(vmin), off, iq) < -_Q_MAX


@nb.njit(cache=True, nogil=True)
def _saturated(out, r0, r1, c0, c1):
    """Whether a code of the block saturated (+-(_Q_MAX + 1))."""
    hi, lo = np.int16(-32768), np.int16(32767)
    for i in range(r0, r1):
        row = out[i, c0:c1]
        for j in range(row.shape[0]):
            c = row[j]
            hi = max(hi, c)
            lo = min(lo, np.int16(0) if c == -32768 else c)
    return hi > _Q_MAX or lo < -_Q_MAX


@nb.njit(cache=True, nogil=True)
def _decode(q, offset, quantum, out, mask):
    nan = np.float32(np.nan)
    for m in range(q.shape[0]):
        o, d = offset[m], quantum[m]
        for i in range(q.shape[1]):
            qr, orow, mrow = q[m, i], out[m, i], mask[m, i]
            for j in range(qr.shape[0]):
                k = qr[j]
                orow[j] = nan if k == -32768 else np.float32(o + k * d)
                mrow[j] = np.uint8(k != -32768)


def quantise_map(phase, quantum_rad: float, bounds, out, key_range=None) -> tuple[float, float]:
    """Fixed-point code of one unwrapped phase map, in place into ``out``.

    ``code = round((phase - offset) / quantum)``; the offset is the middle of the map's
    range, and the quantum is ``quantum_rad`` unless the map spans more than about 65532 of
    them, when it is wider. Decoded, a pixel is within ``0.51 quantum`` of its float32 value
    (half a step, the float32 arithmetic of the code, and the float32 rounding of the decoded
    value).

    Parameters
    ----------
    phase : (H, W) float32
        Unwrapped phase, rad; NaN where invalid.
    quantum_rad : float
        Target step, rad (> 0).
    bounds : (r0, r1, c0, c1)
        Rows and columns (ends exclusive) that can hold valid pixels: only they are coded, and
        ``out`` must hold :data:`INVALID_Q` everywhere else (the phase stage fills its buffers
        once; its valid pixels never leave the reference's support).
    out : (H, W) int16
        Receives the code.
    key_range : (4,) int32, optional
        The order keys ``lo, hi`` of the finite values on every 4th row from ``r0`` and ``lo,
        hi`` over every row (:func:`key_range_row`; the phase stage's fused kernel gathers them
        as it writes the map): the map is then read once, to code it, with the same result.

    Returns
    -------
    offset, quantum : float
        Of this map, rad (the decoder's ``phase = offset + code * quantum``).
    """
    r0, r1, c0, c1 = (int(b) for b in bounds)
    phase = np.ascontiguousarray(phase, dtype=np.float32)
    bits = phase.view(np.int32)
    # The range from every 4th row first, with a margin; a map whose other rows reach beyond
    # it (a saturated code) is coded again with its whole range.
    for stride, margin in ((4, 1.125), (1, 1.0)):
        if key_range is None:
            klo, khi = _finite_range(bits, r0, r1, c0, c1, stride)
        else:
            k0 = 0 if stride == 4 else 2
            klo, khi = int(key_range[k0]), int(key_range[k0 + 1])
        if klo > khi:  # no valid pixel in these rows
            if stride == 1:
                out[r0:r1, c0:c1] = INVALID_Q
                return 0.0, float(quantum_rad)
            continue
        lo, hi = _key_value(klo), _key_value(khi)
        offset = float(np.float32(0.5 * (lo + hi)))
        inv_q = float(np.float32(1.0 / max(float(quantum_rad), margin * (hi - lo) / (2 * _Q_MAX))))
        if stride == 4 and key_range is not None:
            # the whole map's extremes tell whether this code saturates, before coding it
            if _extremes_saturate(_key_value(key_range[2]), _key_value(key_range[3]), offset, inv_q):
                continue
            _encode(phase, r0, r1, c0, c1, offset, inv_q, out)
            return offset, 1.0 / inv_q
        _encode(phase, r0, r1, c0, c1, offset, inv_q, out)
        if stride == 1 or not _saturated(out, r0, r1, c0, c1):
            return offset, 1.0 / inv_q
    raise AssertionError("unreachable")


def decode_maps(q, offset, quantum):
    """Phase (float32, NaN where invalid) and mask (uint8) of ``int16`` maps.

    Parameters
    ----------
    q : (n, H, W) int16
    offset, quantum : (n,) float
        Per-map offset and step, rad.

    Returns
    -------
    phase_rad : (n, H, W) float32
    mask : (n, H, W) uint8
    """
    q = np.ascontiguousarray(q, dtype=np.int16)
    phase = np.empty(q.shape, np.float32)
    mask = np.empty(q.shape, np.uint8)
    _decode(q, np.asarray(offset, np.float64), np.asarray(quantum, np.float64), phase, mask)
    return phase, mask


def map_format(f) -> str:
    """``"int16"`` or ``"float32"``: the stored form of the maps of an open phase file."""
    return "int16" if "phase_q" in f else "float32"


def map_shape(f) -> tuple[int, int, int]:
    """``(n_maps, H, W)`` of an open phase file, either format."""
    return tuple(int(x) for x in f["phase_q" if "phase_q" in f else "phase_rad"].shape)


def read_maps(f, m0: int, m1: int):
    """Maps ``m0 .. m1 - 1`` of an open phase file, either format, as the float32 form.

    Parameters
    ----------
    f : h5py.File
        ``results/phase/<camera>.h5``.
    m0, m1 : int

    Returns
    -------
    phase_rad : (m1 - m0, H, W) float32
        rad, NaN where invalid.
    mask : (m1 - m0, H, W) uint8
        1 where valid.
    """
    if "phase_q" in f:
        return decode_maps(f["phase_q"][m0:m1], f["map_offset_rad"][m0:m1], f["map_quantum_rad"][m0:m1])
    phase = f["phase_rad"][m0:m1]
    mask = f["mask"][m0:m1] if "mask" in f else np.isfinite(phase).astype(np.uint8)
    return phase, mask
