"""Datasets on disk: shards, manifest, resume, parts, and the torch dataset over them."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from asternav import data, optics, shards

SMALL = {"width_px": 64, "height_px": 48}


@pytest.fixture
def generator(small_bank: optics.Bank) -> data.Generator:
    return data.Generator(small_bank, SMALL)


def write(generator: data.Generator, out: Path, **kwargs: object) -> dict[str, object]:
    options: dict[str, object] = {"count": 10, "seed": 4, "shard_size": 4, "progress": False}
    options.update(kwargs)
    return shards.write_dataset(generator, out, **options)  # type: ignore[arg-type]


def test_shards_hold_the_generated_samples(generator: data.Generator, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    manifest = write(generator, out, start=3)
    assert sorted(p.name for p in out.iterdir()) == [
        "dataset.json",
        "shard-000000",
        "shard-000001",
        "shard-000002",
    ]
    on_disk = json.loads((out / "dataset.json").read_text())
    assert on_disk == manifest
    assert on_disk["config"] == generator.config
    assert on_disk["bank"]["sha256"] == generator.bank_sha256
    assert [s["count"] for s in on_disk["shards"]] == [4, 4, 2]
    assert [s["start"] for s in on_disk["shards"]] == [3, 7, 11]
    image = np.load(out / "shard-000002" / "image.npy")
    assert image.dtype == np.float32
    assert image.shape == (2, 1, 48, 64)
    expected = generator.generate(seed=4, start=3, count=10, records=True)
    dataset = shards.open_dataset(out)
    assert dataset.count == 10
    read = dataset.read(list(range(10)))
    for name in ("image", "depth", "valid"):
        np.testing.assert_array_equal(read[name], expected[name])
    assert [r["index"] for r in dataset.records()] == list(range(3, 13))
    assert list(dataset.records()) == expected["records"]


def test_resume_never_rewrites_a_finished_shard(generator: data.Generator, tmp_path: Path) -> None:
    out = tmp_path / "ds"
    write(generator, out)
    before = {p.parent.name: p.stat().st_mtime_ns for p in out.glob("shard-*/image.npy")}
    # An interrupted run: one shard missing and a half-written one left behind.
    reference = np.load(out / "shard-000001" / "depth.npy")
    shutil.rmtree(out / "shard-000001")
    partial = out / ".shard-000001.partial"
    partial.mkdir()
    (partial / "image.npy").write_bytes(b"truncated")
    with pytest.raises(shards.DatasetError, match="1 of 3 shards are not written"):
        shards.open_dataset(out)
    assert shards.open_dataset(out, require_complete=False).count == 6
    write(generator, out)
    assert not partial.exists()
    for name in ("shard-000000", "shard-000002"):
        assert (out / name / "image.npy").stat().st_mtime_ns == before[name]
    np.testing.assert_array_equal(np.load(out / "shard-000001" / "depth.npy"), reference)


def test_parts_written_apart_merge_into_the_whole(
    generator: data.Generator, tmp_path: Path
) -> None:
    whole, merged = tmp_path / "whole", tmp_path / "merged"
    write(generator, whole)
    for j in range(2):
        write(generator, tmp_path / f"part{j}", part=(j, 2))
    assert sorted(p.name for p in (tmp_path / "part1").glob("shard-*")) == ["shard-000001"]
    shutil.copytree(tmp_path / "part0", merged)
    shutil.copytree(tmp_path / "part1", merged, dirs_exist_ok=True)
    a, b = shards.open_dataset(whole), shards.open_dataset(merged)
    np.testing.assert_array_equal(
        a.read(list(range(10)))["image"], b.read(list(range(10)))["image"]
    )


def test_float16_shards_are_widened(generator: data.Generator, tmp_path: Path) -> None:
    out = tmp_path / "half"
    write(generator, out, dtype="float16", count=5)
    assert np.load(out / "shard-000000" / "image.npy").dtype == np.float16
    read = shards.open_dataset(out).read([4, 0])
    expected = generator.generate_indices(seed=4, indices=[4, 0])
    assert read["image"].dtype == np.float32
    np.testing.assert_allclose(read["image"], expected["image"], rtol=1e-3, atol=1e-4)
    np.testing.assert_array_equal(read["valid"], expected["valid"])


def test_mismatched_or_damaged_datasets_are_errors(
    generator: data.Generator, small_bank: optics.Bank, tmp_path: Path
) -> None:
    out = tmp_path / "ds"
    write(generator, out)
    with pytest.raises(shards.DatasetError, match="differs in seed"):
        write(generator, out, seed=5)
    other = data.Generator(small_bank, {**SMALL, "alpha": [0.5, 1.0]})
    with pytest.raises(shards.DatasetError, match="config"):
        write(other, out)
    np.save(out / "shard-000002" / "valid.npy", np.zeros((3, 1, 48, 64), np.bool_))
    with pytest.raises(shards.DatasetError, match=r"valid\.npy"):
        shards.open_dataset(out)
    (out / "dataset.json").write_text("{not json")
    with pytest.raises(shards.DatasetError, match="unreadable manifest"):
        shards.open_dataset(out)
    with pytest.raises(shards.DatasetError, match="no dataset manifest"):
        shards.open_dataset(tmp_path / "nowhere")
    with pytest.raises(shards.DatasetError, match="part"):
        write(generator, tmp_path / "p", part=(2, 2))


def test_shard_dataset_for_torch(generator: data.Generator, tmp_path: Path) -> None:
    torch = pytest.importorskip("torch")
    from torch.utils.data import DataLoader

    out = tmp_path / "ds"
    write(generator, out)
    dataset = data.ShardDataset(out)
    assert len(dataset) == 10
    batches = list(DataLoader(dataset, batch_size=4, shuffle=False))
    image = torch.cat([b["image"] for b in batches]).numpy()
    np.testing.assert_array_equal(image, generator.generate(seed=4, start=0, count=10)["image"])
