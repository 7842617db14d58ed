"""The experiment folder: loading, validation and writing (docs/experiment-format.md).

:func:`load_experiment` is the only way stages read raw data. It validates the whole folder
up front (metadata, pressure table, file names, image headers, frame sizes and dtypes) and
raises :class:`~espi3d.errors.ExperimentError` with one line that names the file, the line or
key, what is wrong and what was expected. Image *pixels* are read lazily through
:class:`FrameStack`, so opening a 1 GB experiment costs milliseconds; a frame that turns out to
be unreadable when decoded raises the same kind of one-line error.
"""

from __future__ import annotations

import csv
import errno
import io
import logging
import math
import re
import tomllib
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .errors import ExperimentError

log = logging.getLogger(__name__)

__all__ = [
    "CameraSpec",
    "Experiment",
    "FrameStack",
    "load_experiment",
    "write_experiment",
    "convert_to_stacks",
    "image_header",
    "read_image",
]

FORMAT_VERSION = 1
IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp")
FRAME_SUFFIXES = (".png", ".tif", ".tiff")
_FRAME_RE = re.compile(r"^(\d{5})_(\d+)$")

# --- the schema of experiment.toml ---------------------------------------------------------
# Each entry: key -> (kind, required). Kinds: "num", "int", "str", "vec3", "numlist", "sign".
_TOP = {
    "format_version": ("int", True),
    "name": ("str", False),
    "specimen": ("str", False),
    "description": ("str", False),
    "espi": ("table", True),
    "illumination": ("table", True),
    "cameras": ("cameras", True),
    "gcp": ("table", False),
    "multiview": ("table", False),
    "simulation": ("table", False),
    "shell": ("table", False),
}
_ESPI = {
    "wavelength_nm": ("num", True),
    "phase_steps": ("int", True),
    "phase_step_rad": ("num", True),
    "phase_sign": ("sign", True),
    "frame_rate_hz": ("num", False),
}
_ILLUMINATION = {"direction": ("vec3", False), "source_mm": ("vec3", False)}
_CAMERA = {
    "name": ("str", True),
    "pixel_size_um": ("num", True),
    "width_px": ("int", True),
    "height_px": ("int", True),
    "sensitivity": ("vec3", False),
}
_GCP = {"markers_mm": ("markers", True), "nearest_first_camera": ("str", False), "marker": ("table", False)}
_GCP_MARKER = {
    "design": ("str", False),
    "cross": ("str", False),
    "disk_diameter_mm": ("num", False),
    "cross_width_mm": ("num", False),
    "aruco_dictionary": ("str", False),
    "charuco_squares": ("numlist", False),
    "charuco_square_mm": ("num", False),
    "charuco_marker_mm": ("num", False),
}
_MARKER_DESIGNS = ("auto", "disk_cross", "aruco", "charuco")  # espi3d.shape.gcp.MARKER_DESIGNS
_CROSS_POLARITIES = ("auto", "darker", "brighter")
_MULTIVIEW = {"table_angles_deg": ("numlist", False), "table_axis": ("vec3", False)}
_SHELL = {"detect": ("bool", False), "max_radius_mm": ("num", False), "min_height_mm": ("num", False),
          "polygon_camera": ("str", False), "polygon_px": ("polygon", False)}


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_value(path: Path, key: str, kind: str, v):
    expected = {
        "num": "a finite number",
        "int": "an integer",
        "str": "a string",
        "vec3": "an array of 3 numbers",
        "numlist": "an array of numbers",
        "sign": "+1 or -1",
        "table": "a table",
    }.get(kind, kind)
    ok = {
        "num": _is_num(v),
        "int": isinstance(v, int) and not isinstance(v, bool),
        "str": isinstance(v, str),
        "vec3": isinstance(v, list) and len(v) == 3 and all(_is_num(x) for x in v),
        "numlist": isinstance(v, list) and all(_is_num(x) for x in v),
        "sign": v in (1, -1) and not isinstance(v, bool),
        "table": isinstance(v, dict),
    }.get(kind, True)
    if not ok:
        raise ExperimentError(f"key '{key}' is {v!r}; expected {expected}", path)


def _check_table(path: Path, prefix: str, table: dict, schema: dict) -> None:
    for key in table:
        if key not in schema:
            raise ExperimentError(
                f"unknown key '{prefix}{key}'; allowed here: {', '.join(sorted(schema))}", path
            )
    for key, (kind, required) in schema.items():
        if key not in table:
            if required:
                raise ExperimentError(f"missing key '{prefix}{key}'", path)
            continue
        if kind in ("cameras", "markers"):
            continue
        _check_value(path, prefix + key, kind, table[key])


# --- data classes --------------------------------------------------------------------------
@dataclass(frozen=True)
class CameraSpec:
    """One ESPI camera as declared in ``experiment.toml``.

    Parameters
    ----------
    name : str
        Folder name under ``multiview/`` and ``espi/``.
    pixel_size_um : float
        Sensor pixel pitch, um.
    width_px, height_px : int
        Image size, pixels.
    sensitivity : (3,) ndarray or None
        Calibrated sensitivity vector (world frame, unitless) overriding the geometric one.
    """

    name: str
    pixel_size_um: float
    width_px: int
    height_px: int
    sensitivity: np.ndarray | None = None


