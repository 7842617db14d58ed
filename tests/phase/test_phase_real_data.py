"""Real third-party fringe data (../shared/data/real): measurable properties of retrieval,
modulation masks, filtering and unwrapping (there is no ground truth, see the README there)."""

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from espi3d.phase import filter_phase, filter_phasor, residues, retrieve, unwrap_spatial, wrap

REAL = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "real"
pytestmark = pytest.mark.skipif(not REAL.is_dir(), reason="real data not found at <repo>/../shared/data/real")


def _grey(path):
    from PIL import Image

    return np.asarray(Image.open(path).convert("L"))


def _clean_jumps(u, res, dist=10):
    """Neighbour pairs with |du| > pi among the pixels farther than ``dist`` from any residue."""
    near = cv2.dilate((res != 0).astype(np.uint8), np.ones((2 * dist + 1,) * 2, np.uint8))
    clean = (np.pad(near, ((0, 1), (0, 1))) == 0) & np.isfinite(u)
    jx = (np.abs(np.diff(u, axis=1)) > np.pi) & clean[:, 1:] & clean[:, :-1]
    jy = (np.abs(np.diff(u, axis=0)) > np.pi) & clean[1:, :] & clean[:-1, :]
    return int(jx.sum() + jy.sum())


def _lens():
    # shifts 0/90/180/270 deg: frame h at +(h - 1) pi/2
    frames = np.stack([_grey(REAL / "fpp_lens_4step" / f"lens_crop_{a:03d}.jpg") for a in (0, 90, 180, 270)])
    return retrieve(frames, math.pi / 2)


def _hologram():
    # the book's phi = atan((I4 - I2) / (I1 - I3)) with I4 = cell21 ... I1 = cell24: steps of +pi/2
    cells = [_grey(REAL / "holography_textbook" / f"cell2{k}.bmp") for k in (1, 2, 3, 4)]
    frames = np.stack(cells[::-1])
    return frames, retrieve(frames, math.pi / 2)


def test_lens_modulation_mask_holds_the_clean_phase():
    r = _lens()
    mask = r.modulation >= 0.3
    res = np.abs(residues(r.phase_rad))
    inside = mask[:-1, :-1]
    # The fringes cover the lens and the wall behind it; the dark rim of the lens has none.
    assert 0.85 < mask.mean() < 0.98
    # residues (noise) live where the modulation is low: 50x denser outside the mask
    assert res[~inside].mean() > 50 * res[inside].mean()
    # filtering the phasor lowers the residue count
    f = filter_phase(r.phase_rad, weights=r.amplitude, window=5)
    assert np.abs(residues(f)).sum() < 0.8 * res.sum()


@pytest.mark.parametrize("method", ["quality", "wls"])
def test_lens_unwrapping_has_no_jump_where_fringes_are_clean(method):
    r = _lens()
    mask = r.modulation >= 0.3
    u = unwrap_spatial(r.phase_rad, weights=r.modulation, mask=mask, method=method)
    assert np.isfinite(u[mask]).mean() > 0.999
    assert _clean_jumps(u, residues(r.phase_rad, mask)) == 0
    k = (u - r.phase_rad)[mask] / (2 * np.pi)
    np.testing.assert_allclose(k, np.rint(k), atol=1e-3)  # congruent with the retrieved phase


def test_hologram_four_step_sign_and_modulation():
    frames, r = _hologram()
    i1, i2, i3, i4 = frames.astype(np.float64)
    book = np.arctan2(i4 - i2, i1 - i3)
    assert np.max(np.abs(wrap(r.phase_rad - book))) < 1e-4  # rad: the book's formula exactly
    mask = r.modulation >= 0.2
    res = np.abs(residues(r.phase_rad))
    assert mask.mean() > 0.8
    assert res[~mask[:-1, :-1]].mean() > 30 * res[mask[:-1, :-1]].mean()  # dust spots: no fringes


def test_hologram_wff_removes_residues_of_dense_fringes():
    _, r = _hologram()
    raw = np.abs(residues(r.phase_rad)).sum()
    fr, fi = filter_phasor(r.phasor_re, r.phasor_im, method="wff", window=32)
    wff = np.abs(residues(np.arctan2(fi, fr))).sum()
    # The fringes approach 2-3 px per period on the right: a 5x5 box smears them (more
    # residues, not fewer); windowed Fourier filtering follows the local frequency.
    box = np.abs(residues(filter_phase(r.phase_rad, weights=r.amplitude, window=5))).sum()
    assert wff < raw / 4, (raw, wff)
    assert box > raw


def test_hologram_unwrapping_is_exact_in_the_residue_free_ring_region():
    _, r = _hologram()
    sub = r.phase_rad[:, :300]  # the rings around their centre: no residue at all
    assert np.abs(residues(sub)).sum() == 0
    u = unwrap_spatial(sub, weights=r.modulation[:, :300])
    assert np.isfinite(u).all()
    assert np.abs(residues(wrap(u))).sum() == 0
    assert _clean_jumps(u, residues(sub), dist=0) == 0


@pytest.mark.parametrize("name", ["sample_stripes1", "sample_fault_stripes2"])
def test_shearography_filtering_and_unwrapping(name):
    g = _grey(REAL / "shearography_wrapped" / f"{name}.png").astype(np.float32)
    wrapped = g / 255.0 * 2 * np.pi - np.pi  # grey 0..255 = -pi..pi
    raw = np.abs(residues(wrapped)).sum()
    f = filter_phase(wrapped, window=7, passes=3)
    filt = np.abs(residues(f)).sum()
    assert raw > 0 and filt < 0.8 * raw, (raw, filt)
    u = unwrap_spatial(f)
    res = residues(f)
    # Residue-free 128x128 tiles unwrap without a single jump.
    h, w = f.shape
    tiles = 0
    for r0 in range(0, h - 128, 128):
        for c0 in range(0, w - 128, 128):
            if np.any(res[r0:r0 + 128, c0:c0 + 128]):
                continue
            tile = unwrap_spatial(f[r0:r0 + 128, c0:c0 + 128])
            assert _clean_jumps(tile, res[r0:r0 + 127, c0:c0 + 127], dist=0) == 0
            tiles += 1
    assert tiles >= 20
    # On the whole map the discontinuities that the residues force stay rare.
    pairs = 2 * h * w
    assert _clean_jumps(u, res) < 1e-4 * pairs
