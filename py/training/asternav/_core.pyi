"""Type stubs for the compiled module ``asternav._core`` (crates/asternav-py)."""

from os import PathLike

import numpy as np
import numpy.typing as npt

class AsterNavError(ValueError): ...
class ConfigError(AsterNavError): ...
class BankError(AsterNavError): ...
class WireError(AsterNavError): ...

def default_config_json() -> str: ...
def blur_diameter_px(z_m: float, camera_json: str | None = None) -> float: ...
def psf(
    z_m: float, aperture: str, model: str, camera_json: str | None = None
) -> npt.NDArray[np.float32]: ...
def spec_psf(spec_json: str, z_m: float) -> npt.NDArray[np.float32]: ...
def simulate_bank(
    *,
    aperture: str,
    model: str,
    depths_m: list[float],
    camera_json: str | None = None,
    projector_json: str | None = None,
    wall_albedo: float = 1.0,
) -> tuple[str, npt.NDArray[np.float32]]: ...
def load_bank(path: str | PathLike[str]) -> tuple[str, npt.NDArray[np.float32]]: ...
def import_bank(path: str | PathLike[str]) -> str: ...
def save_bank(
    path: str | PathLike[str],
    manifest_json: str,
    images: npt.NDArray[np.float32],
    *,
    overwrite: bool = False,
) -> str: ...

# The Zenoh wire layouts (crates/asternav-py/src/wire.rs).
def decode_depth(
    payload: bytes,
) -> tuple[npt.NDArray[np.uint16], npt.NDArray[np.uint16], int, int, int, bool]: ...

FAR_DEPTH_M: float

def synth_config_json(preset: str) -> str: ...

class Generator:
    def __init__(
        self, manifest_json: str, images: npt.NDArray[np.float32], config_json: str | None = None
    ) -> None: ...
    @property
    def config_json(self) -> str: ...
    @property
    def size(self) -> tuple[int, int]: ...
    @property
    def reference_sha256(self) -> str | None: ...
    def generate(
        self,
        *,
        seed: int,
        start: int,
        count: int,
        threads: int | None = None,
        records: bool = False,
    ) -> tuple[
        npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.bool_], str | None
    ]: ...
    def generate_indices(
        self, *, seed: int, indices: list[int], threads: int | None = None, records: bool = False
    ) -> tuple[
        npt.NDArray[np.float32], npt.NDArray[np.float32], npt.NDArray[np.bool_], str | None
    ]: ...
    def generate_into(
        self,
        image: npt.NDArray[np.float32],
        depth: npt.NDArray[np.float32],
        valid: npt.NDArray[np.bool_],
        *,
        seed: int,
        start: int,
        threads: int | None = None,
        records: bool = False,
    ) -> str | None: ...

# The classical path (crates/asternav-py/src/classic.rs).
def gaussian_blur(
    image: npt.NDArray[np.float32], sigma_px: float, *, threads: int | None = None
) -> npt.NDArray[np.float32]: ...
def dog(
    image: npt.NDArray[np.float32],
    sigma_small_px: float,
    sigma_large_px: float,
    *,
    threads: int | None = None,
) -> npt.NDArray[np.float32]: ...
def dog_scales(blur_diameter_px: float) -> tuple[float, float]: ...
def phase_correlate(
    a: npt.NDArray[np.float32], b: npt.NDArray[np.float32], *, max_shift_px: int | None = None
) -> tuple[int, int, float]: ...

class Segmenter:
    def __init__(
        self,
        *,
        z_threshold_m: float,
        depths_m: list[float],
        bank_images: npt.NDArray[np.float32],
        spec_json: str | None = None,
        method: str = "dog",
        known_depths_m: tuple[float, float] | None = None,
        tile_px: int | None = None,
        max_shift_px: int | None = None,
        threads: int | None = None,
    ) -> None: ...
    def segment(
        self, image: npt.NDArray[np.float32], *, threads: int | None = None
    ) -> tuple[
        npt.NDArray[np.bool_],
        npt.NDArray[np.float32],
        npt.NDArray[np.float32],
        npt.NDArray[np.float32] | None,
    ]: ...