class FrameStack:
    """Lazy access to the speckle frames of one camera, shape ``(S, N, H, W)``.

    Backed by per-frame image files, an HDF5 stack (``frames``) or a multi-page TIFF.
    """

    def __init__(self, camera: str, kind: str, shape, dtype, *, files=None, path=None):
        self.camera = camera
        self.kind = kind
        self.shape = tuple(int(s) for s in shape)
        self.dtype = np.dtype(dtype)
        self._files = files
        self.path = path
        self._h5 = None
        self._tif = None

    # context manager
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        if self._h5 is not None:
            self._h5.close()
            self._h5 = None
        if self._tif is not None:
            self._tif.close()
            self._tif = None

    @property
    def n_states(self) -> int:
        return self.shape[0]

    def _dataset(self):
        import h5py

        if self._h5 is None:
            self._h5 = h5py.File(self.path, "r")
        return self._h5["frames"]

    def _read_file(self, f: Path) -> np.ndarray:
        img = read_image(f)
        if img.shape != self.shape[2:] or img.dtype != self.dtype:
            raise ExperimentError(
                f"frame is {img.shape[1]}x{img.shape[0]} {img.dtype}; expected "
                f"{self.shape[3]}x{self.shape[2]} {self.dtype} like the other frames of camera {self.camera}",
                f,
            )
        return img

    def read_range(self, s0: int, s1: int) -> np.ndarray:
        """Frames of states ``s0 .. s1-1``, shape ``(s1 - s0, N, H, W)``."""
        if not (0 <= s0 <= s1 <= self.shape[0]):
            raise IndexError(f"states {s0}:{s1} out of range 0:{self.shape[0]}")
        n = self.shape[1]
        if self.kind == "h5":
            try:
                return np.asarray(self._dataset()[s0:s1])
            except Exception as exc:  # damaged data: OSError or RuntimeError by where it is hit
                raise ExperimentError(f"cannot read frames of states {s0}:{s1}: {_flat(exc)}", self.path) from None
        if self.kind == "tiff":
            import tifffile

            try:
                with _QuietTifffile():
                    if self._tif is None:
                        self._tif = tifffile.TiffFile(self.path)
                    pages = [self._tif.pages[i].asarray() for i in range(s0 * n, s1 * n)]
            except Exception as exc:
                raise ExperimentError(f"cannot read pages of states {s0}:{s1}: {_flat(exc)}", self.path) from None
            return np.stack(pages).reshape((s1 - s0, n) + self.shape[2:])
        out = np.empty((s1 - s0,) + self.shape[1:], dtype=self.dtype)
        for i, s in enumerate(range(s0, s1)):
            for h in range(n):
                out[i, h] = self._read_file(self._files[s][h])
        return out

    def read(self, state: int) -> np.ndarray:
        """Frames of one state, shape ``(N, H, W)``."""
        return self.read_range(state, state + 1)[0]


@dataclass
class Experiment:
    """A validated experiment folder. Build it with :func:`load_experiment`."""

    root: Path
    toml: dict
    wavelength_nm: float
    phase_steps: int
    phase_step_rad: float
    phase_sign: int
    frame_rate_hz: float | None
    illumination_direction: np.ndarray | None
    illumination_source_mm: np.ndarray | None
    cameras: list[CameraSpec]
    gcp_mm: dict[str, np.ndarray]
    table_angles_deg: np.ndarray | None
    table_axis: np.ndarray
    states: np.ndarray
    time_s: np.ndarray
    iop_mmhg: np.ndarray
    results_dir: Path
    _multiview: dict[str, list[Path]]
    _espi: dict[str, dict]
    gcp_marker: dict = field(default_factory=dict)
    """``[gcp.marker]``: the markers' design (keys of :class:`espi3d.shape.gcp.MarkerDesign`)."""
    gcp_nearest_first_camera: str | None = None
    """``gcp.nearest_first_camera``: the marker nearest the first camera (symmetric layouts)."""

    @property
    def camera_names(self) -> list[str]:
        return [c.name for c in self.cameras]

    @property
    def n_states(self) -> int:
        return int(len(self.states))

    @property
    def truth_dir(self) -> Path | None:
        p = self.root / "truth"
        return p if p.is_dir() else None

    def camera(self, name: str) -> CameraSpec:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(name)

    def multiview_images(self, camera: str) -> list[Path]:
        """Sorted multi-view images of ``camera``; the last is at the measuring position."""
        return list(self._multiview[camera])

    def espi_stack(self, camera: str) -> FrameStack:
        """The speckle frames of ``camera`` as a lazy :class:`FrameStack`."""
        e = self._espi[camera]
        return FrameStack(camera, e["kind"], e["shape"], e["dtype"], files=e.get("files"), path=e.get("path"))

    def espi_files(self, camera: str) -> list[Path]:
        """The files (or folder) holding the speckle frames of ``camera``: its stack or its frames."""
        e = self._espi[camera]
        if e.get("path") is not None:
            return [Path(e["path"])]
        return [Path(f) for f in np.asarray(e.get("files", []), dtype=object).ravel()]

    def espi_form(self, camera: str) -> str:
        """``'files'``, ``'h5'`` or ``'tiff'``: how the frames of ``camera`` are stored."""
        return self._espi[camera]["kind"]

    def illumination_at(self, points_mm: np.ndarray) -> np.ndarray:
        """(N, 3) unit propagation directions of the object beam at world points (mm)."""
        points_mm = np.atleast_2d(np.asarray(points_mm, dtype=np.float64))
        if self.illumination_direction is not None:
            return np.broadcast_to(self.illumination_direction, points_mm.shape).copy()
        d = points_mm - self.illumination_source_mm
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def summary(self) -> dict[str, Any]:
        """A short JSON-able description (what ``espi3d check`` prints)."""
        cams = []
        for c in self.cameras:
            e = self._espi[c.name]
            cams.append(
                {
                    "name": c.name,
                    "image_size_px": [c.width_px, c.height_px],
                    "pixel_size_um": c.pixel_size_um,
                    "multiview_images": len(self._multiview[c.name]),
                    "espi_form": e["kind"],
                    "espi_dtype": str(np.dtype(e["dtype"])),
                    "calibrated_sensitivity": c.sensitivity is not None,
                }
            )
        return {
            "root": str(self.root),
            "name": self.toml.get("name"),
            "specimen": self.toml.get("specimen"),
            "wavelength_nm": self.wavelength_nm,
            "phase_steps": self.phase_steps,
            "phase_step_rad": self.phase_step_rad,
            "phase_sign": self.phase_sign,
            "illumination": (
                {"direction": self.illumination_direction.tolist()}
                if self.illumination_direction is not None
                else {"source_mm": self.illumination_source_mm.tolist()}
            ),
            "cameras": cams,
            "n_states": self.n_states,
            "duration_s": float(self.time_s[-1] - self.time_s[0]) if self.n_states else 0.0,
            "iop_mmhg_range": [float(self.iop_mmhg.min()), float(self.iop_mmhg.max())],
            "markers": sorted(self.gcp_mm),
            "has_truth": self.truth_dir is not None,
        }


# --- image headers --------------------------------------------------------------------------
# ESPI frames are grey levels of one of these integer types in every form (files, HDF5, TIFF):
# the phase stage takes the dtype's maximum as the saturation level, which a float has not.
FRAME_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16))


