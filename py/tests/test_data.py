"""The synthetic-data generator through ``asternav.data``, checked against NumPy and
matplotlib re-derivations of paper Eq. 3 and 4 from the recorded draws."""

from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
from matplotlib.path import Path as PolygonPath

from asternav import data, optics
from conftest import write_gray_png

SMALL = {"width_px": 128, "height_px": 96}


def clean_config(**overrides: Any) -> dict[str, Any]:
    """The paper's generator with every noise source off, so values can be predicted."""
    clean = {"gaussian_sigma": [0.0, 0.0], "reference": {"kind": "none"}, **SMALL}
    return data.synth_config("paper", **{**clean, **overrides})


def bank_pixel(layer: dict[str, Any], bank: optics.Bank, rows: Any, cols: Any) -> Any:
    """The bank pixel an output pixel shows: crop offset modulo the bank size, then flips."""
    height, width = bank.images.shape[1:]
    r = (rows + layer["crop_offset_px"][0]) % height
    c = (cols + layer["crop_offset_px"][1]) % width
    if layer["flip_y"]:
        r = height - 1 - r
    if layer["flip_x"]:
        c = width - 1 - c
    return r, c


def distinct_layers(
    record: dict[str, Any], depth: npt.NDArray[np.float32]
) -> list[tuple[dict[str, Any], npt.NDArray[np.bool_]]]:
    """The non-far layers whose depth no other layer shares, with the pixels showing them."""
    layers = [record["background"], *record["polygons"]]
    return [
        (layer, depth == np.float32(layer["depth_m"]))
        for layer in layers
        if not layer["far"] and sum(o["depth_m"] == layer["depth_m"] for o in layers) == 1
    ]


def polygon_masks(record: dict[str, Any], height: int, width: int) -> list[npt.NDArray[np.bool_]]:
    """Each polygon's mask from its vertices, by matplotlib's point-in-polygon test at the
    pixel centres (integer coordinates)."""
    yy, xx = np.mgrid[0:height, 0:width]
    centres = np.column_stack([xx.ravel(), yy.ravel()]).astype(np.float64)
    masks = []
    for layer in record["polygons"]:
        start, count = layer["vertex_start"], layer["vertex_count"]
        vertices = np.asarray(record["vertices_px"][start : start + count])
        masks.append(PolygonPath(vertices).contains_points(centres).reshape(height, width))
    return masks


def test_batch_shapes_and_ground_truth_values(small_bank: optics.Bank) -> None:
    batch = data.generate_batch(small_bank, seed=5, start=0, count=6)
    assert set(batch) == {"image", "depth", "valid"}
    for name, dtype in (("image", np.float32), ("depth", np.float32), ("valid", np.bool_)):
        assert batch[name].shape == (6, 1, 288, 384)
        assert batch[name].dtype == dtype
        assert batch[name].flags.c_contiguous
    planes = {float(np.float32(z)) for z in small_bank.depths_m}
    depths = set(np.unique(batch["depth"]).tolist())
    assert depths <= planes | {data.FAR_DEPTH_M}
    np.testing.assert_array_equal(batch["valid"], batch["depth"] != data.FAR_DEPTH_M)
    assert np.isfinite(batch["image"]).all()
    assert len(depths) > 1


def test_sample_is_the_same_in_any_batch(small_bank: optics.Bank) -> None:
    generator = data.Generator(small_bank, SMALL)
    wide = generator.generate(seed=3, start=10, count=5, threads=2)
    narrow = generator.generate(seed=3, start=12, count=2, threads=1)
    for name in ("image", "depth", "valid"):
        np.testing.assert_array_equal(wide[name][2:4], narrow[name])
    picked = generator.generate_indices(seed=3, indices=[14, 10, 14])
    np.testing.assert_array_equal(picked["image"][0], wide["image"][4])
    np.testing.assert_array_equal(picked["image"][1], wide["image"][0])
    np.testing.assert_array_equal(picked["image"][2], wide["image"][4])
    reused = generator.new_batch(5)
    for _ in range(2):
        generator.generate_into(reused, seed=3, start=10)
        np.testing.assert_array_equal(reused["depth"], wide["depth"])
    other = generator.generate(seed=4, start=10, count=1)
    assert not np.array_equal(other["image"][0], wide["image"][0])
    # The cached path of generate_batch gives the same samples as a prepared generator.
    again = data.generate_batch(small_bank, seed=3, start=11, count=1, config=SMALL)
    np.testing.assert_array_equal(again["image"][0], wide["image"][1])


