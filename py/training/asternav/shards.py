"""Synthetic datasets on disk: sharded ``.npy`` files plus a JSON manifest.

Layout of a dataset folder (format ``asternav-synth-shards``, version 1)::

    dataset.json            manifest: seed, start, count, shard size, dtype, the full
                            generator config, the bank's hash and depths, the shard list
    shard-000000/
        image.npy           [n, 1, H, W] float32 (or float16), see asternav.data
        depth.npy           [n, 1, H, W] same dtype, metres, FAR_DEPTH_M where not valid
        valid.npy           [n, 1, H, W] bool
        records.json        what was drawn for each of the n samples
    shard-000001/ ...

Shard ``i`` holds samples ``start + i * shard_size ...`` of ``seed``; every sample is a pure
function of its index, so any process or machine can write any subset of shards (see
``part``) and the folders can be merged by copying. A shard is written under a
``.partial`` name and renamed into place when complete, so a shard folder that exists is
whole, and a finished shard is never rewritten. Re-running the same command resumes.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from asternav import __version__
from asternav.data import FAR_DEPTH_M, Batch, Generator
from asternav.optics import AsterNavError

__all__ = ["FORMAT", "DatasetError", "ShardedDataset", "open_dataset", "write_dataset"]

FORMAT = "asternav-synth-shards"
FORMAT_VERSION = 1
MANIFEST = "dataset.json"
ARRAYS = ("image", "depth", "valid")
Dtype = Literal["float32", "float16"]
GENERATION_BATCH = 32


class DatasetError(AsterNavError):
    """A dataset folder is missing, malformed, or holds a different dataset."""


@dataclass(frozen=True)
class Shard:
    """One shard: its folder name and the samples it holds."""

    name: str
    start: int
    count: int


def _plan(start: int, count: int, shard_size: int) -> list[Shard]:
    return [
        Shard(f"shard-{i:06d}", start + offset, min(shard_size, count - offset))
        for i, offset in enumerate(range(0, count, shard_size))
    ]


def _identity(manifest: dict[str, Any]) -> dict[str, Any]:
    """The fields that define a dataset's content (what a resumed run must match)."""
    keys = ("format", "version", "seed", "start", "count", "shard_size", "dtype", "config")
    identity = {k: manifest.get(k) for k in keys}
    identity["bank_sha256"] = manifest.get("bank", {}).get("sha256")
    identity["reference_sha256"] = manifest.get("reference_sha256")
    return identity


def _write_json_atomically(path: Path, value: Any) -> None:
    staged = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    staged.write_text(json.dumps(value, indent=2) + "\n")
    os.replace(staged, path)


