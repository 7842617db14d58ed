"""Frames damaged inside their pixel data pass the header checks; reading them is one line, and only that."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import tifffile

from bad_input_cases import catalogue, line_pattern, scribble
from espi3d.errors import Espi3dError
from espi3d.experiment import load_experiment
from test_experiment_loader import H, N, S, W, make_experiment


@pytest.fixture
def root(tmp_path):
    return make_experiment(tmp_path / "exp")


def _expect(case, root, read, capfd):
    row = catalogue()[case]
    with pytest.raises(Espi3dError) as info:
        read()
    assert line_pattern(row["line"], EXP=str(root)).fullmatch(f"error: {info.value}"), str(info.value)
    assert capfd.readouterr() == ("", "")  # libpng and tifffile print nothing of their own


def test_damaged_png_frame_is_one_line(root, capfd):
    f = root / "espi" / "cam1" / "00001_2.png"
    scribble(f, 45, 60)  # inside the first IDAT chunk: header and IEND intact
    exp = load_experiment(root)  # headers only: still loads
    _expect("frame-damaged-crc", root, lambda: exp.espi_stack("cam1").read(1), capfd)
    np.testing.assert_array_equal(exp.espi_stack("cam2").read(1).shape, (N, H, W))


def test_truncated_tiff_pixels_are_one_line(root, capfd):
    frames = np.random.default_rng(4).integers(0, 255, (S * N, H, W), dtype=np.uint8)
    path = root / "espi" / "cam1.tif"
    tifffile.imwrite(path, frames, compression="zlib")
    with tifffile.TiffFile(path) as t:
        offset = t.pages[0].dataoffsets[0]
    scribble(path, offset, offset + 40)  # the first page's compressed pixels
    exp = load_experiment(root)
    assert exp.espi_form("cam1") == "tiff"
    _expect("tiff-damaged-pixels", root, lambda: exp.espi_stack("cam1").read_range(0, S), capfd)


def test_intact_frames_read_back(root):
    """The control for both: the CRC check and the quiet tifffile keep good frames as they were."""
    import cv2

    exp = load_experiment(root)
    got = exp.espi_stack("cam3").read(2)
    ref = cv2.imread(str(root / "espi" / "cam3" / "00002_4.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(got[3], ref)
    shutil.rmtree(root / "espi" / "cam3")
    tifffile.imwrite(root / "espi" / "cam3.tif", np.zeros((S * N, H, W), np.uint16) + 7, compression="zlib")
    assert (load_experiment(root).espi_stack("cam3").read_range(0, S) == 7).all()


@pytest.mark.parametrize("suffix", [".jpg", ".bmp", ".png", ".tif"])
@pytest.mark.parametrize("channels", [1, 3])
def test_image_header_agrees_with_the_decoder(tmp_path, suffix, channels):
    """The header parsers (no decoding) give the decoder's size; the multi-view images may be any of these."""
    import cv2

    from espi3d.experiment import image_header, read_image

    img = np.random.default_rng(5).integers(0, 255, (37, 53, channels)[: 2 if channels == 1 else 3], dtype=np.uint8)
    path = tmp_path / f"im{suffix}"
    if suffix == ".tif":
        tifffile.imwrite(path, img)
    else:
        assert cv2.imwrite(str(path), img)
    h, w, dtype, ch = image_header(path)
    assert (h, w, dtype, ch) == (37, 53, np.uint8, channels)
    assert read_image(path).shape == (37, 53)
