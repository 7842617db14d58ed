"""The map writer: blocks of maps into contiguous datasets, by direct I/O or plain writes."""

import errno

import h5py
import numpy as np
import pytest

from espi3d.phase import mapstore


def _file(path, n, shape):
    f = h5py.File(path, "w", **mapstore.file_access_kwargs())
    ph = mapstore.create_map_dataset(f, "phase_rad", (n,) + shape, np.float32)
    mk = mapstore.create_map_dataset(f, "mask", (n,) + shape, np.uint8)
    f["other"] = np.arange(5)  # h5py keeps writing the rest of the file meanwhile
    return f, ph, mk


def _maps(n, shape, seed=0):
    rng = np.random.default_rng(seed)
    a = rng.standard_normal((n,) + shape).astype(np.float32)
    a[a > 1.5] = np.nan
    return a, np.isfinite(a).astype(np.uint8)


@pytest.mark.parametrize("shape", [(64, 64), (24, 35)])  # map sizes a multiple of 4096 bytes, and not
@pytest.mark.parametrize("direct", [True, False])
def test_blocks_read_back_exactly_in_any_order(tmp_path, shape, direct):
    n, block = 11, 3
    a, m = _maps(n, shape)
    path = tmp_path / "m.h5"
    f, ph, mk = _file(path, n, shape)
    assert ph.chunks is None
    aligned = shape == (64, 64)
    if aligned:  # objects of 64 KiB or more start on a 4096-byte boundary
        assert ph.id.get_offset() % mapstore.ALIGN == 0
    w = mapstore.MapWriter(path, [ph, mk], block=block, buffers=2, direct=direct)
    starts = [9, 0, 6, 3]  # out of order; the last block is short
    for m0 in starts:
        k = min(block, n - m0)
        bp, bm = w.acquire()
        bp[:k] = a[m0:m0 + k]
        bm[:k] = m[m0:m0 + k]
        bp[k:] = 7.0  # past k: never written
        w.submit((bp, bm), m0, k)
    w.wait()
    f["later"] = np.ones(3)
    w.close()
    f.close()
    # direct I/O only where every block is aligned, and only when asked (and the OS has it)
    assert w.direct == (direct and aligned and hasattr(__import__("os"), "O_DIRECT"))
    with h5py.File(path, "r") as g:
        np.testing.assert_array_equal(g["phase_rad"][:], a)
        np.testing.assert_array_equal(g["mask"][:], m)
        np.testing.assert_array_equal(g["other"][:], np.arange(5))
    assert w.wait_s >= 0.0


def test_refused_direct_io_falls_back_to_plain_writes(tmp_path, monkeypatch):
    shape = (64, 64)
    a, m = _maps(4, shape, seed=1)
    path = tmp_path / "m.h5"
    f, ph, mk = _file(path, 4, shape)
    w = mapstore.MapWriter(path, [ph, mk], block=2)
    if not w.direct:
        w.close()
        pytest.skip("no direct I/O here")
    plain = mapstore.MapWriter._write

    def refuse_direct(self, fd, data, offset):  # what a file system without O_DIRECT answers
        if fd == self._dfd:
            raise OSError(errno.EINVAL, "Invalid argument")
        plain(self, fd, data, offset)

    monkeypatch.setattr(mapstore.MapWriter, "_write", refuse_direct)
    for m0 in (0, 2):
        bp, bm = w.acquire()
        bp[:] = a[m0:m0 + 2]
        bm[:] = m[m0:m0 + 2]
        w.submit((bp, bm), m0, 2)
    w.close()
    f.close()
    assert not w.direct
    with h5py.File(path, "r") as g:
        np.testing.assert_array_equal(g["phase_rad"][:], a)
        np.testing.assert_array_equal(g["mask"][:], m)


def test_write_error_is_raised_to_the_caller_with_the_file(tmp_path, monkeypatch):
    path = tmp_path / "m.h5"
    f, ph, mk = _file(path, 4, (8, 8))

    def disk_full(self, fd, data, offset):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(mapstore.MapWriter, "_write", disk_full)
    w = mapstore.MapWriter(path, [ph, mk], block=2, buffers=1)
    bufs = w.acquire()
    w.submit(bufs, 0, 2)
    with pytest.raises(OSError, match="m.h5: writing the maps failed.*No space left"):
        w.wait()
    w.close()  # the error was reported once; closing is clean
    f.close()