DIGEST_SCRIPT = """
import hashlib, sys
from asternav import data, optics
bank = optics.simulate_bank("coded", depths_m=[0.75, 1.5, 2.5])
batch = data.generate_batch(bank, seed=11, start=int(sys.argv[1]), count=int(sys.argv[2]),
                            config={"width_px": 128, "height_px": 96})
digest = hashlib.sha256()
for name in ("image", "depth", "valid"):
    digest.update(batch[name][-1].tobytes())
print(digest.hexdigest())
"""


def digest_of_last(batch: dict[str, Any]) -> str:
    digest = hashlib.sha256()
    for name in ("image", "depth", "valid"):
        digest.update(batch[name][-1].tobytes())
    return digest.hexdigest()


def test_regeneration_is_bit_identical_across_processes(small_bank: optics.Bank) -> None:
    here = digest_of_last(data.generate_batch(small_bank, seed=11, start=7, count=1, config=SMALL))
    for start, count, threads in (("7", "1", "1"), ("0", "8", "2")):
        env = dict(os.environ, RAYON_NUM_THREADS=threads)
        done = subprocess.run(
            [sys.executable, "-c", DIGEST_SCRIPT, start, count],
            capture_output=True,
            text=True,
            timeout=120,
            env=env,
            check=True,
        )
        assert done.stdout.strip() == here


THREADS_SCRIPT = """
import os, threading, time
from asternav import data, optics
bank = optics.simulate_bank("coded", depths_m=[0.75, 1.5])
generator = data.Generator(bank)
def tasks():
    return len(os.listdir("/proc/self/task"))
before = tasks()
peak = [before]
done = threading.Event()
def watch():
    while not done.is_set():
        peak[0] = max(peak[0], tasks())
        time.sleep(0.001)
watcher = threading.Thread(target=watch)
watcher.start()
generator.generate(seed=0, start=0, count=48)
done.set()
watcher.join()
print(peak[0] - before - 1)
"""


@pytest.mark.parametrize("threads", ["1", "3"])
def test_rayon_num_threads_sets_the_worker_count(threads: str) -> None:
    done = subprocess.run(
        [sys.executable, "-c", THREADS_SCRIPT],
        capture_output=True,
        text=True,
        timeout=120,
        env=dict(os.environ, RAYON_NUM_THREADS=threads),
        check=True,
    )
    assert done.stdout.strip() == threads


def test_noise_free_image_is_alpha_times_the_bank_crop(small_bank: optics.Bank) -> None:
    generator = data.Generator(small_bank, clean_config(polygon_count=[1, 4]))
    batch = generator.generate(seed=21, start=0, count=12, records=True)
    height, width = generator.size
    rows, cols = np.mgrid[0:height, 0:width]
    checked = 0
    for image, depth, record in zip(
        batch["image"][:, 0], batch["depth"][:, 0], batch["records"], strict=True
    ):
        for layer, inside in distinct_layers(record, depth):
            r, c = bank_pixel(layer, small_bank, rows, cols)
            expected = np.float32(layer["alpha"]) * small_bank.images[layer["plane"]][r, c]
            np.testing.assert_allclose(image[inside], expected[inside], rtol=1e-5, atol=1e-7)
            checked += int(inside.sum())
        if record["background"]["far"]:
            assert (image[depth == data.FAR_DEPTH_M] == 0).all()
    assert checked > 12 * height * width // 4


