"""PSF banks through the bindings: round trips, the facade's contract, and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from asternav import optics
from conftest import write_gray_png


def test_bank_contract(small_bank: optics.Bank) -> None:
    assert small_bank.depths_m.dtype == np.float64
    np.testing.assert_array_equal(small_bank.depths_m, [0.75, 1.5, 2.5])
    assert small_bank.images.dtype == np.float32
    assert small_bank.images.shape == (3, 288, 384)
    assert small_bank.aperture == "coded"
    assert len(small_bank.sha256) == 64


def test_light_falls_as_inverse_square(small_bank: optics.Bank) -> None:
    energy = small_bank.images.sum(axis=(1, 2), dtype=np.float64)
    # 1.5 m vs 2.5 m: (2.5/1.5)^2 = 2.78, less what spills over the frame edge.
    assert energy[1] / energy[2] == pytest.approx((2.5 / 1.5) ** 2, rel=0.15)


def test_round_trip_is_bit_exact(tmp_path: Path, saved_bank: Path, small_bank: optics.Bank) -> None:
    loaded = optics.load_bank(saved_bank)
    np.testing.assert_array_equal(loaded.images, small_bank.images)
    assert loaded.sha256 == small_bank.sha256
    loaded.save(tmp_path / "copy")
    again = optics.load_bank(tmp_path / "copy")
    np.testing.assert_array_equal(again.images, loaded.images)
    assert again.manifest == loaded.manifest


def test_images_are_sixteen_bit_pngs(saved_bank: Path) -> None:
    manifest = json.loads((saved_bank / "bank.json").read_text())
    data = (saved_bank / manifest["files"][0]).read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert data[24] == 16
    assert data[25] == 0


def test_save_refuses_to_overwrite(saved_bank: Path, small_bank: optics.Bank) -> None:
    with pytest.raises(optics.BankError, match="already exists"):
        small_bank.save(saved_bank)
    small_bank.save(saved_bank, overwrite=True)
    assert sorted(p.name for p in saved_bank.parent.iterdir()) == ["bank"]


def test_missing_file_is_named(saved_bank: Path) -> None:
    victim = sorted(saved_bank.glob("*.png"))[1]
    victim.unlink()
    with pytest.raises(optics.BankError, match=rf"{victim.name}.*missing"):
        optics.load_bank(saved_bank)


def test_extra_file_is_named(saved_bank: Path) -> None:
    write_gray_png(saved_bank / "extra.png", np.zeros((288, 384), dtype=np.uint16), 16)
    with pytest.raises(optics.BankError, match=r"extra\.png"):
        optics.load_bank(saved_bank)


def test_eight_bit_capture_is_rejected(saved_bank: Path) -> None:
    victim = sorted(saved_bank.glob("*.png"))[0]
    write_gray_png(victim, np.zeros((288, 384), dtype=np.uint8), 8)
    with pytest.raises(optics.BankError, match=rf"{victim.name}.*8-bit"):
        optics.load_bank(saved_bank)


def test_user_capture_import(tmp_path: Path) -> None:
    """A user's folder: their own names, a 12-bit-in-16 encoding, no hash yet."""
    folder = tmp_path / "wall"
    folder.mkdir()
    rng = np.random.default_rng(3)
    names = []
    for i in range(2):
        name = f"capture_{i}.png"
        pixels = (rng.integers(256, 4096, size=(96, 128)) * 16).astype(np.uint16)
        write_gray_png(folder / name, pixels, 16)
        names.append(name)
    manifest = {
        "depths_m": [0.6, 1.2],
        "files": names,
        "encoding": {"black_level": 4096, "white_level": 65535},
    }
    (folder / "bank.json").write_text(json.dumps(manifest))
    bank = optics.import_bank(folder)
    recorded = json.loads((folder / "bank.json").read_text())
    assert recorded["content_sha256"] == bank.sha256
    assert (recorded["width_px"], recorded["height_px"]) == (128, 96)
    assert bank.images.shape == (2, 96, 128)
    assert bank.images.min() >= 0.0
    assert bank.images.max() <= 1.0
    assert bank.aperture is None


def test_unsorted_depths_are_rejected(saved_bank: Path) -> None:
    path = saved_bank / "bank.json"
    manifest = json.loads(path.read_text())
    manifest["depths_m"] = [2.5, 1.5, 0.75]
    path.write_text(json.dumps(manifest))
    with pytest.raises(optics.BankError, match="ascending"):
        optics.load_bank(saved_bank)
