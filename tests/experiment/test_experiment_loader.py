"""The experiment format: a valid folder loads; each bad input gives its one-line error."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import cv2
import numpy as np
import pytest

from espi3d.errors import ExperimentError
from espi3d.experiment import convert_to_stacks, load_experiment, write_experiment

H, W, S, N = 12, 16, 3, 4
CAMS = ("cam1", "cam2", "cam3")


def make_experiment(root, *, cams=CAMS, states=S, steps=N, positions=3, dtype=np.uint8):
    rng = np.random.default_rng(0)
    spec = {
        "name": "tiny",
        "espi": {"wavelength_nm": 532.0, "phase_steps": steps, "phase_step_rad": -np.pi / 2, "phase_sign": 1},
        "illumination": {"direction": [0.0, 0.0, -1.0]},
        "cameras": [{"name": c, "pixel_size_um": 4.8, "width_px": W, "height_px": H} for c in cams],
        "gcp": {"markers_mm": {"M1": [1.0, 2.0, 3.0], "M2": [4.0, 5.0, 6.0], "M3": [0, 0, 0], "M4": [1, 1, 1]}},
        "multiview": {"table_angles_deg": [float(a) for a in np.linspace(240, 0, positions)]},
        "pressure": {"time_s": np.arange(states) * 0.5, "iop_mmhg": 5 + np.arange(states) * 0.5},
    }
    write_experiment(root, spec)
    hi = 255 if dtype == np.uint8 else 65535
    for c in cams:
        (root / "multiview" / c).mkdir(parents=True)
        (root / "espi" / c).mkdir(parents=True)
        for j in range(positions):
            cv2.imwrite(str(root / "multiview" / c / f"{j:04d}.png"), rng.integers(0, 255, (H, W), dtype=np.uint8))
        for s in range(states):
            for h in range(1, steps + 1):
                img = rng.integers(0, hi, (H, W)).astype(dtype)
                cv2.imwrite(str(root / "espi" / c / f"{s:05d}_{h}.png"), img)
    return root


@pytest.fixture
def exp_dir(tmp_path):
    return make_experiment(tmp_path / "exp")


def test_valid_experiment_loads(exp_dir):
    exp = load_experiment(exp_dir)
    assert exp.camera_names == list(CAMS)
    assert exp.n_states == S and exp.phase_steps == N
    assert exp.phase_sign == 1 and exp.wavelength_nm == 532.0
    np.testing.assert_allclose(exp.illumination_direction, [0, 0, -1])
    assert exp.espi_form("cam1") == "files"
    with exp.espi_stack("cam2") as st:
        assert st.shape == (S, N, H, W)
        fr = st.read(1)
    ref = cv2.imread(str(exp_dir / "espi" / "cam2" / "00001_3.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_array_equal(fr[2], ref)
    assert len(exp.multiview_images("cam3")) == 3
    assert exp.multiview_images("cam3")[-1].name == "0002.png"
    assert set(exp.gcp_mm) == {"M1", "M2", "M3", "M4"}
    np.testing.assert_allclose(exp.iop_mmhg, [5.0, 5.5, 6.0])


def test_convert_to_h5_stack_reads_same_frames(exp_dir):
    exp = load_experiment(exp_dir)
    before = exp.espi_stack("cam1").read_range(0, S)
    written = convert_to_stacks(exp)
    assert len(written) == 3
    exp2 = load_experiment(exp_dir)
    assert exp2.espi_form("cam1") == "h5"
    np.testing.assert_array_equal(exp2.espi_stack("cam1").read_range(0, S), before)
    # raw frame files are left in place
    assert (exp_dir / "espi" / "cam1" / "00000_1.png").is_file()


def test_tiff_stack_and_16bit(tmp_path):
    import tifffile

    root = make_experiment(tmp_path / "e16", dtype=np.uint16)
    exp = load_experiment(root)
    assert exp.espi_stack("cam1").dtype == np.uint16
    frames = exp.espi_stack("cam1").read_range(0, S)
    shutil.rmtree(root / "espi" / "cam1")
    tifffile.imwrite(root / "espi" / "cam1.tif", frames.reshape(S * N, H, W))
    exp = load_experiment(root)
    assert exp.espi_form("cam1") == "tiff"
    np.testing.assert_array_equal(exp.espi_stack("cam1").read_range(1, 3), frames[1:3])


def test_illumination_point_source(tmp_path):
    root = make_experiment(tmp_path / "e")
    text = (root / "experiment.toml").read_text().replace("direction = [0.0, 0.0, -1.0]", "source_mm = [0.0, 0.0, 100.0]")
    (root / "experiment.toml").write_text(text)
    exp = load_experiment(root)
    d = exp.illumination_at(np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 100.0]]))
    np.testing.assert_allclose(d, [[0, 0, -1], [1, 0, 0]], atol=1e-12)


def _err(root) -> str:
    with pytest.raises(ExperimentError) as ei:
        load_experiment(root)
    msg = str(ei.value)
    assert "\n" not in msg
    return msg


def _edit_toml(root, old, new):
    p = root / "experiment.toml"
    t = p.read_text()
    assert old in t
    p.write_text(t.replace(old, new))


def test_missing_folder_and_files(tmp_path, exp_dir):
    assert "not found" in _err(tmp_path / "nope")
    (exp_dir / "pressure.csv").unlink()
    assert "pressure.csv" in _err(exp_dir)


def test_missing_camera_folder(exp_dir):
    shutil.rmtree(exp_dir / "multiview" / "cam2")
    msg = _err(exp_dir)
    assert "cam2" in msg and "missing folder" in msg


def test_missing_state_step(exp_dir):
    (exp_dir / "espi" / "cam3" / "00001_2.png").unlink()
    msg = _err(exp_dir)
    assert "state 1 step 2" in msg and "cam3" in msg


def test_extra_state_and_step(exp_dir):
    shutil.copy(exp_dir / "espi" / "cam1" / "00000_1.png", exp_dir / "espi" / "cam1" / "00003_1.png")
    assert "extra state 3" in _err(exp_dir)
    (exp_dir / "espi" / "cam1" / "00003_1.png").unlink()
    shutil.copy(exp_dir / "espi" / "cam1" / "00000_1.png", exp_dir / "espi" / "cam1" / "00000_5.png")
    assert "phase step 5" in _err(exp_dir)


def test_frames_of_different_size_or_dtype(exp_dir):
    cv2.imwrite(str(exp_dir / "espi" / "cam2" / "00002_4.png"), np.zeros((H + 1, W), np.uint8))
    msg = _err(exp_dir)
    assert "00002_4.png" in msg and f"{W}x{H + 1}" in msg
    cv2.imwrite(str(exp_dir / "espi" / "cam2" / "00002_4.png"), np.zeros((H, W), np.uint16))
    msg = _err(exp_dir)
    assert "00002_4.png" in msg and "uint16" in msg


def test_truncated_and_unreadable_image(exp_dir):
    f = exp_dir / "espi" / "cam1" / "00001_1.png"
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    msg = _err(exp_dir)
    assert "00001_1.png" in msg and "truncated" in msg
    f.write_bytes(b"this is not an image")
    assert "not a PNG" in _err(exp_dir)


def test_pressure_table_mismatch(exp_dir):
    p = exp_dir / "pressure.csv"
    lines = p.read_text().splitlines()
    p.write_text("\n".join(lines[:-1]) + "\n")  # one state fewer than the frames
    msg = _err(exp_dir)
    assert "extra state 2" in msg
    p.write_text("\n".join(lines[:2] + ["5,1.0,6.0"]) + "\n")
    msg = _err(exp_dir)
    assert "line 3" in msg and "expected state 1" in msg
    p.write_text("state,time,iop\n0,0,5\n")
    assert "line 1" in _err(exp_dir)
    p.write_text("\n".join(lines[:2] + ["1,abc,6.0", "2,1.0,6.5"]) + "\n")
    assert "line 3" in _err(exp_dir)


def test_unknown_and_ill_typed_keys(exp_dir):
    _edit_toml(exp_dir, "wavelength_nm = 532.0", "wavelength_nm = 532.0\nwavelenght_nm = 1.0")
    msg = _err(exp_dir)
    assert "unknown key 'espi.wavelenght_nm'" in msg
    _edit_toml(exp_dir, "wavelenght_nm = 1.0", "")
    _edit_toml(exp_dir, "wavelength_nm = 532.0", 'wavelength_nm = "green"')
    assert "espi.wavelength_nm" in _err(exp_dir)
    _edit_toml(exp_dir, 'wavelength_nm = "green"', "wavelength_nm = 532.0")
    _edit_toml(exp_dir, "phase_sign = 1", "phase_sign = 2")
    assert "+1 or -1" in _err(exp_dir)
    _edit_toml(exp_dir, "phase_sign = 2", "")
    assert "missing key 'espi.phase_sign'" in _err(exp_dir)


def test_invalid_toml_syntax(exp_dir):
    (exp_dir / "experiment.toml").write_text("[espi\nwavelength_nm = ")
    assert "invalid TOML" in _err(exp_dir)


def test_too_few_cameras(tmp_path):
    root = make_experiment(tmp_path / "e2", cams=("a", "b"))
    assert "at least 3" in _err(root)


def test_path_outside_experiment(tmp_path, exp_dir):
    outside = tmp_path / "elsewhere"
    shutil.move(exp_dir / "espi" / "cam1", outside)
    os.symlink(outside, exp_dir / "espi" / "cam1")
    assert "outside the experiment folder" in _err(exp_dir)


def test_cli_check_json_and_error_line(exp_dir, tmp_path):
    out = subprocess.run([sys.executable, "-m", "espi3d.cli", "check", str(exp_dir), "--json"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    s = json.loads(out.stdout)
    assert s["n_states"] == S and len(s["cameras"]) == 3 and s["markers"] == ["M1", "M2", "M3", "M4"]
    (exp_dir / "espi" / "cam3" / "00001_2.png").unlink()
    bad = subprocess.run([sys.executable, "-m", "espi3d.cli", "check", str(exp_dir)], capture_output=True, text=True)
    assert bad.returncode == 2
    assert "Traceback" not in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and "00001_2" not in bad.stdout


def test_write_experiment_roundtrip(tmp_path):
    root = make_experiment(tmp_path / "rt")
    exp = load_experiment(root)
    np.testing.assert_allclose(exp.table_angles_deg, [240.0, 120.0, 0.0])
    assert exp.toml["gcp"]["markers_mm"]["M2"] == [4.0, 5.0, 6.0]
