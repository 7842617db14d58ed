"""Direct chunk writing (espi3d.h5chunks) stores what HDF5's own shuffle + deflate filters store.

The reference is plain h5py writing (``ds[...] = values``) into a dataset with the same
declaration; with the zlib encoder the stored chunks are compared byte for byte, with any encoder
the decoded values bitwise (NaN included), and the displacement stage's file is compared with the
one its previous writer (HDF5's filters on the writing thread) makes.
"""

import h5py
import numpy as np
import pytest
from matching_scene import write_stage_inputs

import espi3d.displacement as disp
from espi3d.displacement import DisplacementConfig, run_displacement
from espi3d.h5chunks import ChunkWriter, available_codec, encode_chunk
from espi3d.results import round_for_storage

CODECS = ["zlib"] + (["isal"] if available_codec() == "isal" else [])


def _declare(f, name, shape, dtype, chunks, level=1, **kw):
    return f.create_dataset(name, shape, dtype, chunks=chunks, shuffle=True, compression="gzip",
                            compression_opts=level, **kw)


def _stored_chunks(ds):
    out = {}
    for i in range(ds.id.get_num_chunks()):
        info = ds.id.get_chunk_info(i)
        out[info.chunk_offset] = ds.id.read_direct_chunk(info.chunk_offset)
    return out


def _same_bits(a, b):
    return a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a.view(np.uint8), b.view(np.uint8))


@pytest.mark.parametrize("codec", CODECS)
@pytest.mark.parametrize("dtype, fill, level", [(np.float32, np.nan, 1), (np.float64, 0.0, 4), (np.int8, None, 1),
                                                (np.int32, None, 9)])
def test_writer_matches_h5py(tmp_path, codec, dtype, fill, level):
    rng = np.random.default_rng(3)
    shape, chunks = (7, 1001, 3), (2, 300, 3)  # partial edge chunks along both chunked axes
    if np.dtype(dtype).kind == "f":
        values = (np.round(rng.normal(0, 50, shape) * 128) / 128).astype(dtype)  # compressible low bits
        values[rng.random(shape[:2]) < 0.2] = np.nan
    else:
        values = rng.integers(-3, 4, shape).astype(dtype)
    kw = {} if fill is None else {"fillvalue": fill}
    path = tmp_path / "c.h5"
    with h5py.File(path, "w") as f:
        _declare(f, "ref", shape, dtype, chunks, level, **kw)[...] = values
        ds = _declare(f, "new", shape, dtype, chunks, level, **kw)
        with ChunkWriter(threads=2, codec=codec) as w:
            for s0 in range(0, shape[0], 4):  # blocks of two chunk rows, the last one partial
                w.write(ds, s0, values[s0:s0 + 4])
    with h5py.File(path, "r") as f:
        ref, new = f["ref"], f["new"]
        assert (new.compression, new.compression_opts, new.shuffle, new.chunks) == ("gzip", level, True, chunks)
        assert _same_bits(new[...], values) and _same_bits(new[...], ref[...])
        assert _same_bits(new[2:5, 250:700], values[2:5, 250:700])  # partial reads decode the same
        ref_chunks, new_chunks = _stored_chunks(ref), _stored_chunks(new)
        assert ref_chunks.keys() == new_chunks.keys() and len(new_chunks) == 4 * 4
        if codec == "zlib":  # HDF5's deflate filter is zlib's compress2 at the level: the same bytes
            assert ref_chunks == new_chunks


@pytest.mark.parametrize("codec", CODECS)
def test_converted_blocks_equal_rounded_h5py_writes(tmp_path, codec):
    rng = np.random.default_rng(4)
    u = rng.normal(0, 300, (3, 5000, 3))
    u[rng.random((3, 5000)) < 0.1] = np.nan
    with h5py.File(tmp_path / "r.h5", "w") as f:
        ref = _declare(f, "ref", u.shape, np.float32, (1, 1700, 3), fillvalue=np.nan)
        new = _declare(f, "new", u.shape, np.float32, (1, 1700, 3), fillvalue=np.nan)
        ref[...] = round_for_storage(u, "u_nm")
        with ChunkWriter(threads=3, codec=codec) as w:
            w.write(new, 0, u, lambda a: round_for_storage(a, "u_nm"))
        assert _same_bits(new[...], ref[...])
        if codec == "zlib":
            assert _stored_chunks(new) == _stored_chunks(ref)


