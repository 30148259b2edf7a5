"""ONNX export of a trained AsterNet: ``asternav export --checkpoint RUN/ckpt.pt --out M.onnx``.

One export writes, beside each other:

- ``M.onnx``: batch dimension dynamic (``image`` is ``[batch, 1, H, W]``);
- ``M.b1.onnx``: the same graph with batch fixed to 1, for runtimes that want static
  shapes (the onboard loop, TensorRT);
- ``M.json``: the metadata below plus the parity figures, for people;
- ``M.reference/``: ``image.npy``, ``depth.npy`` and ``log_variance.npy`` (float32
  ``[K, 1, H, W]``, torch's outputs on held-out generator frames) and ``reference.json``,
  for the Rust runtime's parity test.

**The contract.** One input ``image``: float32 ``[N, 1, H, W]``, exactly the generator's
(and the camera path's) linear sensor values; normalisation is inside the graph. Two
outputs, both ``[N, 1, H, W]`` float32: ``depth`` in metres and ``log_variance``, ln of the
predicted variance in m^2. ``H`` and ``W`` are fixed (``input_height``/``input_width``).

**Metadata** (``metadata_props``, all strings; JSON where structured): ``input_height``,
``input_width``, ``focus_distance_m``, ``aperture``, ``depth_min_m`` and ``depth_max_m``
(the bank's depth range, which the model was trained on), ``bank_sha256``, plus
``bank_depths_m``, ``psf_model``, ``output_depth_min_m``/``output_depth_max_m`` (the
head's bounds), ``log_variance_min``/``log_variance_max``, ``input_semantics``,
``output_semantics``, ``model_name``, ``model_config``, ``synth_config``, the seeds
(``train_seed``, ``validation_seed``, ``test_seed``), ``train_step`` and versions.

**Parity.** Every export runs ``onnx.checker`` (full check) on both files and compares
ONNX Runtime (CPU) with torch (CPU, float32) on the reference frames; it fails unless the
largest differences are within :data:`PARITY_TOLERANCE`.
"""

from __future__ import annotations

import contextlib
import io
import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import torch

from asternav import __version__, configfile, data, optics
from asternav.model import LOG_VARIANCE_RANGE, build_model
from asternav.optics import AsterNavError
from asternav.train import load_checkpoint

__all__ = ["OPSET", "PARITY_TOLERANCE", "ExportError", "ExportResult", "export"]

OPSET = 18
"""ONNX opset of the exported graphs (torch's dynamo exporter targets 18 natively)."""
PARITY_TOLERANCE = {"depth": 1e-4, "log_variance": 1e-3}
"""Largest allowed |ONNX Runtime - torch| per output: 0.1 mm of depth, and 1e-3 in ln m^2
(0.05 % of sigma). Float32 kernels that sum in a different order differ by ~1e-6."""
INPUT_SEMANTICS = (
    "float32 [N,1,H,W]: linear sensor values (DN - black) / (white - black) of the raw "
    "frame, noise included, not normalised (the graph normalises)"
)
OUTPUT_SEMANTICS = {
    "depth": "float32 [N,1,H,W], metres, inside [output_depth_min_m, output_depth_max_m]; "
    "trusted over [depth_min_m, depth_max_m]",
    "log_variance": "float32 [N,1,H,W], ln(sigma^2) with sigma in metres "
    "(sigma = exp(log_variance / 2)), inside [log_variance_min, log_variance_max]",
}


def output_semantics(no_return_depth_m: float) -> dict[str, str]:
    """What the outputs mean, including what the model was taught where nothing returns
    light (``optim.no_return_depth_m`` of its training)."""
    where = "pixels without a surface (no dots; valid = false in training)"
    no_return = (
        f"{where} are trained to read at least {no_return_depth_m} m (one-sided Eq. 5)"
        if no_return_depth_m > 0
        else f"{where} are left out of the loss, so depth and sigma there are not trained"
    )
    return {**OUTPUT_SEMANTICS, "no_return": no_return}


class ExportError(AsterNavError):
    """The checkpoint cannot be exported, or the export fails its checks."""


@dataclass(frozen=True)
class ExportResult:
    """What :func:`export` wrote and measured."""

    model: Path
    model_b1: Path
    sidecar: Path
    references: Path
    metadata: dict[str, str]
    parity: dict[str, float]