def _check_frame_dtype(path: Path, dtype) -> None:
    if dtype is None or np.dtype(dtype) not in FRAME_DTYPES:
        raise ExperimentError(f"frames are {dtype}; expected uint8 or uint16 grey levels (8- or 16-bit images)", path)


class _QuietTifffile(logging.Filter):
    """Keeps what tifffile logs while a file is read (it logs every damaged tag at ERROR level,
    dozens of lines before the one-line :class:`ExperimentError` that says the same)."""

    def __enter__(self):
        self.messages: list[str] = []
        logging.getLogger("tifffile").addFilter(self)
        return self

    def __exit__(self, *exc):
        logging.getLogger("tifffile").removeFilter(self)

    def filter(self, record) -> bool:
        if record.levelno >= logging.ERROR:
            self.messages.append(record.getMessage())
        return False


def _png_header(f: Path) -> tuple[int, int, np.dtype, int]:
    """(height, width, dtype, channels) from a PNG's IHDR; checks the IEND trailer."""
    with open(f, "rb") as fh:
        head = fh.read(33)
        if len(head) < 33 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
            raise ExperimentError("not a PNG image (bad signature or header)", f)
        width = int.from_bytes(head[16:20], "big")
        height = int.from_bytes(head[20:24], "big")
        depth, colour = head[24], head[25]
        fh.seek(-12, 2)
        tail = fh.read(12)
    if tail[4:8] != b"IEND":
        raise ExperimentError("truncated PNG image (no IEND chunk at the end)", f)
    if colour not in (0, 2, 4, 6):
        raise ExperimentError(f"unsupported PNG colour type {colour}", f)
    if depth not in (8, 16):
        raise ExperimentError(f"PNG bit depth {depth}; expected 8 or 16", f)
    channels = {0: 1, 2: 3, 4: 2, 6: 4}[colour]
    return height, width, np.dtype(np.uint8 if depth == 8 else np.uint16), channels


def _png_checked_bytes(f: Path) -> bytes:
    """The bytes of a PNG whose every chunk passes its CRC (libpng would print a line of its own)."""
    data = f.read_bytes()
    pos = 8
    while True:
        if pos + 12 > len(data):
            raise ExperimentError("truncated PNG image (ends inside a chunk)", f)
        length = int.from_bytes(data[pos:pos + 4], "big")
        end = pos + 8 + length
        if end + 4 > len(data):
            raise ExperimentError("truncated PNG image (ends inside a chunk)", f)
        if zlib.crc32(data[pos + 4:end]) != int.from_bytes(data[end:end + 4], "big"):
            name = data[pos + 4:pos + 8].decode("latin-1")
            raise ExperimentError(f"damaged PNG image (chunk {name!r} at byte {pos} fails its CRC)", f)
        if data[pos + 4:pos + 8] == b"IEND":
            return data
        pos = end + 4


_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def _jpeg_header(f: Path) -> tuple[int, int, np.dtype, int]:
    """(height, width, dtype, channels) from a JPEG's start-of-frame segment; checks the EOI marker."""
    with open(f, "rb") as fh:
        if fh.read(2) != b"\xff\xd8":
            raise ExperimentError("not a JPEG image (no start-of-image marker)", f)
        while True:
            marker = fh.read(2)
            if len(marker) < 2 or marker[0] != 0xFF or marker[1] in (0xD9, 0xDA):
                raise ExperimentError("damaged or truncated JPEG image (no frame header)", f)
            seg = fh.read(2)
            if len(seg) < 2:
                raise ExperimentError("truncated JPEG image", f)
            length = int.from_bytes(seg, "big")
            if marker[1] in _JPEG_SOF:
                sof = fh.read(6)
                if len(sof) < 6:
                    raise ExperimentError("truncated JPEG image", f)
                height, width, channels = int.from_bytes(sof[1:3], "big"), int.from_bytes(sof[3:5], "big"), sof[5]
                break
            fh.seek(length - 2, 1)
        fh.seek(0, 2)
        fh.seek(max(0, fh.tell() - 1024))
        tail = fh.read()
    if b"\xff\xd9" not in tail:
        raise ExperimentError("truncated JPEG image (no end-of-image marker)", f)
    return height, width, np.dtype(np.uint8), channels


def _bmp_header(f: Path) -> tuple[int, int, np.dtype, int]:
    """(height, width, dtype, channels) from a BMP's info header; checks the file size it states."""
    with open(f, "rb") as fh:
        head = fh.read(30)
    if len(head) < 30 or head[:2] != b"BM":
        raise ExperimentError("not a BMP image (bad signature or header)", f)
    if f.stat().st_size < int.from_bytes(head[2:6], "little"):
        raise ExperimentError("truncated BMP image (shorter than its header says)", f)
    width = int.from_bytes(head[18:22], "little", signed=True)
    height = abs(int.from_bytes(head[22:26], "little", signed=True))
    bits = int.from_bytes(head[28:30], "little")
    return height, width, np.dtype(np.uint8), 1 if bits <= 8 else bits // 8


def _tiff_header(f: Path) -> tuple[int, int, np.dtype | None, int]:
    """(height, width, dtype, channels) of a TIFF's first page (dtype None: a sample format numpy lacks)."""
    import tifffile

    try:
        with _QuietTifffile(), tifffile.TiffFile(f) as tif:
            page = tif.pages.first
            return int(page.imagelength), int(page.imagewidth), page.dtype, int(page.samplesperpixel)
    except Exception as exc:  # tifffile raises many types on damaged files
        raise ExperimentError(f"unreadable TIFF image: {_flat(exc)}", f) from None


def image_header(f: Path) -> tuple[int, int, np.dtype | None, int]:
    """(height, width, dtype, channels) of a PNG, TIFF, JPEG or BMP file without decoding its pixels.

    Raises :class:`ExperimentError` (one line) for a file that is not such an image or is truncated.
    """
    suffix = f.suffix.lower()
    try:
        if suffix == ".png":
            return _png_header(f)
        if suffix in (".tif", ".tiff"):
            return _tiff_header(f)
        if suffix in (".jpg", ".jpeg"):
            return _jpeg_header(f)
        return _bmp_header(f)
    except OSError as exc:  # an unreadable file, a folder named like an image, a short file
        raise ExperimentError(f"cannot read image: {exc.strerror or exc}", f) from None