def test_reference_adds_w_ref_times_the_reference(tmp_path: Path, small_bank: optics.Bank) -> None:
    folder = tmp_path / "references"
    folder.mkdir()
    level = 40000
    write_gray_png(folder / "grey.png", np.full((60, 80), level, dtype=np.uint16), 16)
    config = clean_config(reference={"kind": "folder", "path": str(folder)}, w_ref=[0.02, 0.2])
    generator = data.Generator(small_bank, config)
    assert generator.reference_sha256 is not None
    batch = generator.generate(seed=2, start=0, count=6, records=True)
    height, width = generator.size
    rows, cols = np.mgrid[0:height, 0:width]
    checked = 0
    for image, depth, record in zip(
        batch["image"][:, 0], batch["depth"][:, 0], batch["records"], strict=True
    ):
        reference = np.float32(record["w_ref"]) * np.float32(level / 65535)
        far = depth == data.FAR_DEPTH_M
        np.testing.assert_allclose(image[far], reference, rtol=1e-5)
        for layer, inside in distinct_layers(record, depth):
            r, c = bank_pixel(layer, small_bank, rows, cols)
            crop = np.float32(layer["alpha"]) * small_bank.images[layer["plane"]][r, c]
            np.testing.assert_allclose(image[inside], (crop + reference)[inside], rtol=1e-5)
            checked += int(inside.sum())
    assert checked > 0


def test_nearest_polygon_wins(small_bank: optics.Bank) -> None:
    generator = data.Generator(
        small_bank, clean_config(polygon_count=[4, 8], polygon_size_frac=[0.4, 0.9])
    )
    batch = generator.generate(seed=8, start=0, count=8, records=True)
    height, width = generator.size
    overlaps, mismatched, total = 0, 0, 0
    for depth, record in zip(batch["depth"][:, 0], batch["records"], strict=True):
        masks = polygon_masks(record, height, width)
        expected = np.full((height, width), record["background"]["depth_m"], dtype=np.float32)
        # Farthest first, so nearer polygons overwrite: an independent painter's algorithm.
        order = sorted(range(len(masks)), key=lambda i: -record["polygons"][i]["depth_m"])
        for i in order:
            expected[masks[i]] = record["polygons"][i]["depth_m"]
        overlaps += int((np.sum(masks, axis=0) > 1).sum())
        mismatched += int((expected != depth).sum())
        total += depth.size
    assert overlaps > 1000
    # Only pixel centres on an edge may be decided differently by the two tests.
    assert mismatched / total < 2e-3


def ks_statistic(samples: npt.NDArray[np.float64], cdf: Any) -> float:
    ordered = np.sort(samples)
    n = len(ordered)
    theoretical = cdf(ordered)
    return float(
        max(
            np.max(np.arange(1, n + 1) / n - theoretical),
            np.max(theoretical - np.arange(n) / n),
        )
    )


def test_drawn_depths_and_alpha_follow_the_config(small_bank: optics.Bank) -> None:
    low, high = 0.02, 1.0
    config = data.synth_config(
        alpha=[low, high],
        alpha_log_uniform=True,
        background_far_prob=0.25,
        width_px=32,
        height_px=24,
        sensor_noise=False,
        soft_edge_px=[0, 0],
    )
    generator = data.Generator(small_bank, config)
    records = generator.generate(seed=1, start=0, count=1500, records=True)["records"]
    layers = [layer for r in records for layer in r["polygons"]] + [
        r["background"] for r in records if not r["background"]["far"]
    ]
    alphas = np.array([layer["alpha"] for layer in layers], dtype=np.float64)
    assert alphas.min() >= low
    assert alphas.max() <= high
    # ln(alpha) is uniform: Kolmogorov-Smirnov at the 0.1 % level (critical 1.95 / sqrt(n)).
    log_cdf = lambda a: np.log(a / low) / math.log(high / low)  # noqa: E731
    assert ks_statistic(alphas, log_cdf) < 1.95 / math.sqrt(len(alphas))
    # Planes are uniform over the bank: chi-square with 2 degrees of freedom, 0.1 % level.
    planes = np.bincount([layer["plane"] for layer in layers], minlength=3)
    expected = len(layers) / 3
    assert float(np.sum((planes - expected) ** 2 / expected)) < 13.8
    far = sum(r["background"]["far"] for r in records)
    assert abs(far / len(records) - 0.25) < 4 * math.sqrt(0.25 * 0.75 / len(records))
    counts = np.array([len(r["polygons"]) for r in records])
    lo, hi = config["polygon_count"]
    assert counts.min() == lo
    assert counts.max() == hi


