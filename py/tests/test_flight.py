"""Closed-loop flights (issue 7): ``asternav eval flight`` over ``asternav-sim``, in-process
and with the unmodified ``asternav-onboard`` in the loop.

The binaries come from ``ASTERNAV_SIM`` / ``ASTERNAV_ONBOARD`` (the Makefile sets them) or
the cargo target folder.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from asternav import flight

REPO = Path(__file__).resolve().parents[1].parent
SITL_LIMIT_S = 120.0


def sim_binary() -> Path:
    try:
        return flight.find_binary("asternav-sim")
    except flight.FlightError as err:
        pytest.fail(f"{err}")


def wall_scene(path: Path, wall_y_m: float = 0.15) -> Path:
    """A 6 m hall with one matte box 1.6 m ahead, a little left of the course."""
    scene = {
        "name": "wall",
        "volume": {"min_m": [0.0, -2.5, 0.0], "max_m": [6.0, 2.5, 2.5]},
        "start": {"position_m": [0.5, 0.0, 1.0], "yaw_rad": 0.0},
        "goal_x_m": 5.0,
        "ambient_lux": 0.001,
        "obstacles": [
            {
                "kind": "box",
                "center_m": [2.4, wall_y_m, 1.0],
                "size_m": [0.4, 0.6, 2.0],
                "material": {"albedo": 0.5, "texture": {"kind": "matte"}},
            }
        ],
    }
    path.write_text(json.dumps(scene))
    return path


def eval_flight(*args: str, timeout: float = SITL_LIMIT_S) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "ASTERNAV_SIM": str(sim_binary())}
    return subprocess.run(
        [sys.executable, "-m", "asternav.cli", "eval", "flight", "--quiet", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=REPO,
    )


def flights(report: Path) -> list[dict[str, Any]]:
    record = json.loads((report / "flights.json").read_text())
    return [f for scene in record["scenes"] for f in scene["flights"]]


def test_eval_flight_writes_the_contract_json_and_a_report(tmp_path: Path) -> None:
    scene = wall_scene(tmp_path / "wall.json")
    out, report = tmp_path / "summary.json", tmp_path / "report"
    done = eval_flight(
        "--scene", str(scene), "--scene", "boxes", "--runs", "2", "--seed", "5",
        "--max-time", "4", "--backend", "dog", "--json", str(out), "--report", str(report),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    summary = json.loads(out.read_text())
    assert set(summary["scenes"]) == {"wall", "boxes"}
    for scene_summary in summary["scenes"].values():
        assert scene_summary["runs"] == 2
        assert 0 <= scene_summary["successes"] <= 2
        assert sum(scene_summary["failures"].values()) == 2 - scene_summary["successes"]
        assert scene_summary["traversability"] > 0
    # The wall scene's traversability is the simulator's AvoidBench measure, which the Rust
    # tests check against hand-computed layouts; the boxes preset is within 3 % of 4.80.
    assert abs(summary["scenes"]["boxes"]["traversability"] - 4.80) / 4.80 < 0.03
    assert summary["backend"] == "dog"
    assert summary["mode"] == "in-process"
    text = (report / "report.md").read_text()
    assert "| wall |" in text
    assert "| boxes |" in text
    assert (report / "wall.png").stat().st_size > 10_000
    assert (report / "boxes.png").stat().st_size > 10_000
    assert (report / "traversability.png").stat().st_size > 10_000
    seeds = [f["seed"] for f in flights(report)]
    assert seeds == [5, 6, 5, 6]


def test_the_two_modes_agree_on_a_short_seeded_flight(tmp_path: Path) -> None:
    scene = wall_scene(tmp_path / "wall.json")
    tracks = {}
    for mode in ("in-process", "sitl"):
        report = tmp_path / mode
        extra = ["--sitl", "--pacing", "lockstep"] if mode == "sitl" else []
        started = time.monotonic()
        done = eval_flight(
            "--scene", str(scene), "--runs", "2", "--seed", "3", "--max-time", "8",
            "--report", str(report), *extra,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        assert time.monotonic() - started < SITL_LIMIT_S
        tracks[mode] = flights(report)
    assert json.loads((tmp_path / "sitl" / "flights.json").read_text())["pacing"] == "lockstep"
    # Before each flight the simulated autopilot left GUIDED and came back, so the runtime
    # was engaged once at start and once per flight, and each engagement started its planner
    # afresh, as the in-process pilot does at each flight's start.
    session = json.loads((tmp_path / "sitl" / "flights.json").read_text())["sitl_session"]
    assert session["runtime_starts"] == 1
    assert session["final_stats"]["engagements"] == 1 + 2
    for local, sitl in zip(tracks["in-process"], tracks["sitl"], strict=True):
        assert local["outcome"] == sitl["outcome"], (local["outcome"], sitl["outcome"])
        # Same frames, same code, the same planner steps, and in lockstep each tick flies
        # the plan of the frame before it, however loaded the machine: the tracks agree to
        # the last bit, here and over 8 preset flights. A millimetre leaves room for
        # rounding, and is far below the 0.37 m the same flights part by in real time.
        gap = max(
            abs(p["position_m"][axis] - q["position_m"][axis])
            for p, q in zip(local["track"], sitl["track"], strict=True)
            for axis in range(3)
        )
        assert gap < 1e-3, gap


def calm_air(path: Path, top_level: str = "") -> Path:
    """A ``--flight-params`` file without the optical-flow drift and the gusts, with any
    ``top_level`` flight keys before the vehicle's."""
    path.write_text(f"{top_level}[vehicle]\ndrift_sd_mps = 0.0\ngust_sd_mps = 0.0\n")
    return path


