"""Training AsterNet (paper §II-B, Eq. 5): ``asternav train --config configs/NAME.toml``.

The config (:class:`TrainConfig`) is four tables, ``[model]``, ``[data]``, ``[optim]`` and
``[run]``; their defaults are the paper's recipe (Adam, learning rate 1e-3, batch 32, 50
epochs, learning rate halved every 10 epochs, 100K images) with the full DenseNet121 model.

**Data.** Training samples are sample indices ``0 .. train_count`` of ``data.seed``, made
on the fly by the Rust generator (or read from ``data.shards``, a folder written by
``asternav generate``); each epoch visits them in a fresh order that is a pure function
of ``(run.seed, epoch)``. With ``resample_each_epoch`` epoch ``e`` draws the indices
``e * train_count ...`` instead, so no image is seen twice. Validation uses seed
``data.seed + VALIDATION_SEED_OFFSET`` and the held-out test set of ``asternav eval`` seed
``data.seed + TEST_SEED_OFFSET``. A sample is a pure function of (seed, index) and the
generator keys its random streams by seed, so as long as training seeds stay below the
offset (1,000,003) no training seed ever draws a validation or test sample.

**Runs.** A run folder holds ``config.toml`` (the resolved config, every field),
``ckpt.pt`` (the latest checkpoint), ``best.pt`` (the one with the lowest validation
% l1), ``metrics.csv``, ``summary.json`` and, if TensorBoard is installed, ``tensorboard/``.
A checkpoint holds the model, optimizer, scheduler and gradient-scaler states, the step,
epoch and position in the epoch, the RNG states, the config and the bank's identity, so
``--resume`` continues exactly: the next step is bit-for-bit the one the uninterrupted run
would have taken (on the same device and thread count).

**Devices.** CUDA when present (mixed precision: bf16, or fp16 with a gradient scaler),
else the CPU in float32. Under ``torchrun`` each of the ``WORLD_SIZE`` ranks trains a
DistributedDataParallel replica on its own slice of every global batch (disjoint sample
indices; ``optim.batch_size`` is the global batch), BatchNorm is synchronised on CUDA,
and rank 0 alone validates, logs and writes checkpoints.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import random
import shutil
import time
from collections.abc import Iterator
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as torch_dist
from torch import nn
from torch.utils.data import DataLoader

from asternav import __version__, configfile, data, optics
from asternav.data import TEST_SEED_OFFSET, VALIDATION_SEED_OFFSET
from asternav.loss import DEFAULT_HUBER_DELTA_M, heteroscedastic_loss
from asternav.model import ModelConfig, build_model
from asternav.optics import ConfigError

__all__ = [
    "TEST_SEED_OFFSET",
    "VALIDATION_SEED_OFFSET",
    "DataConfig",
    "OptimConfig",
    "RunConfig",
    "TrainConfig",
    "load_checkpoint",
    "load_config",
    "train",
]


CHECKPOINT_FORMAT = "asternav-checkpoint"
CHECKPOINT_VERSION = 1
METRIC_COLUMNS = (
    "step",
    "epoch",
    "split",
    "loss",
    "l1_m",
    "l1_pct",
    "lr",
    "images_per_s",
    "time_s",
)


@dataclass
class DataConfig:
    """Where the images come from (``[data]``)."""

    bank: str = "out/banks/coded"
    """PSF bank folder (``asternav bank simulate --aperture coded --out ...``)."""
    shards: str = ""
    """A dataset folder written by ``asternav generate`` to train from instead of the
    on-the-fly generator ("" = generate); it must come from the same bank."""
    train_count: int = 100_000
    """Training images per epoch (the paper's 100K)."""
    val_count: int = 1_000
    """Validation images (seed ``seed + 1,000,003``)."""
    seed: int = 0
    """Generator seed of the training images; keep it below 1,000,003."""
    resample_each_epoch: bool = False
    """Draw new images every epoch instead of revisiting the same ``train_count``."""
    width_px: int = 0
    """Training crop width, working pixels (0 = the bank's width). The network is fully
    convolutional, so it may train on crops and run on whole frames."""
    height_px: int = 0
    """Training crop height, working pixels (0 = the bank's height)."""
    preset: str = "default"
    """Generator preset: ``"default"`` (every domain randomisation) or ``"paper"``."""
    synth: dict[str, Any] = field(default_factory=dict)
    """Overrides of generator fields (``SynthConfig``), e.g. ``alpha = [0.05, 1.0]``."""
    num_workers: int = 0
    """DataLoader worker processes (0 = generate in the training process)."""
    generator_threads: int = 0
    """Threads per generator call (0 = all cores, split between workers)."""


@dataclass
class OptimConfig:
    """The optimisation recipe (``[optim]``); defaults are the paper's."""

    lr: float = 1e-3
    """Adam's initial learning rate."""
    batch_size: int = 32
    """Images per step, summed over all ranks."""
    epochs: int = 50
    """Passes over ``data.train_count`` images."""
    lr_step_epochs: int = 10
    """The learning rate is multiplied by ``lr_gamma`` every this many epochs."""
    lr_gamma: float = 0.5
    """Learning-rate decay factor."""
    weight_decay: float = 0.0
    """Adam's L2 weight decay."""
    huber_delta_m: float = DEFAULT_HUBER_DELTA_M
    """Huber threshold delta of Eq. 5, metres."""
    no_return_depth_m: float = 0.0
    """Supervise "no return" pixels (no surface in range) to read at least this far, metres;
    0 masks them out of the loss, as the paper's Eq. 5 does (see :mod:`asternav.loss`)."""
    no_return_weight: float = 1.0
    """Weight of each supervised no-return pixel in the loss's mean, against 1 for a pixel
    with a surface."""
    grad_clip_norm: float = 0.0
    """Clip the gradient's global norm to this value (0 = no clipping)."""


@dataclass
class RunConfig:
    """How the run executes (``[run]``); none of these change what one step computes
    except ``seed``, ``device``, ``amp`` and ``deterministic``."""

    seed: int = 0
    """Seeds the weight initialisation and the epoch orders."""
    device: str = "auto"
    """``"auto"`` (CUDA if available), ``"cpu"``, ``"cuda"``."""
    amp: str = "auto"
    """Mixed precision on CUDA: ``"auto"`` (bf16 where supported, else fp16), ``"bf16"``,
    ``"fp16"`` or ``"off"``. The CPU always trains in float32."""
    deterministic: bool = True
    """Deterministic kernels where PyTorch has them (cuDNN benchmark off)."""
    threads: int = 0
    """torch intra-op threads (0 = torch's default)."""
    max_steps: int = 0
    """Stop after this many steps in all (0 = run every epoch)."""
    max_minutes: float = 0.0
    """Stop (with a checkpoint) after this much wall time in this process (0 = no limit)."""
    log_every_steps: int = 50
    """Steps between training rows of ``metrics.csv``."""
    val_every_steps: int = 0
    """Steps between validations (0 = at the end of every epoch only)."""
    checkpoint_every_steps: int = 1000
    """Steps between checkpoints (one is also written at every epoch end and at the end)."""
    progress: bool = True
    """Show a tqdm progress bar."""
    tensorboard: bool = True
    """Also log to ``tensorboard/`` when the tensorboard package is installed."""


@dataclass
class TrainConfig:
    """Everything that defines a training run."""

    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    run: RunConfig = field(default_factory=RunConfig)


# Keys that may differ between a run and its resumption: they change how it executes or
# when it stops, not what any step computes.
RESUMABLE_CHANGES = frozenset(
    {
        "optim.epochs",
        "run.max_steps",
        "run.max_minutes",
        "run.log_every_steps",
        "run.val_every_steps",
        "run.checkpoint_every_steps",
        "run.progress",
        "run.tensorboard",
        "run.threads",
        "data.num_workers",
        "data.generator_threads",
    }
)


def load_config(path: str | Path | None, overrides: list[str] | None = None) -> TrainConfig:
    """The config in the TOML file ``path`` (``None``: the defaults), with ``KEY=VALUE``
    overrides (dotted keys, TOML values) applied on top."""
    values: dict[str, Any] = {}
    if path is not None:
        config = configfile.load_toml(TrainConfig, path)
        values = configfile.to_dict(config)
    for text in overrides or []:
        key, value = configfile.parse_override(text)
        configfile.set_dotted(values, key, value)
    where = f"{path}: " if path is not None else ""
    try:
        config = configfile.from_dict(TrainConfig, values)
    except ConfigError as err:
        raise ConfigError(f"{where}{err}") from None
    validate(config)
    return config


def validate(config: TrainConfig) -> None:
    """Range checks the types alone do not express; the error names the key."""
    checks = [
        (config.data.train_count >= 1, "data.train_count must be >= 1"),
        (config.data.val_count >= 0, "data.val_count must be >= 0"),
        (
            0 <= config.data.seed < VALIDATION_SEED_OFFSET,
            f"data.seed must be in [0, {VALIDATION_SEED_OFFSET}) so that it never draws "
            "validation or test samples",
        ),
        (config.data.width_px >= 0 and config.data.height_px >= 0, "data sizes must be >= 0"),
        (config.data.preset in ("default", "paper"), "data.preset must be default or paper"),
        (config.data.num_workers >= 0, "data.num_workers must be >= 0"),
        (config.data.generator_threads >= 0, "data.generator_threads must be >= 0"),
        (config.optim.lr > 0, "optim.lr must be > 0"),
        (config.optim.batch_size >= 1, "optim.batch_size must be >= 1"),
        (config.optim.epochs >= 1, "optim.epochs must be >= 1"),
        (config.optim.lr_step_epochs >= 1, "optim.lr_step_epochs must be >= 1"),
        (0 < config.optim.lr_gamma <= 1, "optim.lr_gamma must be in (0, 1]"),
        (config.optim.weight_decay >= 0, "optim.weight_decay must be >= 0"),
        (config.optim.huber_delta_m > 0, "optim.huber_delta_m must be > 0"),
        (config.optim.grad_clip_norm >= 0, "optim.grad_clip_norm must be >= 0"),
        (
            config.optim.no_return_depth_m == 0
            or config.model.depth_min_m < config.optim.no_return_depth_m < config.model.depth_max_m,
            "optim.no_return_depth_m must be 0 (off) or inside the depth head's range "
            f"({config.model.depth_min_m}, {config.model.depth_max_m}) m, got "
            f"{config.optim.no_return_depth_m}",
        ),
        (config.optim.no_return_weight > 0, "optim.no_return_weight must be > 0"),
        (config.run.seed >= 0, "run.seed must be >= 0"),
        (config.run.device in ("auto", "cpu", "cuda"), "run.device must be auto, cpu or cuda"),
        (config.run.amp in ("auto", "off", "bf16", "fp16"), "run.amp must be auto/off/bf16/fp16"),
        (config.run.threads >= 0, "run.threads must be >= 0"),
        (config.run.max_steps >= 0, "run.max_steps must be >= 0"),
        (config.run.max_minutes >= 0, "run.max_minutes must be >= 0"),
        (config.run.log_every_steps >= 1, "run.log_every_steps must be >= 1"),
        (config.run.val_every_steps >= 0, "run.val_every_steps must be >= 0"),
        (config.run.checkpoint_every_steps >= 1, "run.checkpoint_every_steps must be >= 1"),
        (config.data.train_count >= config.optim.batch_size, "data.train_count < batch_size"),
    ]
    for ok, message in checks:
        if not ok:
            raise ConfigError(f"invalid training config: {message}")
    try:
        data.synth_config("default", **config.data.synth)
    except ConfigError as err:
        raise ConfigError(f"invalid training config: data.synth: {err}") from None
    for key in ("width_px", "height_px"):
        if key in config.data.synth:
            raise ConfigError(f"invalid training config: set data.{key}, not data.synth.{key}")


def _flatten(values: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in values.items():
        if isinstance(value, dict) and key != "synth":
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[prefix + key] = value
    return flat


def config_differences(a: TrainConfig, b: TrainConfig) -> list[str]:
    """Dotted keys whose values differ between two configs."""
    fa, fb = _flatten(configfile.to_dict(a)), _flatten(configfile.to_dict(b))
    return sorted(k for k in fa.keys() | fb.keys() if fa.get(k) != fb.get(k))


def recipe_differences(a: TrainConfig, b: TrainConfig) -> list[str]:
    """The keys that differ between two configs and that a resumed run may not change."""
    return [k for k in config_differences(a, b) if k not in RESUMABLE_CHANGES]


# ---------------------------------------------------------------------------------------
# Devices and ranks


@dataclass(frozen=True)
class _Ranks:
    rank: int
    world: int
    local_rank: int

    @property
    def main(self) -> bool:
        return self.rank == 0

    @classmethod
    def from_env(cls) -> _Ranks:
        """torchrun sets RANK, WORLD_SIZE and LOCAL_RANK; a plain process is rank 0 of 1."""
        world = int(os.environ.get("WORLD_SIZE", "1"))
        return cls(
            rank=int(os.environ.get("RANK", "0")),
            world=world,
            local_rank=int(os.environ.get("LOCAL_RANK", "0")),
        )


def _device(config: RunConfig, ranks: _Ranks) -> torch.device:
    wanted = config.device
    if wanted == "auto":
        wanted = "cuda" if torch.cuda.is_available() else "cpu"
    if wanted == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError("run.device = cuda, but no CUDA device is available")
        return torch.device("cuda", ranks.local_rank)
    return torch.device("cpu")


def _amp_dtype(config: RunConfig, device: torch.device) -> torch.dtype | None:
    if device.type != "cuda":
        if config.amp in ("bf16", "fp16"):
            raise ConfigError(f"run.amp = {config.amp} needs CUDA; the CPU trains in float32")
        return None
    if config.amp == "off":
        return None
    if config.amp == "bf16" or (config.amp == "auto" and torch.cuda.is_bf16_supported()):
        return torch.bfloat16
    return torch.float16


# ---------------------------------------------------------------------------------------
# Data


@dataclass
class _Data:
    bank: optics.Bank
    synth_config: dict[str, Any]
    train: Any  # SyntheticDataset or ShardDataset
    val: data.SyntheticDataset | None
    train_seed: int


def _bank_identity(bank: optics.Bank, path: str) -> dict[str, Any]:
    spec = bank.manifest.get("spec") or {}
    lens = spec.get("camera", {}).get("lens", {})
    return {
        # Resolved, so that export finds the bank from any working directory.
        "path": str(Path(path).resolve()),
        "sha256": bank.sha256,
        "depths_m": [float(z) for z in bank.depths_m],
        "aperture": bank.aperture or "captured",
        "focus_distance_m": lens.get("focus_distance_m"),
        "psf_model": spec.get("psf_model", {}).get("model", "captured"),
        "width_px": int(bank.images.shape[2]),
        "height_px": int(bank.images.shape[1]),
    }


def _prepare_data(config: TrainConfig) -> _Data:
    cfg = config.data
    bank = optics.load_bank(cfg.bank)
    lo, hi = float(bank.depths_m.min()), float(bank.depths_m.max())
    if not config.model.depth_min_m < lo <= hi < config.model.depth_max_m:
        raise ConfigError(
            f"the bank's depths {lo:g}..{hi:g} m must lie strictly inside the model's "
            f"[model.depth_min_m, model.depth_max_m] = [{config.model.depth_min_m:g}, "
            f"{config.model.depth_max_m:g}] m"
        )
    sizes = {k: v for k, v in (("width_px", cfg.width_px), ("height_px", cfg.height_px)) if v}
    threads = cfg.generator_threads or None
    train: Any
    if cfg.shards:
        if cfg.resample_each_epoch:
            raise ConfigError("data.resample_each_epoch needs the generator, not data.shards")
        train = data.ShardDataset(cfg.shards)
        manifest = train.dataset.manifest
        if manifest["bank"]["sha256"] != bank.sha256:
            raise ConfigError(
                f"data.shards {cfg.shards} was generated from bank "
                f"{manifest['bank']['sha256'][:12]}, data.bank is {bank.sha256[:12]}"
            )
        if len(train) < cfg.train_count:
            raise ConfigError(
                f"data.shards holds {len(train)} samples, data.train_count asks {cfg.train_count}"
            )
        synth = dict(manifest["config"])
        seed = int(manifest["seed"])
    else:
        synth = data.synth_config(cfg.preset, **cfg.synth, **sizes)  # type: ignore[arg-type]
        seed = cfg.seed
        count = cfg.train_count * (config.optim.epochs if cfg.resample_each_epoch else 1)
        train = data.SyntheticDataset(bank, count=count, seed=seed, config=synth, threads=threads)
    val = None
    if cfg.val_count:
        val = data.SyntheticDataset(
            bank,
            count=cfg.val_count,
            seed=seed + VALIDATION_SEED_OFFSET,
            config=synth,
            threads=threads,
        )
    return _Data(bank=bank, synth_config=synth, train=train, val=val, train_seed=seed)


def _epoch_batches(config: TrainConfig, epoch: int, ranks: _Ranks) -> list[list[int]]:
    """This rank's share of every global batch of ``epoch``, in order.

    The order is a permutation drawn from ``(run.seed, epoch)`` alone, so any process can
    recompute it; each global batch is cut into ``world`` contiguous, disjoint slices.
    """
    count, batch = config.data.train_count, config.optim.batch_size
    order = np.random.default_rng([config.run.seed, epoch]).permutation(count)
    if config.data.resample_each_epoch and not config.data.shards:
        order = order + epoch * count
    per_rank = batch // ranks.world
    batches = []
    for b in range(count // batch):
        global_batch = order[b * batch : (b + 1) * batch]
        mine = global_batch[ranks.rank * per_rank : (ranks.rank + 1) * per_rank]
        batches.append([int(i) for i in mine])
    return batches


def _collate(samples: list[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    return {name: torch.stack([s[name] for s in samples]) for name in ("image", "depth", "valid")}


# ---------------------------------------------------------------------------------------
# Metrics


class _Sums:
    """Running sums over valid pixels (and batches for the loss), kept as tensors on the
    training device so that logging does not synchronise with the GPU every step."""

    def __init__(self) -> None:
        self.totals: torch.Tensor | None = None
        self.images = 0

    def add(self, loss: torch.Tensor, depth: torch.Tensor, batch: dict[str, torch.Tensor]) -> None:
        with torch.no_grad():
            valid = batch["valid"]
            target = batch["depth"]
            error = (depth.float() - target).abs()
            zero = torch.zeros_like(error)
            relative = torch.where(valid, error / torch.where(valid, target, 1.0), zero)
            step = torch.stack(
                [
                    loss.detach().float(),
                    torch.ones_like(loss, dtype=torch.float32),
                    torch.where(valid, error, zero).sum(),
                    relative.sum(),
                    valid.sum().float(),
                ]
            ).double()
            self.totals = step if self.totals is None else self.totals + step
            self.images += int(depth.shape[0])

    def summary(self) -> dict[str, float]:
        if self.totals is None:
            return {"loss": math.nan, "l1_m": math.nan, "l1_pct": math.nan}
        loss, batches, abs_error, rel_error, pixels = self.totals.tolist()
        pixels = max(pixels, 1.0)
        return {
            "loss": loss / max(batches, 1.0),
            "l1_m": abs_error / pixels,
            "l1_pct": 100.0 * rel_error / pixels,
        }


class _MetricsLog:
    """``metrics.csv`` (and TensorBoard when installed), on rank 0 only."""

    def __init__(self, run_dir: Path, *, resume_step: int, tensorboard: bool) -> None:
        self.path = run_dir / "metrics.csv"
        kept: list[dict[str, str]] = []
        if resume_step and self.path.exists():
            # Rows logged after the checkpoint belong to steps that will be re-run.
            with self.path.open(newline="") as file:
                kept = [row for row in csv.DictReader(file) if int(row["step"]) <= resume_step]
        with self.path.open("w", newline="") as file:
            writer = csv.DictWriter(file, fieldnames=METRIC_COLUMNS)
            writer.writeheader()
            writer.writerows(kept)
        self.writer: Any = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError:
                pass
            else:
                self.writer = SummaryWriter(str(run_dir / "tensorboard"), purge_step=resume_step)

    def write(self, row: dict[str, Any]) -> None:
        with self.path.open("a", newline="") as file:
            csv.DictWriter(file, fieldnames=METRIC_COLUMNS).writerow(
                {k: _csv_value(row.get(k)) for k in METRIC_COLUMNS}
            )
        if self.writer is not None:
            for key in ("loss", "l1_m", "l1_pct", "lr", "images_per_s"):
                if row.get(key) is not None:
                    self.writer.add_scalar(f"{row['split']}/{key}", row[key], row["step"])

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()


def _csv_value(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


# ---------------------------------------------------------------------------------------
# Checkpoints


@dataclass
class _Progress:
    step: int = 0
    epoch: int = 0
    batch_in_epoch: int = 0
    best_val_l1_pct: float = math.inf
    best_step: int = -1


def _rng_states() -> dict[str, Any]:
    return {
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else [],
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def _set_rng_states(states: dict[str, Any]) -> None:
    torch.set_rng_state(states["torch"])
    if states["cuda"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(states["cuda"])
    np.random.set_state(states["numpy"])
    random.setstate(states["python"])


def _unwrap(model: nn.Module) -> nn.Module:
    inner = getattr(model, "module", model)
    assert isinstance(inner, nn.Module)
    return inner


def _save_checkpoint(
    path: Path,
    *,
    config: TrainConfig,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    scaler: torch.amp.GradScaler,
    progress: _Progress,
    prepared: _Data,
) -> None:
    checkpoint = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "written_by": f"asternav {__version__}, torch {torch.__version__}",
        "config": configfile.to_dict(config),
        "model": _unwrap(model).state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "scaler": scaler.state_dict(),
        "progress": dataclasses.asdict(progress),
        "rng": _rng_states(),
        "bank": _bank_identity(prepared.bank, config.data.bank),
        "synth_config": prepared.synth_config,
        "seeds": {
            "train": prepared.train_seed,
            "validation": prepared.train_seed + VALIDATION_SEED_OFFSET,
            "test": prepared.train_seed + TEST_SEED_OFFSET,
        },
    }
    staged = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    torch.save(checkpoint, staged)
    os.replace(staged, path)


def load_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint written by :func:`train` (CPU tensors), with its config as a
    :class:`TrainConfig` under ``"train_config"``."""
    file = Path(path)
    try:
        # Our checkpoints hold NumPy and Python RNG states, which weights_only refuses.
        checkpoint: dict[str, Any] = torch.load(file, map_location="cpu", weights_only=False)
    except FileNotFoundError:
        raise ConfigError(f"{file}: no such checkpoint") from None
    except Exception as err:
        raise ConfigError(f"{file}: unreadable checkpoint: {err}") from err
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise ConfigError(f"{file}: not an {CHECKPOINT_FORMAT} file")
    if checkpoint.get("version") != CHECKPOINT_VERSION:
        raise ConfigError(
            f"{file}: checkpoint version {checkpoint.get('version')!r}, this asternav reads "
            f"{CHECKPOINT_VERSION}"
        )
    checkpoint["train_config"] = configfile.from_dict(TrainConfig, checkpoint["config"])
    return checkpoint


# ---------------------------------------------------------------------------------------
# The loop


def _autocast(device: torch.device, dtype: torch.dtype | None) -> AbstractContextManager[Any]:
    if dtype is None:
        return nullcontext()
    return torch.autocast(device_type=device.type, dtype=dtype)


def _to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def _batches(
    dataset: Any, batches: list[list[int]], config: DataConfig
) -> Iterator[dict[str, torch.Tensor]]:
    loader = DataLoader(
        dataset,
        batch_sampler=batches,
        num_workers=config.num_workers,
        collate_fn=_collate,
        pin_memory=torch.cuda.is_available(),
        persistent_workers=False,
    )
    yield from loader


def _loss(
    depth: torch.Tensor,
    log_variance: torch.Tensor,
    batch: dict[str, torch.Tensor],
    optim: OptimConfig,
) -> torch.Tensor:
    return heteroscedastic_loss(
        depth,
        log_variance,
        batch["depth"],
        batch["valid"],
        delta_m=optim.huber_delta_m,
        no_return_depth_m=optim.no_return_depth_m,
        no_return_weight=optim.no_return_weight,
    )


def _validate(
    model: nn.Module,
    val: data.SyntheticDataset,
    *,
    config: TrainConfig,
    device: torch.device,
    amp: torch.dtype | None,
) -> dict[str, float]:
    batch = config.optim.batch_size
    batches = [list(range(i, min(i + batch, len(val)))) for i in range(0, len(val), batch)]
    sums = _Sums()
    was_training = model.training
    model.eval()
    with torch.no_grad():
        for cpu_batch in _batches(val, batches, config.data):
            b = _to_device(cpu_batch, device)
            with _autocast(device, amp):
                depth, log_variance = model(b["image"])
            loss = _loss(depth, log_variance, b, config.optim)
            sums.add(loss, depth, b)
    model.train(was_training)
    return sums.summary()


def train(
    config: TrainConfig,
    run_dir: str | Path,
    *,
    resume: bool = False,
) -> dict[str, Any]:
    """Trains (or with ``resume``, continues) the run in ``run_dir``; returns the summary
    also written to ``summary.json``."""
    validate(config)
    run_dir = Path(run_dir)
    ranks = _Ranks.from_env()
    device = _device(config.run, ranks)
    amp = _amp_dtype(config.run, device)
    started_group = False
    if ranks.world > 1:
        if config.optim.batch_size % ranks.world:
            raise ConfigError(
                f"optim.batch_size {config.optim.batch_size} is not divisible by the "
                f"{ranks.world} ranks"
            )
        if not torch_dist.is_initialized():
            torch_dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
            started_group = True
        if device.type == "cuda":
            torch.cuda.set_device(device)
    if config.run.threads:
        torch.set_num_threads(config.run.threads)
    if config.run.deterministic:
        torch.backends.cudnn.benchmark = False
        torch.backends.cudnn.deterministic = True
    torch.manual_seed(config.run.seed)

    prepared = _prepare_data(config)
    model: nn.Module = build_model(config.model).to(device)
    optimizer = torch.optim.Adam(
        model.parameters(), lr=config.optim.lr, weight_decay=config.optim.weight_decay
    )
    scheduler = torch.optim.lr_scheduler.StepLR(
        optimizer, step_size=config.optim.lr_step_epochs, gamma=config.optim.lr_gamma
    )
    scaler = torch.amp.GradScaler(device.type, enabled=amp == torch.float16)
    progress = _Progress()
    checkpoint_path = run_dir / "ckpt.pt"
    if resume:
        checkpoint = load_checkpoint(checkpoint_path)
        changed = recipe_differences(checkpoint["train_config"], config)
        if changed:
            raise ConfigError(
                f"cannot resume {run_dir} with a different config: {', '.join(changed)} "
                "changed (only run-control keys and optim.epochs may change)"
            )
        if checkpoint["bank"]["sha256"] != prepared.bank.sha256:
            raise ConfigError(f"cannot resume {run_dir}: data.bank's content has changed")
        _unwrap(model).load_state_dict(checkpoint["model"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        scheduler.load_state_dict(checkpoint["scheduler"])
        scaler.load_state_dict(checkpoint["scaler"])
        progress = _Progress(**checkpoint["progress"])
        _set_rng_states(checkpoint["rng"])
    elif ranks.main:
        if checkpoint_path.exists():
            raise ConfigError(f"{run_dir} already holds a run; resume it with --resume {run_dir}")
        run_dir.mkdir(parents=True, exist_ok=True)
    if ranks.main:
        header = f"Resolved training config of this run (asternav {__version__})."
        (run_dir / "config.toml").write_text(
            configfile.to_toml(configfile.to_dict(config), header=header)
        )
    if ranks.world > 1:
        if device.type == "cuda":
            model = nn.SyncBatchNorm.convert_sync_batchnorm(model)  # type: ignore[no-untyped-call]
        model = nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None
        )

    steps_per_epoch = config.data.train_count // config.optim.batch_size
    total_steps = config.optim.epochs * steps_per_epoch
    if config.run.max_steps:
        total_steps = min(total_steps, config.run.max_steps)
    log = (
        _MetricsLog(run_dir, resume_step=progress.step, tensorboard=config.run.tensorboard)
        if (ranks.main)
        else None
    )
    bar = _progress_bar(
        total=total_steps, initial=progress.step, enabled=config.run.progress and ranks.main
    )
    started = time.monotonic()
    window, window_start = _Sums(), time.monotonic()
    last_val: dict[str, float] = {}
    last_val_step = -1
    stop_reason = "done"

    def save(*, also_best: bool = False) -> None:
        if not ranks.main:
            return
        _save_checkpoint(
            checkpoint_path,
            config=config,
            model=model,
            optimizer=optimizer,
            scheduler=scheduler,
            scaler=scaler,
            progress=progress,
            prepared=prepared,
        )
        if also_best:
            shutil.copyfile(checkpoint_path, run_dir / "best.pt")

    def validate_now() -> bool:
        """Validates (rank 0); true when this is the best validation % l1 so far."""
        nonlocal last_val, last_val_step
        if prepared.val is None or not ranks.main:
            return False
        last_val = _validate(_unwrap(model), prepared.val, config=config, device=device, amp=amp)
        last_val_step = progress.step
        improved = last_val["l1_pct"] < progress.best_val_l1_pct
        if improved:
            progress.best_val_l1_pct, progress.best_step = last_val["l1_pct"], progress.step
        assert log is not None
        log.write(
            {
                "step": progress.step,
                "epoch": progress.epoch,
                "split": "val",
                **last_val,
                "lr": optimizer.param_groups[0]["lr"],
                "time_s": time.monotonic() - started,
            }
        )
        bar.set_postfix(val_l1_pct=f"{last_val['l1_pct']:.2f}")
        return improved

    model.train()
    try:
        while progress.step < total_steps:
            batches = _epoch_batches(config, progress.epoch, ranks)[progress.batch_in_epoch :]
            for cpu_batch in _batches(prepared.train, batches, config.data):
                b = _to_device(cpu_batch, device)
                with _autocast(device, amp):
                    depth, log_variance = model(b["image"])
                loss = _loss(depth, log_variance, b, config.optim)
                optimizer.zero_grad(set_to_none=True)
                scaler.scale(loss).backward()  # type: ignore[no-untyped-call]
                if config.optim.grad_clip_norm:
                    scaler.unscale_(optimizer)
                    nn.utils.clip_grad_norm_(model.parameters(), config.optim.grad_clip_norm)
                scaler.step(optimizer)
                scaler.update()
                progress.step += 1
                progress.batch_in_epoch += 1
                window.add(loss.detach(), depth.detach(), b)
                bar.update(1)
                if ranks.main and progress.step % config.run.log_every_steps == 0:
                    assert log is not None
                    elapsed = time.monotonic() - window_start
                    summary = window.summary()
                    log.write(
                        {
                            "step": progress.step,
                            "epoch": progress.epoch,
                            "split": "train",
                            **summary,
                            "lr": optimizer.param_groups[0]["lr"],
                            "images_per_s": window.images * ranks.world / max(elapsed, 1e-9),
                            "time_s": time.monotonic() - started,
                        }
                    )
                    bar.set_postfix(loss=f"{summary['loss']:.4f}", l1=f"{summary['l1_m']:.3f}")
                    window, window_start = _Sums(), time.monotonic()
                if progress.batch_in_epoch == steps_per_epoch:
                    scheduler.step()
                    progress.epoch += 1
                    progress.batch_in_epoch = 0
                    save(also_best=validate_now())
                elif config.run.val_every_steps and progress.step % config.run.val_every_steps == 0:
                    save(also_best=validate_now())
                elif progress.step % config.run.checkpoint_every_steps == 0:
                    save()
                if progress.step >= total_steps:
                    break
                if config.run.max_minutes and _out_of_time(
                    started, config.run.max_minutes, ranks, device
                ):
                    stop_reason = f"time limit ({config.run.max_minutes:g} min)"
                    break
            if stop_reason != "done":
                break
        if last_val_step != progress.step:
            save(also_best=validate_now())
    finally:
        bar.close()
        if log is not None:
            log.close()
    result: dict[str, Any] = {
        "step": progress.step,
        "epoch": progress.epoch,
        "total_steps": total_steps,
        "stopped": stop_reason,
        "best_val_l1_pct": progress.best_val_l1_pct if progress.best_step >= 0 else None,
        "best_step": progress.best_step,
        "last_val": last_val,
        "train_seed": prepared.train_seed,
        "validation_seed": prepared.train_seed + VALIDATION_SEED_OFFSET,
        "test_seed": prepared.train_seed + TEST_SEED_OFFSET,
        "bank_sha256": prepared.bank.sha256,
        "wall_s": time.monotonic() - started,
    }
    if ranks.main:
        (run_dir / "summary.json").write_text(json.dumps(result, indent=2) + "\n")
    if started_group:
        # Keep every rank alive until rank 0 has written its last checkpoint.
        torch_dist.barrier()
        torch_dist.destroy_process_group()
    return result


def _out_of_time(started: float, minutes: float, ranks: _Ranks, device: torch.device) -> bool:
    """Whether the time limit is reached; rank 0's clock decides for every rank, since
    ranks that stopped at different steps would wait on each other forever."""
    late = torch.tensor([float(time.monotonic() - started >= 60.0 * minutes)], device=device)
    if ranks.world > 1:
        torch_dist.broadcast(late, src=0)
    return bool(late.item())


def _progress_bar(*, total: int, initial: int, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="step", desc="train", disable=not enabled)
