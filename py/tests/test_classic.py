"""asternav.classic against OpenCV, NumPy, hand-drawn blobs and scenes built from bank images."""

from __future__ import annotations

import itertools
import math

import cv2
import numpy as np
import pytest

from asternav import classic, optics

RNG_SEED = 5


def opencv_blur(image: np.ndarray, sigma: float) -> np.ndarray:
    """The reference: OpenCV with the same ksize (2 ceil(3 sigma) + 1) and border."""
    ksize = 2 * math.ceil(3 * sigma) + 1
    return cv2.GaussianBlur(
        image, (ksize, ksize), sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT_101
    )


def disc(diameter_px: float, size: int = 96) -> np.ndarray:
    """A uniform disc of unit total energy, supersampled 8x at the image centre."""
    fine = 8
    coords = (np.arange(size * fine) + 0.5) / fine - size / 2
    inside = (coords[:, None] ** 2 + coords[None, :] ** 2) <= (diameter_px / 2) ** 2
    image = inside.reshape(size, fine, size, fine).mean(axis=(1, 3)).astype(np.float32)
    return image / image.sum()


def tiled_scene(bank: optics.Bank, planes: np.ndarray, tile: int = 32) -> np.ndarray:
    """Each tile of the frame copied from the bank image of the plane chosen for it."""
    _, height, width = bank.images.shape
    frame = np.empty((height, width), dtype=np.float32)
    for (ty, tx), plane in np.ndenumerate(planes):
        rows = slice(ty * tile, (ty + 1) * tile)
        cols = slice(tx * tile, (tx + 1) * tile)
        frame[rows, cols] = bank.images[plane, rows, cols]
    return frame