def test_encode_chunk_is_shuffle_then_zlib():
    import zlib

    block = np.arange(12, dtype="<u4").reshape(4, 3)
    shuffled = np.frombuffer(zlib.decompress(encode_chunk(block, 1)), np.uint8).reshape(4, 12)
    np.testing.assert_array_equal(shuffled, block.view(np.uint8).reshape(12, 4).T)


def test_bad_blocks_and_datasets_are_refused(tmp_path):
    with h5py.File(tmp_path / "b.h5", "w") as f:
        ds = _declare(f, "a", (6, 10), np.float32, (2, 5))
        plain = f.create_dataset("p", (6, 10), np.float32, chunks=(2, 5), compression="gzip")
        with ChunkWriter(threads=1, codec="zlib") as w:
            with pytest.raises(ValueError, match="whole chunks"):
                w.write(ds, 1, np.zeros((2, 10), np.float32))
            with pytest.raises(ValueError, match="whole chunks"):
                w.write(ds, 0, np.zeros((3, 10), np.float32))
            with pytest.raises(ValueError, match="dtype"):
                w.write(ds, 0, np.zeros((2, 10)))
            with pytest.raises(ValueError, match="shape"):
                w.write(ds, 0, np.zeros((2, 9), np.float32))
            with pytest.raises(ValueError, match="shuffle then deflate"):
                w.write(plain, 0, np.zeros((2, 10), np.float32))
    with pytest.raises(ValueError, match="codec"):
        available_codec("lz4")


@pytest.fixture(scope="module")
def stage_files(scene, tmp_path_factory):
    """displacement.h5 written by HDF5's filters (the previous writer) and by each direct-chunk encoder."""
    root = tmp_path_factory.mktemp("direct")
    exp = write_stage_inputs(scene, root)
    # small chunks: many per state, the last one of each state partial
    config = DisplacementConfig(chunk_bytes=1 << 12)
    paths = {}
    mp = pytest.MonkeyPatch()
    try:
        for codec in [None] + CODECS:
            mp.setattr(disp, "_CODEC", codec)
            p = run_displacement(exp, exp.results_dir, config, overwrite=True)
            paths[codec] = p.rename(p.with_name(f"displacement-{codec}.h5"))
    finally:
        mp.undo()
    return paths


@pytest.mark.parametrize("codec", CODECS)
def test_stage_output_equals_the_previous_writer(stage_files, codec):
    with h5py.File(stage_files[None], "r") as a, h5py.File(stage_files[codec], "r") as b:
        assert sorted(a) == sorted(b)
        u = a["u_nm"]
        assert u.shape[0] >= 3 and u.shape[1] > 2 * u.chunks[1] and u.shape[1] % u.chunks[1]
        assert np.isfinite(u[1]).mean() > 0.5  # a real displacement field, not a file of fill values
        for name in a:
            x, y = a[name], b[name]
            assert (x.chunks, x.compression, x.compression_opts, x.shuffle) == \
                   (y.chunks, y.compression, y.compression_opts, y.shuffle), name
            assert _same_bits(x[...], y[...]), name
            assert dict(x.attrs).keys() == dict(y.attrs).keys(), name
            if codec == "zlib" and x.chunks is not None:  # the (S, N) and the per-vertex datasets
                assert _stored_chunks(x) == _stored_chunks(y), name
        skip = {"timings_json", "sources_json"}
        assert {k: a.attrs[k] for k in a.attrs if k not in skip} == {k: b.attrs[k] for k in b.attrs if k not in skip}