def read_image(f: Path) -> np.ndarray:
    """Decode an image to grey levels, ``(H, W)`` of its own dtype; colour is converted to grey.

    A damaged or truncated file is a one-line :class:`ExperimentError` naming it; nothing else is
    printed (PNG chunk CRCs are checked before libpng sees the data, tifffile's log is kept).
    """
    import cv2

    try:
        if f.suffix.lower() in (".tif", ".tiff"):
            import tifffile

            with _QuietTifffile():
                img = tifffile.imread(f)
        elif f.suffix.lower() == ".png":
            img = cv2.imdecode(np.frombuffer(_png_checked_bytes(f), np.uint8), cv2.IMREAD_UNCHANGED)
        else:
            img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
    except ExperimentError:
        raise
    except Exception as exc:
        raise ExperimentError(f"unreadable image: {_flat(exc)}", f) from None
    if img is None or img.ndim not in (2, 3):
        raise ExperimentError("unreadable or truncated image", f)
    if img.ndim == 3:
        if img.shape[2] < 3:  # grey (+ alpha)
            return np.ascontiguousarray(img[..., 0])
        img = cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_BGR2GRAY)
    return img


def _flat(exc_or_text) -> str:
    """One line of an exception's (or any) text: messages must not break the CLI's one line."""
    return " ".join(str(exc_or_text).split())


# --- loading ---------------------------------------------------------------------------------
MAX_PHASE_STEPS = 64  # far beyond any phase-shifting scheme; bounds what a typo can allocate


def _inside(root: Path, p: Path) -> None:
    try:
        p.resolve().relative_to(root)
    except ValueError:
        raise ExperimentError(
            f"points outside the experiment folder (to {p.resolve()}); raw data must live inside {root}", p
        ) from None


def _read_text(path: Path) -> str:
    """A UTF-8 text file; a byte-order mark (Excel and Notepad write one) is dropped."""
    try:
        return path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ExperimentError(
            f"not UTF-8 text (byte {exc.start} is 0x{exc.object[exc.start]:02x}); save it as UTF-8", path
        ) from None
    except OSError as exc:
        raise ExperimentError(f"cannot read: {exc.strerror or exc}", path) from None


def steps_determine_phase(n_steps: int, phase_step_rad: float) -> bool:
    """Whether N frames stepped by ``phase_step_rad`` determine the phase (docs/experiment-format.md).

    The least-squares fit of ``I_h = A + a cos d_h + b sin d_h`` needs a well-conditioned normal
    matrix; steps that are multiples of pi (0, pi, 2 pi, ...) make it singular. The threshold is
    that of :func:`espi3d.phase.step_weights`, so what loads here retrieves there.
    """
    d = np.arange(int(n_steps)) * float(phase_step_rad)
    basis = np.stack([np.ones_like(d), np.cos(d), np.sin(d)], axis=1)
    return bool(np.linalg.cond(basis.T @ basis) <= 1e8)


def _parse_toml(root: Path) -> dict:
    path = root / "experiment.toml"
    if not path.is_file():
        raise ExperimentError("missing experiment.toml (see docs/experiment-format.md)", root)
    _inside(root, path)
    try:
        data = tomllib.loads(_read_text(path))
    except tomllib.TOMLDecodeError as exc:
        raise ExperimentError(f"invalid TOML: {_flat(exc)}", path) from None
    except RecursionError:
        raise ExperimentError("invalid TOML: arrays or tables nested too deeply", path) from None
    _check_table(path, "", data, _TOP)
    if data["format_version"] != FORMAT_VERSION:
        raise ExperimentError(
            f"format_version is {data['format_version']}; this espi3d reads version {FORMAT_VERSION}", path
        )
    _check_table(path, "espi.", data["espi"], _ESPI)
    _check_espi(path, data["espi"])
    _check_table(path, "illumination.", data["illumination"], _ILLUMINATION)
    ill = data["illumination"]
    if ("direction" in ill) == ("source_mm" in ill):
        raise ExperimentError(
            "[illumination] needs exactly one of 'direction' (collimated) or 'source_mm' (point source)", path
        )
    _check_nonzero(path, "illumination.direction", ill.get("direction"))
    _check_cameras(path, data["cameras"])
    if "shell" in data:
        _check_shell(path, data["shell"], [c.get("name") for c in data["cameras"]])
    if "gcp" in data:
        _check_table(path, "gcp.", data["gcp"], _GCP)
        markers = data["gcp"]["markers_mm"]
        if not isinstance(markers, dict):
            raise ExperimentError("'gcp.markers_mm' must be a table of marker id -> [x, y, z]", path)
        for k, v in markers.items():
            _check_value(path, f"gcp.markers_mm.{k}", "vec3", v)
        _check_gcp_marker(path, data["gcp"])
    if "multiview" in data:
        _check_table(path, "multiview.", data["multiview"], _MULTIVIEW)
        _check_nonzero(path, "multiview.table_axis", data["multiview"].get("table_axis"))
    return data


