"""Temporal and spatial unwrapping on wrapped synthetic phases with noise and masks."""

import numpy as np
import pytest

from espi3d.phase import phase_quality, residues, unwrap_spatial, unwrap_temporal, wrap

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


def _reference_quality_guided(wrapped, quality, valid):
    """Plain quality-guided flood fill: one last-in-first-out list per quality bin (1024 bins),
    the best non-empty bin found by a linear scan, neighbours right, left, down, up; each
    region of ``valid`` (scipy's labelling) from its best pixel. Returns the 2-pi multiples."""
    from scipy import ndimage

    h, w = wrapped.shape
    n_bins = 1024
    bins = np.minimum((quality * np.float32(n_bins - 1)).astype(np.int64), n_bins - 1)
    inv, half = np.float32(1 / TWO_PI), np.float32(0.5)

    def turns(a, b):  # round((a - b) / 2 pi) as float32 arithmetic gives it
        return int(np.floor((np.float32(a) - np.float32(b)) * inv + half))

    unset = np.iinfo(np.int64).min
    k = np.full((h, w), unset)
    labels, n = ndimage.label(valid)
    for lab in range(1, n + 1):
        idx = np.flatnonzero(labels.ravel() == lab)
        seed = divmod(int(idx[np.argmax(quality.ravel()[idx])]), w)
        k[seed] = 0
        lists = [[] for _ in range(n_bins)]
        top, cur = -1, seed
        while True:
            i, j = cur
            for m in ((i, j + 1), (i, j - 1), (i + 1, j), (i - 1, j)):
                if 0 <= m[0] < h and 0 <= m[1] < w and valid[m] and k[m] == unset:
                    # an edge's count is taken from its left/upper end, so that it is the same both ways
                    n_turns = turns(wrapped[m], wrapped[cur]) if m > cur else -turns(wrapped[cur], wrapped[m])
                    k[m] = k[cur] - n_turns
                    lists[bins[m]].append(m)
                    top = max(top, bins[m])
            while top >= 0 and not lists[top]:
                top -= 1
            if top < 0:
                break
            cur = lists[top].pop()
    return np.where(valid, k, 0)


def test_quality_guided_follows_the_reference_flood_fill_exactly():
    # residue-rich (noise 1 rad) and cut into regions: every bucket-queue path is taken
    truth, wrapped, mask, modulation = _test_map(shape=(48, 64), noise=1.0, seed=3)
    mask[:, 30:32] = False
    mask[5:9, 5:9] = False
    mask[20, :] = False
    u = unwrap_spatial(wrapped, weights=modulation, mask=mask)
    assert np.abs(residues(wrapped, mask)).sum() > 50
    q = phase_quality(wrapped, weights=modulation, mask=mask)
    k = np.where(mask, np.rint((u - wrapped) / TWO_PI), 0)
    np.testing.assert_array_equal(k, _reference_quality_guided(wrapped, q, mask))
    np.testing.assert_array_equal(unwrap_spatial(wrapped, weights=modulation, mask=mask), u)  # bit-identical rerun
    np.testing.assert_allclose((u - wrapped)[mask] / TWO_PI, k[mask], atol=1e-5)  # exactly congruent


def test_phase_outside_pi_is_unwrapped_as_its_wrap():
    truth, wrapped, mask, modulation = _test_map()
    rng = np.random.default_rng(5)
    shifted = (wrapped + TWO_PI * rng.integers(-3, 4, wrapped.shape)).astype(np.float32)
    u = unwrap_spatial(shifted, weights=modulation, mask=mask)
    assert _fraction_correct(u, truth, mask) > 0.999
    k = (u - shifted)[mask] / TWO_PI
    np.testing.assert_allclose(k, np.rint(k), atol=1e-4)  # congruent with the input as given
    u0 = unwrap_spatial(wrapped, weights=modulation, mask=mask)
    np.testing.assert_allclose(u[mask], u0[mask], atol=1e-4)  # rad: float32 rounding of the shifts


def test_wls_kernels_match_their_numpy_forms_bit_for_bit():
    from espi3d.phase.unwrap import _divergence, _wrapped_differences

    rng = np.random.default_rng(2)
    p = rng.uniform(-np.pi, np.pi, (9, 11))
    p[0, :4] = [np.pi, -np.pi, 0.0, -0.0]
    p[1, :3] = [5 * np.pi, -7.5 * np.pi, 3e5]  # not wrapped: the general modulo
    gx, gy = _wrapped_differences(p)
    np.testing.assert_array_equal(gx, wrap(p[:, 1:] - p[:, :-1]))
    np.testing.assert_array_equal(gy, wrap(p[1:, :] - p[:-1, :]))
    fx, fy = rng.normal(size=(9, 10)), rng.normal(size=(8, 11))
    ref = np.zeros((9, 11))
    ref[:, :-1] -= fx
    ref[:, 1:] += fx
    ref[:-1, :] -= fy
    ref[1:, :] += fy
    np.testing.assert_array_equal(_divergence(fx, fy, np.empty((9, 11))), ref)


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
