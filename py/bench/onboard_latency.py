"""Benchmark (and the main job's flight demo): the onboard runtime end to end.

Runs ``asternav-onboard`` on ``config/onboard.toml`` (synthetic camera, shipped model)
for ``--seconds`` against a simulated ArduCopter (:class:`asternav.autopilot.FakeAutopilot`,
armed in GUIDED) on loopback, and reports from its final stats and from the setpoints the
autopilot received:

- frame-to-setpoint latency p50/p99 (capture to the setpoint leaving on MAVLink);
- the frame's wait for the backend (the handoff, or the rest of a busy inference);
- the loop's own overhead (that latency minus the wait and inference: planner, handoff,
  send) against the 2 ms target;
- p99 latency against the target of inference p99 + 5 ms;
- the sustained inference and setpoint rates, and frames dropped (the newest frame wins);
- the baseline, measured in the same run: the same model in ONNX Runtime's Python API,
  batch 1, same thread count, on the same frames. The ratio says what the loop adds.

``--camera-rate-hz 200`` floods the loop with frames to show that the rate is bounded by
inference alone and that nothing queues (dropped frames rise, latency does not).

    python py/bench/onboard_latency.py --binary target/release/asternav-onboard --seconds 30 \\
        --out out/bench/onboard
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from asternav import configfile, data, optics
from asternav.autopilot import FakeAutopilot

REPO = Path(__file__).resolve().parents[2]
OVERHEAD_TARGET_MS = 2.0
P99_MARGIN_MS = 5.0


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def baseline_inference_ms(model: Path, threads: int, runs: int) -> dict[str, float]:
    """Bare ONNX Runtime (Python) on generator frames of the default bank."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    if threads > 0:
        options.intra_op_num_threads = threads
    session = ort.InferenceSession(str(model), options, providers=["CPUExecutionProvider"])
    frames = data.generate_batch(optics.simulate_bank("coded"), seed=1, start=0, count=8)["image"]
    times = []
    for i in range(runs + 5):
        frame = frames[i % len(frames)][None].astype(np.float32)
        start = time.perf_counter()
        session.run(None, {"image": frame})
        if i >= 5:
            times.append((time.perf_counter() - start) * 1e3)
    return {"p50": float(np.percentile(times, 50)), "p99": float(np.percentile(times, 99))}


def run_loop(
    binary: Path, seconds: float, camera_rate_hz: float, threads: int, work: Path
) -> tuple[dict[str, Any], float, int]:
    config = tomllib.loads((REPO / "config" / "onboard.toml").read_text())
    config["camera"]["rate_hz"] = camera_rate_hz
    config["perception"]["model"] = str(REPO / "models" / "asternet-lite.onnx")
    config["perception"]["threads"] = threads
    config["telemetry"]["listen"] = [f"tcp/127.0.0.1:{free_port(socket.SOCK_STREAM)}"]
    port = free_port(socket.SOCK_DGRAM)
    config["mavlink"]["url"] = f"udpout:127.0.0.1:{port}"
    config_path = work / "onboard.toml"
    config_path.write_text(configfile.to_toml(config))
    stats_path = work / "stats.json"
    env = dict(os.environ, VIRTUAL_ENV=sys.prefix, ASTERNAV_LOG="warn")
    with FakeAutopilot(f"udpin:127.0.0.1:{port}") as autopilot:
        started = time.monotonic()
        result = subprocess.run(
            [
                str(binary),
                "-c",
                str(config_path),
                "--duration",
                str(seconds),
                "--stats-out",
                str(stats_path),
            ],
            env=env,
            capture_output=True,
            text=True,
            timeout=seconds + 120,
        )
        if result.returncode != 0:
            sys.exit(f"asternav-onboard failed:\n{result.stderr}")
        setpoints = autopilot.setpoints(since=started)
    stats = json.loads(stats_path.read_text())
    flying = [s for s in setpoints if s.time_s > started + 3.0]
    span = (flying[-1].time_s - flying[0].time_s) if len(flying) > 1 else 0.0
    rate = (len(flying) - 1) / span if span > 0 else 0.0
    return stats, rate, len(setpoints)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--binary", type=Path, required=True)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--camera-rate-hz", type=float, default=20.0)
    parser.add_argument("--threads", type=int, default=2, help="ONNX Runtime intra-op threads")
    parser.add_argument("--baseline-runs", type=int, default=100)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    model = REPO / "models" / "asternet-lite.onnx"
    baseline = baseline_inference_ms(model, args.threads, args.baseline_runs)
    with tempfile.TemporaryDirectory() as work:
        stats, setpoint_rate, setpoints = run_loop(
            args.binary, args.seconds, args.camera_rate_hz, args.threads, Path(work)
        )
    latency = stats["latency_ms"]
    frame_to_setpoint = latency["frame_to_setpoint"]
    overhead = latency["loop_overhead"]
    inference = latency["inference"]
    report = {
        "machine": {"cpus": os.cpu_count(), "threads": args.threads},
        "seconds": args.seconds,
        "camera_rate_hz": args.camera_rate_hz,
        "baseline_python_onnxruntime_ms": baseline,
        "stats": stats,
        "setpoints_received": setpoints,
        "setpoint_rate_hz": setpoint_rate,
        "targets": {
            "overhead_p99_under_2ms": overhead["p99"] < OVERHEAD_TARGET_MS,
            "latency_p99_within_inference_p99_plus_5ms": frame_to_setpoint["p99"]
            <= inference["p99"] + P99_MARGIN_MS,
        },
        "ratios": {
            "frame_to_setpoint_p50_over_baseline_p50": frame_to_setpoint["p50"] / baseline["p50"],
            "rust_inference_p50_over_baseline_p50": inference["p50"] / baseline["p50"],
        },
    }
    (args.out / "onboard.json").write_text(json.dumps(report, indent=2) + "\n")
    rows = [
        ("frame to setpoint", frame_to_setpoint),
        ("inference (Rust, ONNX Runtime)", inference),
        ("frame wait (capture to inference start)", latency["frame_wait"]),
        ("planner", latency["planner"]),
        ("loop overhead (latency - wait - inference)", overhead),
        ("baseline: Python ONNX Runtime, same model", baseline),
    ]
    lines = [
        f"# asternav-onboard: {args.seconds:.0f} s, camera {args.camera_rate_hz:g} Hz, "
        f"{args.threads} inference threads, {os.cpu_count()} CPUs",
        "",
        "| stage | p50 ms | p99 ms |",
        "|---|---:|---:|",
        *[f"| {name} | {v['p50']:.2f} | {v['p99']:.2f} |" for name, v in rows],
        "",
        f"- frames captured {stats['frames_captured']}, inferred {stats['frames_inferred']}, "
        f"dropped {stats['frames_dropped']}; "
        f"inference rate {stats['rates_hz']['inference']:.1f} Hz",
        f"- setpoints received by the autopilot: {setpoints} ({setpoint_rate:.1f} Hz); "
        f"missed ticks {stats['missed_ticks']} of {stats['control_ticks']}",
        f"- overhead p99 < {OVERHEAD_TARGET_MS} ms: {report['targets']['overhead_p99_under_2ms']}; "
        f"latency p99 <= inference p99 + {P99_MARGIN_MS} ms: "
        f"{report['targets']['latency_p99_within_inference_p99_plus_5ms']}",
        f"- frame-to-setpoint p50 / bare Python inference p50: "
        f"{report['ratios']['frame_to_setpoint_p50_over_baseline_p50']:.2f}",
    ]
    (args.out / "onboard.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