def _check_gcp_marker(path: Path, gcp: dict) -> None:
    """``[gcp.marker]`` (the markers' design) and ``gcp.nearest_first_camera``."""
    near = gcp.get("nearest_first_camera")
    if near is not None and near not in gcp["markers_mm"]:
        raise ExperimentError(f"key 'gcp.nearest_first_camera' is {near!r}, not a marker of [gcp.markers_mm] "
                              f"({', '.join(sorted(gcp['markers_mm']))})", path)
    m = gcp.get("marker", {})
    _check_table(path, "gcp.marker.", m, _GCP_MARKER)
    for key, allowed in (("design", _MARKER_DESIGNS), ("cross", _CROSS_POLARITIES)):
        if key in m and m[key] not in allowed:
            raise ExperimentError(f"key 'gcp.marker.{key}' is {m[key]!r}; expected one of {', '.join(allowed)}", path)
    for key in ("disk_diameter_mm", "cross_width_mm", "charuco_square_mm", "charuco_marker_mm"):
        if key in m and m[key] <= 0:
            raise ExperimentError(f"key 'gcp.marker.{key}' is {m[key]!r}; expected > 0", path)
    if m.get("design") not in ("aruco", "charuco"):
        return
    n_ids = None
    if m["design"] == "charuco":
        sq = m.get("charuco_squares")
        if not (isinstance(sq, list) and len(sq) == 2 and all(isinstance(x, int) and x >= 2 for x in sq)):
            raise ExperimentError(f"key 'gcp.marker.charuco_squares' is {sq!r}; expected [columns, rows] of the "
                                  "ChArUco board, integers >= 2", path)
        sq_mm, mk_mm = m.get("charuco_square_mm"), m.get("charuco_marker_mm")
        if sq_mm is None or mk_mm is None or mk_mm >= sq_mm:
            raise ExperimentError("design 'charuco' needs 'gcp.marker.charuco_square_mm' and "
                                  "'gcp.marker.charuco_marker_mm', the marker smaller than the square", path)
        n_ids = (sq[0] - 1) * (sq[1] - 1)
    import cv2

    name = m.get("aruco_dictionary", "DICT_4X4_50")
    if not (name.startswith("DICT_") and isinstance(getattr(cv2.aruco, name, None), int)):
        raise ExperimentError(f"key 'gcp.marker.aruco_dictionary' is {name!r}; expected an OpenCV predefined "
                              "dictionary such as DICT_4X4_50 or DICT_APRILTAG_36h11", path)
    n_codes = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)).bytesList.shape[0]
    for k in gcp["markers_mm"]:
        if n_ids is not None and not (str(k).isdigit() and int(k) < n_ids):
            raise ExperimentError(f"key 'gcp.markers_mm.{k}': with design 'charuco' a marker is an inner corner of "
                                  f"the board, named by its id 0..{n_ids - 1} (row by row)", path)
        if n_ids is None and not (str(k).isdigit() and int(k) < n_codes):
            raise ExperimentError(f"key 'gcp.markers_mm.{k}': with design 'aruco' a marker is named by its code id, "
                                  f"0..{n_codes - 1} for {name}", path)


def _check_shell(path: Path, table: dict, camera_names: list) -> None:
    """``[shell]``: the user's statement of the specimen region (espi3d.shape.segment.user_region)."""
    _check_table(path, "shell.", table, _SHELL)
    if "detect" in table and not isinstance(table["detect"], bool):
        raise ExperimentError(f"key 'shell.detect' is {table['detect']!r}; expected true or false", path)
    if "max_radius_mm" in table and table["max_radius_mm"] <= 0:
        raise ExperimentError(f"key 'shell.max_radius_mm' is {table['max_radius_mm']!r}; expected > 0", path)
    poly, cam = table.get("polygon_px"), table.get("polygon_camera")
    if poly is not None and not (isinstance(poly, list) and len(poly) >= 3 and all(
            isinstance(q, list) and len(q) == 2 and all(_is_num(x) for x in q) for q in poly)):
        raise ExperimentError(f"key 'shell.polygon_px' is {poly!r}; expected an array of >= 3 [x, y] pixel pairs", path)
    if (poly is None) != (cam is None):
        raise ExperimentError("keys 'shell.polygon_px' and 'shell.polygon_camera' go together", path)
    if cam is not None and cam not in camera_names:
        raise ExperimentError(f"key 'shell.polygon_camera' is {cam!r}; expected one of the cameras "
                              f"({', '.join(map(str, camera_names))})", path)


def _check_nonzero(path: Path, key: str, vec) -> None:
    if vec is not None and not any(vec):
        raise ExperimentError(f"key '{key}' is the zero vector; expected a direction", path)


def _check_espi(path: Path, e: dict) -> None:
    """Ranges of the [espi] values (their types are checked already)."""
    if not 3 <= e["phase_steps"] <= MAX_PHASE_STEPS:
        raise ExperimentError(
            f"key 'espi.phase_steps' is {e['phase_steps']}; expected 3 to {MAX_PHASE_STEPS} frames per state", path
        )
    if e["wavelength_nm"] <= 0:
        raise ExperimentError(f"key 'espi.wavelength_nm' is {e['wavelength_nm']}; expected > 0", path)
    if "frame_rate_hz" in e and e["frame_rate_hz"] <= 0:
        raise ExperimentError(f"key 'espi.frame_rate_hz' is {e['frame_rate_hz']}; expected > 0", path)
    if not steps_determine_phase(e["phase_steps"], e["phase_step_rad"]):
        raise ExperimentError(
            f"key 'espi.phase_step_rad' is {e['phase_step_rad']}: {e['phase_steps']} frames stepped by it do not "
            "determine the phase (a step must not be a multiple of pi; the paper's is -pi/2)",
            path,
        )


def _check_cameras(path: Path, cams) -> None:
    if not isinstance(cams, list) or not all(isinstance(c, dict) for c in cams):
        raise ExperimentError("'cameras' must be an array of tables ([[cameras]])", path)
    for i, c in enumerate(cams):
        _check_table(path, f"cameras[{i}].", c, _CAMERA)
    names = [c["name"] for c in cams]
    if len(set(names)) != len(names):
        raise ExperimentError(f"camera names repeat: {names}", path)
    if len(cams) < 3:
        raise ExperimentError(
            f"{len(cams)} camera(s) declared; Eq. (2) needs at least 3 linearly independent phase measurements",
            path,
        )
    for n in names:
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", n) or n in (".", ".."):
            raise ExperimentError(f"camera name {n!r} is not a plain folder name", path)
    for c in cams:
        if c["width_px"] <= 0 or c["height_px"] <= 0 or c["pixel_size_um"] <= 0:
            raise ExperimentError(f"camera {c['name']}: sizes must be positive", path)
        _check_nonzero(path, f"cameras.{c['name']}.sensitivity", c.get("sensitivity"))