def write_dataset(
    generator: Generator,
    out: str | os.PathLike[str],
    *,
    count: int,
    seed: int,
    start: int = 0,
    shard_size: int = 256,
    dtype: Dtype = "float32",
    part: tuple[int, int] = (0, 1),
    bank_path: str | None = None,
    threads: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Writes (or resumes) a dataset of ``count`` samples of ``seed`` into ``out``.

    ``part = (j, n)`` writes only shards ``i`` with ``i % n == j``, so ``n`` processes or
    machines can share the work without talking to each other. Returns the manifest.
    """
    if count <= 0 or shard_size <= 0 or seed < 0 or start < 0:
        raise DatasetError(
            "invalid dataset size: count and shard_size must be > 0, seed and start >= 0 "
            f"(got count={count}, shard_size={shard_size}, seed={seed}, start={start})"
        )
    if dtype not in ("float32", "float16"):
        raise DatasetError(f"invalid dtype {dtype!r}: expected float32 or float16")
    index, parts = part
    if not 0 <= index < parts:
        raise DatasetError(f"invalid part {index}/{parts}: need 0 <= j < n")
    root = Path(out)
    plan = _plan(start, count, shard_size)
    height, width = generator.size
    manifest: dict[str, Any] = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "written_by": f"asternav {__version__}",
        "seed": seed,
        "start": start,
        "count": count,
        "shard_size": shard_size,
        "dtype": dtype,
        "height_px": height,
        "width_px": width,
        "far_depth_m": FAR_DEPTH_M,
        "image": "linear sensor units (DN - black) / (white - black), noise included",
        "config": generator.config,
        "bank": {
            "sha256": generator.bank_sha256,
            "path": bank_path,
            "depths_m": generator.depths_m,
        },
        "reference_sha256": generator.reference_sha256,
        "shards": [vars(shard) for shard in plan],
    }
    root.mkdir(parents=True, exist_ok=True)
    manifest_path = root / MANIFEST
    if manifest_path.exists():
        existing = _read_manifest(root)
        differing = [
            key
            for key, value in _identity(manifest).items()
            if _identity(existing).get(key) != value
        ]
        if differing:
            raise DatasetError(
                f"{root} already holds a different dataset (differs in {', '.join(differing)}); "
                "choose another --out or remove it"
            )
    else:
        _write_json_atomically(manifest_path, manifest)
    mine = [shard for i, shard in enumerate(plan) if i % parts == index]
    todo = [shard for shard in mine if not (root / shard.name).is_dir()]
    total = sum(shard.count for shard in mine)
    bar = _progress(total=total, initial=total - sum(s.count for s in todo), enabled=progress)
    try:
        for shard in todo:
            _write_shard(generator, root, shard, seed=seed, dtype=dtype, threads=threads, bar=bar)
    finally:
        bar.close()
    return manifest


def _progress(*, total: int, initial: int, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="img", desc="generate", disable=not enabled)


def _write_shard(
    generator: Generator,
    root: Path,
    shard: Shard,
    *,
    seed: int,
    dtype: Dtype,
    threads: int | None,
    bar: Any,
) -> None:
    staged = root / f".{shard.name}.partial"
    if staged.exists():
        shutil.rmtree(staged)
    staged.mkdir()
    height, width = generator.size
    shape = (shard.count, 1, height, width)
    files = {
        name: np.lib.format.open_memmap(
            staged / f"{name}.npy",
            mode="w+",
            dtype=np.bool_ if name == "valid" else np.dtype(dtype),
            shape=shape,
        )
        for name in ARRAYS
    }
    # float32 samples are generated straight into the memory-mapped files; float16 ones
    # through one reused float32 batch.
    staging = None if dtype == "float32" else generator.new_batch(GENERATION_BATCH)
    records: list[dict[str, Any]] = []
    for offset in range(0, shard.count, GENERATION_BATCH):
        n = min(GENERATION_BATCH, shard.count - offset)
        window = slice(offset, offset + n)
        target = (
            {name: files[name][window] for name in ARRAYS}
            if staging is None
            else {name: staging[name][:n] for name in ARRAYS}
        )
        drawn = generator.generate_into(
            target, seed=seed, start=shard.start + offset, threads=threads, records=True
        )
        if staging is not None:
            for name in ARRAYS:
                files[name][window] = target[name]
        records.extend(drawn or [])
        bar.update(n)
    for file in files.values():
        file.flush()
    del files
    (staged / "records.json").write_text(json.dumps(records))
    os.replace(staged, root / shard.name)


def _read_manifest(root: Path) -> dict[str, Any]:
    path = root / MANIFEST
    try:
        manifest: dict[str, Any] = json.loads(path.read_text())
    except FileNotFoundError:
        raise DatasetError(
            f"{path}: no dataset manifest (write one with asternav generate)"
        ) from None
    except (OSError, json.JSONDecodeError) as err:
        raise DatasetError(f"{path}: unreadable manifest: {err}") from err
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise DatasetError(f"{path}: not an {FORMAT} manifest")
    if manifest.get("version") != FORMAT_VERSION:
        raise DatasetError(
            f"{path}: {FORMAT} version {manifest.get('version')!r}, this asternav reads "
            f"version {FORMAT_VERSION}"
        )
    return manifest


@dataclass(frozen=True)
class ShardedDataset:
    """An opened dataset folder: its manifest and memory-mapped complete shards."""

    root: Path
    manifest: dict[str, Any]
    shards: tuple[Shard, ...]
    arrays: tuple[dict[str, npt.NDArray[Any]], ...]

    @property
    def count(self) -> int:
        """Samples in the complete shards."""
        return sum(shard.count for shard in self.shards)

    @property
    def missing(self) -> list[str]:
        """Planned shards not written yet."""
        present = {shard.name for shard in self.shards}
        return [s["name"] for s in self.manifest["shards"] if s["name"] not in present]

    def read(self, items: Sequence[int]) -> Batch:
        """Items ``items`` (positions among the complete shards, in order) as float32/bool
        arrays ``[len(items), 1, H, W]``."""
        ends = np.cumsum([shard.count for shard in self.shards])
        height, width = self.manifest["height_px"], self.manifest["width_px"]
        shape = (len(items), 1, height, width)
        batch: Batch = {
            "image": np.empty(shape, np.float32),
            "depth": np.empty(shape, np.float32),
            "valid": np.empty(shape, np.bool_),
        }
        for slot, item in enumerate(items):
            k = item + self.count if item < 0 else item
            if not 0 <= k < self.count:
                raise IndexError(f"item {item} out of range for {self.count} samples")
            which = int(np.searchsorted(ends, k, side="right"))
            local = k - (int(ends[which - 1]) if which else 0)
            for name in ARRAYS:
                batch[name][slot] = self.arrays[which][name][local]
        return batch

    def records(self) -> Iterator[dict[str, Any]]:
        """What was drawn for each sample, shard by shard."""
        for shard in self.shards:
            yield from json.loads((self.root / shard.name / "records.json").read_text())


def open_dataset(path: str | os.PathLike[str], *, require_complete: bool = True) -> ShardedDataset:
    """Opens a dataset folder and checks every present shard against the manifest.

    With ``require_complete`` (the default) a dataset with shards still to write is an
    error naming how many are missing.
    """
    root = Path(path)
    manifest = _read_manifest(root)
    height, width = manifest["height_px"], manifest["width_px"]
    shards, arrays = [], []
    for entry in manifest["shards"]:
        shard = Shard(str(entry["name"]), int(entry["start"]), int(entry["count"]))
        folder = root / shard.name
        if not folder.is_dir():
            continue
        opened: dict[str, npt.NDArray[Any]] = {}
        for name in ARRAYS:
            file = folder / f"{name}.npy"
            try:
                array = np.load(file, mmap_mode="r")
            except (OSError, ValueError) as err:
                raise DatasetError(f"{file}: unreadable shard array: {err}") from err
            expected = np.dtype(np.bool_ if name == "valid" else manifest["dtype"])
            if array.shape != (shard.count, 1, height, width) or array.dtype != expected:
                raise DatasetError(
                    f"{file}: holds {array.dtype}{list(array.shape)}, the manifest says "
                    f"{expected}{[shard.count, 1, height, width]}"
                )
            opened[name] = array
        shards.append(shard)
        arrays.append(opened)
    dataset = ShardedDataset(root, manifest, tuple(shards), tuple(arrays))
    if require_complete and dataset.missing:
        raise DatasetError(
            f"{root}: {len(dataset.missing)} of {len(manifest['shards'])} shards are not written "
            "yet (re-run asternav generate with the same arguments to finish)"
        )
    return dataset
