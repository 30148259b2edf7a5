"""Fault injection in software-in-the-loop flights (issue 8): the unmodified
``asternav-onboard`` flies ``asternav-sim``'s vehicle while the simulator breaks its camera,
its MAVLink link, its Zenoh peers or the runtime itself, and each test asserts the outcome
the runtime promises, from what the simulated autopilot received.

Every flight record carries each setpoint datagram that reached the autopilot's socket with
its wall time on the flight's clock (flight time 0 = the flight's start) and its fate, and
the wall times at which each fault was really applied and lifted. The flights cross an
empty hall on the DoG backend, which flies straight ahead on any frame without
foreground, so every hold comes from a fault; the inference tests fly AsterNet-shaped
models built here that are deliberately slow.

The binaries come from ``ASTERNAV_SIM`` / ``ASTERNAV_ONBOARD`` (the Makefile sets them) or the
cargo target folder.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from asternav import configfile, flight

REPO = Path(__file__).resolve().parents[2]
MODEL = REPO / "models" / "asternet-lite.onnx"
TICK_S = 0.05
PERCEPTION_TIMEOUT_S = 0.2
#: Scheduling slack on a shared CI machine, on top of the runtime's own bounds.
SLACK_S = 0.1
HEARTBEAT_TIMEOUT_S = 1.0
FORWARD_SPEED_MPS = 0.5
MAX_LATERAL_MPS = 1.0
MAX_VERTICAL_MPS = 0.5
#: Holds allowed in a window without faults, as a share of its setpoints.
STRAY_HOLDS = 0.05
#: One SITL run: the runtime's start-up, the flight, and its shutdown.
RUN_LIMIT_S = 90.0

pytestmark = pytest.mark.sitl


def binary(name: str) -> Path:
    try:
        return flight.find_binary(name)
    except flight.FlightError as err:
        pytest.fail(f"{err}")


def open_hall(path: Path) -> Path:
    """A 200 m hall, 20 m wide, with nothing in it: any hold is a fault's doing."""
    scene = {
        "name": "hall",
        "volume": {"min_m": [0.0, -10.0, 0.0], "max_m": [200.0, 10.0, 4.0]},
        "start": {"position_m": [1.0, 0.0, 1.5], "yaw_rad": 0.0},
        "goal_x_m": 199.0,
        "ambient_lux": 0.001,
        "obstacles": [],
    }
    path.write_text(json.dumps(scene))
    return path


@dataclass
class Setpoint:
    wall_s: float
    frd: tuple[float, float, float]
    fate: str

    @property
    def hold(self) -> bool:
        return self.frd == (0.0, 0.0, 0.0)

    @property
    def moving(self) -> bool:
        return self.frd[0] > 0.0


@dataclass
class Flight:
    """One SITL flight's record and the session's."""

    record: dict[str, Any]
    session: dict[str, Any]

    @property
    def log(self) -> dict[str, Any]:
        sitl: dict[str, Any] = self.record["sitl"]
        return sitl

    def setpoints(self, fate: str | None = "accepted") -> list[Setpoint]:
        return [
            Setpoint(s["wall_s"], tuple(s["frd_mps"]), s["fate"])  # type: ignore[arg-type]
            for s in self.log["setpoints"]
            if fate is None or s["fate"] == fate
        ]

    def between(self, start: float, end: float, fate: str | None = "accepted") -> list[Setpoint]:
        return [s for s in self.setpoints(fate) if start <= s.wall_s < end]

    def fault(self, spec_start: str) -> tuple[float, float]:
        """When the fault whose spec starts with ``spec_start`` was applied and lifted."""
        (event,) = [f for f in self.log["faults"] if f["fault"].startswith(spec_start)]
        return event["started_wall_s"], event["ended_wall_s"]


