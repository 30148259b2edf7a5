"""Benchmark: the Rust generator against a straightforward vectorised NumPy version of Eq. 3.

Both make the same kind of sample at the working resolution: 1-6 random convex or concave
polygons of 3-12 vertices on a background (far or a plane), each layer a randomly
placed wrapped crop of its bank plane times a reflectivity, nearest polygon wins, a
procedural reference image times w_ref, then the sensor's shot and read noise with
quantisation, and Gaussian noise. The NumPy version runs on one core (NumPy's elementwise
operations are single-threaded); the Rust one with 1 thread and with all cores.

    python py/bench/synth_vs_numpy.py [--seconds 10] [--json out.json]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from asternav import data, optics

FloatImage = npt.NDArray[np.float32]


class NumpyEq3:
    """Paper Eq. 3 and 4 written directly in NumPy, one sample per call."""

    def __init__(self, bank: optics.Bank, seed: int) -> None:
        self.bank = bank.images.astype(np.float32)
        self.depths = bank.depths_m.astype(np.float32)
        self.height, self.width = self.bank.shape[1:]
        self.rng = np.random.default_rng(seed)
        yy, xx = np.mgrid[0 : self.height, 0 : self.width]
        self.xx, self.yy = xx.astype(np.float64), yy.astype(np.float64)
        self.rows, self.cols = np.arange(self.height), np.arange(self.width)
        camera = optics.default_config()["camera"]
        readout = camera["sensor"]["readout"]
        bits = camera["sensor"]["bit_depth"]
        self.white_dn = 2.0**bits - 1
        self.black_dn = readout["black_level_dn"]
        self.gain = readout["gain_dn_per_e"]
        self.read_e = readout["read_noise_e"]
        self.full_well = readout["full_well_e"]
        full = camera["sensor"]["full_width_px"] * camera["sensor"]["full_height_px"]
        self.bins = full / (self.width * self.height)

    def expose(self, linear: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Shot and read noise on the binned electrons, full well, quantisation of the sum."""
        rng = self.rng
        scale = (self.white_dn - self.black_dn) / self.gain
        electrons = np.maximum(linear * scale, 0.0) * self.bins
        read = rng.normal(0.0, self.read_e * np.sqrt(self.bins), electrons.shape)
        mean_e = np.minimum((rng.poisson(electrons) + read) / self.bins, self.full_well)
        summed_dn = np.clip(
            np.round((self.black_dn + self.gain * mean_e) * self.bins), 0, self.white_dn * self.bins
        )
        exposed: npt.NDArray[np.float64] = (summed_dn / self.bins - self.black_dn) / (
            self.white_dn - self.black_dn
        )
        return exposed

    def polygon_mask(self) -> npt.NDArray[np.bool_]:
        rng = self.rng
        count = int(rng.integers(3, 13))
        radius = rng.uniform(0.15, 0.9) * self.height / 2
        cx, cy = rng.uniform(0, self.width), rng.uniform(0, self.height)
        angles = np.sort(rng.uniform(0, 2 * np.pi, count))
        radii = radius * (rng.uniform(0.35, 1.0, count) if rng.random() < 0.5 else 1.0)
        vx, vy = cx + radii * np.cos(angles), cy + radii * np.sin(angles)
        inside = np.zeros((self.height, self.width), dtype=bool)
        for i in range(count):
            ax, ay, bx, by = vx[i - 1], vy[i - 1], vx[i], vy[i]
            crosses = (ay > self.yy) != (by > self.yy)
            at_x = ax + (self.yy - ay) * (bx - ax) / (by - ay + 1e-300)
            inside ^= crosses & (self.xx < at_x)
        return inside

    def layer(self, plane: int) -> FloatImage:
        rows = (self.rows + self.rng.integers(self.height)) % self.height
        cols = (self.cols + self.rng.integers(self.width)) % self.width
        alpha = np.float32(np.exp(self.rng.uniform(np.log(0.02), 0.0)))
        crop: FloatImage = alpha * self.bank[plane][np.ix_(rows, cols)]
        return crop

    def reference(self) -> FloatImage:
        lattice = self.rng.random((self.height // 24 + 2, self.width // 24 + 2))
        ys = np.linspace(0, lattice.shape[0] - 1.001, self.height)
        xs = np.linspace(0, lattice.shape[1] - 1.001, self.width)
        y0, x0 = ys.astype(int), xs.astype(int)
        ty, tx = (ys - y0)[:, None], (xs - x0)[None, :]
        top = lattice[y0][:, x0] * (1 - tx) + lattice[y0][:, x0 + 1] * tx
        bottom = lattice[y0 + 1][:, x0] * (1 - tx) + lattice[y0 + 1][:, x0 + 1] * tx
        image: FloatImage = (top * (1 - ty) + bottom * ty).astype(np.float32)
        return image

    def sample(self, sensor_noise: bool) -> tuple[FloatImage, FloatImage]:
        rng = self.rng
        planes = len(self.depths)
        far = rng.random() < 0.3
        background_plane = int(rng.integers(planes))
        image = np.zeros((self.height, self.width), np.float32)
        depth = np.zeros((self.height, self.width), np.float32)
        if not far:
            image[:] = self.layer(background_plane)
            depth[:] = self.depths[background_plane]
        polygons = [
            (int(rng.integers(planes)), self.polygon_mask()) for _ in range(rng.integers(1, 7))
        ]
        # Farthest first, so nearer polygons overwrite (the nearest wins).
        for plane, mask in sorted(polygons, key=lambda p: -p[0]):
            image[mask] = self.layer(plane)[mask]
            depth[mask] = self.depths[plane]
        image += np.float32(rng.uniform(0.0, 0.02)) * self.reference()
        linear = image.astype(np.float64)
        if sensor_noise:
            linear = self.expose(linear)
        linear += rng.normal(0.0, rng.uniform(0.0005, 0.005), linear.shape)
        floor = -self.black_dn / (self.white_dn - self.black_dn)
        return np.clip(linear, floor, 1.0).astype(np.float32), depth


def rate(make: Callable[[], int], seconds: float) -> float:
    """Images per second of `make` (which returns how many it made), over about `seconds`."""
    make()  # warm-up
    made, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        made += make()
    return made / (time.perf_counter() - start)


def batches_of(generator: data.Generator, size: int, threads: int) -> Callable[[], int]:
    """A maker of consecutive batches of `size` into one reused buffer."""
    batch = generator.new_batch(size)
    start = 0

    def make() -> int:
        nonlocal start
        generator.generate_into(batch, seed=1, start=start, threads=threads)
        start += size
        return size

    return make


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="time per measurement")
    parser.add_argument("--batch", type=int, default=32, help="Rust batch size")
    parser.add_argument("--json", default=None, help="also write the figures here")
    args = parser.parse_args()
    bank = optics.simulate_bank("coded")
    cores = len(os.sched_getaffinity(0))
    reference = NumpyEq3(bank, seed=0)
    eq3 = data.synth_config("paper", gaussian_sigma=[0.0005, 0.005], w_ref=[0.0, 0.02])
    # (name, Rust config, whether the NumPy version applies the sensor's noise too)
    cases = [
        ("Eq. 3 as in the paper (Gaussian noise)", eq3, False),
        ("Eq. 3 + shot/read noise and quantisation", {**eq3, "sensor_noise": True}, True),
        ("training default (all randomisation)", data.synth_config(), True),
    ]
    figures: dict[str, Any] = {"cores": cores, "height_px": 288, "width_px": 384, "cases": []}
    numpy_rates: dict[bool, float] = {}
    for name, config, sensor_noise in cases:
        if sensor_noise not in numpy_rates:
            numpy_rates[sensor_noise] = rate(
                lambda noise=sensor_noise: (reference.sample(noise), 1)[1], args.seconds
            )
        numpy_rate = numpy_rates[sensor_noise]
        case: dict[str, Any] = {"name": name, "numpy_img_per_s": numpy_rate}
        print(f"{name}: NumPy, 1 core: {numpy_rate:.1f} img/s")
        generator = data.Generator(bank, config)
        for threads in sorted({1, cores}):
            measured = rate(batches_of(generator, args.batch, threads), args.seconds)
            per_core = measured / threads
            case[f"rust_threads_{threads}"] = {
                "img_per_s": measured,
                "img_per_s_per_core": per_core,
                "ratio_per_core_vs_numpy": per_core / numpy_rate,
            }
            print(
                f"  Rust, {threads} thread(s): {measured:.1f} img/s, {per_core:.1f} per core "
                f"= {per_core / numpy_rate:.1f}x NumPy per core"
            )
        figures["cases"].append(case)
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(figures, indent=2) + "\n")


if __name__ == "__main__":
    main()
