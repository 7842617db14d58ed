"""Temporal and spatial unwrapping on wrapped synthetic phases with noise and masks."""

import numpy as np
import pytest

from espi3d.phase import residues, unwrap_spatial, unwrap_temporal, wrap

TWO_PI = 2 * np.pi


def _test_map(shape=(240, 300), noise=0.2, seed=0):
    """A smooth phase spanning ~12 fringes, an elliptic object mask with noise outside it."""
    h, w = shape
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:h, :w].astype(np.float64)
    truth = 40 * np.exp(-(((xx - 0.45 * w) / (0.4 * w)) ** 2 + ((yy - 0.55 * h) / (0.4 * h)) ** 2)) + 0.05 * xx
    mask = ((xx - w / 2) / (0.45 * w)) ** 2 + ((yy - h / 2) / (0.45 * h)) ** 2 < 1
    mask[h // 2 - 3:h // 2 + 3, w // 3:w // 2] = False  # a masked slot inside the object
    wrapped = wrap(truth + rng.normal(0, noise, truth.shape))
    wrapped[~mask] = rng.uniform(-np.pi, np.pi, (~mask).sum())  # background: pure noise
    modulation = np.where(mask, 0.5, 0.02)
    return truth, wrapped.astype(np.float32), mask, modulation


def _fraction_correct(u, truth, mask):
    """Fraction of mask pixels whose unwrapped value has the right 2-pi multiple (one offset)."""
    d = (u - truth)[mask]
    k = np.rint((d - np.nanmedian(d)) / TWO_PI)
    return float(np.mean(k == 0))


def test_residues_of_clean_and_noisy_maps():
    truth, wrapped, mask, _ = _test_map(noise=0.0)
    assert np.abs(residues(wrapped, mask)).sum() == 0
    assert np.abs(residues(wrapped)).sum() > 1000  # the noisy background is full of them
    # a vortex (the phase of x + iy) has exactly one residue
    yy, xx = np.mgrid[-10:10, -10:10] + 0.5
    r = residues(np.arctan2(yy, xx))
    assert r.sum() == 1 and np.abs(r).sum() == 1


@pytest.mark.parametrize("method", ["quality", "wls"])
def test_spatial_unwrap_recovers_truth_on_masked_noisy_map(method):
    truth, wrapped, mask, modulation = _test_map()
    u = unwrap_spatial(wrapped, weights=modulation, mask=mask, method=method)
    assert np.isnan(u[~mask]).all()
    assert _fraction_correct(u, truth, mask) > 0.999
    # congruent with the input: only 2-pi multiples are added
    k = (u - wrapped)[mask] / TWO_PI
    np.testing.assert_allclose(k, np.rint(k), atol=1e-4)


def test_masked_noise_does_not_spread_and_regions_unwrap_separately():
    truth, wrapped, mask, modulation = _test_map()
    cut = mask.copy()
    cut[:, 148:152] = False  # split the object into two regions
    u = unwrap_spatial(wrapped, weights=modulation, mask=cut)
    for region in (cut & (np.arange(300) < 148)[None], cut & (np.arange(300) > 152)[None]):
        assert _fraction_correct(u, truth, region) > 0.999


def test_tiny_regions_are_kept_unless_a_minimum_is_asked_for():
    truth, wrapped, mask, _ = _test_map(noise=0.0)
    m = mask.copy()
    m[:4, :4] = True  # 16 isolated pixels
    m[4:8, :8] = False
    m[:8, 4:8] = False
    wrapped[:4, :4] = wrap(truth[:4, :4])
    for method in ("quality", "wls"):
        u = unwrap_spatial(wrapped, mask=m, method=method)  # default: every region is unwrapped
        assert np.isfinite(u[:4, :4]).all()
        assert _fraction_correct(u, truth, np.pad(np.ones((4, 4), bool), ((0, 236), (0, 296)))) == 1.0
    u = unwrap_spatial(wrapped, mask=m, min_region_px=64)
    assert np.isnan(u[:4, :4]).all()


def _real_residue_rich_maps(factor=48.0, crop=(slice(300, 556), slice(600, 856))):
    """Real shearography phase maps made residue-rich, with their exact unwrapped phase.

    The maps of ../shared/data/real/shearography_wrapped with no residue unwrap exactly (every
    path gives the same result); that phase times ``factor`` is the truth and its wrap the
    input: the sensor's real noise and fringe shapes, steepened until the map is full of
    residues (640-2,250 in a 256 x 256 crop at 48x), as the re-wrapped InSAR maps of issue 17.
    """
    import glob
    from pathlib import Path

    import cv2
    from skimage.restoration import unwrap_phase

    folder = Path(__file__).resolve().parents[2] / ".." / "shared" / "data" / "real" / "shearography_wrapped"
    out = []
    for f in sorted(glob.glob(str(folder / "sample_*nostripes*.png"))):
        p = cv2.imread(f, cv2.IMREAD_GRAYSCALE).astype(np.float64) / 255 * TWO_PI - np.pi
        if np.abs(residues(p)).sum() == 0:
            truth = unwrap_phase(p[crop]) * factor
            out.append((Path(f).name, truth, wrap(truth).astype(np.float32)))
    if not out:
        pytest.skip("shearography maps not found under ../shared/data/real")
    return out


def test_real_residue_rich_maps_every_method_at_least_as_correct_as_skimage():
    from skimage.restoration import unwrap_phase

    for name, truth, wrapped in _real_residue_rich_maps():
        assert np.abs(residues(wrapped)).sum() > 200, name  # residue-rich indeed
        ok = np.ones(truth.shape, bool)
        ref = _fraction_correct(unwrap_phase(wrapped), truth, ok)
        for method in ("quality", "wls"):
            # measured: skimage 0.958 / 0.9955 / 0.992, quality and wls 0.965 / 0.9956 / 0.993
            assert _fraction_correct(unwrap_spatial(wrapped, method=method), truth, ok) >= ref, (name, method)


def test_spatial_unwrap_rejects_bad_arguments():
    with pytest.raises(ValueError, match="not one of"):
        unwrap_spatial(np.zeros((4, 4)), method="branch-cut")
    with pytest.raises(ValueError, match="2-D"):
        unwrap_spatial(np.zeros((2, 4, 4)))


def test_temporal_unwrap_follows_many_cycles_and_skips_invalid_samples():
    rng = np.random.default_rng(1)
    s_n, h, w = 40, 16, 20
    rate = rng.uniform(-2.5, 2.5, (h, w))  # rad per state, below pi
    truth = rate[None] * np.arange(s_n)[:, None, None]
    wrapped = wrap(truth + rng.normal(0, 0.05, truth.shape))
    mask = np.ones(truth.shape, bool)
    mask[10, 3, 3] = False  # one lost sample: the next step spans 2 x rate < 2 pi ... only if < pi
    rate[3, 3] = 1.0
    truth[:, 3, 3] = 1.0 * np.arange(s_n)
    wrapped[:, 3, 3] = wrap(truth[:, 3, 3])
    u = unwrap_temporal(wrapped, mask=mask)
    assert np.isnan(u[10, 3, 3])
    ok = mask
    assert np.max(np.abs(u[ok] - truth[ok])) < 0.3  # rad: 6 sigma of the added noise
