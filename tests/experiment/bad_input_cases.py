"""Bad experiment folders, one per case id of docs/errors.md: each turns a valid tiny experiment bad.

``CASES[id](root)`` damages the experiment at ``root`` (made by ``make_experiment``) in one way.
The line each must give is the catalogue's (docs/errors.md), read by the tests, not repeated here.
"""

from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

import cv2
import h5py
import numpy as np

from test_experiment_loader import H, N, S, W

DOCS = Path(__file__).resolve().parents[2] / "docs" / "errors.md"


def _toml(root: Path, old: str, new: str) -> None:
    p = root / "experiment.toml"
    text = p.read_text()
    assert old in text, old
    p.write_text(text.replace(old, new, 1))


def _frames(dtype=np.uint8, shape=(S, N, H, W)) -> np.ndarray:
    return np.random.default_rng(1).integers(0, 200, shape).astype(dtype)


def _h5_stack(root: Path, frames=None, *, group=False) -> Path:
    p = root / "espi" / "cam1.h5"
    with h5py.File(p, "w") as f:
        if group:
            f.create_group("frames").create_dataset("data", data=_frames())
        else:
            f["frames"] = _frames() if frames is None else frames
    return p


def _tiff_stack(root: Path, pages: list[np.ndarray]) -> Path:
    import tifffile

    p = root / "espi" / "cam1.tif"
    with tifffile.TiffWriter(p) as t:
        for page in pages:
            t.write(page, photometric="rgb" if page.ndim == 3 else "minisblack", contiguous=False)
    return p


def _grey_pages(n=S * N, dtype=np.uint8) -> list[np.ndarray]:
    return list(_frames(dtype, (n, H, W)))


def scribble(path: Path, start: int, stop: int) -> None:
    """Overwrite bytes ``start:stop`` of a file with fixed noise."""
    b = bytearray(path.read_bytes())
    b[start:stop] = np.random.default_rng(2).integers(0, 256, stop - start, dtype=np.uint8).tobytes()
    path.write_bytes(bytes(b))


def _damage_h5_metadata(root: Path) -> None:
    # the superblock is the first 96 bytes (version 0); the object headers and B-tree follow it
    scribble(_h5_stack(root), 200, 1200)


def _damage_tiff_ifd(root: Path) -> None:
    p = _tiff_stack(root, _grey_pages())
    b = bytearray(p.read_bytes())
    # the second page's tag list lies after the first page's pixels: scribble over the tags
    first = int.from_bytes(b[4:8], "little")
    n_tags = int.from_bytes(b[first:first + 2], "little")
    second = int.from_bytes(b[first + 2 + 12 * n_tags:first + 6 + 12 * n_tags], "little")
    b[second + 2:second + 2 + 12 * 6] = bytes(range(72))
    p.write_bytes(bytes(b))


def _one_page_other_size(root: Path) -> None:
    pages = _grey_pages()
    pages[5] = pages[5][:, : W - 2].copy()
    _tiff_stack(root, pages)


def _colour_png_frame(root: Path) -> None:
    cv2.imwrite(str(root / "espi" / "cam2" / "00001_2.png"), np.zeros((H, W, 3), np.uint8))


def _float_tiff_frame(root: Path) -> None:
    import tifffile

    (root / "espi" / "cam2" / "00000_1.png").unlink()
    tifffile.imwrite(root / "espi" / "cam2" / "00000_1.tif", np.zeros((H, W), np.float32))


