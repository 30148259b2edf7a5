"""The classical depth path (paper §III): the Python face of ``asternav-core::classic``.

Filters (:func:`gaussian_blur`, :func:`dog`) work on any 2-D float32 image. The detectors
(:class:`Segmenter`, :func:`segment`) work on frames of a PSF bank's size and are calibrated
on that bank: ``"dog"`` separates what is nearer than a threshold depth Z_F by the size of its
blur circles, ``"multiscale"`` gives every pixel its nearest bank plane the same way, and
``"tm"`` matches 32x32 tiles against the bank by phase correlation. Without a bank, the
paper's default bank (simulated once per process, 0.5-2.5 m) calibrates them.

Borders are reflect-101 (OpenCV's default) and Gaussian kernels have radius ceil(3 sigma).
Every function takes ``threads=``: the number of threads to use (default
``RAYON_NUM_THREADS``, else every core); the GIL is released while they work.
"""

from __future__ import annotations

import functools
import json
from typing import Any, Literal, NotRequired, TypedDict

import numpy as np
import numpy.typing as npt

from asternav import _core, optics
from asternav._core import ConfigError

__all__ = [
    "Method",
    "Segmentation",
    "Segmenter",
    "dog",
    "dog_scales",
    "gaussian_blur",
    "phase_correlate",
    "segment",
]

Method = Literal["dog", "multiscale", "tm"]


class Segmentation(TypedDict):
    """One frame's segmentation at a threshold depth Z_F.

    ``depth`` is in metres. With ``known_depths_m=(near, far)`` it is ``near`` on the
    foreground and ``far`` elsewhere (the paper's Fig. 8 conversion); otherwise ``"dog"``
    paints Z_F and the bank's farthest depth, and ``"multiscale"`` and ``"tm"`` give their
    own per-pixel depth. ``confidence`` is 0..1. ``score`` (``"dog"`` only) is the DoG
    score, whose threshold is the score of a wall at Z_F.
    """

    foreground: npt.NDArray[np.bool_]
    depth: npt.NDArray[np.float32]
    confidence: npt.NDArray[np.float32]
    score: NotRequired[npt.NDArray[np.float32]]


def _image(image: npt.ArrayLike, name: str = "image") -> npt.NDArray[np.float32]:
    array = np.ascontiguousarray(image, dtype=np.float32)
    if array.ndim != 2:
        raise ConfigError(f"invalid {name}: expected a 2-D image, got shape {array.shape}")
    return array


def gaussian_blur(
    image: npt.ArrayLike, sigma: float, *, threads: int | None = None
) -> npt.NDArray[np.float32]:
    """Gaussian blur of standard deviation ``sigma`` px, reflect-101 borders, float32.

    The kernel has 2 ceil(3 sigma) + 1 taps, like ``cv2.GaussianBlur`` with that ``ksize``
    and ``borderType=cv2.BORDER_REFLECT_101``; it must not be longer than the image.
    """
    return _core.gaussian_blur(_image(image), float(sigma), threads=threads)


def dog(
    image: npt.ArrayLike,
    sigma_small: float,
    sigma_large: float,
    *,
    threads: int | None = None,
) -> npt.NDArray[np.float32]:
    """Difference of Gaussians ``gaussian_blur(sigma_small) - gaussian_blur(sigma_large)``."""
    return _core.dog(_image(image), float(sigma_small), float(sigma_large), threads=threads)


def dog_scales(
    z_m: float, *, lens: optics.Lens | None = None, sensor: optics.Sensor | None = None
) -> tuple[float, float]:
    """The DoG scales ``(sigma_small, sigma_large)`` px that detect the blur circles at ``z_m``.

    sigma_large is the Gaussian whose full width at half maximum is the blur diameter of
    paper Eq. 1; sigma_small is sigma_large / 1.6.
    """
    return _core.dog_scales(optics.blur_diameter_px(z_m, lens=lens, sensor=sensor))


def phase_correlate(
    a: npt.ArrayLike, b: npt.ArrayLike, *, max_shift_px: int | None = None
) -> tuple[int, int, float]:
    """Phase correlation of two equally sized patches: ``(dy, dx, score)``.

    ``a`` is ``b`` moved by ``(dy, dx)`` (``np.roll(b, (dy, dx), (0, 1))`` for a circular
    shift); ``score`` is 1 for a perfect match and about 0 for unrelated patches. The search
    covers shifts up to ``max_shift_px`` each way, or all of them.
    """
    return _core.phase_correlate(_image(a, "a"), _image(b, "b"), max_shift_px=max_shift_px)


@functools.cache
def _default_bank() -> optics.Bank:
    return optics.simulate_bank("coded")


class Segmenter:
    """A classical segmenter calibrated once on a bank, for a stream of frames of its size.

    ``method`` is ``"dog"``, ``"multiscale"`` or ``"tm"`` (see the module docs);
    ``tile_px`` and ``max_shift_px`` tune ``"tm"`` (32 and 4 px by default).
    """

    def __init__(
        self,
        bank: optics.Bank | None = None,
        *,
        z_threshold_m: float,
        method: Method = "dog",
        known_depths_m: tuple[float, float] | None = None,
        tile_px: int | None = None,
        max_shift_px: int | None = None,
        threads: int | None = None,
    ) -> None:
        bank = bank if bank is not None else _default_bank()
        spec: dict[str, Any] | None = bank.manifest.get("spec")
        self._core = _core.Segmenter(
            z_threshold_m=float(z_threshold_m),
            depths_m=[float(z) for z in bank.depths_m],
            bank_images=np.ascontiguousarray(bank.images, dtype=np.float32),
            spec_json=None if spec is None else json.dumps(spec),
            method=method,
            known_depths_m=known_depths_m,
            tile_px=tile_px,
            max_shift_px=max_shift_px,
            threads=threads,
        )

    def __call__(self, image: npt.ArrayLike, *, threads: int | None = None) -> Segmentation:
        """Segments one frame (linear intensity, the bank's size)."""
        foreground, depth, confidence, score = self._core.segment(_image(image), threads=threads)
        result = Segmentation(foreground=foreground, depth=depth, confidence=confidence)
        if score is not None:
            result["score"] = score
        return result


def segment(
    image: npt.ArrayLike,
    *,
    z_threshold_m: float,
    bank: optics.Bank | None = None,
    method: Method = "dog",
    known_depths_m: tuple[float, float] | None = None,
    threads: int | None = None,
) -> Segmentation:
    """Foreground (nearer than ``z_threshold_m``) and depth of one frame; see :class:`Segmenter`.

    Calibrating costs about as much as a few frames; keep a :class:`Segmenter` for a stream.
    """
    segmenter = Segmenter(
        bank,
        z_threshold_m=z_threshold_m,
        method=method,
        known_depths_m=known_depths_m,
        threads=threads,
    )
    return segmenter(image, threads=threads)
