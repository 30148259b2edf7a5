"""``asternav eval soak``: the onboard runtime flown for minutes on end, with figures.

Runs ``asternav-sim flight --sitl --scene all --duration S``: the unmodified
``asternav-onboard`` flies the four preset scenes in turn, back to back, at 20 Hz, while the
simulator samples the runtime's resident memory (``VmRSS`` and ``RssAnon``) and keeps every
``<prefix>/stats`` message it publishes (docs/telemetry.md). This module turns that record
into the soak's figures: memory at the start, end and peak with its growth against its own
noise, missed control ticks, the frame-to-setpoint p99 per window, the setpoint intervals the
autopilot saw per window, and the runtime's log volume.

The runtime's p99 is over its last 1024 frames (about 51 s at 20 Hz), so the last stats
message of each window stands for that window.
"""

from __future__ import annotations

import itertools
import json
import math
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from asternav.flight import FlightError, find_binary, run_simulator

#: A gap between two setpoints longer than this many control periods is a missed tick, as
#: the runtime counts its own (docs/telemetry.md).
MISSED_TICK_PERIODS = 1.5


@dataclass(frozen=True)
class SoakOptions:
    """What ``asternav eval soak`` flies."""

    minutes: float
    seed: int = 0
    backend: str | None = None
    config: Path | None = None
    window_s: float = 60.0
    max_flight_s: float = 60.0
    monitor_period_s: float = 2.0
    binary: Path | None = None
    progress: bool = True


def fly(options: SoakOptions, work: Path) -> dict[str, Any]:
    """Flies the soak and returns the simulator's full record."""
    binary = find_binary("asternav-sim", options.binary)
    record_path = work / "soak-flights.json"
    seconds = options.minutes * 60.0
    command = [
        str(binary), "flight", "--sitl", "--scene", "all", "--seed", str(options.seed),
        "--duration", str(seconds), "--max-time", str(options.max_flight_s),
        "--monitor-period", str(options.monitor_period_s),
        "--json", str(record_path), "--progress", "--log-dir", str(work),
    ]  # fmt: skip
    if options.backend is not None:
        command += ["--backend", options.backend]
    if options.config is not None:
        command += ["-c", str(options.config)]
    from tqdm import tqdm

    total_s = round(seconds)
    with tqdm(total=total_s, unit="s", disable=not options.progress) as bar:
        flights = 0

        def show(event: dict[str, Any]) -> None:
            nonlocal flights
            flights += 1
            bar.set_postfix_str(f"{flights} flights, last {event['scene']}: {event['outcome']}")
            bar.update(max(0, min(round(event["wall_s"]), total_s) - bar.n))

        return run_simulator(command, record_path, show)


def nearest_rank(values: Sequence[float], q: float) -> float:
    """The smallest value with at least ``q`` of ``values`` at or below it (nan if empty)."""
    if not values:
        return math.nan
    ordered = sorted(values)
    return ordered[min(len(ordered), max(1, math.ceil(q * len(ordered)))) - 1]


def linear_fit(xs: Sequence[float], ys: Sequence[float]) -> tuple[float, float, float]:
    """Least-squares slope and intercept of ``ys`` on ``xs``, and the residuals' sd."""
    n = len(xs)
    if n < 2:
        return 0.0, ys[0] if ys else math.nan, 0.0
    mean_x, mean_y = sum(xs) / n, sum(ys) / n
    sxx = sum((x - mean_x) ** 2 for x in xs)
    slope = sum((x - mean_x) * (y - mean_y) for x, y in zip(xs, ys, strict=True)) / sxx
    intercept = mean_y - slope * mean_x
    residuals = [y - (intercept + slope * x) for x, y in zip(xs, ys, strict=True)]
    return slope, intercept, math.sqrt(sum(r * r for r in residuals) / (n - 1))