def _truncated_jpeg(root: Path) -> None:
    p = root / "multiview" / "cam3" / "0001.png"
    ok, buf = cv2.imencode(".jpg", cv2.imread(str(p)))
    p.unlink()
    (root / "multiview" / "cam3" / "0001.jpg").write_bytes(buf.tobytes()[: len(buf) // 2])


def _symlink_outside(root: Path) -> None:
    outside = root.parent / "elsewhere.png"
    p = root / "espi" / "cam1" / "00000_1.png"
    os.replace(p, outside)
    p.symlink_to(outside)


def _pressure(text: bytes):
    return lambda root: (root / "pressure.csv").write_bytes(text)


def _huge_field(root: Path) -> None:
    (root / "pressure.csv").write_text("state,time_s,iop_mmhg\n0,0.0," + "5" * 200_000 + "\n")


CASES = {
    # experiment.toml
    "toml-not-utf8": lambda r: (r / "experiment.toml").write_bytes(
        (r / "experiment.toml").read_bytes().replace(b'"tiny"', b'"t\xe9"')),
    "toml-syntax": lambda r: _toml(r, "phase_steps = 4", "phase_steps = = 4"),
    "toml-unknown-key": lambda r: _toml(r, "phase_steps = 4", "phase_steps = 4\nphase_stepz = 4"),
    "toml-ill-typed": lambda r: _toml(r, "wavelength_nm = 532.0", 'wavelength_nm = "532"'),
    "step-zero": lambda r: _toml(r, "phase_step_rad = -1.5707963267948966", "phase_step_rad = 0.0"),
    "step-two-pi": lambda r: _toml(r, "phase_step_rad = -1.5707963267948966", "phase_step_rad = 6.283185307179586"),
    "steps-too-many": lambda r: _toml(r, "phase_steps = 4", "phase_steps = 100000000000"),
    "frame-rate-negative": lambda r: _toml(r, "phase_sign = 1", "phase_sign = 1\nframe_rate_hz = -90.0"),
    "table-axis-zero": lambda r: _toml(r, "[multiview]", "[multiview]\ntable_axis = [0, 0, 0]"),
    "illumination-zero": lambda r: _toml(r, "direction = [0.0, 0.0, -1.0]", "direction = [0.0, 0.0, 0.0]"),
    "gcp-marker-design": lambda r: _toml(r, "[gcp.markers_mm]", '[gcp.marker]\ndesign = "circles"\n\n[gcp.markers_mm]'),
    "gcp-nearest-unknown": lambda r: _toml(r, "[gcp]\n", '[gcp]\nnearest_first_camera = "M9"\n'),
    "gcp-aruco-names": lambda r: _toml(r, "[gcp.markers_mm]", '[gcp.marker]\ndesign = "aruco"\n\n[gcp.markers_mm]'),
    "too-few-cameras": lambda r: (r / "experiment.toml").write_text(
        re.sub(r"\[\[cameras\]\]\nname = \"cam3\"[^\[]*", "", (r / "experiment.toml").read_text())),
    # pressure.csv
    "pressure-not-utf8": _pressure(b"state,time_s,iop_mmhg\n0,0.0,5.0\n1,0.5,5.5\xb0\n2,1.0,6.0\n"),
    "pressure-bad-header": _pressure(b"state;time_s;iop_mmhg\n0;0.0;5.0\n"),
    "pressure-not-numbers": _pressure(b"state,time_s,iop_mmhg\n0,0.0,5.0\n1,0.5,high\n2,1.0,6.0\n"),
    "pressure-huge-field": _huge_field,
    "pressure-fewer-states": _pressure(b"state,time_s,iop_mmhg\n0,0.0,5.0\n1,0.5,5.5\n"),
    # HDF5 stacks
    "h5-frames-group": lambda r: _h5_stack(r, group=True),
    "h5-no-frames": lambda r: h5py.File(r / "espi" / "cam1.h5", "w").close(),
    "h5-damaged-metadata": _damage_h5_metadata,
    "h5-truncated": lambda r: os.truncate(_h5_stack(r), 3000),
    "h5-3d": lambda r: _h5_stack(r, _frames(shape=(S, N, H))),
    "h5-5d": lambda r: _h5_stack(r, _frames(shape=(S, N, H, W, 1))),
    "h5-rgb": lambda r: _h5_stack(r, _frames(shape=(S, N, H, W, 3))),
    "h5-float32": lambda r: _h5_stack(r, _frames(np.float32)),
    "h5-wrong-steps": lambda r: _h5_stack(r, _frames(shape=(S, N + 1, H, W))),
    # TIFF stacks
    "tiff-rgb": lambda r: _tiff_stack(r, [np.stack([p] * 3, axis=2) for p in _grey_pages()]),
    "tiff-page-size": _one_page_other_size,
    "tiff-float32": lambda r: _tiff_stack(r, _grey_pages(dtype=np.float32)),
    "tiff-damaged": _damage_tiff_ifd,
    "tiff-page-count": lambda r: _tiff_stack(r, _grey_pages(S * N - 1)),
    # per-frame files
    "frame-colour": _colour_png_frame,
    "frame-float-tiff": _float_tiff_frame,
    "frame-truncated": lambda r: os.truncate(r / "espi" / "cam1" / "00001_1.png", 40),
    "frame-missing": lambda r: (r / "espi" / "cam2" / "00002_3.png").unlink(),
    "frame-other-size": lambda r: cv2.imwrite(str(r / "espi" / "cam1" / "00002_4.png"), np.zeros((H, W + 1), np.uint8)),
    "frame-symlink-outside": _symlink_outside,
    # multi-view images, results folder
    "multiview-jpeg-truncated": _truncated_jpeg,
    "multiview-missing": lambda r: shutil.rmtree(r / "multiview" / "cam2"),
    "results-is-file": lambda r: (r / "results").write_text("not a folder"),
}


def catalogue() -> dict[str, dict[str, str]]:
    """The rows of docs/errors.md's tables: id -> {input, line, exit, test}."""
    rows = {}
    for line in DOCS.read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 5 or not re.fullmatch(r"`[a-z0-9-]+`", cells[0]):
            continue
        rows[cells[0].strip("`")] = {
            "input": cells[1], "line": cells[2].strip("`"), "exit": cells[3], "test": cells[4].strip("`"),
        }
    return rows


def line_pattern(line: str, **names: str) -> re.Pattern:
    """The catalogue's line as a regex: ``…`` is any text, each name (``EXP``...) its value."""
    parts = re.split("(…|" + "|".join(names) + ")", line) if names else re.split("(…)", line)
    return re.compile("".join(".*" if p == "…" else re.escape(names[p]) if p in names else re.escape(p) for p in parts))
