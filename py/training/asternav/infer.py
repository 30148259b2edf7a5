"""Running an exported AsterNet with ONNX Runtime (no torch needed).

:class:`OnnxDepthModel` loads ``M.onnx`` (see :mod:`asternav.export` for the contract),
reads its metadata, and checks every input before it reaches the graph, so that a wrong
frame is a clear :class:`InputError` rather than an ONNX Runtime shape message or, worse,
a silent NaN depth map.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from asternav.optics import AsterNavError

__all__ = ["REQUIRED_METADATA", "InputError", "ModelError", "OnnxDepthModel", "Prediction"]

REQUIRED_METADATA = (
    "input_height",
    "input_width",
    "focus_distance_m",
    "aperture",
    "depth_min_m",
    "depth_max_m",
    "bank_sha256",
)
"""Metadata keys every exported model carries (the runtime refuses a model without them)."""


class ModelError(AsterNavError):
    """The model file is missing, unreadable, or not an AsterNet export."""


class InputError(AsterNavError):
    """A frame the model cannot take: wrong shape, size, dtype, or non-finite values."""


@dataclass(frozen=True)
class Prediction:
    """Outputs for ``N`` frames: ``depth`` (metres) and ``log_variance`` (ln m^2), both
    float32 ``[N, 1, H, W]``."""

    depth: npt.NDArray[np.float32]
    log_variance: npt.NDArray[np.float32]

    @property
    def sigma_m(self) -> npt.NDArray[np.float32]:
        """Predicted standard deviation, metres: ``exp(log_variance / 2)``."""
        sigma: npt.NDArray[np.float32] = np.exp(0.5 * self.log_variance).astype(np.float32)
        return sigma


class OnnxDepthModel:
    """An exported AsterNet in an ONNX Runtime CPU session.

    ``threads`` sets ONNX Runtime's intra-op threads (default: its own choice).
    """

    def __init__(self, path: str | os.PathLike[str], *, threads: int | None = None) -> None:
        import onnxruntime as ort

        self.path = Path(path)
        if not self.path.is_file():
            raise ModelError(f"{self.path}: no such model file")
        options = ort.SessionOptions()
        if threads is not None:
            options.intra_op_num_threads = threads
        try:
            self.session = ort.InferenceSession(
                str(self.path), options, providers=["CPUExecutionProvider"]
            )
        except Exception as err:
            raise ModelError(f"{self.path}: ONNX Runtime cannot load it: {err}") from err
        self.metadata: dict[str, str] = dict(self.session.get_modelmeta().custom_metadata_map)
        missing = [k for k in REQUIRED_METADATA if k not in self.metadata]
        if missing:
            raise ModelError(
                f"{self.path}: not an AsterNet export (metadata lacks {', '.join(missing)})"
            )
        inputs = self.session.get_inputs()
        outputs = [o.name for o in self.session.get_outputs()]
        if [i.name for i in inputs] != ["image"] or outputs != ["depth", "log_variance"]:
            raise ModelError(
                f"{self.path}: expected input 'image' and outputs 'depth', 'log_variance', got "
                f"{[i.name for i in inputs]} -> {outputs}"
            )
        self.height = int(self.metadata["input_height"])
        self.width = int(self.metadata["input_width"])
        batch = inputs[0].shape[0]
        self.fixed_batch: int | None = batch if isinstance(batch, int) else None

    @property
    def depths_m(self) -> list[float]:
        """The bank's depth planes the model was trained on."""
        return [float(z) for z in json.loads(self.metadata.get("bank_depths_m", "[]"))]

    def meta_json(self, key: str) -> Any:
        """A metadata value stored as JSON (``model_config``, ``synth_config``, ...)."""
        if key not in self.metadata:
            raise ModelError(f"{self.path}: metadata has no {key!r}")
        return json.loads(self.metadata[key])

    def check(self, image: npt.ArrayLike) -> npt.NDArray[np.float32]:
        """``image`` as float32 ``[N, 1, H, W]``, or an :class:`InputError` saying why not.

        Accepts ``[H, W]``, ``[1, H, W]`` and ``[N, 1, H, W]`` arrays of floats: linear
        sensor values as the generator and the camera path produce them.
        """
        array = np.asarray(image)
        if not np.issubdtype(array.dtype, np.floating):
            raise InputError(
                f"image must hold floats (linear sensor values), got dtype {array.dtype}"
            )
        if array.ndim == 2:
            array = array[None, None]
        elif array.ndim == 3:
            array = array[None]
        if array.ndim != 4:
            raise InputError(f"image must be [N, 1, H, W] (or [H, W]), got shape {array.shape}")
        if array.shape[1] != 1:
            raise InputError(
                f"image must have 1 channel (a raw grayscale frame), got {array.shape[1]} "
                f"in shape {array.shape}"
            )
        if array.shape[2:] != (self.height, self.width):
            raise InputError(
                f"image is {array.shape[3]}x{array.shape[2]} px, this model takes "
                f"{self.width}x{self.height} (W x H)"
            )
        if array.shape[0] == 0:
            raise InputError("image holds no frame (batch of 0)")
        finite = np.isfinite(array)
        if not finite.all():
            bad = int((~finite).sum())
            raise InputError(f"image holds {bad} non-finite value(s) (NaN or inf)")
        return np.ascontiguousarray(array, dtype=np.float32)

    def predict(self, image: npt.ArrayLike) -> Prediction:
        """Depth and log-variance of the frames in ``image`` (see :meth:`check`)."""
        frames = self.check(image)
        if self.fixed_batch is None:
            depth, log_variance = self.session.run(None, {"image": frames})
        else:
            if self.fixed_batch != 1:
                raise ModelError(f"{self.path}: unsupported fixed batch {self.fixed_batch}")
            parts = [
                self.session.run(None, {"image": frames[i : i + 1]}) for i in range(len(frames))
            ]
            depth = np.concatenate([p[0] for p in parts])
            log_variance = np.concatenate([p[1] for p in parts])
        return Prediction(
            depth=np.asarray(depth, dtype=np.float32),
            log_variance=np.asarray(log_variance, dtype=np.float32),
        )