def fly(
    tmp_path: Path,
    *faults: str,
    max_time_s: float,
    backend: str = "dog",
    sections: dict[str, dict[str, Any]] | None = None,
) -> Flight:
    """One SITL flight across the empty hall with ``faults``, on a config of ``sections``."""
    config: dict[str, dict[str, Any]] = {
        "perception": {"backend": backend, "model": str(MODEL), "threads": 1},
        "control": {"perception_timeout_s": PERCEPTION_TIMEOUT_S, "rate_hz": 1 / TICK_S},
        "mavlink": {"heartbeat_timeout_s": HEARTBEAT_TIMEOUT_S},
    }
    for section, keys in (sections or {}).items():
        config.setdefault(section, {}).update(keys)
    config_path = tmp_path / "onboard.toml"
    config_path.write_text(configfile.to_toml(config))
    out = tmp_path / "flight.json"
    command = [
        str(binary("asternav-sim")), "flight", "--sitl", "--scene",
        str(open_hall(tmp_path / "hall.json")), "--runs", "1", "--seed", "1",
        "--max-time", str(max_time_s), "-c", str(config_path), "--json", str(out),
        "--log-dir", str(tmp_path), "--onboard", str(binary("asternav-onboard")),
        "--monitor-period", "0.5",
    ]  # fmt: skip
    for fault in faults:
        command += ["--fault", fault]
    env = {**os.environ, "VIRTUAL_ENV": sys.prefix, "ASTERNAV_LOG": "info,zenoh=error"}
    env.pop("ORT_DYLIB_PATH", None)
    done = subprocess.run(
        command, capture_output=True, text=True, timeout=RUN_LIMIT_S, env=env, cwd=REPO
    )
    logs = "\n".join(p.read_text()[-3000:] for p in tmp_path.glob("asternav-sitl-*.log"))
    assert done.returncode == 0, f"{done.stderr}\nruntime log:\n{logs}"
    report = json.loads(out.read_text())
    (record,) = report["scenes"][0]["flights"]
    return Flight(record, report["sitl_session"])


def intervals(setpoints: Iterable[Setpoint]) -> list[float]:
    return [b.wall_s - a.wall_s for a, b in itertools.pairwise(setpoints)]


def p99(values: list[float]) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered), max(1, math.ceil(0.99 * len(ordered)))) - 1]


def assert_flying(setpoints: list[Setpoint], seconds: float, what: str) -> None:
    """The runtime followed its planner: setpoints at the tick rate or faster, moving.

    A shared CI machine can delay one plan past the 200 ms limit now and then; the runtime
    then rightly holds for a tick, so a few stray holds are allowed, never a run of them.
    """
    assert len(setpoints) >= 0.9 * seconds / TICK_S, f"{what}: {len(setpoints)} in {seconds} s"
    holds = [s for s in setpoints if not s.moving]
    assert len(holds) <= STRAY_HOLDS * len(setpoints), (
        f"{what}: {len(holds)} holds of {len(setpoints)}, first at {holds[0].wall_s:.3f} s"
    )


def assert_holding(setpoints: list[Setpoint], seconds: float, what: str) -> None:
    """Zero velocity, still sent at the tick rate."""
    assert len(setpoints) >= 0.9 * seconds / TICK_S, f"{what}: {len(setpoints)} in {seconds} s"
    moving = [s for s in setpoints if not s.hold]
    assert not moving, f"{what}: {len(moving)} not holds, first {moving[0]}"


def first_moving_after(flight_: Flight, start: float) -> float:
    later = [s.wall_s for s in flight_.setpoints() if s.wall_s >= start and s.moving]
    assert later, f"the runtime never flew again after {start:.2f} s"
    return later[0]


def test_camera_freeze_holds_within_the_perception_limit_and_resumes(tmp_path: Path) -> None:
    # 1.5 s is shorter than the runtime's 2 s reopen limit: a pure stall, no reconnect.
    run = fly(tmp_path, "camera-freeze@3+1.5", max_time_s=6.0)
    start, end = run.fault("camera-freeze")
    assert_flying(run.between(1.0, start), start - 1.0, "before the freeze")
    # The last frame went out one tick before the freeze; its plan is stale 0.2 s later and
    # the next tick holds.
    hold_from = start + PERCEPTION_TIMEOUT_S + TICK_S + SLACK_S
    assert_holding(run.between(hold_from, end), end - hold_from, "frozen camera")
    assert first_moving_after(run, end) < end + 0.5
    assert_flying(run.between(end + 0.5, end + 1.5), 1.0, "after the freeze")
    assert run.session["exit_code"] == 0