def _torch_export(
    model: torch.nn.Module, example: torch.Tensor, out: Path, *, dynamic_batch: bool
) -> None:
    dynamic_shapes = ({0: torch.export.Dim("batch", min=1, max=1024)},) if dynamic_batch else None
    # The exporter narrates its passes on stdout and warns about internals we do not
    # control; neither is the user's business when the checks below pass.
    with (
        contextlib.redirect_stdout(io.StringIO()),
        warnings.catch_warnings(),
    ):
        warnings.simplefilter("ignore")
        program = torch.onnx.export(
            model,
            (example,),
            dynamo=True,
            opset_version=OPSET,
            input_names=["image"],
            output_names=["depth", "log_variance"],
            dynamic_shapes=dynamic_shapes,
            verbose=False,
        )
    if program is None:
        raise ExportError("torch.onnx.export returned no program")
    program.save(str(out), external_data=False)


def _finish(path: Path, metadata: dict[str, str], *, doc: str) -> None:
    import onnx

    proto = onnx.load(str(path))
    del proto.metadata_props[:]
    for key, value in metadata.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    proto.doc_string = doc
    proto.producer_name = "asternav"
    proto.producer_version = __version__
    try:
        onnx.checker.check_model(proto, full_check=True)
    except onnx.checker.ValidationError as err:
        raise ExportError(f"{path}: onnx.checker rejects the export: {err}") from err
    opsets = {o.domain: o.version for o in proto.opset_import}
    if opsets.get("", 0) < 17:
        raise ExportError(f"{path}: opset {opsets.get('')} < 17")
    onnx.save(proto, str(path))


def _reference_frames(
    checkpoint: dict[str, Any], bank: optics.Bank, *, height: int, width: int, count: int
) -> npt.NDArray[np.float32]:
    """Held-out generator frames (the test seed) at the export size."""
    config = dict(checkpoint["synth_config"], width_px=width, height_px=height)
    generator = data.Generator(bank, config)
    batch = generator.generate(seed=int(checkpoint["seeds"]["test"]), start=0, count=count)
    image: npt.NDArray[np.float32] = batch["image"]
    return image