def halves(bank: optics.Bank, near: int, far: int) -> np.ndarray:
    """The near plane's image on the left half, the far plane's on the right."""
    width = bank.images.shape[2]
    frame = bank.images[far].copy()
    frame[:, : width // 2] = bank.images[near, :, : width // 2]
    return frame


@pytest.fixture(scope="module")
def rng() -> np.random.Generator:
    return np.random.default_rng(RNG_SEED)


@pytest.mark.parametrize("sigma", [0.4, 1.0, 2.3, 4.9])
def test_gaussian_blur_matches_opencv(sigma: float, small_bank: optics.Bank, rng) -> None:
    noise = rng.random((61, 83), dtype=np.float32)
    for image in (noise, small_bank.images[0], small_bank.images[2][:50, :37]):
        image = np.ascontiguousarray(image)
        ours = classic.gaussian_blur(image, sigma)
        assert ours.dtype == np.float32
        assert ours.shape == image.shape
        np.testing.assert_allclose(ours, opencv_blur(image, sigma), rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize(("small", "large"), [(0.8, 1.6), (3.06, 4.9), (2.0, 2.1)])
def test_dog_matches_a_numpy_dog_of_opencv_blurs(
    small: float, large: float, small_bank: optics.Bank, rng
) -> None:
    for image in (rng.random((70, 90), dtype=np.float32), small_bank.images[1]):
        expected = opencv_blur(image, small) - opencv_blur(image, large)
        # The difference of two values near the image's level: float32 rounding of that
        # level, a few ulp, bounds the error.
        tolerance = 1e-6 * float(image.max())
        np.testing.assert_allclose(classic.dog(image, small, large), expected, atol=tolerance)


def test_results_do_not_depend_on_the_thread_count(small_bank: optics.Bank) -> None:
    image = small_bank.images[1]
    one = classic.dog(image, 2.0, 3.2, threads=1)
    np.testing.assert_array_equal(one, classic.dog(image, 2.0, 3.2, threads=2))
    seg = [classic.segment(image, z_threshold_m=1.0, bank=small_bank, threads=t) for t in (1, 2)]
    np.testing.assert_array_equal(seg[0]["score"], seg[1]["score"])


def test_dog_scales_put_the_half_maximum_at_the_blur_diameter() -> None:
    blur = optics.blur_diameter_px(1.0)
    small, large = classic.dog_scales(1.0)
    # FWHM of a Gaussian = 2 sqrt(2 ln 2) sigma.
    assert 2 * math.sqrt(2 * math.log(2)) * large == pytest.approx(blur, rel=1e-12)
    assert large / small == pytest.approx(1.6, rel=1e-12)


def test_dog_scale_pair_prefers_blobs_up_to_its_blur_diameter() -> None:
    # The share of a blob's light that the DoG tuned to 11 px keeps (its positive part)
    # falls as blobs grow, so blobs smaller than 11 px score above an 11 px blob and
    # larger ones below.
    small, large = classic.dog_scales(1.0)
    blur = optics.blur_diameter_px(1.0)

    def kept(diameter: float) -> float:
        return float(np.maximum(classic.dog(disc(diameter), small, large), 0).sum())

    at_threshold = kept(blur)
    shares = [kept(d) for d in (3.0, 6.0, 9.0, blur, 14.0, 18.0, 23.0)]
    assert all(a > b for a, b in itertools.pairwise(shares)), shares
    assert kept(0.7 * blur) > 1.2 * at_threshold
    assert kept(1.4 * blur) < 0.8 * at_threshold


def test_dog_segment_picks_out_the_near_plane_of_a_bank_scene(small_bank: optics.Bank, rng) -> None:
    # Left: the wall at 0.75 m (7.7 px blur circles); right: 2.5 m (18.5 px). With Z_F
    # between them, the left is foreground, through a dimmer wall and sensor noise.
    width = small_bank.images.shape[2]
    frame = 0.6 * halves(small_bank, 0, 2) + rng.normal(0, 0.002, (288, width))
    result = classic.segment(frame, z_threshold_m=1.5, bank=small_bank)
    foreground = result["foreground"]
    assert foreground.dtype == np.bool_
    assert foreground[:, :150].mean() > 0.97
    assert foreground[:, 234:].mean() < 0.03
    # The segmentation painted with Z_F and the bank's far end.
    assert result["depth"].dtype == np.float32
    assert set(np.unique(result["depth"])) == {np.float32(1.5), np.float32(2.5)}
    assert np.all((result["confidence"] >= 0) & (result["confidence"] <= 1))
    assert result["score"][:, :150].mean() > result["score"][:, 234:].mean()


def test_dog_threshold_is_the_score_of_a_wall_at_z_f(small_bank: optics.Bank) -> None:
    # Z_F = 1.5 m is a bank plane: half of that wall scores above the threshold.
    result = classic.segment(small_bank.images[1], z_threshold_m=1.5, bank=small_bank)
    assert result["foreground"].mean() == pytest.approx(0.5, abs=0.01)


def test_segment_without_a_bank_uses_the_default_bank() -> None:
    default = optics.simulate_bank("coded")
    near, far = (int(np.flatnonzero(default.depths_m == z)[0]) for z in (0.75, 2.0))
    result = classic.segment(halves(default, near, far), z_threshold_m=1.25)
    assert result["foreground"][:, :150].mean() > 0.97
    assert result["foreground"][:, 234:].mean() < 0.03


def test_phase_correlation_recovers_known_shifts(rng) -> None:
    dots = np.zeros((40, 56), dtype=np.float32)
    ys, xs = rng.integers(0, 40, 60), rng.integers(0, 56, 60)
    dots[ys, xs] = rng.uniform(0.5, 1.0, 60)
    for dy, dx in [(0, 0), (5, -3), (-11, 17), (19, -27)]:
        shifted = np.roll(dots, (dy, dx), axis=(0, 1))
        got_dy, got_dx, score = classic.phase_correlate(shifted, dots)
        assert (got_dy, got_dx) == (dy, dx)
        assert score > 0.99
    # A window of a bigger scene against the same window moved, at another brightness.
    scene = optics.simulate_bank("coded", depths_m=[1.0]).images[0]
    reference = scene[100:164, 150:214]
    for dy, dx in [(3, -2), (-6, 5)]:
        moved = 0.4 * scene[100 - dy : 164 - dy, 150 - dx : 214 - dx]
        got_dy, got_dx, score = classic.phase_correlate(moved, reference, max_shift_px=10)
        assert (got_dy, got_dx) == (dy, dx)
        assert score > 0.5


def test_template_matching_recovers_the_plane_of_noisy_bank_crops(
    small_bank: optics.Bank, rng
) -> None:
    planes = rng.integers(0, len(small_bank.depths_m), (9, 12))
    frame = tiled_scene(small_bank, planes)
    frame = 0.5 * frame + rng.normal(0, 0.003, frame.shape).astype(np.float32)
    result = classic.segment(frame, z_threshold_m=1.0, bank=small_bank, method="tm")
    depth = result["depth"][::32, ::32]
    nearest = np.abs(depth[..., None] - small_bank.depths_m[None, None, :]).argmin(axis=2)
    assert (nearest == planes).mean() > 0.97
    np.testing.assert_array_equal(result["foreground"], result["depth"] < 1.0)
    assert "score" not in result


def test_template_matching_interpolates_between_planes(small_bank: optics.Bank) -> None:
    # A wall at 1.1 m, between the 0.75 and 1.5 m planes: nearer the truth than either.
    frame = optics.simulate_bank("coded", depths_m=[1.1]).images[0]
    result = classic.segment(frame, z_threshold_m=1.0, bank=small_bank, method="tm")
    median = float(np.median(result["depth"]))
    assert 0.75 < median < 1.5
    assert abs(median - 1.1) < min(1.1 - 0.75, 1.5 - 1.1)


def test_multiscale_assigns_the_nearest_plane(small_bank: optics.Bank) -> None:
    segmenter = classic.Segmenter(small_bank, z_threshold_m=1.0, method="multiscale")
    for plane, z in enumerate(small_bank.depths_m):
        depth = segmenter(small_bank.images[plane])["depth"]
        assert (depth == np.float32(z)).mean() > 0.8, z


@pytest.mark.parametrize("method", ["dog", "multiscale", "tm"])
def test_known_depths_paint_the_segmentation(method: str, small_bank: optics.Bank) -> None:
    result = classic.segment(
        halves(small_bank, 0, 2),
        z_threshold_m=1.0,
        bank=small_bank,
        method=method,  # type: ignore[arg-type]
        known_depths_m=(0.7, 2.4),
    )
    expected = np.where(result["foreground"], np.float32(0.7), np.float32(2.4))
    np.testing.assert_array_equal(result["depth"], expected)
    assert result["foreground"][:, :150].mean() > 0.95
    assert result["foreground"][:, 234:].mean() < 0.05


def test_bad_input_is_an_error(small_bank: optics.Bank) -> None:
    image = small_bank.images[0]
    nan = image.copy()
    nan[3, 4] = np.nan
    inf = image.copy()
    inf[0, 0] = np.inf
    with pytest.raises(optics.ConfigError, match="empty"):
        classic.gaussian_blur(np.zeros((0, 4), np.float32), 1.0)
    with pytest.raises(optics.ConfigError, match="non-finite value NaN at row 3, column 4"):
        classic.gaussian_blur(nan, 1.0)
    with pytest.raises(optics.ConfigError, match="spans 13 px"):
        classic.gaussian_blur(np.ones((5, 40), np.float32), 2.0)
    for sigma in (0.0, -1.0, math.nan, math.inf):
        with pytest.raises(optics.ConfigError, match="sigma_px"):
            classic.gaussian_blur(image, sigma)
    with pytest.raises(optics.ConfigError, match="sigma_small_px"):
        classic.dog(image, 3.0, 2.0)
    with pytest.raises(optics.ConfigError, match="2-D"):
        classic.gaussian_blur(np.ones((3, 4, 5), np.float32), 1.0)
    with pytest.raises(optics.ConfigError, match="threads"):
        classic.gaussian_blur(image, 1.0, threads=0)
    with pytest.raises(optics.ConfigError, match="320x240"):
        classic.segment(np.zeros((240, 320), np.float32), z_threshold_m=1.0, bank=small_bank)
    with pytest.raises(optics.ConfigError, match="non-finite"):
        classic.segment(inf, z_threshold_m=1.0, bank=small_bank, method="tm")
    with pytest.raises(optics.ConfigError, match="outside the bank"):
        classic.segment(image, z_threshold_m=3.0, bank=small_bank)
    with pytest.raises(optics.ConfigError, match="unknown method"):
        classic.segment(image, z_threshold_m=1.0, bank=small_bank, method="sift")  # type: ignore[arg-type]
    with pytest.raises(optics.ConfigError, match="patch"):
        classic.phase_correlate(np.ones((8, 8), np.float32), np.ones((8, 9), np.float32))
