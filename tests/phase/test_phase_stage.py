"""The phase stage: streaming, refresh, resume, schema, experiment/CLI wiring and bad input."""

import json
import math

import cv2
import h5py
import numpy as np
import pytest

from espi3d.errors import StageError
from espi3d.experiment import load_experiment, write_experiment
from espi3d.phase import PhaseConfig, phase_camera, run_phase
from espi3d.phase.synthetic import SpeckleSimulator

STEP = -math.pi / 2
H, W = 96, 120


def _bump(h=H, w=W):
    yy, xx = np.mgrid[:h, :w].astype(np.float32)
    return np.exp(-((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / (2 * (0.3 * w) ** 2))


def _stack(S=16, rate=2.0, seed=1, decorrelation=None, noise=2.0, shape=(H, W)):
    truth = np.stack([s * rate * _bump(*shape) for s in range(S)]).astype(np.float32)
    sim = SpeckleSimulator(shape, seed=seed, noise_grey=noise)
    return truth, sim.stack(truth, decorrelation=decorrelation)


def _errors(path, truth, border=4):
    with h5py.File(path) as f:
        ph = f["phase_rad"][:]
        m = f["mask"][:].astype(bool)
    sl = (slice(None), slice(border, -border), slice(border, -border))
    e = (ph - truth)[sl]
    m = m[sl]
    rms = np.array([np.sqrt(np.mean(e[s][m[s]] ** 2)) for s in range(len(truth))])
    worst = np.array([np.max(np.abs(e[s][m[s]])) for s in range(len(truth))])
    return rms, worst, m


def test_classic_stream_follows_many_fringes_at_the_noise_floor(tmp_path):
    truth, frames = _stack(S=16, rate=2.5)  # 37 rad = 6 fringes at the peak, 2.5 rad per state
    # 6 fringes over 120 px: a 5-px window resolves them (the default 7 drops the densest part,
    # see test_dense_fringes_beyond_the_window_are_dropped_not_wrapped)
    p = phase_camera(frames, tmp_path / "cam1.h5", PhaseConfig(chunk_states=3, window=5), camera="cam1",
                     phase_step_rad=STEP, phase_sign=-1, wavelength_nm=532.0)
    rms, worst, m = _errors(p, truth)
    with h5py.File(p) as f:
        assert f.attrs["complete"] == 1 and f.attrs["camera"] == "cam1" and f.attrs["phase_sign"] == -1
        assert f.attrs["wavelength_nm"] == 532.0
        assert json.loads(f.attrs["config_json"])["window"] == 5
        assert f["phase_rad"].shape == (16, H, W) and f["phase_rad"].dtype == np.float32
        assert f["mask"].dtype == np.uint8 and f["modulation"].shape == (H, W)
        assert f["mean_intensity"].dtype == np.float32 and f["refresh_states"].dtype == np.int32
        noise = f["noise_rad"][:]
        ph0 = f["phase_rad"][0]
        assert np.all(ph0[f["mask"][0] == 1] == 0)  # state 0 is the reference
        assert f["refresh_states"].shape == (0,)  # no decorrelation, no refresh
    assert m.mean() > 0.95
    assert np.all(worst < np.pi)  # no 2-pi error on any valid pixel
    # The floor: camera noise 2 DN on B ~ 60 DN speckles, averaged over a 5x5 window, plus the
    # speckle-weighting error of the phase slope (grows with the fringe density).
    assert np.all(rms[1:] < 0.1), rms
    # the recorded noise estimate follows the true error (within a factor 1.5)
    assert np.all((noise[1:] > rms[1:] / 1.5) & (noise[1:] < rms[1:] * 1.5)), (noise, rms)


def test_dense_fringes_beyond_the_window_are_dropped_not_wrapped(tmp_path):
    # the default window on fringes denser than it resolves: the coherence test drops those
    # pixels for good instead of letting a slipped 2 pi through
    truth, frames = _stack(S=16, rate=2.5)
    p = phase_camera(frames, tmp_path / "c.h5", PhaseConfig(), camera="c", phase_step_rad=STEP)
    rms, worst, m = _errors(p, truth)
    assert PhaseConfig().window > 5
    assert m[-1].mean() < 0.9  # the steep flanks of the bump are lost at the end
    assert m[-1].mean() > 0.3
    assert np.all(worst < np.pi)  # and what is kept is right
    # the window's bias on the fringe curvature grows with the density: 0.10 rad at the end
    assert np.all(rms[1:] < 0.12), rms


def test_reference_refresh_on_decorrelation_keeps_unwrapping(tmp_path):
    S = 24
    rho = np.ones(S)
    rho[4:] = 0.95  # the speckle renews by 5 % per state from state 4 on
    truth, frames = _stack(S=S, rate=1.5, decorrelation=rho, seed=2)
    p_ref = phase_camera(frames, tmp_path / "a.h5", PhaseConfig(), camera="c", phase_step_rad=STEP)
    p_no = phase_camera(frames, tmp_path / "b.h5", PhaseConfig(refresh_correlation=0), camera="c", phase_step_rad=STEP)
    rms_ref, worst_ref, _ = _errors(p_ref, truth)
    rms_no, _, _ = _errors(p_no, truth)
    with h5py.File(p_no) as f:
        lost_no = f["lost_fraction"][:]
    with h5py.File(p_ref) as f:
        lost_ref = f["lost_fraction"][:]
        refresh = f["refresh_states"][:]
        refstate = f["reference_state"][:]
        corr = f["correlation"][:]
        noise = f["noise_rad"][:]
    assert len(refresh) >= 2
    assert refstate[-1] == refresh[-1] and refstate[0] == 0
    assert corr[1] > 0.95 and corr[6] < corr[1]  # the speckle correlation falls with decorrelation
    # Against the old reference the decorrelated pixels lose their fringe coherence and are
    # dropped (most of the map by the end); chaining keeps them, and is more accurate.
    assert lost_no[-1] > 0.3 and lost_ref[-1] < 0.1, (lost_no[-1], lost_ref[-1])
    assert rms_ref[-1] < rms_no[-1], (rms_ref[-1], rms_no[-1])
    assert np.all(worst_ref < np.pi)  # no 2-pi slips after the refreshes
    # the noise estimate includes the error frozen in at each refresh
    assert 0.67 < noise[-1] / rms_ref[-1] < 1.5


def _interrupted(tmp_path, S, seed, after, shape=(H, W)):
    """A whole run of camera ``c`` and one stopped once ``after`` of it was done: (frames,
    config, the whole run's file, the stopped run's output path)."""
    truth, frames = _stack(S=S, seed=seed, shape=shape)
    cfg = PhaseConfig(chunk_states=2, checkpoint_states=4)
    full = phase_camera(frames, tmp_path / "full" / "c.h5", cfg, camera="c", phase_step_rad=STEP)
    out = tmp_path / "res" / "c.h5"

    class Stop(Exception):
        pass

    def stop_after(frac, msg):
        if frac > after:
            raise Stop

    with pytest.raises(Stop):
        phase_camera(frames, out, cfg, camera="c", phase_step_rad=STEP, progress=stop_after)
    return frames, cfg, full, out


# 96 x 120 maps are written by plain pwrite, 64 x 128 ones (32 KiB) by direct I/O (mapstore)
@pytest.mark.parametrize("shape", [(H, W), (64, 128)])
def test_interrupted_run_resumes_to_the_same_result(tmp_path, shape):
    frames, cfg, full, out = _interrupted(tmp_path, 14, 3, 0.6, shape)
    assert not out.exists()  # never a half file under the final name
    assert (out.parent / ".c.h5.part").exists() and (out.parent / ".c.resume.npz").exists()
    seen = []
    phase_camera(frames, out, cfg, camera="c", phase_step_rad=STEP, progress=lambda f, m: seen.append(f))
    assert seen[0] > 0.5  # resumed, not redone from the start
    assert not (out.parent / ".c.resume.npz").exists()
    with h5py.File(full) as a, h5py.File(out) as b:
        for k in ("phase_rad", "mask", "noise_rad", "correlation", "refresh_states"):
            np.testing.assert_array_equal(a[k][:], b[k][:], err_msg=k)


def test_sliding_mode_gives_one_map_per_frame(tmp_path):
    """Continuous deformation: the phase grows during the four frames of each state."""
    S, N = 6, 4
    rate = 0.4  # rad per frame at the bump peak (1.6 rad per state)
    bump = _bump()
    sim = SpeckleSimulator((H, W), seed=4, noise_grey=2.0)
    frames = np.empty((S, N, H, W), np.uint8)
    for s in range(S):
        t = s * N + np.arange(N)
        frames[s] = sim.frames(np.zeros((H, W)), phase_offsets=None) if False else 0
        for h in range(N):
            frames[s, h] = sim.frames(rate * t[h] * bump)[h]
    p = phase_camera(frames, tmp_path / "s.h5", PhaseConfig(mode="sliding"), camera="c", phase_step_rad=STEP,
                     time_s=np.arange(S) * N / 90.0, frame_rate_hz=90.0)
    with h5py.File(p) as f:
        ph = f["phase_rad"][:]
        m = f["mask"][:].astype(bool)
        assert f.attrs["mode"] == "sliding"
        assert ph.shape[0] == S * N - N + 1
        np.testing.assert_array_equal(f["frame_index"][:], np.arange(S * N - N + 1))
        np.testing.assert_allclose(f["time_s"][1] - f["time_s"][0], 1 / 90.0)
    # Map j covers frames j..j+3; its phase change is that of the window centre (j + 1.5
    # frames) against the first window's centre (1.5): rate * j at the peak.
    truth = np.stack([rate * j * bump for j in range(ph.shape[0])])
    e = (ph - truth)[:, 4:-4, 4:-4]
    mm = m[:, 4:-4, 4:-4]
    rms = np.array([np.sqrt(np.mean(e[j][mm[j]] ** 2)) for j in range(len(e))])
    # The four-step formula under a phase drift of delta per frame errs by ~delta/2 * sin(2 phi)
    # (here delta <= 0.4 rad): an RMS of ~0.1-0.15 rad, not a 2-pi slip.
    assert np.all(np.abs(e[mm]) < np.pi)
    assert rms.max() < 0.2, rms


def test_spatial_unwrapping_option_for_few_states(tmp_path):
    truth, frames = _stack(S=2, rate=20.0, seed=5)  # one loaded state, 3 fringes: temporal cannot follow
    p = phase_camera(frames, tmp_path / "q.h5", PhaseConfig(unwrap="quality"), camera="c", phase_step_rad=STEP)
    with h5py.File(p) as f:
        ph = f["phase_rad"][1]
        m = f["mask"][1].astype(bool)
    d = (ph - truth[1])[m]
    d -= np.median(d)  # spatial unwrapping knows the phase up to one 2-pi multiple
    assert np.mean(np.abs(d) < np.pi) > 0.999


# --------------------------------------------------------------------------- bad input


def test_dark_reference_and_no_modulation_are_clear_errors(tmp_path):
    frames = np.zeros((3, 4, 32, 32), np.uint8)
    with pytest.raises(StageError, match="dark"):
        phase_camera(frames, tmp_path / "d.h5", camera="c", phase_step_rad=STEP)
    frames[:] = 255
    with pytest.raises(StageError, match="saturated"):
        phase_camera(frames, tmp_path / "s.h5", camera="c", phase_step_rad=STEP)
    frames[:] = 90  # light but no fringes at all
    with pytest.raises(StageError, match="no fringe modulation"):
        phase_camera(frames, tmp_path / "m.h5", camera="c", phase_step_rad=STEP)


def test_dark_state_is_recorded_as_lost_pixels(tmp_path):
    truth, frames = _stack(S=6, seed=6, rate=1.2)  # 2.4 rad across the lost state: still < pi
    frames[3] = 0  # the laser went off for one state
    p = phase_camera(frames, tmp_path / "c.h5", camera="c", phase_step_rad=STEP)
    with h5py.File(p) as f:
        lost = f["lost_fraction"][:]
        warnings = json.loads(f.attrs["warnings"])
        m = f["mask"][:]
        ph = f["phase_rad"][:]
    assert lost[3] == 1.0 and lost[2] < 0.05
    assert any("map 3" in w and "100%" in w for w in warnings)
    # the pixels come back after the dark state, unwrapped against their last valid value
    ok = m[5].astype(bool)
    assert ok.mean() > 0.9 and np.max(np.abs(ph[5][ok] - truth[5][ok])) < np.pi


class _BadStack:
    shape = (3, 4, 32, 32)
    dtype = np.uint8

    def read_range(self, s0, s1):
        return np.full((s1 - s0, 3, 32, 32), 80, np.uint8)  # one step missing


def test_wrong_frame_count_is_a_clear_error(tmp_path):
    with pytest.raises(StageError, match="expected"):
        phase_camera(_BadStack(), tmp_path / "c.h5", camera="c", phase_step_rad=STEP)


def test_config_rejects_unknown_choices():
    with pytest.raises(ValueError, match="mode"):
        PhaseConfig(mode="fast")
    with pytest.raises(ValueError, match="odd"):
        PhaseConfig(window=4)


# --------------------------------------------------------------------------- experiment + CLI


def _experiment(root, cams=("cam1", "cam2", "cam3"), S=5):
    spec = {
        "espi": {"wavelength_nm": 532.0, "phase_steps": 4, "phase_step_rad": STEP, "phase_sign": 1,
                 "frame_rate_hz": 90.0},
        "illumination": {"direction": [0.0, 0.0, -1.0]},
        "cameras": [{"name": c, "pixel_size_um": 4.8, "width_px": 64, "height_px": 48} for c in cams],
        "gcp": {"markers_mm": {"M1": [1.0, 2.0, 3.0], "M2": [4.0, 5.0, 6.0], "M3": [0, 0, 0], "M4": [1, 1, 1]}},
        "pressure": {"time_s": np.arange(S) * 4 / 90.0, "iop_mmhg": 5 + np.arange(S) * 0.5},
    }
    write_experiment(root, spec)
    rng = np.random.default_rng(0)
    for k, c in enumerate(cams):
        (root / "multiview" / c).mkdir(parents=True)
        for j in range(3):
            cv2.imwrite(str(root / "multiview" / c / f"{j:04d}.png"), rng.integers(0, 255, (48, 64), dtype=np.uint8))
        _, frames = _stack(S=S, seed=10 + k, shape=(48, 64))
        (root / "espi").mkdir(exist_ok=True)
        with h5py.File(root / "espi" / f"{c}.h5", "w") as f:
            f["frames"] = frames
    return root


def test_run_phase_skips_finished_cameras_and_cli_runs(tmp_path):
    from espi3d.cli import main

    root = _experiment(tmp_path / "exp")
    exp = load_experiment(root)
    paths = run_phase(exp, exp.results_dir, PhaseConfig(chunk_states=2))
    assert set(paths) == {"cam1", "cam2", "cam3"}
    for c, p in paths.items():
        assert p == root / "results" / "phase" / f"{c}.h5"
        with h5py.File(p) as f:
            assert f.attrs["complete"] == 1 and f["phase_rad"].shape == (5, 48, 64)
    mtime = {c: p.stat().st_mtime_ns for c, p in paths.items()}
    paths[("cam2")].unlink()
    run_phase(exp, exp.results_dir, PhaseConfig(chunk_states=2))
    assert paths["cam1"].stat().st_mtime_ns == mtime["cam1"]  # finished: skipped
    assert paths["cam2"].exists()
    run_phase(exp, exp.results_dir, PhaseConfig(workers=2, chunk_states=5))  # same results: still skipped
    assert paths["cam3"].stat().st_mtime_ns == mtime["cam3"]
    # a file written before an option existed (its config lacks the key) is redone, not
    # taken as made with today's default of that option
    with h5py.File(paths["cam3"], "r+") as f:
        cfg = json.loads(f.attrs["config_json"])
        del cfg["window_choice"]
        f.attrs["config_json"] = json.dumps(cfg)
    mtime["cam3"] = paths["cam3"].stat().st_mtime_ns
    run_phase(exp, exp.results_dir, PhaseConfig(chunk_states=2))
    assert paths["cam3"].stat().st_mtime_ns != mtime["cam3"]
    assert paths["cam1"].stat().st_mtime_ns == mtime["cam1"]
    # the CLI, with another configuration, in two processes
    assert main(["phase", str(root), "--out", str(tmp_path / "r2"), "--window", "3", "--workers", "2",
                 "--window-choice", "0", "--no-spin"]) == 0
    with h5py.File(tmp_path / "r2" / "phase" / "cam3.h5") as f:
        cfg = json.loads(f.attrs["config_json"])
        assert cfg["window"] == 3 and cfg["window_choice"] == 0 and cfg["spin"] is False


@pytest.mark.parametrize("mode", ["classic", "sliding"])
def test_mapped_hdf5_stack_gives_the_same_maps_as_arrays(tmp_path, mode):
    root = _experiment(tmp_path / "exp", cams=("cam1", "cam2", "cam3"), S=5)
    exp = load_experiment(root)
    cfg = PhaseConfig(mode=mode, chunk_states=2)
    with exp.espi_stack("cam2") as st:
        frames = st.read_range(0, 5)
        a = phase_camera(st, tmp_path / "a.h5", cfg, camera="cam2", phase_step_rad=STEP)  # memory-mapped
    b = phase_camera(frames, tmp_path / "b.h5", cfg, camera="cam2", phase_step_rad=STEP)  # in-memory array
    with h5py.File(a) as fa, h5py.File(b) as fb:
        np.testing.assert_array_equal(fa["phase_rad"][:], fb["phase_rad"][:])
        np.testing.assert_array_equal(fa["mask"][:], fb["mask"][:])


def test_partial_file_with_chunked_maps_is_begun_again(tmp_path):
    # A partial file from a version that chunked the maps cannot take the direct writer: the
    # run starts over (and gives the same result as a fresh one) instead of resuming into it.
    frames, cfg, full, out = _interrupted(tmp_path, 10, 4, 0.5)
    part = out.parent / ".c.h5.part"
    with h5py.File(part, "r+") as f:  # what the older version left: chunked map datasets
        for name in ("phase_rad", "mask"):
            data = f[name][:]
            del f[name]
            f.create_dataset(name, data=data, chunks=(1,) + data.shape[1:])
    seen = []
    phase_camera(frames, out, cfg, camera="c", phase_step_rad=STEP, progress=lambda f, m: seen.append(f))
    assert seen[0] < 0.5  # begun again
    with h5py.File(full) as a, h5py.File(out) as b:
        assert b["phase_rad"].chunks is None
        for k in ("phase_rad", "mask", "noise_rad"):
            np.testing.assert_array_equal(a[k][:], b[k][:], err_msg=k)


def test_window_choice_and_spin_follow_a_sharp_ridge(tmp_path):
    # A ring ridge 4 px wide (std) on the bump, like the limbal ring of the rig's cornea: the
    # 7 px box flattens it (bias up to half a radian at the crest); the window choice takes the
    # smaller boxes there, the spin window (the default) a window along the ring; both leave
    # the smooth part alone.
    S = 10
    yy, xx = np.mgrid[:H, :W].astype(np.float32)
    d = np.hypot(xx - W / 2, yy - H / 2) - 30.0
    field = 1.0 * _bump() + 0.4 * np.exp(-((d / (4 * math.sqrt(2))) ** 2))
    truth = np.stack([s * field for s in range(S)]).astype(np.float32)
    frames = SpeckleSimulator((H, W), seed=4, noise_grey=2.0).stack(truth)
    kw = dict(camera="c", phase_step_rad=STEP)
    configs = {"box": PhaseConfig(spin=False, window_choice=0), "choice": PhaseConfig(spin=False),
               "spin": PhaseConfig()}
    ridge = (np.abs(d) < 8)[4:-4, 4:-4]
    flat = (np.abs(d) > 16)[4:-4, 4:-4]
    out = {}
    for name, cfg in configs.items():
        p = phase_camera(frames, tmp_path / f"{name}.h5", cfg, **kw)
        with h5py.File(p) as f:
            ph = f["phase_rad"][-1]
            noise = f["noise_rad"][-1]
        e = (ph - truth[-1])[4:-4, 4:-4]
        ok = np.isfinite(e)
        assert np.all(np.abs(e[ok]) < np.pi)
        assert ok[ridge].mean() > 0.7  # most of the ridge is kept (the coherence test drops its steepest flanks)
        out[name] = dict(ridge=np.sqrt(np.mean(e[ok & ridge] ** 2)), flat=np.sqrt(np.mean(e[ok & flat] ** 2)),
                         noise=noise)
    assert out["choice"]["ridge"] < 0.6 * out["box"]["ridge"], out  # measured 0.094 against 0.215 rad (spin 0.092)
    assert out["spin"]["ridge"] < 0.6 * out["box"]["ridge"], out
    for name in ("choice", "spin"):
        assert out[name]["flat"] < 1.15 * out["box"]["flat"], out  # 0.0186 with the box
        # the recorded noise (here raised by the ridge's dense fringes, with or without the
        # choice) counts the pixels that took another window with that window's noise
        assert out[name]["noise"] < 1.3 * out["box"]["noise"], out  # 0.100 box, 0.095 choice, 0.120 spin
