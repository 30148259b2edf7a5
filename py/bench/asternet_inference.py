"""Benchmark: ONNX Runtime CPU inference time of AsterNet per frame, batch 1, against the
50 ms budget of the paper's 20 Hz onboard loop.

Each model is exported exactly as ``asternav export`` does it (the batch-1 graph, opset
18) from freshly initialised weights (the time does not depend on the values), or taken
from ``--model M.b1.onnx`` files. Frames are generator images at the bank's size
(384x288 by default). The figure is the median over ``--runs`` timed calls after
``--warmup`` untimed ones; the minimum and 90th percentile are reported too, because
other processes on a shared machine inflate single calls. ``--threads`` sets ONNX
Runtime's intra-op threads (default: the cores this process may use).

    python py/bench/asternet_inference.py [--models lite asternet] [--threads 2] [--json out.json]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import platform
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from asternav import data, optics

BUDGET_MS = 50.0  # 20 Hz


def export_fresh(name: str, height: int, width: int, out: Path) -> Path:
    """A batch-1 ONNX graph of model ``name`` with its default config."""
    import torch

    from asternav.model import ModelConfig, build_model

    torch.manual_seed(0)
    model = build_model(ModelConfig(name=name)).eval()
    with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(
            model,
            (torch.zeros(1, 1, height, width),),
            dynamo=True,
            opset_version=18,
            input_names=["image"],
            output_names=["depth", "log_variance"],
        )
    assert program is not None
    path = out / f"{name}.b1.onnx"
    program.save(str(path), external_data=False)
    return path


def time_model(
    path: Path, frames: np.ndarray, *, threads: int, warmup: int, runs: int
) -> dict[str, Any]:
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    for i in range(warmup):
        session.run(None, {"image": frames[i % len(frames)][None]})
    times = []
    for i in range(runs):
        frame = frames[i % len(frames)][None]
        start = time.perf_counter()
        session.run(None, {"image": frame})
        times.append(1000.0 * (time.perf_counter() - start))
    median = float(np.median(times))
    return {
        "model": str(path),
        "median_ms": median,
        "min_ms": float(np.min(times)),
        "p90_ms": float(np.percentile(times, 90)),
        "runs": runs,
        "threads": threads,
        "budget_ms": BUDGET_MS,
        "median_over_budget": median / BUDGET_MS,
        "median_hz": 1000.0 / median,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", nargs="+", default=["lite", "asternet"])
    parser.add_argument("--model", type=Path, action="append", default=[], help="ONNX files")
    parser.add_argument("--threads", type=int, default=len(os.sched_getaffinity(0)))
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    bank = optics.simulate_bank("coded")
    height, width = int(bank.images.shape[1]), int(bank.images.shape[2])
    frames = data.generate_batch(bank, seed=2_000_006, start=0, count=8)["image"][:, 0:1]
    load = os.getloadavg()[0]
    results = []
    with tempfile.TemporaryDirectory() as tmp:
        paths = [export_fresh(name, height, width, Path(tmp)) for name in args.models]
        for path in [*paths, *args.model]:
            result = time_model(
                path, frames[:, :, :, :], threads=args.threads, warmup=args.warmup, runs=args.runs
            )
            result["model"] = path.name
            results.append(result)
            print(
                f"{path.name:24s} {width}x{height} batch 1, {args.threads} threads: "
                f"median {result['median_ms']:.1f} ms (min {result['min_ms']:.1f}, p90 "
                f"{result['p90_ms']:.1f}) = {result['median_over_budget']:.2f} x the 50 ms "
                f"budget ({result['median_hz']:.1f} Hz)"
            )
    report = {
        "benchmark": "asternet_inference",
        "input": f"float32 [1,1,{height},{width}]",
        "machine": {
            "cpu": platform.processor() or platform.machine(),
            "cores_available": len(os.sched_getaffinity(0)),
            "load_average_1min_at_start": load,
        },
        "results": results,
    }
    print(f"1-minute load average at start: {load:.2f} on {len(os.sched_getaffinity(0))} cores")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