def test_camera_disconnect_holds_then_flies_again_after_the_peer_returns(
    tmp_path: Path,
) -> None:
    run = fly(tmp_path, "camera-disconnect@2+2.5", max_time_s=10.0)
    start, end = run.fault("camera-disconnect")
    assert_flying(run.between(0.5, start), start - 0.5, "before the disconnect")
    hold_from = start + PERCEPTION_TIMEOUT_S + TICK_S + SLACK_S
    # The MAVLink link is untouched: holds keep coming while the camera's peer is gone.
    assert_holding(run.between(hold_from, end), end - hold_from, "camera peer gone")
    # The runtime's Zenoh session reconnects on its own retry schedule (1 s, then 2 s, then
    # every 4 s), and its camera stage reopened its subscriber after 2 s of silence.
    back = first_moving_after(run, end)
    assert back < end + 4.5, f"flying again {back - end:.2f} s after the peer returned"
    assert_flying(run.between(back + 0.2, back + 1.2), 1.0, "after the reconnect")
    assert run.session["exit_code"] == 0


def test_nan_frames_hold_at_once_and_constant_frames_give_bounded_commands(
    tmp_path: Path,
) -> None:
    run = fly(
        tmp_path,
        "nan-frames@2+1.5",
        "constant-frames:0@4.5+1",
        "constant-frames:0.5@6+1",
        "constant-frames:1@7.5+1",
        max_time_s=9.0,
        backend="asternet",
    )
    start, end = run.fault("nan-frames")
    # A NaN frame is refused before inference, so the hold is the next plan: one tick.
    hold_from = start + TICK_S + SLACK_S
    assert_holding(run.between(hold_from, end), end - hold_from, "NaN frames")
    assert first_moving_after(run, end) < end + 1.0
    for value in ("0@", "0.5@", "1@"):
        start, end = run.fault(f"constant-frames:{value}")
        during = run.between(start, end)
        assert len(during) >= 0.9 * (end - start) / TICK_S, (value, len(during))
        for setpoint in during:
            forward, right, down = setpoint.frd
            assert all(math.isfinite(v) for v in setpoint.frd), setpoint
            assert 0.0 <= forward <= FORWARD_SPEED_MPS + 1e-6, setpoint
            assert abs(right) <= MAX_LATERAL_MPS + 1e-6, setpoint
            assert abs(down) <= MAX_VERTICAL_MPS + 1e-6, setpoint
    assert run.session["exit_code"] == 0
    assert run.record["outcome"]["kind"] in ("timeout", "success"), run.record["outcome"]