def _parse_pressure(root: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    path = root / "pressure.csv"
    if not path.is_file():
        raise ExperimentError("missing pressure.csv (header state,time_s,iop_mmhg)", root)
    _inside(root, path)
    try:
        rows = list(csv.reader(io.StringIO(_read_text(path), newline="")))
    except csv.Error as exc:
        raise ExperimentError(f"not a CSV table: {_flat(exc)}", path) from None
    if not rows or [c.strip() for c in rows[0]] != ["state", "time_s", "iop_mmhg"]:
        raise ExperimentError(
            f"line 1: header is {','.join(rows[0]) if rows else '(empty file)'!r}; expected 'state,time_s,iop_mmhg'",
            path,
        )
    states, times, iops = [], [], []
    for ln, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        s, t, p = _pressure_row(path, ln, row)
        if s != len(states):
            raise ExperimentError(f"line {ln}: state {s}; expected state {len(states)} (states 0..S-1 in order)", path)
        if times and t < times[-1]:
            raise ExperimentError(f"line {ln}: time_s {t} goes backwards (previous {times[-1]})", path)
        states.append(s)
        times.append(t)
        iops.append(p)
    if not states:
        raise ExperimentError("no states: the table has a header but no rows", path)
    return np.array(states), np.array(times), np.array(iops)


def _pressure_row(path: Path, ln: int, row: list[str]) -> tuple[int, float, float]:
    if len(row) != 3:
        raise ExperimentError(f"line {ln}: {len(row)} fields; expected 3 (state,time_s,iop_mmhg)", path)
    try:
        s, t, p = int(row[0]), float(row[1]), float(row[2])
    except ValueError:
        raise ExperimentError(f"line {ln}: {','.join(row)!r} is not an integer state and two numbers", path) from None
    if not (math.isfinite(t) and math.isfinite(p)):
        raise ExperimentError(f"line {ln}: non-finite time or pressure", path)
    return s, t, p


def _list_images(folder: Path, root: Path, suffixes) -> list[Path]:
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes)
    for f in files:
        _inside(root, f)
    return files


def _scan_multiview(root: Path, cams: list[CameraSpec]) -> dict[str, list[Path]]:
    mv = root / "multiview"
    if not mv.is_dir():
        raise ExperimentError("missing folder multiview/ (rotary-table images, one folder per camera)", root)
    out: dict[str, list[Path]] = {}
    for c in cams:
        folder = mv / c.name
        if not folder.is_dir():
            raise ExperimentError(f"missing folder for camera {c.name} (declared in experiment.toml)", folder)
        _inside(root, folder)
        files = _list_images(folder, root, IMAGE_SUFFIXES)
        if len(files) < 3:
            raise ExperimentError(f"{len(files)} image(s); expected at least 3 multi-view images", folder)
        for f in files:
            h, w, _, _ = image_header(f)
            if (w, h) != (c.width_px, c.height_px):
                raise ExperimentError(
                    f"image is {w}x{h}; expected {c.width_px}x{c.height_px} (camera {c.name} in experiment.toml)", f
                )
        out[c.name] = files
    counts = {n: len(v) for n, v in out.items()}
    if len(set(counts.values())) > 1:
        raise ExperimentError(
            f"cameras have different numbers of multi-view images {counts}; image j of every camera is position j",
            mv,
        )
    return out


def _scan_espi(root: Path, cams: list[CameraSpec], n_steps: int, n_states: int) -> dict[str, dict]:
    espi = root / "espi"
    if not espi.is_dir():
        raise ExperimentError("missing folder espi/ (speckle frames)", root)
    out: dict[str, dict] = {}
    for c in cams:
        h5 = espi / f"{c.name}.h5"
        tif = next((p for p in (espi / f"{c.name}.tif", espi / f"{c.name}.tiff") if p.is_file()), None)
        folder = espi / c.name
        expected = (n_states, n_steps, c.height_px, c.width_px)
        if h5.is_file():
            _inside(root, h5)
            out[c.name] = _scan_h5_stack(h5, expected, c.name)
        elif tif is not None:
            _inside(root, tif)
            out[c.name] = _scan_tiff_stack(tif, expected, c.name)
        elif folder.is_dir():
            _inside(root, folder)
            out[c.name] = _scan_frame_files(root, folder, c, n_steps, n_states)
        else:
            raise ExperimentError(
                f"no speckle frames for camera {c.name}: expected folder espi/{c.name}/ or espi/{c.name}.h5 "
                f"or espi/{c.name}.tif",
                espi,
            )
    return out


def _scan_h5_stack(h5: Path, expected: tuple, cam: str) -> dict:
    import h5py

    try:
        with h5py.File(h5, "r") as f:
            if "frames" not in f:
                raise ExperimentError("no dataset 'frames' (S, N, H, W)", h5)
            ds = f["frames"]
            if not isinstance(ds, h5py.Dataset):
                raise ExperimentError("'frames' is a group; expected a dataset (S, N, H, W)", h5)
            shape, dtype = ds.shape, ds.dtype
            _check_stack_shape(h5, shape, expected, cam)
            _check_frame_dtype(h5, dtype)
            ds[0, 0]  # one frame: a filter this h5py lacks or a damaged first chunk shows now, not in phase
    except ExperimentError:
        raise
    except Exception as exc:  # damaged metadata gives OSError, RuntimeError, KeyError... by where it is hit
        raise ExperimentError(f"unreadable, truncated or damaged HDF5 file: {_flat(exc)}", h5) from None
    return {"kind": "h5", "path": h5, "shape": shape, "dtype": dtype}


