"""Property-based: no experiment.toml, pressure.csv or damaged file makes the loader hang, crash with
anything but its own one-line error, or print anything."""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import signal

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from espi3d.errors import ExperimentError
from espi3d.experiment import load_experiment, to_toml
from test_experiment_loader import make_experiment

# ESPI3D_FUZZ_EXAMPLES=2000 for a longer, randomised hunt (the default run is fixed and short)
_EXAMPLES = int(os.environ.get("ESPI3D_FUZZ_EXAMPLES", "0"))
SETTINGS = settings(
    max_examples=_EXAMPLES or 60, deadline=None, database=None, derandomize=not _EXAMPLES,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
HANG_S = 20  # a tiny experiment loads in ~10 ms; this long is a hang


class Hang(Exception):
    pass


@contextlib.contextmanager
def _no_hang():
    def alarm(*_):
        raise Hang(f"load_experiment ran past {HANG_S} s")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(HANG_S)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def _loads_or_one_line(root, capfd) -> None:
    """The property: an Experiment, or an ExperimentError of one line; nothing on stdout or stderr."""
    with _no_hang():
        try:
            load_experiment(root)
        except ExperimentError as exc:
            text = str(exc)
            assert text and "\n" not in text and "\r" not in text, text
    assert capfd.readouterr() == ("", "")


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return make_experiment(tmp_path_factory.mktemp("prop") / "exp")


@pytest.fixture
def exp(base, tmp_path):
    root = tmp_path / "exp"
    shutil.copytree(base, root)
    return root


@contextlib.contextmanager
def _replaced(path, data: bytes):
    old = path.read_bytes()
    path.write_bytes(data)
    try:
        yield
    finally:
        path.write_bytes(old)


# --- experiment.toml --------------------------------------------------------------------------
_scalars = st.one_of(
    st.integers(-(2**63), 2**63 - 1), st.floats(allow_nan=True, allow_infinity=True), st.booleans(),
    st.text(max_size=12), st.sampled_from([0, 1, -1, 3, 4, 0.0, -90.0, math.pi, 2 * math.pi, 532.0]),
)
_values = st.recursive(_scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                        st.dictionaries(st.text(min_size=1, max_size=8), inner,
                                                                        max_size=3)), max_leaves=8)
_KEYS = {
    "": ["format_version", "name", "espi", "illumination", "cameras", "gcp", "multiview", "bogus"],
    "espi": ["wavelength_nm", "phase_steps", "phase_step_rad", "phase_sign", "frame_rate_hz", "bogus"],
    "illumination": ["direction", "source_mm"],
    "multiview": ["table_angles_deg", "table_axis"],
}


def _valid_spec(base) -> dict:
    import tomllib

    return tomllib.loads((base / "experiment.toml").read_text())


@SETTINGS
@given(edits=st.lists(st.tuples(st.sampled_from(sorted(_KEYS)), st.data()), max_size=4), data=st.data())
def test_toml_values(base, exp, capfd, edits, data):
    """A valid experiment.toml with some values replaced, added or removed at random."""
    spec = _valid_spec(base)
    for table, _ in edits:
        target = spec if table == "" else spec.setdefault(table, {})
        if not isinstance(target, dict):
            continue
        key = data.draw(st.sampled_from(_KEYS[table]))
        if data.draw(st.booleans()):
            target.pop(key, None)
        else:
            target[key] = data.draw(_values)
    if data.draw(st.booleans()) and isinstance(spec.get("cameras"), list) and spec["cameras"]:
        cam = spec["cameras"][0]
        cam[data.draw(st.sampled_from(["name", "pixel_size_um", "width_px", "height_px", "sensitivity"]))] = (
            data.draw(_values))
    try:
        text = to_toml(spec)
    except TypeError:  # a value to_toml has no TOML for
        return
    with _replaced(exp / "experiment.toml", text.encode()):
        _loads_or_one_line(exp, capfd)


@SETTINGS
@given(raw=st.one_of(st.binary(max_size=300), st.text(max_size=300).map(str.encode)))
def test_toml_raw_bytes(exp, capfd, raw):
    with _replaced(exp / "experiment.toml", raw):
        _loads_or_one_line(exp, capfd)


# --- pressure.csv -----------------------------------------------------------------------------
_cells = st.one_of(st.text(max_size=8), st.integers(-3, 5).map(str), st.floats().map(repr),
                   st.sampled_from(["0", "1", "2", "0.5", "nan", "inf", "", " ", '"', "1e999"]))


@SETTINGS
@given(header=st.sampled_from(["state,time_s,iop_mmhg", "\ufeffstate,time_s,iop_mmhg", "state, time_s ,iop_mmhg",
                               "", "state,time_s"]),
       rows=st.lists(st.lists(_cells, min_size=0, max_size=4), max_size=6),
       newline=st.sampled_from(["\n", "\r\n", "\r"]))
def test_pressure_rows(exp, capfd, header, rows, newline):
    text = newline.join([header] + [",".join(r) for r in rows]) + newline
    with _replaced(exp / "pressure.csv", text.encode("utf-8", "surrogatepass")):
        _loads_or_one_line(exp, capfd)


@SETTINGS
@given(raw=st.binary(max_size=300))
def test_pressure_raw_bytes(exp, capfd, raw):
    with _replaced(exp / "pressure.csv", raw):
        _loads_or_one_line(exp, capfd)


# --- damaged files ----------------------------------------------------------------------------
def _stacks(root) -> None:
    """cam1 as an HDF5 stack, cam2 as a TIFF stack (cam3 stays per-frame PNGs)."""
    from espi3d.experiment import convert_to_stacks

    import tifffile

    exp = load_experiment(root)
    frames = exp.espi_stack("cam2").read_range(0, exp.n_states)
    convert_to_stacks(exp, ["cam1"])
    shutil.rmtree(root / "espi" / "cam1")
    shutil.rmtree(root / "espi" / "cam2")
    tifffile.imwrite(root / "espi" / "cam2.tif", frames.reshape((-1,) + frames.shape[2:]))


FILES = ["espi/cam1.h5", "espi/cam2.tif", "espi/cam3/00001_2.png", "multiview/cam3/0002.png"]


@SETTINGS
@given(name=st.sampled_from(FILES), cut=st.one_of(st.none(), st.integers(0, 5000)),
       patches=st.lists(st.tuples(st.integers(0, 5000), st.binary(min_size=1, max_size=16)), max_size=4))
def test_damaged_files(exp, capfd, name, cut, patches):
    """Truncated or overwritten stacks and images: the loader and reading every frame."""
    if not (exp / "espi" / "cam1.h5").exists():
        _stacks(exp)
        capfd.readouterr()
    path = exp / name
    data = bytearray(path.read_bytes())
    for pos, chunk in patches:
        data[pos:pos + len(chunk)] = chunk
    if cut is not None:
        del data[cut:]
    with _replaced(path, bytes(data)):
        with _no_hang():
            try:
                e = load_experiment(exp)
                for cam in e.camera_names:
                    with e.espi_stack(cam) as stack:
                        stack.read_range(0, stack.n_states)
            except ExperimentError as exc:
                assert "\n" not in str(exc), str(exc)
        assert capfd.readouterr() == ("", "")