def memory(rss: Sequence[dict[str, Any]], ready_s: float) -> dict[str, Any]:
    """Resident memory from the moment the runtime was ready (``ready_s``, session time)
    to the end: start, end, peak, and growth against noise, of the whole resident set
    (``rss_*``) and of its anonymous pages (``anon_*``).

    A leak grows the anonymous pages: heap and stacks. The resident set also holds the mapped
    library and model pages, which the kernel drops under memory pressure and reads back on
    use, so on a shared machine it can shrink by tens of MB without the runtime freeing
    anything.

    Growth is the mean of the last tenth of the samples minus the mean of the first tenth;
    noise is the sd of the samples around their straight-line fit.
    """
    flying = [s for s in rss if s["session_s"] >= ready_s]
    if not flying:
        raise FlightError("the soak recorded no resident-memory samples after start-up")
    minutes = [s["session_s"] / 60.0 for s in flying]
    tenth = max(1, len(flying) // 10)
    figures: dict[str, Any] = {"rss_samples": len(flying)}
    for prefix, key in (("rss", "rss_kib"), ("anon", "anon_kib")):
        mb = [s[key] / 1024.0 for s in flying]
        slope, _, noise = linear_fit(minutes, mb)
        figures |= {
            f"{prefix}_start_mb": mb[0],
            f"{prefix}_end_mb": mb[-1],
            f"{prefix}_max_mb": max(mb),
            f"{prefix}_min_mb": min(mb),
            f"{prefix}_growth_mb": sum(mb[-tenth:]) / tenth - sum(mb[:tenth]) / tenth,
            f"{prefix}_noise_mb": noise,
            f"{prefix}_slope_mb_per_min": slope,
        }
    return figures


def latency_windows(stats: Sequence[dict[str, Any]], window_s: float) -> list[dict[str, Any]]:
    """Per window of session time, the last stats message's frame-to-setpoint p50/p99 and
    the window's counters."""
    windows: dict[int, dict[str, Any]] = {}
    for sample in stats:
        windows[int(sample["session_s"] // window_s)] = sample
    out = []
    for index in sorted(windows):
        sample = windows[index]
        latency = sample["stats"]["latency_ms"]["frame_to_setpoint"]
        out.append(
            {
                "window": index,
                "end_s": sample["session_s"],
                "p50_latency_ms": latency["p50"],
                "p99_latency_ms": latency["p99"],
                "control_ticks": sample["stats"]["control_ticks"],
                "missed_ticks": sample["stats"]["missed_ticks"],
            }
        )
    return out


def setpoint_windows(
    flights: Sequence[dict[str, Any]], window_s: float, period_s: float
) -> list[dict[str, Any]]:
    """Per window of session time, the intervals between the setpoints the autopilot
    accepted (within flights, not across the gaps between them)."""
    intervals: dict[int, list[float]] = {}
    for flight in flights:
        times = [
            flight["sitl"]["epoch_session_s"] + s["wall_s"]
            for s in flight["sitl"]["setpoints"]
            if s["fate"] == "accepted"
        ]
        for earlier, later in itertools.pairwise(times):
            intervals.setdefault(int(later // window_s), []).append(later - earlier)
    return [
        {
            "window": index,
            "setpoints": len(gaps) + 1,
            "p99_interval_ms": 1e3 * nearest_rank(gaps, 0.99),
            "max_interval_ms": 1e3 * max(gaps),
            "late": sum(gap > MISSED_TICK_PERIODS * period_s for gap in gaps),
        }
        for index, gaps in sorted(intervals.items())
    ]


def summarise(record: dict[str, Any], window_s: float) -> dict[str, Any]:
    """The soak's figures from the simulator's record; the contract's keys are
    ``rss_start_mb``, ``rss_end_mb``, ``missed_tick_pct`` and ``p99_latency_ms``."""
    session = record.get("sitl_session")
    if session is None:
        raise FlightError("the record has no sitl_session: not a software-in-the-loop run")
    final = session["final_stats"]
    if final is None:
        raise FlightError("the runtime wrote no final stats")
    flights = [f for scene in record["scenes"] for f in scene["flights"]]
    outcomes: dict[str, int] = {}
    for flight in flights:
        kind = flight["outcome"]["kind"]
        outcomes[kind] = outcomes.get(kind, 0) + 1
    period_s = 1.0 / record["flight"]["rate_hz"]
    latency = latency_windows(session["stats"], window_s)
    setpoints = setpoint_windows(flights, window_s, period_s)
    minutes = session["session_s"] / 60.0
    ticks = final["control_ticks"]
    return {
        "minutes": minutes,
        "backend": record["backend"],
        **memory(session["rss"], session["ready_session_s"][0]),
        "control_ticks": ticks,
        "missed_ticks": final["missed_ticks"],
        "missed_tick_pct": 100.0 * final["missed_ticks"] / ticks if ticks else math.nan,
        "p99_latency_ms": max((w["p99_latency_ms"] for w in latency), default=math.nan),
        "p99_latency_ms_final": final["latency_ms"]["frame_to_setpoint"]["p99"],
        "p50_latency_ms_final": final["latency_ms"]["frame_to_setpoint"]["p50"],
        "latency_windows": latency,
        "frames_captured": final["frames_captured"],
        "frames_inferred": final["frames_inferred"],
        "frames_dropped": final["frames_dropped"],
        "setpoints": session["setpoints_accepted"],
        "setpoint_rate_hz": session["setpoints_accepted"] / session["session_s"],
        "setpoint_windows": setpoints,
        "log_bytes": session["log_bytes"],
        "log_lines": session["log_lines"],
        "log_bytes_per_min": session["log_bytes"] / minutes if minutes else math.nan,
        "flights": len(flights),
        "outcomes": outcomes,
        "runtime_exit_code": session["exit_code"],
    }


def markdown(result: dict[str, Any]) -> str:
    """The soak's figures as a short report."""
    outcomes = ", ".join(f"{count} {kind}" for kind, count in result["outcomes"].items())
    lines = [
        f"# Soak: {result['minutes']:.1f} min of SITL flight ({result['backend']})",
        "",
        f"- Resident memory: {result['rss_start_mb']:.1f} MB at the start, "
        f"{result['rss_end_mb']:.1f} MB at the end, {result['rss_max_mb']:.1f} MB at peak; "
        f"growth {result['rss_growth_mb']:+.2f} MB against noise (sd) "
        f"{result['rss_noise_mb']:.2f} MB, slope {result['rss_slope_mb_per_min']:+.3f} MB/min.",
        f"- Anonymous memory (heap and stacks): {result['anon_start_mb']:.1f} MB at the start, "
        f"{result['anon_end_mb']:.1f} MB at the end; growth {result['anon_growth_mb']:+.2f} MB "
        f"against noise (sd) {result['anon_noise_mb']:.2f} MB, "
        f"slope {result['anon_slope_mb_per_min']:+.3f} MB/min.",
        f"- Missed control ticks: {result['missed_ticks']} of {result['control_ticks']} "
        f"({result['missed_tick_pct']:.3f} %).",
        f"- Frame-to-setpoint p99: worst window {result['p99_latency_ms']:.1f} ms; "
        f"final p50/p99 {result['p50_latency_ms_final']:.1f}/"
        f"{result['p99_latency_ms_final']:.1f} ms.",
        f"- Setpoints accepted: {result['setpoints']} ({result['setpoint_rate_hz']:.1f}/s).",
        f"- Runtime log: {result['log_bytes']} bytes, {result['log_lines']} lines "
        f"({result['log_bytes_per_min']:.0f} bytes/min).",
        f"- Flights: {result['flights']} ({outcomes}).",
        "",
        "| window | p50 ms | p99 ms | setpoint p99 interval ms | late setpoints |",
        "|---|---|---|---|---|",
    ]
    intervals = {w["window"]: w for w in result["setpoint_windows"]}
    for window in result["latency_windows"]:
        gaps = intervals.get(window["window"])
        interval = f"{gaps['p99_interval_ms']:.1f}" if gaps else "-"
        late = str(gaps["late"]) if gaps else "-"
        lines.append(
            f"| {window['window']} | {window['p50_latency_ms']:.1f} | "
            f"{window['p99_latency_ms']:.1f} | {interval} | {late} |"
        )
    return "\n".join(lines) + "\n"


def run(options: SoakOptions, json_out: Path | None, report: Path | None) -> dict[str, Any]:
    """Flies the soak, then writes the figures as JSON and Markdown; returns them."""
    if not (options.minutes > 0 and math.isfinite(options.minutes)):
        raise FlightError(f"--minutes must be positive, got {options.minutes}")
    with tempfile.TemporaryDirectory(prefix="asternav-soak-") as work:
        record = fly(options, Path(work))
    result = summarise(record, options.window_s)
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(result, indent=2) + "\n")
    if report is not None:
        report.parent.mkdir(parents=True, exist_ok=True)
        report.write_text(markdown(result))
    return result