def test_chunked_dataset_is_refused(tmp_path):
    with h5py.File(tmp_path / "c.h5", "w") as f:
        d = f.create_dataset("phase_rad", (2, 8, 8), np.float32, chunks=(1, 8, 8))
        with pytest.raises(ValueError, match="not contiguous"):
            mapstore.MapWriter(tmp_path / "c.h5", [d], block=2)


def test_stage_files_are_the_same_by_direct_and_plain_writes(tmp_path, monkeypatch):
    import math

    from espi3d.phase import PhaseConfig, phase_camera
    from espi3d.phase.synthetic import SpeckleSimulator

    shape = (64, 128)  # maps of 32 KiB: direct I/O where the file system has it
    yy, xx = np.mgrid[:64, :128].astype(np.float32)
    bump = np.exp(-((xx - 64) ** 2 + (yy - 32) ** 2) / (2 * 30.0**2))
    frames = SpeckleSimulator(shape, seed=2).stack(np.stack([1.5 * s * bump for s in range(11)]))
    cfg = PhaseConfig(chunk_states=3)
    seen = []
    init = mapstore.MapWriter.__init__

    def watched(self, *a, direct=True, **k):
        init(self, *a, direct=direct and not plain, **k)
        seen.append(self.direct)

    monkeypatch.setattr(mapstore.MapWriter, "__init__", watched)
    plain = False
    a = phase_camera(frames, tmp_path / "a.h5", cfg, camera="c", phase_step_rad=-math.pi / 2)
    plain = True
    b = phase_camera(frames, tmp_path / "b.h5", cfg, camera="c", phase_step_rad=-math.pi / 2)
    assert seen[1] is False
    with h5py.File(a) as fa, h5py.File(b) as fb:
        assert fa["phase_rad"].shape == (11,) + shape
        for k in ("phase_rad", "mask", "noise_rad", "correlation"):
            np.testing.assert_array_equal(fa[k][:], fb[k][:], err_msg=k)
        assert np.isfinite(fa["phase_rad"][10]).mean() > 0.5


def test_without_pwrite_the_blocks_are_written_by_seek_and_write(tmp_path, monkeypatch):
    # Windows has no os.pwrite (nor O_DIRECT): the writer thread seeks and writes
    import os

    monkeypatch.delattr(os, "pwrite")
    a, m = _maps(5, (24, 35), seed=2)
    path = tmp_path / "m.h5"
    f, ph, mk = _file(path, 5, (24, 35))
    w = mapstore.MapWriter(path, [ph, mk], block=2, direct=False)
    for m0 in (4, 0, 2):
        k = min(2, 5 - m0)
        bp, bm = w.acquire()
        bp[:k], bm[:k] = a[m0:m0 + k], m[m0:m0 + k]
        w.submit((bp, bm), m0, k)
    w.close()
    f.close()
    with h5py.File(path, "r") as g:
        np.testing.assert_array_equal(g["phase_rad"][:], a)
        np.testing.assert_array_equal(g["mask"][:], m)


def test_full_disk_is_one_stage_error_naming_the_file(tmp_path, monkeypatch):
    import math

    from espi3d.errors import StageError
    from espi3d.phase import PhaseConfig, phase_camera
    from espi3d.phase.synthetic import SpeckleSimulator

    def disk_full(self, fd, data, offset):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(mapstore.MapWriter, "_write", disk_full)
    frames = SpeckleSimulator((32, 48), seed=1).stack(np.zeros((6, 32, 48), np.float32))
    out = tmp_path / "c.h5"
    with pytest.raises(StageError, match=r"\.c\.h5\.part: camera c: writing the maps failed: .*No space left"):
        phase_camera(frames, out, PhaseConfig(chunk_states=2), camera="c", phase_step_rad=-math.pi / 2)
    assert not out.exists()
