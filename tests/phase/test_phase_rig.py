"""The phase stage on the virtual rig against the truth phase (documented truth/ files only,
``phase_rig_truth.truth_phase``), evaluated on pixels whose 3x3 neighbourhood has a truth
value (one truth sample at a displacement step, e.g. the optic-nerve-head rim, is ambiguous).

Figures (5x5 box, 2 DN frame noise, speckle 2.5 px, decorrelation 0.5 per um, per camera):

- small rig (``--small``: 320x256, 12 states, 7.5-8 rad peak): RMS 0.018 rad at state 1,
  0.06 rad at the last state (fringes down to 4-5 px per period near the limb, 45 % of the
  speckle renewed); worst pixel < 2 rad.
- full-size rig (1280x1024, 24 states, 20 rad peak, one reference refresh): RMS 0.014 rad at
  state 1, 0.057 rad at state 21; worst pixel < 0.9 rad, so no 2-pi error (slow test).
"""

import h5py
import numpy as np
import pytest
from scipy import ndimage

from espi3d.cli import main
from espi3d.experiment import load_experiment
from espi3d.phase import PhaseConfig, run_phase
from phase_rig_truth import truth_phase


def _simulate(root, *extra):
    assert main(["simulate", "--specimen", "sclera", "--out", str(root), *extra]) == 0
    exp = load_experiment(root)
    return exp, run_phase(exp, exp.results_dir, PhaseConfig())


def _check(exp, paths, cameras, rms_first, rms_max):
    for cam in cameras:
        tp = truth_phase(exp, cam)
        with h5py.File(paths[cam]) as f:
            ph = f["phase_rad"][:]
            m = f["mask"][:].astype(bool)
            noise = f["noise_rad"][:]
            assert f.attrs["phase_sign"] == exp.phase_sign and f.attrs["wavelength_nm"] == exp.wavelength_nm
        seen = np.isfinite(tp[0])
        inner = ndimage.binary_erosion(seen, np.ones((3, 3)))
        # The modulation mask is the specimen: what the camera sees of it, no background.
        assert (m[1] & ~seen).sum() < 0.05 * m[1].sum(), cam  # (truth gaps: holes, grazing edges)
        assert (m[1] & inner).sum() > 0.95 * inner.sum(), cam
        rms = []
        for s in range(1, len(ph)):
            e = (ph[s] - tp[s])[m[s] & inner]
            assert np.max(np.abs(e)) < np.pi, (cam, s)  # no 2-pi error on any valid pixel
            rms.append(np.sqrt(np.mean(e**2)))
        rms = np.array(rms)
        assert rms[0] < rms_first and rms.max() < rms_max, (cam, rms)
        # the recorded noise is the right order (it cannot see errors correlated over more
        # than the window, e.g. the bias of steep fringes)
        assert np.all(noise[1:] > rms / 3) and np.all(noise[1:] < rms * 1.5), (cam, noise, rms)


def test_small_rig_phase_matches_truth_without_2pi_errors(tmp_path):
    exp, paths = _simulate(tmp_path / "sclera", "--small")
    _check(exp, paths, ("cam1", "cam3"), rms_first=0.03, rms_max=0.1)


@pytest.mark.slow
def test_full_size_rig_phase_matches_truth_through_refreshes(tmp_path):
    exp, paths = _simulate(tmp_path / "sclera", "--states", "24", "--positions", "3")
    with h5py.File(paths["cam1"]) as f:
        corr = f["correlation"][:]
    assert corr[1] > 0.98 and corr[-2] < 0.92  # the speckle decorrelates as it deforms
    _check(exp, paths, exp.camera_names, rms_first=0.02, rms_max=0.08)
    # a stricter refresh threshold: refreshes, and still no 2-pi error after them
    strict = run_phase(exp, tmp_path / "strict", PhaseConfig(refresh_correlation=0.97))
    with h5py.File(strict["cam2"]) as f:
        assert len(f["refresh_states"]) >= 1
    _check(exp, strict, ("cam2",), rms_first=0.02, rms_max=0.1)