def _scan_tiff_stack(tif: Path, expected: tuple, cam: str) -> dict:
    """Every page's header (not only the first): one page of another size must fail here, not in phase."""
    import tifffile

    try:
        with _QuietTifffile() as quiet, tifffile.TiffFile(tif) as t:
            pages = [(tuple(p.shape), p.dtype) for p in t.pages]
    except Exception as exc:  # tifffile raises many types on damaged files
        raise ExperimentError(f"unreadable TIFF stack: {_flat(exc)}", tif) from None
    if quiet.messages:
        raise ExperimentError(f"damaged TIFF stack: {_flat(quiet.messages[0])}", tif)
    if not pages:
        raise ExperimentError("TIFF stack without pages", tif)
    n_steps = expected[1]
    for i, (shape, dtype) in enumerate(pages):
        if len(shape) != 2:
            raise ExperimentError(f"page {i} has shape {shape}; expected grey pages (rows, columns)", tif)
        if (shape, dtype) != pages[0]:
            raise ExperimentError(
                f"page {i} is {shape[1]}x{shape[0]} {dtype}; expected {pages[0][0][1]}x{pages[0][0][0]} "
                f"{pages[0][1]} like page 0",
                tif,
            )
    if len(pages) % n_steps:
        raise ExperimentError(f"{len(pages)} pages is not a whole number of states of {n_steps} steps", tif)
    shape = (len(pages) // n_steps, n_steps) + pages[0][0]
    _check_stack_shape(tif, shape, expected, cam)
    _check_frame_dtype(tif, pages[0][1])
    return {"kind": "tiff", "path": tif, "shape": shape, "dtype": pages[0][1]}


def _check_stack_shape(path: Path, shape, expected, cam: str) -> None:
    if shape is None or len(shape) != 4:
        colour = " (colour frames? ESPI frames are grey)" if shape and len(shape) == 5 and shape[-1] in (3, 4) else ""
        raise ExperimentError(
            f"frames have shape {shape}; expected 4 dimensions (states, steps, rows, columns){colour}", path
        )
    names = ("states", "steps", "rows", "columns")
    for got, exp, what in zip(shape, expected, names):
        if got != exp:
            src = "pressure.csv" if what == "states" else "experiment.toml"
            raise ExperimentError(
                f"frames have shape {tuple(shape)}: {got} {what}, expected {exp} (from {src}, camera {cam})", path
            )


def _frame_grid(folder: Path, files: list[Path], n_steps: int, n_states: int) -> dict[tuple[int, int], Path]:
    """(state, step) -> file, every frame present once."""
    grid: dict[tuple[int, int], Path] = {}
    for f in files:
        m = _FRAME_RE.match(f.stem)
        if not m:
            raise ExperimentError("frame name does not match <SSSSS>_<h> (5-digit state, step 1..N)", f)
        s, h = int(m.group(1)), int(m.group(2))
        if h < 1 or h > n_steps:
            raise ExperimentError(f"phase step {h}; experiment.toml declares steps 1..{n_steps}", f)
        if s >= n_states:
            raise ExperimentError(f"extra state {s}: pressure.csv has states 0..{n_states - 1}", f)
        if (s, h) in grid:
            raise ExperimentError(f"state {s} step {h} given twice (also {grid[(s, h)].name})", f)
        grid[(s, h)] = f
    for s in range(n_states):
        for h in range(1, n_steps + 1):
            if (s, h) not in grid:
                raise ExperimentError(
                    f"missing frame of state {s} step {h} (expected {s:05d}_{h}.png; "
                    f"{n_steps} steps per state from experiment.toml, {n_states} states from pressure.csv)",
                    folder,
                )
    return grid


def _scan_frame_files(root: Path, folder: Path, c: CameraSpec, n_steps: int, n_states: int) -> dict:
    grid = _frame_grid(folder, _list_images(folder, root, FRAME_SUFFIXES), n_steps, n_states)
    first = grid[(0, 1)]
    hh, ww, dtype0, channels = image_header(first)
    if (ww, hh) != (c.width_px, c.height_px):
        raise ExperimentError(
            f"frame is {ww}x{hh}; expected {c.width_px}x{c.height_px} (camera {c.name} in experiment.toml)", first
        )
    for s in range(n_states):
        for h in range(1, n_steps + 1):
            f = grid[(s, h)]
            hh, ww, dt, channels = image_header(f)
            if channels != 1:
                raise ExperimentError(f"frame has {channels} channels; ESPI frames are grey (one channel)", f)
            if (hh, ww) != (c.height_px, c.width_px) or dt != dtype0:
                raise ExperimentError(
                    f"frame is {ww}x{hh} {dt}; expected {c.width_px}x{c.height_px} {dtype0} like {first.name}", f
                )
            _check_frame_dtype(f, dt)
    files_grid = [[grid[(s, h)] for h in range(1, n_steps + 1)] for s in range(n_states)]
    return {
        "kind": "files",
        "files": files_grid,
        "shape": (n_states, n_steps, c.height_px, c.width_px),
        "dtype": dtype0,
        "path": folder,
    }


def _results_dir(root: Path, results_dir: str | Path | None) -> Path:
    """Where results go; a regular file there is an error now rather than in the first stage."""
    if results_dir is not None:
        out = Path(results_dir)
        if out.exists() and not out.is_dir():
            raise ExperimentError("--out names a file; expected a folder for the results", out)
        return out
    out = root / "results"
    if out.exists() and not out.is_dir():
        raise ExperimentError(
            "is a file where espi3d keeps its results folder; move it away or pass --out FOLDER", out
        )
    return out


def _cameras(data: dict) -> list[CameraSpec]:
    return [
        CameraSpec(
            name=c["name"],
            pixel_size_um=float(c["pixel_size_um"]),
            width_px=int(c["width_px"]),
            height_px=int(c["height_px"]),
            sensitivity=None if "sensitivity" not in c else np.asarray(c["sensitivity"], dtype=np.float64),
        )
        for c in data["cameras"]
    ]


def _table_angles(path: Path, mv: dict, n_positions: int) -> np.ndarray | None:
    if "table_angles_deg" not in mv:
        return None
    angles = np.asarray(mv["table_angles_deg"], dtype=np.float64)
    if len(angles) != n_positions:
        raise ExperimentError(
            f"key 'multiview.table_angles_deg' has {len(angles)} angles; there are {n_positions} multi-view positions",
            path,
        )
    return angles


def toml_before_region(exp):
    """``experiment.toml`` as an input of the stages before the displacement (phase, shape,
    matching): without ``[shell]``, which only the displacement stage on reads, so that stating or
    correcting the specimen region does not redo the shape (:class:`espi3d.records.TomlView`)."""
    from .records import TomlView

    return TomlView(Path(exp.root) / "experiment.toml", without=("shell",))


def load_experiment(path: str | Path, *, results_dir: str | Path | None = None) -> Experiment:
    """Open and validate an experiment folder.

    Parameters
    ----------
    path : str or Path
        The experiment folder (docs/experiment-format.md).
    results_dir : str or Path, optional
        Where stages write results; default ``<path>/results``. It is not created here, but a
        regular file in its place is an error.

    Returns
    -------
    Experiment

    Raises
    ------
    ExperimentError
        One line naming the file (line or key), what is wrong and what was expected
        (docs/errors.md lists them).
    """
    try:
        return _load(Path(path), results_dir)
    except ExperimentError as exc:
        if "\n" not in str(exc) and "\r" not in str(exc):
            raise
        # a key, a file name or a library's message with a line break in it
        one = ExperimentError(_flat(exc))
        one.path, one.message = exc.path, _flat(exc.message)
        raise one from None


def _load(root: Path, results_dir: str | Path | None) -> Experiment:
    if not root.exists():
        raise ExperimentError("experiment folder not found", root)
    if not root.is_dir():
        raise ExperimentError("not a folder (expected an experiment folder)", root)
    root = root.resolve()
    data = _parse_toml(root)
    results = _results_dir(root, results_dir)
    e, ill, mv = data["espi"], data["illumination"], data.get("multiview", {})
    cams = _cameras(data)
    states, times, iops = _parse_pressure(root)
    multiview = _scan_multiview(root, cams)
    espi = _scan_espi(root, cams, int(e["phase_steps"]), len(states))
    direction = source = None
    if "direction" in ill:
        direction = np.asarray(ill["direction"], dtype=np.float64)
        direction = direction / np.linalg.norm(direction)
    else:
        source = np.asarray(ill["source_mm"], dtype=np.float64)
    axis = np.asarray(mv.get("table_axis", [0.0, 0.0, 1.0]), dtype=np.float64)
    gcp = {str(k): np.asarray(v, dtype=np.float64) for k, v in data.get("gcp", {}).get("markers_mm", {}).items()}
    return Experiment(
        root=root,
        toml=data,
        wavelength_nm=float(e["wavelength_nm"]),
        phase_steps=int(e["phase_steps"]),
        phase_step_rad=float(e["phase_step_rad"]),
        phase_sign=int(e["phase_sign"]),
        frame_rate_hz=float(e["frame_rate_hz"]) if "frame_rate_hz" in e else None,
        illumination_direction=direction,
        illumination_source_mm=source,
        cameras=cams,
        gcp_mm=gcp,
        table_angles_deg=_table_angles(root / "experiment.toml", mv, len(next(iter(multiview.values())))),
        table_axis=axis / np.linalg.norm(axis),
        states=states,
        time_s=times,
        iop_mmhg=iops,
        results_dir=results,
        _multiview=multiview,
        _espi=espi,
        gcp_marker=dict(data.get("gcp", {}).get("marker", {})),
        gcp_nearest_first_camera=data.get("gcp", {}).get("nearest_first_camera"),
    )


# --- writing ---------------------------------------------------------------------------------
def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return repr(float(v))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def _toml_table(lines: list[str], prefix: str, table: dict) -> None:
    scalars = {k: v for k, v in table.items() if not isinstance(v, dict) and not _is_table_list(v)}
    for k, v in scalars.items():
        lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    for k, v in table.items():
        name = f"{prefix}{_toml_key(k)}"
        if isinstance(v, dict):
            lines.append("")
            lines.append(f"[{name}]")
            _toml_table(lines, name + ".", v)
        elif _is_table_list(v):
            for item in v:
                lines.append("")
                lines.append(f"[[{name}]]")
                _toml_table(lines, name + ".", item)


def _toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else _toml_value(k)


def _is_table_list(v) -> bool:
    return isinstance(v, list) and len(v) > 0 and all(isinstance(x, dict) for x in v)


def to_toml(data: dict) -> str:
    """Serialise the plain structure of ``experiment.toml`` (scalars, arrays, tables)."""
    lines: list[str] = []
    _toml_table(lines, "", data)
    return "\n".join(lines).lstrip("\n") + "\n"


def write_experiment(root: str | Path, spec: dict) -> Path:
    """Write ``experiment.toml`` (and ``pressure.csv``) of an experiment folder.

    Parameters
    ----------
    root : str or Path
        The experiment folder (created if needed).
    spec : dict
        The TOML structure (see docs/experiment-format.md); ``format_version`` is filled in.
        An optional ``"pressure"`` entry ``{"time_s": [...], "iop_mmhg": [...]}`` is written
        to ``pressure.csv`` instead of the TOML.

    Returns
    -------
    Path
        The path of ``experiment.toml``.
    """
    from .io import atomic_write_text

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    spec = dict(spec)
    pressure = spec.pop("pressure", None)
    spec = {"format_version": FORMAT_VERSION, **{k: v for k, v in spec.items() if k != "format_version"}}
    text = to_toml(spec)
    tomllib.loads(text)  # round-trip guard: never write a file we could not read back
    out = atomic_write_text(root / "experiment.toml", text)
    if pressure is not None:
        t = np.asarray(pressure["time_s"], dtype=np.float64)
        p = np.asarray(pressure["iop_mmhg"], dtype=np.float64)
        rows = ["state,time_s,iop_mmhg"] + [f"{i},{ti:.6f},{pi:.6f}" for i, (ti, pi) in enumerate(zip(t, p))]
        atomic_write_text(root / "pressure.csv", "\n".join(rows) + "\n")
    return out


def convert_to_stacks(exp: Experiment, cameras: list[str] | None = None, *, progress=None) -> list[Path]:
    """Convert per-frame ESPI files into one uncompressed HDF5 stack per camera.

    Writes ``espi/<camera>.h5`` (dataset ``frames`` (S, N, H, W), one chunk per state) atomically
    beside the frame folder and leaves the frame files untouched. Cameras already stored as a
    stack are skipped.

    Returns
    -------
    list of Path
        The stacks written.
    """
    import h5py

    from .io import atomic_path

    written = []
    names = cameras or exp.camera_names
    total = sum(exp.n_states for n in names if exp.espi_form(n) == "files")
    done = 0
    for name in names:
        if exp.espi_form(name) != "files":
            continue
        stack = exp.espi_stack(name)
        target = exp.root / "espi" / f"{name}.h5"
        try:
            with atomic_path(target, suffix=".h5") as tmp:
                with h5py.File(tmp, "w") as f:
                    ds = f.create_dataset("frames", shape=stack.shape, dtype=stack.dtype,
                                          chunks=(1,) + stack.shape[1:])
                    ds.attrs["layout"] = "state, step, row, column"
                    for s in range(stack.n_states):
                        ds[s] = stack.read(s)
                        done += 1
                        if progress:
                            progress(done / max(total, 1), f"{name}: state {s + 1}/{stack.n_states}")
        except OSError as exc:
            raise ExperimentError(_write_problem(exc), target) from None
        written.append(target)
    return written


def _write_problem(exc: OSError) -> str:
    """What stopped a write into the experiment folder, in words (``convert`` writes beside the frames)."""
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return "cannot write the stack: the experiment folder is read-only (convert writes espi/<camera>.h5 in it)"
    if exc.errno in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        return f"cannot write the stack: {exc.strerror} (it needs the size of the camera's frames, uncompressed)"
    return f"cannot write the stack: {_flat(exc)}"
