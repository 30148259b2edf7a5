"""``asternav eval soak`` (issue 8): the figures against a hand-made record, and the
60-second soak of the real runtime in the loop that CI runs (``make soak`` flies 30 minutes).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from asternav import flight, soak

REPO = Path(__file__).resolve().parents[2]


def hand_made_record() -> dict[str, Any]:
    """Two minutes of a soak: memory 100 MB then 101 MB once ready, two stats windows, one
    flight."""

    def stats(ticks: int, missed: int, p99: float) -> dict[str, Any]:
        return {
            "control_ticks": ticks,
            "missed_ticks": missed,
            "frames_captured": 10,
            "frames_inferred": 9,
            "frames_dropped": 1,
            "latency_ms": {"frame_to_setpoint": {"p50": p99 / 2, "p99": p99}},
        }

    # Accepted setpoints 50 ms apart, one 100 ms gap (late: over 1.5 periods), one lost.
    times = [0.0, 0.05, 0.10, 0.20, 0.25]
    setpoints = [{"wall_s": t, "frd_mps": [0.5, 0, 0], "fate": "accepted"} for t in times]
    setpoints.insert(3, {"wall_s": 0.15, "frd_mps": [0.5, 0, 0], "fate": "lost"})
    return {
        "backend": "dog",
        "flight": {"rate_hz": 20.0},
        "scenes": [
            {
                "flights": [
                    {
                        "outcome": {"kind": "timeout"},
                        "sitl": {"epoch_session_s": 59.92, "setpoints": setpoints},
                    }
                ]
            }
        ],
        "sitl_session": {
            "session_s": 120.0,
            "ready_session_s": [1.0],
            # Before the runtime is ready its memory is still its start-up's: left out.
            "rss": [{"session_s": 0.5, "pid": 1, "rss_kib": 5 * 1024, "anon_kib": 2 * 1024}]
            + [
                {
                    "session_s": 1.0 + 60.0 * i / 9,
                    "pid": 1,
                    "rss_kib": 1024 * (100 + (i >= 5)),
                    # The heap grows 1 MB per sample.
                    "anon_kib": 1024 * (40 + i),
                }
                for i in range(10)
            ],
            "stats": [
                {"session_s": 30.0, "stats": stats(600, 0, 20.0)},
                {"session_s": 59.0, "stats": stats(1200, 1, 22.0)},
                {"session_s": 119.0, "stats": stats(2400, 3, 30.0)},
            ],
            "setpoints_accepted": 2400,
            "exit_code": 0,
            "final_stats": stats(2400, 3, 30.0),
            "log_bytes": 600,
            "log_lines": 6,
        },
    }


def test_soak_figures_from_a_hand_made_record() -> None:
    result = soak.summarise(hand_made_record(), window_s=60.0)
    assert (result["rss_start_mb"], result["rss_end_mb"], result["rss_max_mb"]) == (
        100.0,
        101.0,
        101.0,
    )
    # First tenth = 1 sample (100 MB), last tenth = 1 sample (101 MB).
    assert result["rss_growth_mb"] == pytest.approx(1.0)
    # 40 MB to 49 MB on a straight line over one minute: 9 MB/min, no noise.
    assert (result["anon_start_mb"], result["anon_end_mb"]) == (40.0, 49.0)
    assert result["anon_growth_mb"] == pytest.approx(9.0)
    assert result["anon_slope_mb_per_min"] == pytest.approx(9.0)
    assert result["anon_noise_mb"] == pytest.approx(0.0, abs=1e-9)
    assert result["missed_tick_pct"] == pytest.approx(100 * 3 / 2400)
    # The last message of window 0 (59 s) has p99 22, window 1 (119 s) has 30: the worst.
    assert [w["p99_latency_ms"] for w in result["latency_windows"]] == [22.0, 30.0]
    assert result["p99_latency_ms"] == 30.0
    assert result["setpoint_rate_hz"] == pytest.approx(20.0)
    assert result["log_bytes_per_min"] == pytest.approx(300.0)
    assert result["outcomes"] == {"timeout": 1}
    # Setpoints at session 59.92 .. 60.17 s: the first interval lands in window 0, the rest in
    # window 1; the 100 ms gap is the only late one and the p99 of window 1.
    windows = {w["window"]: w for w in result["setpoint_windows"]}
    assert windows[0]["setpoints"] == 2
    assert windows[1]["late"] == 1
    assert windows[1]["p99_interval_ms"] == pytest.approx(100.0)
    assert "| 1 | 15.0 | 30.0 | 100.0 | 1 |" in soak.markdown(result)


def test_nearest_rank_and_the_memory_fit() -> None:
    assert soak.nearest_rank([5.0, 1.0, 3.0, 2.0, 4.0], 0.5) == 3.0
    assert soak.nearest_rank([5.0, 1.0, 3.0, 2.0, 4.0], 0.99) == 5.0
    slope, intercept, noise = soak.linear_fit([0.0, 1.0, 2.0, 3.0], [1.0, 3.0, 5.0, 7.0])
    assert (slope, intercept, noise) == pytest.approx((2.0, 1.0, 0.0))


def test_a_record_without_a_session_is_refused() -> None:
    record = hand_made_record()
    del record["sitl_session"]
    with pytest.raises(flight.FlightError, match="not a software-in-the-loop run"):
        soak.summarise(record, 60.0)


@pytest.mark.sitl
def test_a_one_minute_soak_holds_memory_ticks_and_latency(tmp_path: Path) -> None:
    env = {
        **os.environ,
        "ASTERNAV_SIM": str(flight.find_binary("asternav-sim")),
        "VIRTUAL_ENV": sys.prefix,
    }
    env.pop("ORT_DYLIB_PATH", None)
    out = tmp_path / "soak.json"
    done = subprocess.run(
        [sys.executable, "-m", "asternav.cli", "eval", "soak", "--minutes", "1", "--quiet",
         "--json", str(out), "--report", str(tmp_path / "soak.md")],
        capture_output=True, text=True, timeout=240, env=env, cwd=REPO,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    result = json.loads(out.read_text())
    for key in ("rss_start_mb", "rss_end_mb", "missed_tick_pct", "p99_latency_ms"):
        assert key in result, key
    assert result["minutes"] >= 1.0
    # A debug build of the runtime with the shipped model: tens of MB, its heap not growing by
    # more than a few MB in a minute. The resident set is only held from above: on a busy CI
    # machine it once fell 40 MB in the minute, and a fall is no leak.
    assert 10 < result["rss_start_mb"] < 1000
    assert 0 < result["anon_start_mb"] <= result["rss_start_mb"]
    assert result["anon_growth_mb"] < 25, result
    assert result["rss_end_mb"] - result["rss_start_mb"] < 25, result
    # The target is 0.1 %; one minute on a shared CI machine gets a looser bound.
    assert result["missed_tick_pct"] < 1.0, result
    assert result["setpoint_rate_hz"] > 18.0, result
    assert 0 < result["p99_latency_ms"] < 200, result
    assert result["flights"] >= 1
    assert result["log_lines"] > 0
    assert result["runtime_exit_code"] == 0
    assert "Missed control ticks" in (tmp_path / "soak.md").read_text()
