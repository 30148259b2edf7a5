"""Shared fixtures: small banks and an independent grayscale PNG writer."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from asternav import optics


def write_gray_png(path: Path, pixels: npt.NDArray[np.integer], bit_depth: int) -> None:
    """Writes a grayscale PNG by hand (independent of the Rust encoder under test)."""
    height, width = pixels.shape
    dtype = ">u2" if bit_depth == 16 else "u1"
    raw = b"".join(b"\x00" + row.astype(dtype).tobytes() for row in pixels)

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    header = struct.pack(">IIBBBBB", width, height, bit_depth, 0, 0, 0, 0)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(raw))
        + chunk(b"IEND", b"")
    )


@pytest.fixture(scope="session")
def small_bank() -> optics.Bank:
    return optics.simulate_bank("coded", depths_m=[0.75, 1.5, 2.5])


@pytest.fixture
def saved_bank(tmp_path: Path, small_bank: optics.Bank) -> Path:
    path = tmp_path / "bank"
    small_bank.save(path)
    return path


@pytest.fixture(scope="session")
def other_bank(tmp_path_factory: pytest.TempPathFactory, small_bank: optics.Bank) -> optics.Bank:
    """A bank with other content (half the light) than ``small_bank``, saved and reloaded
    so that its content hash is its own; cheaper than simulating a second aperture."""
    path = tmp_path_factory.mktemp("other") / "bank"
    dimmer = optics.Bank(
        depths_m=small_bank.depths_m, images=small_bank.images * 0.5, manifest=small_bank.manifest
    )
    dimmer.save(path)
    return optics.load_bank(path)
