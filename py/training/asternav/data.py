"""Synthetic training data from the Rust generator (``asternav-core::synth``), for PyTorch.

A sample is a pure function of ``(seed, index, config, bank)``: sample ``k`` is the same in
any batch, process or machine. Arrays are ``[N, 1, H, W]``:

- ``image`` (float32): what the onboard camera delivers after the documented conversion of
  raw values, ``(DN - black) / (white - black)``, shot and read noise, quantisation and
  Gaussian noise included. Any normalisation belongs inside the network.
- ``depth`` (float32): ground truth in metres; :data:`FAR_DEPTH_M` where there is no return.
- ``valid`` (bool): true where ``depth`` is a real surface.

Configs are dicts of the fields of ``SynthConfig`` (see :func:`synth_config`); absent fields
take the training default, in which every domain randomisation is on.

Work runs on ``threads`` threads (default: ``RAYON_NUM_THREADS``, else every core) with the
GIL released, on a pool that lives only for the call, so the generator is safe in forked
DataLoader workers.
"""

from __future__ import annotations

import json
import os
import weakref
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import numpy.typing as npt

from asternav import _core
from asternav.optics import Bank, ConfigError

if TYPE_CHECKING:
    import torch

__all__ = [
    "FAR_DEPTH_M",
    "Generator",
    "ShardDataset",
    "SyntheticDataset",
    "generate_batch",
    "synth_config",
]

FAR_DEPTH_M: float = _core.FAR_DEPTH_M
"""Ground-truth depth of pixels with no return ("far"); ``valid`` is false there."""

VALIDATION_SEED_OFFSET = 1_000_003
"""Validation samples are drawn from generator seed ``data.seed + VALIDATION_SEED_OFFSET``."""
TEST_SEED_OFFSET = 2 * VALIDATION_SEED_OFFSET
"""The default held-out test seed of ``asternav eval`` is ``data.seed + TEST_SEED_OFFSET``,
so training (seed ``data.seed``) never draws it."""

Batch = dict[str, Any]
"""``image``, ``depth``, ``valid`` arrays, and optionally ``records`` (a list of dicts)."""
Preset = Literal["default", "paper"]


def synth_config(preset: Preset = "default", **overrides: Any) -> dict[str, Any]:
    """The full generator config of ``preset`` with ``overrides`` applied.

    ``"default"`` is the training default (the paper's generator plus every domain
    randomisation); ``"paper"`` is the paper's generator alone.
    """
    config: dict[str, Any] = json.loads(_core.synth_config_json(preset))
    unknown = sorted(set(overrides) - set(config))
    if unknown:
        raise ConfigError(f"invalid synth config: unknown field(s) {', '.join(unknown)}")
    config.update(overrides)
    return config


class Generator:
    """The generator prepared for one bank and config: reuse it for many batches."""

    def __init__(self, bank: Bank, config: Mapping[str, Any] | None = None) -> None:
        config_json = None if config is None else json.dumps(dict(config))
        self._core = _core.Generator(*bank.core_parts(), config_json)
        self.bank_sha256 = bank.sha256
        self.depths_m = [float(z) for z in bank.depths_m]
        self.config: dict[str, Any] = json.loads(self._core.config_json)

    @property
    def size(self) -> tuple[int, int]:
        """Output ``(height, width)`` in pixels."""
        return self._core.size

    @property
    def reference_sha256(self) -> str | None:
        """Hash of the reference-folder images a sample depends on (``None`` if built in)."""
        return self._core.reference_sha256

    def generate(
        self,
        *,
        seed: int,
        start: int,
        count: int,
        threads: int | None = None,
        records: bool = False,
    ) -> Batch:
        """Samples ``start .. start + count`` of ``seed``.

        With ``records``, the result also holds ``"records"``: what was drawn for each
        sample (layers with depth, reflectivity, crop; gains; noise), as a list of dicts.
        """
        _check_indices(seed, start)
        image, depth, valid, drawn = self._core.generate(
            seed=seed, start=start, count=count, threads=threads, records=records
        )
        return _batch(image, depth, valid, drawn)

    def generate_indices(
        self,
        *,
        seed: int,
        indices: Sequence[int],
        threads: int | None = None,
        records: bool = False,
    ) -> Batch:
        """The samples ``indices`` of ``seed``, in that order (as :meth:`generate`)."""
        wanted = [int(i) for i in indices]
        _check_indices(seed, *wanted)
        image, depth, valid, drawn = self._core.generate_indices(
            seed=seed, indices=wanted, threads=threads, records=records
        )
        return _batch(image, depth, valid, drawn)

    def new_batch(self, count: int) -> Batch:
        """Zeroed arrays for :meth:`generate_into` of ``count`` samples."""
        height, width = self.size
        shape = (count, 1, height, width)
        return {
            "image": np.zeros(shape, dtype=np.float32),
            "depth": np.zeros(shape, dtype=np.float32),
            "valid": np.zeros(shape, dtype=np.bool_),
        }

    def generate_into(
        self,
        batch: Batch,
        *,
        seed: int,
        start: int,
        threads: int | None = None,
        records: bool = False,
    ) -> list[dict[str, Any]] | None:
        """Fills caller-owned arrays (see :meth:`new_batch`; any C-contiguous arrays of that
        shape and dtype) with samples from ``start``; returns their records if asked."""
        _check_indices(seed, start)
        drawn = self._core.generate_into(
            batch["image"],
            batch["depth"],
            batch["valid"],
            seed=seed,
            start=start,
            threads=threads,
            records=records,
        )
        return None if drawn is None else list(json.loads(drawn))


