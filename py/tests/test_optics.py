"""asternav.optics against hand-computed optics (paper Eq. 1) and expected PSF geometry."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from asternav import optics
from conftest import write_gray_png

# Paper camera: f = 16 mm, N = 1.4, Z_f = 0.5 m; IMX477 1.55 um x 4056 binned to 384 px.
WORKING_PITCH_M = 1.55e-6 * 4056 / 384

LEVIN = [
    "0000000000000",
    "0001101011000",
    "0000001000000",
    "0110000000110",
    "0010011100100",
    "0100001000010",
    "0100111110010",
    "0100001000010",
    "0010011100100",
    "0110000000110",
    "0000001000000",
    "0001101011000",
    "0000000000000",
]


def hand_blur_m(z: float, f: float = 0.016, n: float = 1.4, zf: float = 0.5) -> float:
    return f * f * abs(z - zf) / (n * (zf - f) * z)


def support_diameter(kernel: np.ndarray, threshold: float = 1e-4) -> int:
    """Distance between the centres of the outermost lit rows or columns."""
    lit = kernel > threshold * kernel.max()
    rows = np.flatnonzero(lit.any(axis=1))
    cols = np.flatnonzero(lit.any(axis=0))
    return int(max(rows[-1] - rows[0], cols[-1] - cols[0]))


@pytest.mark.parametrize("z", [0.75, 1.0, 1.5, 2.0, 2.5])
def test_blur_diameter_matches_eq1(z: float) -> None:
    assert optics.blur_diameter_px(z) == pytest.approx(hand_blur_m(z) / WORKING_PITCH_M, rel=1e-9)


def test_blur_diameter_for_other_lenses_and_sensors() -> None:
    lens = optics.Lens(focal_length_m=0.025, f_number=2.0, focus_distance_m=1.0)
    expected = hand_blur_m(3.0, f=0.025, n=2.0, zf=1.0) / WORKING_PITCH_M
    assert optics.blur_diameter_px(3.0, lens=lens) == pytest.approx(expected, rel=1e-9)
    sensor = optics.Sensor(working_width_px=640, working_height_px=480)
    pitch = 1.55e-6 * 4056 / 640
    assert optics.blur_diameter_px(1.0, sensor=sensor) == pytest.approx(
        hand_blur_m(1.0) / pitch, rel=1e-9
    )


def test_bad_camera_is_a_config_error() -> None:
    with pytest.raises(optics.ConfigError, match="multiples of 32"):
        optics.blur_diameter_px(1.0, sensor=optics.Sensor(working_width_px=300))
    with pytest.raises(optics.ConfigError, match="focus_distance_m"):
        optics.blur_diameter_px(1.0, lens=optics.Lens(focus_distance_m=0.01))


@pytest.mark.parametrize("aperture", ["coded", "zhou-nayar", "open", "pinhole"])
@pytest.mark.parametrize("model", ["geometric", "wave"])
def test_psf_is_normalised_float32(aperture: str, model: str) -> None:
    kernel = optics.psf(1.25, aperture=aperture, model=model)  # type: ignore[arg-type]
    assert kernel.dtype == np.float32
    assert kernel.ndim == 2
    assert kernel.shape[0] == kernel.shape[1]
    assert kernel.shape[0] % 2 == 1
    assert float(kernel.sum(dtype=np.float64)) == pytest.approx(1.0, abs=1e-5)
    assert (kernel >= 0).all()


@pytest.mark.parametrize("aperture", ["coded", "open"])
@pytest.mark.parametrize("z", [0.75, 1.0, 1.5, 2.0, 2.5])
def test_support_matches_blur_diameter(aperture: str, z: float) -> None:
    kernel = optics.psf(z, aperture=aperture)
    assert abs(support_diameter(kernel) - hand_blur_m(z) / WORKING_PITCH_M) <= 1.0


def test_pinhole_blur_is_stopped_down_to_f8() -> None:
    z = 2.5
    expected = hand_blur_m(z, n=8.0) / WORKING_PITCH_M
    assert abs(support_diameter(optics.psf(z, aperture="pinhole")) - expected) <= 1.0
    assert support_diameter(optics.psf(z, aperture="open")) > 4 * expected


def test_near_side_psf_is_rotated() -> None:
    # Equal blur either side of focus: (Z_f - Z)/Z = (Z - Z_f)/Z at Z = 1/3 and 1 m.
    far = optics.psf(1.0, aperture="zhou-nayar")
    near = optics.psf(1.0 / 3.0, aperture="zhou-nayar")
    assert np.abs(np.rot90(far, 2) - near).sum() < 1e-4
    assert np.abs(far - near).sum() > 0.1


def test_coded_psf_has_the_mask_pattern() -> None:
    # At 2.5 m the 11 open mask cells span ~18.5 px: a cell is ~1.7 px, so the cross at the
    # mask's centre row (cells 3..7 of row 6, counting the closed border) shows up.
    kernel = optics.psf(2.5, aperture="coded")
    open_kernel = optics.psf(2.5, aperture="open")
    lit_fraction = (kernel > 0.05 * kernel.max()).mean()
    open_fraction = (open_kernel > 0.05 * open_kernel.max()).mean()
    assert lit_fraction < open_fraction - 0.15
    r = kernel.shape[0] // 2
    assert kernel[r, r] > 0.5 * kernel.max()  # centre cell of Levin's mask is open


def test_mask_png_matches_built_in(tmp_path: Path) -> None:
    pixels = np.array([[int(c) * 255 for c in row] for row in LEVIN], dtype=np.uint8)
    mask = tmp_path / "levin.png"
    write_gray_png(mask, pixels, 8)
    from_file = optics.psf(1.5, aperture=str(mask))
    np.testing.assert_array_equal(from_file, optics.psf(1.5, aperture="coded"))


def test_bad_mask_png_names_the_file(tmp_path: Path) -> None:
    black = tmp_path / "black.png"
    write_gray_png(black, np.zeros((13, 13), dtype=np.uint8), 8)
    with pytest.raises(optics.AsterNavError, match=r"black\.png.*no open"):
        optics.psf(1.5, aperture=str(black))
    with pytest.raises(optics.AsterNavError, match=r"missing\.png"):
        optics.psf(1.5, aperture=str(tmp_path / "missing.png"))


def test_focal_plane_psf_is_a_spot() -> None:
    kernel = optics.psf(0.5)
    assert kernel.max() > 0.99
    assert math.isclose(float(kernel.sum()), 1.0, abs_tol=1e-5)


def test_defaults_come_from_rust() -> None:
    config = optics.default_config()
    assert config["camera"]["lens"] == {
        "focal_length_m": 0.016,
        "f_number": 1.4,
        "focus_distance_m": 0.5,
    }
    assert config["bank_depths_m"] == [0.5 + 0.25 * i for i in range(9)]