def slow_model(path: Path, *, iterations: int, bright_iterations: int = 0) -> Path:
    """A model with the shipped model's interface and metadata that loops a 384 x 384 MatMul
    ``iterations`` times per frame (``iterations + bright_iterations`` on a frame whose mean
    exceeds 0.9), then answers a flat depth of 2.5 m, the shipped model's far limit, as it
    reads open space: beyond Z_F and the wide-face depth, background everywhere."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    shipped = onnx.load(str(MODEL))
    rng = np.random.default_rng(0)
    weights = (rng.standard_normal((384, 384)) / math.sqrt(384)).astype(np.float32)
    constants = [
        numpy_helper.from_array(weights, "weights"),
        numpy_helper.from_array(np.array([288, 384], dtype=np.int64), "plane"),
        numpy_helper.from_array(np.array(0.9, dtype=np.float32), "bright_mean"),
        numpy_helper.from_array(np.array(iterations, dtype=np.int64), "iterations"),
        numpy_helper.from_array(np.array(bright_iterations, dtype=np.int64), "bright_extra"),
        numpy_helper.from_array(np.array(0.0, dtype=np.float32), "zero"),
        numpy_helper.from_array(np.array(2.5, dtype=np.float32), "depth_m"),
        numpy_helper.from_array(np.array(-6.0, dtype=np.float32), "log_variance_value"),
    ]
    body = helper.make_graph(
        [
            helper.make_node("MatMul", ["x_in", "weights"], ["product"]),
            helper.make_node("Tanh", ["product"], ["x_out"]),
            helper.make_node("Identity", ["cond_in"], ["cond_out"]),
        ],
        "matmul_step",
        [
            helper.make_tensor_value_info("i", TensorProto.INT64, []),
            helper.make_tensor_value_info("cond_in", TensorProto.BOOL, []),
            helper.make_tensor_value_info("x_in", TensorProto.FLOAT, [288, 384]),
        ],
        [
            helper.make_tensor_value_info("cond_out", TensorProto.BOOL, []),
            helper.make_tensor_value_info("x_out", TensorProto.FLOAT, [288, 384]),
        ],
    )
    nodes = [
        helper.make_node("Reshape", ["image", "plane"], ["x"]),
        helper.make_node("ReduceMean", ["image"], ["mean"], keepdims=0),
        helper.make_node("Greater", ["mean", "bright_mean"], ["bright"]),
        helper.make_node("Cast", ["bright"], ["bright_count"], to=TensorProto.INT64),
        helper.make_node("Mul", ["bright_count", "bright_extra"], ["extra"]),
        helper.make_node("Add", ["iterations", "extra"], ["trips"]),
        # Loop's inputs: the trip count, no condition, then the carried value.
        helper.make_node("Loop", ["trips", "", "x"], ["y"], body=body),
        # The loop's result enters the outputs times zero, so nothing optimises it away.
        helper.make_node("ReduceMean", ["y"], ["y_mean"], keepdims=0),
        helper.make_node("Mul", ["y_mean", "zero"], ["nothing"]),
        helper.make_node("Mul", ["image", "zero"], ["blank"]),
        helper.make_node("Add", ["blank", "nothing"], ["base"]),
        helper.make_node("Add", ["base", "depth_m"], ["depth"]),
        helper.make_node("Add", ["base", "log_variance_value"], ["log_variance"]),
    ]
    graph = helper.make_graph(
        nodes,
        "slow_depth",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 1, 288, 384])],
        [
            helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 1, 288, 384]),
            helper.make_tensor_value_info("log_variance", TensorProto.FLOAT, [1, 1, 288, 384]),
        ],
        initializer=constants,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = shipped.ir_version
    for entry in shipped.metadata_props:
        model.metadata_props.add(key=entry.key, value=entry.value)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    return path


PROBE_ITERATIONS = 100


def iteration_cost_s() -> float:
    """Seconds per loop iteration of :func:`slow_model` in ONNX Runtime on one thread, from the
    fastest of several runs: a lower bound, so a model built from it is at least as slow as asked
    whether the machine is busier while this measures or while the model flies."""
    import tempfile

    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    frame = np.zeros((1, 1, 288, 384), np.float32)
    costs = []
    with tempfile.TemporaryDirectory() as folder:
        for count in (0, PROBE_ITERATIONS):
            path = slow_model(Path(folder) / f"probe{count}.onnx", iterations=count)
            session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
            session.run(None, {"image": frame})
            times = []
            for _ in range(7):
                started = time.perf_counter()
                session.run(None, {"image": frame})
                times.append(time.perf_counter() - started)
            costs.append(min(times))
    return max((costs[1] - costs[0]) / PROBE_ITERATIONS, 1e-5)


@pytest.fixture(scope="module")
def loop_cost_s() -> float:
    return iteration_cost_s()


def test_the_slow_model_keeps_the_interface_and_costs_what_it_is_built_for(
    tmp_path: Path, loop_cost_s: float
) -> None:
    import onnxruntime as ort

    path = slow_model(tmp_path / "slow.onnx", iterations=0, bright_iterations=30)
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    dark = np.full((1, 1, 288, 384), 0.2, np.float32)
    depth, log_variance = session.run(["depth", "log_variance"], {"image": dark})
    assert depth.shape == log_variance.shape == (1, 1, 288, 384)
    assert np.all(depth == 2.5)
    assert np.all(log_variance == -6.0)
    # NaN pixels reach the outputs, as in any network.
    spoiled = dark.copy()
    spoiled[0, 0, 5, 5] = np.nan
    assert np.isnan(session.run(["depth"], {"image": spoiled})[0]).all()
    import onnx

    metadata = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert metadata == {p.key: p.value for p in onnx.load(str(MODEL)).metadata_props}
    assert loop_cost_s > 0


def test_slow_inference_drops_frames_but_setpoints_stay_on_time(
    tmp_path: Path, loop_cost_s: float
) -> None:
    # Twice the frame period at the fastest measured cost; CI once measured the cost on a busy
    # machine and flew on an idle one, and 90 ms built that way ran in 59 ms.
    iterations = max(1, round(0.1 / loop_cost_s))
    model = slow_model(tmp_path / "slow.onnx", iterations=iterations)
    # A re-sent plan is as old as its frame: up to a frame period plus two inferences, more
    # on a loaded machine. This test is about setpoint timing, so the stale-plan limit
    # (the stall test's subject) is set well above that.
    run = fly(
        tmp_path,
        max_time_s=6.0,
        backend="asternet",
        sections={
            # One intra-op thread, as iteration_cost_s measured: with one per core the
            # MatMul splits and the model can run faster than the frame period.
            "perception": {"model": str(model), "require_bank_match": True, "threads": 1},
            "control": {"perception_timeout_s": 0.6},
        },
    )
    stats = run.session["final_stats"]
    inference_ms = stats["latency_ms"]["inference"]["p50"]
    # Slower than the 50 ms frame period, so the capture stage must overwrite frames.
    assert inference_ms > 1.2 * TICK_S * 1e3, f"inference p50 {inference_ms} ms"
    dropped = stats["frames_dropped"] / stats["frames_captured"]
    assert dropped > 0.3, stats
    window = run.between(1.0, 5.5)
    gaps = intervals(window)
    # The control tick goes on at 20 Hz between plans (a fresh plan goes out at once too).
    assert len(window) >= 0.95 * 4.5 / TICK_S, len(window)
    assert p99(gaps) <= TICK_S + SLACK_S / 2, f"p99 setpoint interval {p99(gaps):.3f} s"
    # Most plans are younger than the perception limit when re-sent: the vehicle flies.
    moving = sum(s.moving for s in window) / len(window)
    assert moving > 0.8, f"only {moving:.0%} of setpoints moved"


def test_an_inference_stall_holds_within_200_ms_of_the_last_plan(
    tmp_path: Path, loop_cost_s: float
) -> None:
    # Frames of mean above 0.9 cost this model about 2 s; two of them arrive at t = 3 s.
    model = slow_model(
        tmp_path / "stall.onnx", iterations=0, bright_iterations=round(2.0 / loop_cost_s)
    )
    run = fly(
        tmp_path,
        "constant-frames:1@3+0.08",
        max_time_s=7.0,
        backend="asternet",
        sections={"perception": {"model": str(model), "threads": 1}},
    )
    start, _ = run.fault("constant-frames")
    assert_flying(run.between(1.0, start), start - 1.0, "before the stall")
    # The last plan is the frame published one tick before the bright one.
    last_plan = start - TICK_S
    hold_from = last_plan + PERCEPTION_TIMEOUT_S + TICK_S + SLACK_S
    # The stall ends when the bright frame's inference returns; its plan is stale by then,
    # and the next frame's plan flies.
    back = first_moving_after(run, hold_from)
    assert back - start > 1.0, f"the stall lasted only {back - start:.2f} s"
    assert_holding(run.between(hold_from, back), back - hold_from, "inference stalled")
    assert back - start < 5.0, f"flying again only {back - start:.2f} s after"


def test_mavlink_loss_of_10_and_50_percent_keeps_setpoints_coming(tmp_path: Path) -> None:
    # ArduPilot's own heartbeat timeout, 3 s: at 50 % loss, two lost heartbeats in a row
    # (a 1 s gap) are common and must not count as a lost autopilot.
    run = fly(
        tmp_path,
        "mavlink-loss:0.1@1+3",
        "mavlink-loss:0.5@4.5+3",
        max_time_s=8.0,
        sections={"mavlink": {"heartbeat_timeout_s": 3.0}},
    )
    for spec, fraction in (("mavlink-loss:0.1", 0.1), ("mavlink-loss:0.5", 0.5)):
        start, end = run.fault(spec)
        arrived = run.between(start, end, fate=None)
        accepted = [s for s in arrived if s.fate == "accepted"]
        lost = len(arrived) - len(accepted)
        # Binomial loss: within 4 sd of the injected fraction.
        sd = math.sqrt(len(arrived) * fraction * (1 - fraction))
        assert abs(lost - fraction * len(arrived)) < 4 * sd + 1, (spec, lost, len(arrived))
        # The runtime never lost the autopilot: it kept sending at the tick rate or faster.
        assert len(arrived) >= 0.9 * (end - start) / TICK_S, (spec, len(arrived))
        assert max(intervals(arrived)) < 0.25, (spec, max(intervals(arrived)))
        # No hold storm: the setpoints that got through were the planner's (loss never
        # reaches perception, so only the machine's stray holds may appear).
        holds = [s for s in accepted if s.hold]
        assert len(holds) <= STRAY_HOLDS * len(accepted), (spec, len(holds), len(accepted))
        # What the autopilot flew stayed fresh: the longest run of losses is short.
        longest = max(intervals(accepted))
        assert longest < 0.5, f"{spec}: {longest:.3f} s without a setpoint"
    assert run.log["heartbeats_lost"] > 0
    assert run.session["exit_code"] == 0


def test_autopilot_reboot_stops_setpoints_and_they_resume_with_its_heartbeat(
    tmp_path: Path,
) -> None:
    run = fly(tmp_path, "autopilot-reboot@2+3", max_time_s=7.0)
    start, end = run.fault("autopilot-reboot")
    assert_flying(run.between(0.5, start), start - 0.5, "before the reboot")
    # Until the runtime's heartbeat timeout runs out it still sends; the rebooting autopilot
    # ignores them.
    ignored = run.between(start, end, fate="ignored")
    assert ignored, "no setpoint reached the rebooting autopilot"
    assert not run.between(start, end), "a rebooting autopilot accepted setpoints"
    # The last heartbeat was at most one heartbeat period (0.5 s) before the reboot began.
    silent_from = start + HEARTBEAT_TIMEOUT_S + SLACK_S
    late = run.between(silent_from, end, fate=None)
    assert not late, f"{len(late)} setpoints sent with the autopilot lost, first {late[0]}"
    assert ignored[-1].wall_s < silent_from
    # The first heartbeat after the reboot brings the setpoints back.
    back = run.between(end, end + 2.0)
    assert back, "no setpoints after the autopilot came back"
    assert back[0].wall_s < end + 0.5 + SLACK_S, f"back {back[0].wall_s - end:.2f} s after"
    assert_flying(run.between(back[0].wall_s + 0.3, end + 1.5), 1.0, "after the reboot")


def test_zenoh_peer_gone_and_flooding_leave_the_setpoint_timing_alone(tmp_path: Path) -> None:
    run = fly(tmp_path, "zenoh-peer-gone@2+2", "zenoh-flood:1000@5+2", max_time_s=8.0)
    baseline = intervals(run.between(0.5, 2.0))
    assert run.log["telemetry_peer_samples"] > 0, "the peer never got telemetry"
    assert run.log["flood_messages"] > 0.5 * 1000 * 2, run.log["flood_messages"]
    for spec, what in (("zenoh-peer-gone", "peer"), ("zenoh-flood", "flood")):
        start, end = run.fault(spec)
        # The peer's window includes its vanishing; the flood's, every garbage message.
        window = run.between(start, end + 0.5)
        assert_flying(window, end + 0.5 - start, what)
        gaps = intervals(window)
        bound = max(TICK_S + SLACK_S / 2, p99(baseline) + SLACK_S / 2)
        assert p99(gaps) <= bound, f"{what}: p99 interval {p99(gaps):.3f} s > {bound:.3f}"
    assert run.session["exit_code"] == 0


def test_sigterm_mid_flight_sends_zero_velocity_and_exits_cleanly(tmp_path: Path) -> None:
    run = fly(tmp_path, "sigterm@3", max_time_s=5.0)
    exit_ = run.log["runtime_exit"]
    assert exit_["exit_code"] == 0, exit_
    assert exit_["killed_by_signal"] is None
    signalled, exited = exit_["signalled_wall_s"], exit_["exited_wall_s"]
    assert exited - signalled < 2.0, f"took {exited - signalled:.2f} s to exit"
    assert_flying(run.between(1.0, signalled), signalled - 1.0, "before SIGTERM")
    after = run.between(signalled, exited + 1.0)
    assert after, "nothing after SIGTERM"
    assert after[-1].hold, f"the last setpoint was {after[-1]}"
    assert not run.between(exited + SLACK_S, 100.0), "setpoints after the exit"
    assert exit_["final_stats"]["frames_inferred"] > 0
    # The session's runtime is the one restarted only for later flights: none here.
    assert run.session["runtime_starts"] == 1


def test_bad_fault_specifications_are_refused_by_name(tmp_path: Path) -> None:
    scene = str(open_hall(tmp_path / "hall.json"))
    sim = str(binary("asternav-sim"))
    command = [sim, "flight", "--sitl", "--scene", scene, "--fault", "mavlink-loss:1.5@2"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=30)
    assert done.returncode == 2
    assert "mavlink-loss:1.5@2" in done.stderr
    assert "outside 0-1" in done.stderr
    command = [sim, "flight", "--scene", scene, "--fault", "sigterm@1"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=30)
    assert done.returncode == 1
    assert "--fault needs --sitl" in done.stderr
