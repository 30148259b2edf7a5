"""Times the classical path against OpenCV in the same run, single-threaded.

Usage: ``python py/bench/bench_classic.py [--rounds N]`` (or ``make bench``). For each
working resolution it renders the default bank, takes the DoG scales of Z_F = 1 m from the
optics (paper Eq. 1), and times, per frame: the Gaussian blur at sigma_large and the DoG
against ``cv2.GaussianBlur`` with the same kernel size and border, then DoG segmentation,
multi-scale DoG and template matching. Every figure is the best over interleaved rounds of
the mean time per call, so that a busy machine slows both sides alike. Our calls include
the per-call cost of the Python binding (thread pool, output arrays), reported on its own.
"""

from __future__ import annotations

import argparse
import math
import platform
import time
from collections.abc import Callable

import cv2
import numpy as np
import numpy.typing as npt

from asternav import classic, optics

Z_THRESHOLD_M = 1.0


def opencv_blur(image: npt.NDArray[np.float32], sigma: float) -> npt.NDArray[np.float32]:
    ksize = 2 * math.ceil(3 * sigma) + 1
    out: npt.NDArray[np.float32] = cv2.GaussianBlur(
        image, (ksize, ksize), sigma, sigmaY=sigma, borderType=cv2.BORDER_REFLECT_101
    )
    return out


def best_ms(cases: dict[str, Callable[[], object]], rounds: int, calls: int) -> dict[str, float]:
    """Best mean time per call of each case, over `rounds` rounds that interleave them."""
    for run in cases.values():
        run()
    best = dict.fromkeys(cases, math.inf)
    for _ in range(rounds):
        for name, run in cases.items():
            start = time.perf_counter()
            for _ in range(calls):
                run()
            best[name] = min(best[name], (time.perf_counter() - start) / calls * 1e3)
    return best


def bench_resolution(width: int, height: int, rounds: int) -> None:
    sensor = optics.Sensor(working_width_px=width, working_height_px=height)
    bank = optics.simulate_bank("coded", sensor=sensor)
    frame = np.ascontiguousarray(bank.images[2])
    small, large = classic.dog_scales(Z_THRESHOLD_M, sensor=sensor)
    segmenters = {
        method: classic.Segmenter(bank, z_threshold_m=Z_THRESHOLD_M, method=method, threads=1)
        for method in ("dog", "multiscale", "tm")
    }
    tiny = np.zeros((8, 8), np.float32)
    cases: dict[str, Callable[[], object]] = {
        "blur ours": lambda: classic.gaussian_blur(frame, large, threads=1),
        "blur opencv": lambda: opencv_blur(frame, large),
        "dog ours": lambda: classic.dog(frame, small, large, threads=1),
        "dog opencv": lambda: opencv_blur(frame, small) - opencv_blur(frame, large),
        "call overhead": lambda: classic.gaussian_blur(tiny, 0.5, threads=1),
    }
    for method, segmenter in segmenters.items():
        cases[f"segment {method}"] = lambda s=segmenter: s(frame, threads=1)
    ms = best_ms(cases, rounds=rounds, calls=10)
    print(
        f"\n{width}x{height}, Z_F = {Z_THRESHOLD_M} m: sigma_small {small:.2f} px, "
        f"sigma_large {large:.2f} px, 1 thread"
    )
    print("| step | ours (ms) | OpenCV (ms) | ours / OpenCV |")
    print("|---|---|---|---|")
    for step in ("blur", "dog"):
        ours, reference = ms[f"{step} ours"], ms[f"{step} opencv"]
        print(f"| {step} | {ours:.3f} | {reference:.3f} | {ours / reference:.2f} |")
    for method in segmenters:
        print(f"| segment {method} | {ms[f'segment {method}']:.3f} | | |")
    print(f"| binding call overhead | {ms['call overhead']:.3f} | | |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=15, help="interleaved rounds (default 15)")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    print(f"{platform.processor() or platform.machine()}, OpenCV {cv2.__version__}")
    for width, height in ((384, 288), (640, 480)):
        bench_resolution(width, height, args.rounds)


if __name__ == "__main__":
    main()