def export(
    checkpoint_path: str | Path,
    out: str | Path,
    *,
    height: int | None = None,
    width: int | None = None,
    bank_path: str | Path | None = None,
    focus_distance_m: float | None = None,
    references: int = 4,
) -> ExportResult:
    """Exports the checkpoint to ``out`` (and its siblings, see the module docs).

    ``height``/``width`` default to the bank's frame size; ``bank_path`` to the bank the
    run trained on (its content must match the checkpoint's bank hash).
    ``focus_distance_m`` is only needed for captured banks, whose manifest lacks it.
    """
    out = Path(out)
    if out.suffix != ".onnx":
        raise ExportError(f"--out must end in .onnx, got {out}")
    if references < 1:
        raise ExportError(f"references must be >= 1, got {references}")
    checkpoint = load_checkpoint(checkpoint_path)
    config = checkpoint["train_config"]
    bank_info = checkpoint["bank"]
    bank_dir = Path(bank_path if bank_path is not None else bank_info["path"])
    try:
        bank = optics.load_bank(bank_dir)
    except AsterNavError as err:
        raise ExportError(
            f"cannot load the run's bank for the reference frames ({err}); pass --bank DIR"
        ) from err
    if bank.sha256 != bank_info["sha256"]:
        raise ExportError(
            f"{bank_dir} holds bank {bank.sha256[:12]}, the checkpoint was trained on "
            f"{bank_info['sha256'][:12]}"
        )
    height = int(height or bank_info["height_px"])
    width = int(width or bank_info["width_px"])
    if not (0 < height <= bank_info["height_px"] and 0 < width <= bank_info["width_px"]):
        raise ExportError(
            f"input size {width}x{height} must be within the bank's "
            f"{bank_info['width_px']}x{bank_info['height_px']}"
        )
    focus = focus_distance_m if focus_distance_m is not None else bank_info["focus_distance_m"]
    if focus is None:
        raise ExportError("the bank records no focus distance; pass --focus-distance-m")

    model = build_model(config.model)
    model.load_state_dict(checkpoint["model"])
    model.eval()

    progress = checkpoint["progress"]
    seeds = checkpoint["seeds"]
    lo, hi = LOG_VARIANCE_RANGE
    metadata = {
        "format": "asternav-depth-onnx",
        "input_height": str(height),
        "input_width": str(width),
        "input_semantics": INPUT_SEMANTICS,
        "focus_distance_m": repr(float(focus)),
        "aperture": str(bank_info["aperture"]),
        "psf_model": str(bank_info["psf_model"]),
        "depth_min_m": repr(min(bank_info["depths_m"])),
        "depth_max_m": repr(max(bank_info["depths_m"])),
        "output_depth_min_m": repr(config.model.depth_min_m),
        "output_depth_max_m": repr(config.model.depth_max_m),
        "log_variance_min": repr(lo),
        "log_variance_max": repr(hi),
        "bank_sha256": str(bank_info["sha256"]),
        "bank_depths_m": json.dumps(bank_info["depths_m"]),
        "outputs": "depth,log_variance",
        "output_semantics": json.dumps(output_semantics(config.optim.no_return_depth_m)),
        "model_name": config.model.name,
        "model_config": json.dumps(configfile.to_dict(config.model)),
        "synth_config": json.dumps(checkpoint["synth_config"]),
        "train_seed": str(seeds["train"]),
        "validation_seed": str(seeds["validation"]),
        "test_seed": str(seeds["test"]),
        "train_step": str(progress["step"]),
        "train_epoch": str(progress["epoch"]),
        "asternav_version": __version__,
        "torch_version": torch.__version__,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    model_b1 = out.with_name(out.stem + ".b1.onnx")
    example = torch.zeros(2, 1, height, width)
    for path, dynamic in ((out, True), (model_b1, False)):
        _torch_export(model, example[:1] if not dynamic else example, path, dynamic_batch=dynamic)
        meta = dict(metadata, batch="dynamic" if dynamic else "1")
        _finish(path, meta, doc=f"AsterNet ({config.model.name}) depth and uncertainty")

    frames = _reference_frames(checkpoint, bank, height=height, width=width, count=references)
    with torch.no_grad():
        expected = [t.numpy() for t in model(torch.from_numpy(frames))]
    parity = _parity(out, model_b1, frames, expected)
    ref_dir = out.with_name(out.stem + ".reference")
    ref_dir.mkdir(exist_ok=True)
    np.save(ref_dir / "image.npy", frames)
    np.save(ref_dir / "depth.npy", expected[0])
    np.save(ref_dir / "log_variance.npy", expected[1])
    (ref_dir / "reference.json").write_text(
        json.dumps(
            {
                "model": out.name,
                "source": f"generator frames of seed {seeds['test']}, samples 0..{references - 1}",
                "outputs_from": "torch (CPU, float32)",
                "tolerance": PARITY_TOLERANCE,
                "onnxruntime_vs_torch": parity,
            },
            indent=2,
        )
        + "\n"
    )
    sidecar = out.with_suffix(".json")
    sidecar.write_text(
        json.dumps(
            {
                "metadata": dict(metadata, batch="dynamic (M.onnx); 1 (M.b1.onnx)"),
                "files": [out.name, model_b1.name, ref_dir.name],
                "parity": parity,
            },
            indent=2,
        )
        + "\n"
    )
    return ExportResult(out, model_b1, sidecar, ref_dir, metadata, parity)


def _parity(
    model: Path,
    model_b1: Path,
    frames: npt.NDArray[np.float32],
    expected: list[npt.NDArray[np.float32]],
) -> dict[str, float]:
    from asternav.infer import OnnxDepthModel

    worst: dict[str, float] = {}
    for path in (model, model_b1):
        prediction = OnnxDepthModel(path).predict(frames)
        for name, got, want in (
            ("depth", prediction.depth, expected[0]),
            ("log_variance", prediction.log_variance, expected[1]),
        ):
            diff = float(np.max(np.abs(got.astype(np.float64) - want)))
            worst[name] = max(worst.get(name, 0.0), diff)
            if not diff <= PARITY_TOLERANCE[name]:
                raise ExportError(
                    f"{path}: ONNX Runtime differs from torch by {diff:.3g} in {name} "
                    f"(tolerance {PARITY_TOLERANCE[name]:g})"
                )
    return {f"max_abs_diff_{k}": v for k, v in worst.items()}