def test_true_depth_flies_the_planner_alone_past_the_wall(tmp_path: Path) -> None:
    scene = wall_scene(tmp_path / "wall.json")
    out, report = tmp_path / "summary.json", tmp_path / "report"
    # No backend runs on true depth, so none is opened: a model that is not there is fine.
    absent_model = tmp_path / "absent.onnx"
    # In calm air the planner alone decides the flight. With the default drift and gusts,
    # a gust can carry the vehicle back into the box after it has left the narrow view.
    # Seeds 4 and 5 start 6 cm either side of the course. A start within a few centimetres
    # of the box's centre line (seeds 3, 6 and 11) hovers before it in calm air: the face
    # fills the view with no free pixel, and its push cancels (docs/flight.md, "Sidesteps
    # within the view").
    calm = calm_air(tmp_path / "calm.toml")
    done = eval_flight(
        "--scene", str(scene), "--runs", "2", "--seed", "4", "--max-time", "20",
        "--true-depth", "--model", str(absent_model), "--flight-params", str(calm),
        "--json", str(out), "--report", str(report),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    summary = json.loads(out.read_text())
    assert summary["backend"] == "true-depth"
    assert summary["scenes"]["wall"]["successes"] == 2
    # The box spans y = -0.15 to 0.45 m (left is +y): passing it untouched means passing
    # right of y = -0.15 m minus the robot's 0.105 m radius.
    for record in flights(report):
        beside = [p["position_m"][1] for p in record["track"] if 2.2 < p["position_m"][0] < 2.6]
        assert beside
        assert max(beside) < -0.255, beside
    refused = eval_flight("--scene", str(scene), "--runs", "1", "--sitl", "--true-depth")
    assert refused.returncode != 0
    assert "--true-depth" in refused.stderr
    needs_model = eval_flight("--scene", str(scene), "--runs", "1", "--model", str(absent_model))
    assert needs_model.returncode != 0
    assert "absent.onnx" in needs_model.stderr


def test_flight_parameters_come_from_a_file_and_bad_keys_are_named(tmp_path: Path) -> None:
    scene = wall_scene(tmp_path / "wall.json")
    calm = calm_air(tmp_path / "calm.toml", "max_time_s = 3.0\n")
    # The box's 0.6 m face is a wide face, dodged from 2.0 m; here it waits for Z_F as any
    # obstacle does, so the first frames ask for no sidestep.
    faces_at_z_f = tmp_path / "faces-at-z-f.toml"
    faces_at_z_f.write_text("[planner]\nwide_face_depth_m = 1.5\n")
    report = tmp_path / "report"
    done = eval_flight(
        "--scene", str(scene), "--runs", "1", "--true-depth", "--flight-params", str(calm),
        "--config", str(faces_at_z_f), "--report", str(report),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    record = json.loads((report / "flights.json").read_text())
    assert record["flight"]["vehicle"]["drift_sd_mps"] == 0.0
    assert record["flight"]["vehicle"]["gust_sd_mps"] == 0.0
    (flown,) = flights(report)
    assert record["flight"]["max_time_s"] == 3.0
    assert flown["outcome"]["kind"] == "timeout"
    # Without disturbances, and with the box's face 1.7 m ahead (beyond Z_F) for the first
    # half second, the vehicle flies the course exactly straight.
    start_y = flown["track"][0]["position_m"][1]
    assert all(p["position_m"][1] == start_y for p in flown["track"][:10])
    bad = tmp_path / "bad.toml"
    bad.write_text("[vehicle]\ngusts = 1\n")
    refused = eval_flight("--scene", str(scene), "--runs", "1", "--flight-params", str(bad))
    assert refused.returncode != 0
    assert "gusts" in refused.stderr


def test_bad_scenes_are_named(tmp_path: Path) -> None:
    done = eval_flight("--scene", "meadow", "--runs", "1")
    assert done.returncode == 2
    assert "meadow" in done.stderr
    assert "forest1" in done.stderr
    broken = tmp_path / "broken.json"
    broken.write_text('{"name": "x", "volume": 3}')
    done = eval_flight("--scene", str(broken), "--runs", "1")
    assert done.returncode == 2
    assert "broken.json" in done.stderr


def test_summary_counts_against_a_hand_made_record() -> None:
    def run(kind: str, duration: float, seen: float | None = None) -> dict[str, Any]:
        return {
            "outcome": {"kind": kind}, "duration_s": duration, "track": [],
            "hit_seen_before_s": seen,
        }  # fmt: skip

    record = {
        "mode": "in-process", "backend": "asternet", "seed": 7, "real_time_factor": 2.0,
        "wall_s": 10.0, "simulated_s": 20.0, "seen_depths_m": [0.5, 2.5],
        "scenes": [{
            "name": "boxes", "source": "preset boxes, seed 7", "runs": 4, "successes": 2,
            "success_rate": 2 / 4, "traversability": 4.8, "ambient_lux": 0.001,
            "failures": {"collision: box": 2},
            "flights": [
                run("success", 10.0), run("success", 8.0), run("collision", 2.0, 0.05),
                run("collision", 4.0, 2.1),
            ],
        }, {
            "name": "forest2", "source": "preset forest2, seed 7", "runs": 4, "successes": 0,
            "success_rate": 0.0, "traversability": 8.2, "ambient_lux": 0.1,
            "failures": {"collision: pole": 3, "timeout": 1},
            "flights": [
                run("collision", 5.0), run("collision", 9.0, 3.7), run("collision", 8.0, 1.5),
                run("timeout", 90.0),
            ],
        }],
    }  # fmt: skip
    result = flight.summary(record)
    assert result["runs"] == 8
    assert result["successes"] == 2
    assert result["scenes"]["boxes"]["mean_duration_s"] == pytest.approx(24.0 / 4)
    assert result["scenes"]["boxes"]["collisions_last_seen"] == {
        "never_in_view": 0, "in_view": 1, "left_view_s_before": [2.1],
    }  # fmt: skip
    assert result["scenes"]["forest2"]["collisions_last_seen"] == {
        "never_in_view": 1, "in_view": 0, "left_view_s_before": [1.5, 3.7],
    }  # fmt: skip
    table = flight.markdown(result)
    assert "hit at 0.5-2.5 m, the depths the perception reads" in table
    rows = {line.split(" | ")[0]: line for line in table.splitlines() if line.startswith("| ")}
    # Wilson's 95 % bounds for 2/4 and 0/4, and the paper's 14/15 and 15/15.
    assert rows["| boxes"] == (
        "| boxes | 4.80 (4.80) | 0.001 lux (indoor) | 2/4 (50.0%) | 15%-85% | 14/15 (93%) |"
    )
    assert rows["| forest2"] == (
        "| forest2 | 8.20 (8.20) | 0.1 lux (outdoor) | 0/4 (0.0%) | 0%-49% | 15/15 (100%) |"
    )
    assert "- boxes: 2 x collision: box" in table
    assert "- boxes: 0 never in view, 1 in view, 1 after it left the view 2.1 s before\n" in table
    assert (
        "- forest2: 1 never in view, 0 in view, 2 after it left the view 1.5 to 3.7 s before "
        "(median 3.7 s)"
    ) in table


def test_success_intervals_match_hand_computed_wilson_bounds() -> None:
    # 0/30: the upper bound is z^2 / (n + z^2) = 3.8415 / 33.8415.
    assert flight.success_interval(0, 30) == pytest.approx((0.0, 0.11352), abs=1e-5)
    # 15/30: centre 1/2, half-width z sqrt(1/120 + z^2/3600) / (1 + z^2/30) = 0.16846.
    assert flight.success_interval(15, 30) == pytest.approx((0.33154, 0.66846), abs=1e-5)
    low, high = flight.success_interval(30, 30)
    assert high == 1.0
    assert low == pytest.approx(1 - 0.11352, abs=1e-5)
    for bad in ((1, 0), (5, 4), (-1, 4)):
        with pytest.raises(ValueError, match="successes <= runs"):
            flight.success_interval(*bad)


def test_a_missing_simulator_says_where_it_looked(tmp_path: Path) -> None:
    with pytest.raises(flight.FlightError, match="make onboard"):
        flight.find_binary("asternav-sim", tmp_path / "nope")


def test_accuracy_scores_the_backend_on_a_grid_through_the_scene(tmp_path: Path) -> None:
    scene = wall_scene(tmp_path / "wall.json")
    out = tmp_path / "accuracy.json"
    argv = [str(sim_binary()), "accuracy", "--scene", str(scene), "--spacing", "1.0"]
    done = subprocess.run(
        [*argv, "--json", str(out)], capture_output=True, text=True, timeout=120, cwd=REPO
    )
    assert done.returncode == 0, done.stderr
    report = json.loads(out.read_text())
    (row,) = report["scenes"]
    # x = 0.5 .. 4.5 by y = -2.2 .. 1.8 in 1 m steps (0.3 m from the sides): 25 poses, less
    # (2.5, -0.2), which is 0.05 m from the box's side.
    assert row["poses"] == 24
    assert row["frames"] + row["failed_frames"] == 24
    assert row["frames"] > 0
    assert report["all"]["frames"] == row["frames"]
    assert (report["foreground_depth_m"], report["caution_sigmas"]) == (1.5, 2.0)
    # The shipped model reads a matte box and the hall's floor within a few tens of
    # centimetres, and the open hall beyond them as far: a scoring that compared the wrong
    # planes, or counted nothing, would not.
    assert row["surface_pixels"] > 0
    assert 0.0 < row["l1_m"] < 0.25
    assert row["beyond_pixels"] > 0
    assert row["beyond_read_near_fraction"] < 0.5
    # Every scored pixel is counted at one bank plane, and the planes are the bank's.
    assert [plane["depth_m"] for plane in row["per_plane"]] == report["planes_m"]
    assert report["planes_m"][0] == 0.5
    assert report["planes_m"][-1] == 2.5
    assert sum(plane["pixels"] for plane in row["per_plane"]) == row["surface_pixels"]
    bad = subprocess.run([*argv[:-1], "0"], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert bad.returncode != 0
    assert "--spacing" in bad.stderr


def test_wall_sweep_scores_a_wall_at_each_depth(tmp_path: Path) -> None:
    out = tmp_path / "walls.json"
    argv = [str(sim_binary()), "wall-sweep", "--step", "0.5"]
    done = subprocess.run(
        [*argv, "--json", str(out)], capture_output=True, text=True, timeout=120, cwd=REPO
    )
    assert done.returncode == 0, done.stderr
    report = json.loads(out.read_text())
    walls = report["walls"]
    assert [wall["depth_m"] for wall in walls] == [0.5, 1.0, 1.5, 2.0, 2.5]
    for wall in walls:
        # The wall fills the view (every pixel is scored), and the shipped model reads a
        # matte wall on one of its bank's planes within 10 %.
        assert wall["surface_pixels"] == 384 * 288, wall
        assert abs(wall["median_estimate_m"] - wall["depth_m"]) < 0.1 * wall["depth_m"], wall
    assert len(done.stdout.splitlines()) == 1 + len(walls)
    bad = subprocess.run([*argv[:-1], "0"], capture_output=True, text=True, timeout=60, cwd=REPO)
    assert bad.returncode != 0
    assert "--step" in bad.stderr
