"""The documented Python face of the optical model in ``asternav-core::optics`` and the PSF bank.

Lengths are metres and image sizes are *working* pixels. A ``None`` lens or sensor means the
paper's camera: a 16 mm f/1.4 lens focused at 0.5 m on an IMX477 binned to 384x288. Defaults
live in Rust alone; the dataclasses here only carry the values a caller overrides.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from asternav import _core
from asternav._core import AsterNavError, BankError, ConfigError

__all__ = [
    "APERTURES",
    "AsterNavError",
    "Bank",
    "BankError",
    "ConfigError",
    "Lens",
    "Sensor",
    "blur_diameter_px",
    "default_config",
    "import_bank",
    "load_bank",
    "psf",
    "simulate_bank",
]

APERTURES = ("coded", "zhou-nayar", "open", "pinhole")
PsfModelName = Literal["geometric", "wave"]


def _overrides(obj: object) -> dict[str, Any]:
    return {k: v for k, v in asdict(obj).items() if v is not None}  # type: ignore[call-overload]


@dataclass(frozen=True)
class Lens:
    """A thin lens; unset fields take the paper's values."""

    focal_length_m: float | None = None
    f_number: float | None = None
    focus_distance_m: float | None = None


@dataclass(frozen=True)
class Sensor:
    """An image sensor read out at a working resolution; unset fields take the IMX477's.

    ``readout`` overrides photon-transfer values by name (``gain_dn_per_e``,
    ``read_noise_e``, ``full_well_e``, ``black_level_dn``, ``quantum_efficiency``,
    ``exposure_s``).
    """

    pixel_pitch_m: float | None = None
    full_width_px: int | None = None
    full_height_px: int | None = None
    working_width_px: int | None = None
    working_height_px: int | None = None
    bit_depth: int | None = None
    readout: dict[str, float] = field(default_factory=dict)

    def _config(self) -> dict[str, Any]:
        config = _overrides(self)
        if not self.readout:
            config.pop("readout")
        return config


def _camera_json(lens: Lens | None, sensor: Sensor | None) -> str | None:
    if lens is None and sensor is None:
        return None
    config: dict[str, Any] = {}
    if lens is not None:
        config["lens"] = _overrides(lens)
    if sensor is not None:
        config["sensor"] = sensor._config()
    return json.dumps(config)


def default_config() -> dict[str, Any]:
    """The defaults, as the Rust core defines them: ``camera``, ``projector``, ``bank_depths_m``."""
    config: dict[str, Any] = json.loads(_core.default_config_json())
    return config


def blur_diameter_px(
    z_m: float, *, lens: Lens | None = None, sensor: Sensor | None = None
) -> float:
    """Blur-circle diameter of paper Eq. 1 at depth ``z_m``, in working pixels."""
    return _core.blur_diameter_px(float(z_m), _camera_json(lens, sensor))


def psf(
    z_m: float,
    *,
    aperture: str = "coded",
    model: PsfModelName = "geometric",
    lens: Lens | None = None,
    sensor: Sensor | None = None,
) -> npt.NDArray[np.float32]:
    """The PSF of a dot at depth ``z_m`` centred on a pixel: 2-D float32, summing to 1.

    ``aperture`` is one of :data:`APERTURES` or the path of a grayscale mask PNG
    (white = open). ``model`` is ``"geometric"`` (scaled mask plus diffraction spot) or
    ``"wave"`` (Fresnel optics over the emitter's 850 +/- 10 nm band).
    """
    return _core.psf(float(z_m), os.fspath(aperture), model, _camera_json(lens, sensor))


@dataclass(frozen=True)
class Bank:
    """A PSF bank: one linear-intensity image of the dot pattern on a wall per depth."""

    depths_m: npt.NDArray[np.float64]
    images: npt.NDArray[np.float32]
    manifest: dict[str, Any]

    @classmethod
    def _from_core(cls, manifest_json: str, images: npt.NDArray[np.float32]) -> Bank:
        manifest: dict[str, Any] = json.loads(manifest_json)
        depths = np.asarray(manifest["depths_m"], dtype=np.float64)
        return cls(depths_m=depths, images=images, manifest=manifest)

    @property
    def sha256(self) -> str:
        """Content hash over the depths and the 16-bit samples."""
        return str(self.manifest["content_sha256"])

    @property
    def aperture(self) -> str | None:
        """The aperture's name for simulated banks, else ``None``."""
        spec = self.manifest.get("spec")
        return None if spec is None else str(spec["aperture"]["name"])

    def core_parts(self) -> tuple[str, npt.NDArray[np.float32]]:
        """``(manifest_json, images)`` as ``asternav._core`` takes a bank."""
        manifest = dict(self.manifest, depths_m=[float(z) for z in self.depths_m])
        return json.dumps(manifest), np.ascontiguousarray(self.images, dtype=np.float32)

    def save(self, path: str | os.PathLike[str], *, overwrite: bool = False) -> None:
        """Writes the bank as 16-bit PNGs plus ``bank.json``; all or nothing."""
        _core.save_bank(path, *self.core_parts(), overwrite=overwrite)


def load_bank(path: str | os.PathLike[str]) -> Bank:
    """Loads and validates a bank folder (see ``asternav bank import`` for captures)."""
    return Bank._from_core(*_core.load_bank(path))


def import_bank(path: str | os.PathLike[str]) -> Bank:
    """Validates a user's bank folder and records its size and content hash in the manifest."""
    _core.import_bank(path)
    return load_bank(path)


def simulate_bank(
    aperture: str = "coded",
    *,
    model: PsfModelName = "geometric",
    depths_m: list[float] | None = None,
    lens: Lens | None = None,
    sensor: Sensor | None = None,
    projector: dict[str, Any] | None = None,
    wall_albedo: float = 1.0,
) -> Bank:
    """Renders a bank of a white (or ``wall_albedo``) wall at ``depths_m``.

    ``projector`` overrides the projector config by key (``pattern``, ``pose``,
    ``power_w``, ``wavelength_m``); see :func:`default_config` for its shape.
    """
    depths = depths_m if depths_m is not None else default_config()["bank_depths_m"]
    return Bank._from_core(
        *_core.simulate_bank(
            aperture=os.fspath(aperture),
            model=model,
            depths_m=[float(z) for z in depths],
            camera_json=_camera_json(lens, sensor),
            projector_json=None if projector is None else json.dumps(projector),
            wall_albedo=float(wall_albedo),
        )
    )