@pytest.mark.parametrize(
    ("config", "message"),
    [
        ({"alpha": [2.0, 1.0]}, "alpha"),
        ({"no_such_field": 1}, "no_such_field"),
        ({"width_px": 4096}, "width_px"),
        ({"dot_dropout_prob": 1.5}, "dot_dropout_prob"),
        ({"reference": {"kind": "folder", "path": "/nonexistent/refs"}}, "/nonexistent/refs"),
    ],
)
def test_bad_configs_are_named(
    small_bank: optics.Bank, config: dict[str, Any], message: str
) -> None:
    with pytest.raises(optics.AsterNavError, match=message):
        data.Generator(small_bank, config)


def test_bad_banks_and_calls_are_errors(small_bank: optics.Bank) -> None:
    broken = optics.Bank(
        depths_m=small_bank.depths_m[:2], images=small_bank.images, manifest=small_bank.manifest
    )
    with pytest.raises(optics.AsterNavError, match="3 images for 2 depths"):
        data.Generator(broken)
    generator = data.Generator(small_bank, SMALL)
    with pytest.raises(optics.ConfigError, match="threads"):
        generator.generate(seed=0, start=0, count=1, threads=0)
    with pytest.raises(optics.ConfigError, match=">= 0"):
        generator.generate(seed=-1, start=0, count=1)
    wrong = generator.new_batch(2)
    wrong["depth"] = np.zeros((2, 1, 96, 127), np.float32)
    with pytest.raises(optics.ConfigError, match="depth"):
        generator.generate_into(wrong, seed=0, start=0)
    strided = generator.new_batch(4)
    strided["image"] = np.zeros((4, 1, 96, 256), np.float32)[..., ::2]
    strided = {k: v[:4] for k, v in strided.items()}
    with pytest.raises(optics.ConfigError, match="contiguous"):
        generator.generate_into(strided, seed=0, start=0)
    with pytest.raises(optics.ConfigError, match="preset"):
        data.synth_config("nonsense")  # type: ignore[arg-type]


def test_dataset_in_forked_dataloader_workers(small_bank: optics.Bank) -> None:
    torch = pytest.importorskip("torch")
    from torch.utils.data import DataLoader

    dataset = data.SyntheticDataset(small_bank, count=12, seed=9, start=100, config=SMALL)
    # The parent uses the generator first: forked children inherit its state.
    expected = dataset.generator.generate(seed=9, start=100, count=12)
    holder: dict[str, Any] = {}

    def load() -> None:
        loader = DataLoader(
            dataset,
            batch_size=4,
            num_workers=2,
            multiprocessing_context="fork",
            timeout=60,
        )
        holder["batches"] = list(loader)

    worker = threading.Thread(target=load)
    worker.start()
    worker.join(timeout=120)
    assert not worker.is_alive(), "forked DataLoader workers hung"
    batches = holder["batches"]
    assert len(batches) == 3
    image = torch.cat([b["image"] for b in batches]).numpy()
    np.testing.assert_array_equal(image, expected["image"])
    valid = torch.cat([b["valid"] for b in batches]).numpy()
    np.testing.assert_array_equal(valid, expected["valid"])
    assert batches[0]["depth"].dtype == torch.float32
    item = dataset[-1]
    np.testing.assert_array_equal(item["depth"].numpy(), expected["depth"][-1])
    with pytest.raises(IndexError):
        dataset[12]


def test_manifest_config_round_trips() -> None:
    config = data.synth_config("paper", alpha=[0.1, 0.5])
    assert config["alpha"] == [0.1, 0.5]
    assert config["sensor_noise"] is False
    assert json.loads(json.dumps(config)) == config
    assert data.synth_config()["sensor_noise"] is True