def _check_indices(seed: int, *starts: int) -> None:
    if seed < 0 or any(s < 0 for s in starts):
        raise ConfigError(
            f"invalid sample index: seed and indices must be >= 0, got {seed}, {starts}"
        )


def _batch(
    image: npt.NDArray[np.float32],
    depth: npt.NDArray[np.float32],
    valid: npt.NDArray[np.bool_],
    records_json: str | None,
) -> Batch:
    batch: Batch = {"image": image, "depth": depth, "valid": valid}
    if records_json is not None:
        batch["records"] = list(json.loads(records_json))
    return batch


# Preparing a generator copies the bank and builds its dot labels; keep the last few.
_GENERATORS: OrderedDict[tuple[int, str], tuple[weakref.ref[Bank], Generator]] = OrderedDict()
_CACHED_GENERATORS = 4


def _generator_for(bank: Bank, config: Mapping[str, Any] | None) -> Generator:
    key = (id(bank), json.dumps(None if config is None else dict(config), sort_keys=True))
    cached = _GENERATORS.get(key)
    if cached is not None and cached[0]() is bank:
        _GENERATORS.move_to_end(key)
        return cached[1]
    generator = Generator(bank, config)
    _GENERATORS[key] = (weakref.ref(bank), generator)
    while len(_GENERATORS) > _CACHED_GENERATORS:
        _GENERATORS.popitem(last=False)
    return generator


def generate_batch(
    bank: Bank,
    *,
    seed: int,
    start: int,
    count: int,
    config: Mapping[str, Any] | None = None,
    threads: int | None = None,
) -> Batch:
    """Samples ``start .. start + count`` of ``seed`` from ``bank``: ``"image"``, ``"depth"``
    (float32 ``[count, 1, H, W]``, metres, :data:`FAR_DEPTH_M` for far) and ``"valid"``.

    Sample ``start + i`` is the same whichever batch it is drawn in. The prepared generator
    is cached per bank object and config.
    """
    return _generator_for(bank, config).generate(
        seed=seed, start=start, count=count, threads=threads
    )


def _threads_per_worker(threads: int | None) -> int | None:
    """Splits the cores between DataLoader workers so they do not oversubscribe them."""
    if threads is not None:
        return threads
    from torch.utils.data import get_worker_info

    info = get_worker_info()
    if info is None:
        return None
    cores = len(os.sched_getaffinity(0))
    return max(1, cores // info.num_workers)


def _to_samples(batch: Batch) -> list[dict[str, torch.Tensor]]:
    import torch

    tensors = {
        name: torch.from_numpy(np.asarray(batch[name])) for name in ("image", "depth", "valid")
    }
    count = tensors["image"].shape[0]
    return [{name: t[i] for name, t in tensors.items()} for i in range(count)]


class SyntheticDataset:
    """A map-style PyTorch dataset generating samples on the fly: item ``k`` is sample
    ``start + k`` of ``seed``.

    Items are dicts of tensors ``image``, ``depth`` (float32 ``[1, H, W]``) and ``valid``
    (bool). A DataLoader fetches whole batches through :meth:`__getitems__`, generated in
    parallel in Rust. Nothing depends on a worker's random state, so workers need no
    seeding and any sampler (shuffling, ``DistributedSampler``) sees the same samples.
    Inside DataLoader workers each call uses ``cores // num_workers`` threads unless
    ``threads`` is given.
    """

    def __init__(
        self,
        bank: Bank,
        *,
        count: int,
        seed: int,
        start: int = 0,
        config: Mapping[str, Any] | None = None,
        threads: int | None = None,
    ) -> None:
        if count < 0 or start < 0 or seed < 0:
            raise ConfigError(
                f"invalid dataset: count, start and seed must be >= 0, got {count}, {start}, {seed}"
            )
        self.generator = Generator(bank, config)
        self.count, self.seed, self.start, self.threads = count, seed, start, threads

    def __len__(self) -> int:
        return self.count

    def _indices(self, items: Sequence[int]) -> list[int]:
        indices = []
        for item in items:
            k = int(item)
            if k < 0:
                k += self.count
            if not 0 <= k < self.count:
                raise IndexError(f"sample {item} out of range for a dataset of {self.count}")
            indices.append(self.start + k)
        return indices

    def __getitems__(self, items: Sequence[int]) -> list[dict[str, torch.Tensor]]:
        batch = self.generator.generate_indices(
            seed=self.seed, indices=self._indices(items), threads=_threads_per_worker(self.threads)
        )
        return _to_samples(batch)

    def __getitem__(self, item: int) -> dict[str, torch.Tensor]:
        return self.__getitems__([item])[0]


class ShardDataset:
    """A map-style PyTorch dataset over a dataset written by ``asternav generate``.

    Shards are memory-mapped; items are as :class:`SyntheticDataset`'s (float16 shards are
    widened to float32). Every shard is checked against the manifest when opened.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        from asternav import shards

        self.dataset = shards.open_dataset(path)

    def __len__(self) -> int:
        return self.dataset.count

    def __getitems__(self, items: Sequence[int]) -> list[dict[str, torch.Tensor]]:
        return _to_samples(self.dataset.read([int(i) for i in items]))

    def __getitem__(self, item: int) -> dict[str, torch.Tensor]:
        return self.__getitems__([item])[0]
