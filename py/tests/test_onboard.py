"""The ``asternav-onboard`` binary against real peers on loopback: a pymavlink autopilot
(:class:`asternav.autopilot.FakeAutopilot`), Zenoh subscribers and publishers, and bad input.

The binary is found through ``ASTERNAV_ONBOARD`` (the Makefile sets it) or in the cargo
target folder; ``make test`` builds it first.
"""

from __future__ import annotations

import json
import math
import os
import queue
import signal
import socket
import subprocess
import sys
import time
import tomllib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from asternav import configfile, data, optics
from asternav.autopilot import FakeAutopilot, Setpoint
from asternav.telemetry import decode_depth, decode_json, encode_frame

REPO = Path(__file__).resolve().parents[2]
MODEL = REPO / "models" / "asternet-lite.onnx"
BODY_OFFSET_NED = 9
VELOCITY_AND_YAW_RATE = 1479
MAX_YAW_RATE_RADPS = 1.0
FORWARD_SPEED_MPS = 0.5
MAX_LATERAL_MPS = 1.0
MAX_VERTICAL_MPS = 0.5
PERCEPTION_TIMEOUT_S = 0.2
HEARTBEAT_TIMEOUT_S = 1.0
START_TIMEOUT_S = 60.0


def onboard_binary() -> Path:
    candidates = []
    if os.environ.get("ASTERNAV_ONBOARD"):
        candidates.append(Path(os.environ["ASTERNAV_ONBOARD"]))
    target = Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    candidates += [target / "debug" / "asternav-onboard", target / "release" / "asternav-onboard"]
    for path in candidates:
        if path.is_file():
            return path
    pytest.fail(
        "asternav-onboard is not built (looked at "
        + ", ".join(str(p) for p in candidates)
        + "); run `make onboard` or set ASTERNAV_ONBOARD"
    )


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def write_config(path: Path, sections: dict[str, dict[str, Any]]) -> Path:
    plain = {
        name: {key: str(v) if isinstance(v, Path) else v for key, v in keys.items()}
        for name, keys in sections.items()
    }
    path.write_text(configfile.to_toml(plain))
    return path


def runtime_env() -> dict[str, str]:
    env = dict(os.environ)
    # The runtime finds the onnxruntime wheel of the active environment by itself.
    env.pop("ORT_DYLIB_PATH", None)
    env["VIRTUAL_ENV"] = sys.prefix
    env["ASTERNAV_LOG"] = "info,zenoh=error"
    return env


@dataclass
class Loop:
    """A running ``asternav-onboard`` and the loopback ports it talks on."""

    process: subprocess.Popen[str]
    zenoh_endpoint: str
    prefix: str

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 15.0) -> tuple[int, str]:
        if self.process.poll() is None:
            self.process.send_signal(sig)
        try:
            _, stderr = self.process.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            _, stderr = self.process.communicate()
            pytest.fail(f"asternav-onboard ignored signal {sig} for {timeout_s} s:\n{stderr}")
        return self.process.returncode, stderr


@pytest.fixture
def start_loop(tmp_path: Path) -> Iterator[Callable[..., Loop]]:
    started: list[Loop] = []

    def start(
        *, mavlink_port: int, camera: str = "synthetic", model: Path = MODEL, **sections: Any
    ) -> Loop:
        zenoh_port = free_port()
        prefix = f"test{zenoh_port}"
        config: dict[str, dict[str, Any]] = {
            "camera": {"source": camera, "rate_hz": 20.0},
            "perception": {"model": model, "threads": 1},
            "control": {"perception_timeout_s": PERCEPTION_TIMEOUT_S},
            "mavlink": {
                "url": f"udpout:127.0.0.1:{mavlink_port}",
                "heartbeat_timeout_s": HEARTBEAT_TIMEOUT_S,
            },
            "telemetry": {
                "prefix": prefix,
                "listen": [f"tcp/127.0.0.1:{zenoh_port}"],
                "depth_rate_hz": 5.0,
                "stats_rate_hz": 2.0,
            },
        }
        for section, keys in sections.items():
            config.setdefault(section, {}).update(keys)
        path = write_config(tmp_path / f"onboard-{zenoh_port}.toml", config)
        process = subprocess.Popen(
            [str(onboard_binary()), "-c", str(path)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env=runtime_env(),
        )
        loop = Loop(process, f"tcp/127.0.0.1:{zenoh_port}", prefix)
        started.append(loop)
        return loop

    yield start
    for loop in started:
        if loop.process.poll() is None:
            loop.process.kill()
            loop.process.communicate()


@dataclass
class Subscriber:
    """A Zenoh session subscribed to every telemetry key of one prefix."""

    session: Any
    messages: queue.Queue[tuple[str, bytes, float]] = field(default_factory=queue.Queue)
    handles: list[Any] = field(default_factory=list)

    def drain(self) -> None:
        """Forgets every message received so far."""
        while True:
            try:
                self.messages.get_nowait()
            except queue.Empty:
                return

    def latest(self, topic: str, timeout_s: float, predicate: Callable[[Any], bool]) -> Any:
        """Waits for a decoded message on ``topic`` that satisfies ``predicate``."""
        deadline = time.monotonic() + timeout_s
        seen = None
        while time.monotonic() < deadline:
            try:
                key, payload, _ = self.messages.get(timeout=0.05)
            except queue.Empty:
                continue
            if not key.endswith("/" + topic):
                continue
            seen = decode_depth(payload) if topic == "depth" else decode_json(payload, topic)
            if predicate(seen):
                return seen
        pytest.fail(f"no {topic} message matched within {timeout_s} s; last was {seen}")


@pytest.fixture
def subscribe() -> Iterator[Callable[[Loop], Subscriber]]:
    import zenoh

    sessions: list[Any] = []

    def open_for(loop: Loop) -> Subscriber:
        config = zenoh.Config()
        for key, value in {
            "mode": "peer",
            "connect/endpoints": [loop.zenoh_endpoint],
            "listen/endpoints": [],
            "scouting/multicast/enabled": False,
            "scouting/gossip/enabled": False,
        }.items():
            config.insert_json5(key, json.dumps(value))
        session = zenoh.open(config)
        sessions.append(session)
        subscriber = Subscriber(session)

        def on_sample(sample: Any) -> None:
            subscriber.messages.put(
                (str(sample.key_expr), bytes(sample.payload.to_bytes()), time.monotonic())
            )

        subscriber.handles.append(session.declare_subscriber(f"{loop.prefix}/**", on_sample))
        return subscriber

    yield open_for
    for session in sessions:
        session.close()


def wait_setpoints(
    autopilot: FakeAutopilot,
    *,
    after: float,
    count: int,
    timeout_s: float,
    where: Callable[[Setpoint], bool] = lambda _: True,
) -> list[Setpoint]:
    def matching() -> list[Setpoint]:
        return [s for s in autopilot.setpoints(since=after) if where(s)]

    if not autopilot.wait_for(lambda: len(matching()) >= count, timeout_s):
        pytest.fail(
            f"fewer than {count} matching setpoints within {timeout_s} s "
            f"(got {len(matching())}, {len(autopilot.setpoints(since=after))} in all)"
        )
    return matching()


def is_hold(setpoint: Setpoint) -> bool:
    return setpoint.vx_mps == 0.0 and setpoint.vy_mps == 0.0 and setpoint.vz_mps == 0.0


def moving(setpoint: Setpoint) -> bool:
    return setpoint.vx_mps > 0.0


def no_setpoints_between(autopilot: FakeAutopilot, start: float, seconds: float) -> None:
    time.sleep(seconds)
    late = autopilot.setpoints(since=start)
    assert late == [], f"{len(late)} setpoints arrived after they should have stopped"


def test_setpoints_follow_guided_and_armed_and_stop_when_the_autopilot_goes_quiet(
    start_loop: Callable[..., Loop], subscribe: Callable[[Loop], Subscriber]
) -> None:
    port = free_port(socket.SOCK_DGRAM)
    with FakeAutopilot(f"udpin:127.0.0.1:{port}", heartbeat_period_s=0.2) as autopilot:
        loop = start_loop(mavlink_port=port)
        telemetry = subscribe(loop)
        first = wait_setpoints(
            autopilot, after=0.0, count=1, timeout_s=START_TIMEOUT_S, where=moving
        )[0]

        # Frame, mask, limits and rate over two seconds of flight.
        window_start = time.monotonic()
        time.sleep(2.0)
        window = autopilot.setpoints(since=window_start)
        assert len(window) >= 20, f"{len(window)} setpoints in 2 s is under 10 Hz"
        for setpoint in window:
            assert (setpoint.frame, setpoint.type_mask) == (BODY_OFFSET_NED, VELOCITY_AND_YAW_RATE)
            velocity = (setpoint.vx_mps, setpoint.vy_mps, setpoint.vz_mps)
            assert all(math.isfinite(v) for v in velocity)
            assert 0.0 <= setpoint.vx_mps <= FORWARD_SPEED_MPS + 1e-6
            assert abs(setpoint.vy_mps) <= MAX_LATERAL_MPS + 1e-6
            assert abs(setpoint.vz_mps) <= MAX_VERTICAL_MPS + 1e-6
            assert abs(setpoint.yaw_rate_radps) <= MAX_YAW_RATE_RADPS + 1e-6
        assert first.time_s < window_start
        heartbeats = autopilot.companion_heartbeats()
        assert heartbeats
        assert heartbeats[-1].component == 191

        for leave, back in (
            (lambda: autopilot.set_mode("LOITER"), lambda: autopilot.set_mode("GUIDED")),
            (lambda: autopilot.set_armed(False), lambda: autopilot.set_armed(True)),
        ):
            leave()
            time.sleep(0.5)  # the mode reaches the runtime with the next heartbeat
            no_setpoints_between(autopilot, time.monotonic(), 1.0)
            back()
            wait_setpoints(autopilot, after=time.monotonic(), count=5, timeout_s=5.0)

        telemetry.latest("state", 5.0, lambda s: s["autopilot_link"] == "alive" and s["armed"])
        autopilot.pause_heartbeat()
        time.sleep(HEARTBEAT_TIMEOUT_S + 0.5)
        state = telemetry.latest("state", 5.0, lambda s: s["autopilot_link"] == "lost")
        assert state["sending_setpoints"] is False
        no_setpoints_between(autopilot, time.monotonic(), 1.0)
        autopilot.resume_heartbeat()
        wait_setpoints(autopilot, after=time.monotonic(), count=5, timeout_s=5.0)

        # SIGTERM mid-flight: zero velocity goes out before a clean exit.
        signalled = time.monotonic()
        code, stderr = loop.stop(signal.SIGTERM)
        assert code == 0, stderr
        after = autopilot.setpoints(since=signalled)
        assert after, "no setpoint after SIGTERM"
        assert is_hold(after[-1]), f"last setpoints after SIGTERM: {after[-3:]}"
        assert "panicked" not in stderr


def test_telemetry_topics_decode_and_obstacle_distance_goes_out(
    start_loop: Callable[..., Loop], subscribe: Callable[[Loop], Subscriber]
) -> None:
    port = free_port(socket.SOCK_DGRAM)
    with FakeAutopilot(f"udpin:127.0.0.1:{port}", heartbeat_period_s=0.2) as autopilot:
        loop = start_loop(mavlink_port=port, mavlink={"send_obstacle_distance": True})
        telemetry = subscribe(loop)
        stats = telemetry.latest("stats", START_TIMEOUT_S, lambda s: s["frames_inferred"] >= 10)
        assert stats["rates_hz"]["capture"] > 10.0
        latency = stats["latency_ms"]
        assert latency["frame_to_setpoint"]["p99"] >= latency["inference"]["p50"]
        state = telemetry.latest("state", 5.0, lambda s: s["sending_setpoints"])
        assert (state["mode"], state["armed"], state["failsafe"]) == ("GUIDED", True, None)
        command = telemetry.latest("cmd", 5.0, lambda c: c["sent"])
        assert command["hold"] is False
        assert command["sequence"] > 0
        assert 0.0 <= command["forward_mps"] <= FORWARD_SPEED_MPS + 1e-6
        depth = telemetry.latest("depth", 5.0, lambda d: d.sequence > 0)
        # 384x288 inference, published at a quarter of the resolution.
        assert (depth.depth_m.shape, depth.downsample) == ((72, 96), 4)
        valid = depth.depth_m[depth.depth_m > 0]
        assert valid.size > 0
        assert valid.min() >= 0.4
        assert valid.max() <= 2.75
        assert (depth.sigma_m[depth.depth_m > 0] > 0).all()
        obstacles = autopilot.obstacle_distances()
        assert obstacles, "no OBSTACLE_DISTANCE with send_obstacle_distance = true"
        sectors = obstacles[-1].distances_cm
        assert len(sectors) == 72
        # Every sector is an obstacle within the depth range, beyond max (max + 1), or unknown.
        assert all(40 <= d <= 1001 or d == 65535 for d in sectors), sectors
        code, stderr = loop.stop()
        assert code == 0, stderr


def test_the_dog_backend_flies_on_the_same_frames(
    start_loop: Callable[..., Loop], subscribe: Callable[[Loop], Subscriber]
) -> None:
    port = free_port(socket.SOCK_DGRAM)
    with FakeAutopilot(f"udpin:127.0.0.1:{port}", heartbeat_period_s=0.2) as autopilot:
        loop = start_loop(mavlink_port=port, perception={"backend": "dog"})
        telemetry = subscribe(loop)
        setpoints = wait_setpoints(autopilot, after=0.0, count=20, timeout_s=START_TIMEOUT_S)
        for setpoint in setpoints:
            assert (setpoint.frame, setpoint.type_mask) == (BODY_OFFSET_NED, VELOCITY_AND_YAW_RATE)
            assert 0.0 <= setpoint.vx_mps <= FORWARD_SPEED_MPS + 1e-6
            assert abs(setpoint.vy_mps) <= MAX_LATERAL_MPS + 1e-6
        depth = telemetry.latest("depth", 10.0, lambda d: d.sequence > 0)
        # The DoG paints two depths: Z_F (the config's default) on the foreground, the bank's
        # far plane elsewhere.
        planner = tomllib.loads((REPO / "config" / "onboard.toml").read_text())["planner"]
        z_f_mm = round(1000 * planner["foreground_depth_m"])
        assert set(np.unique(depth.depth_mm)) <= {0, z_f_mm, 2500}
        code, stderr = loop.stop()
        assert code == 0, stderr


@pytest.fixture(scope="module")
def default_frames() -> np.ndarray:
    """Generator frames of the default coded bank (the shipped model's), 384x288."""
    bank = optics.simulate_bank("coded")
    return data.generate_batch(bank, seed=7, start=0, count=8)["image"][:, 0]


def publish_frames(session: Any, key: str, frames: np.ndarray, seconds: float) -> None:
    publisher = session.declare_publisher(key)
    end = time.monotonic() + seconds
    sequence = 0
    while time.monotonic() < end:
        frame = frames[sequence % len(frames)]
        publisher.put(encode_frame(frame, sequence=sequence + 1, capture_time_unix_ns=0))
        sequence += 1
        time.sleep(0.05)
    publisher.undeclare()


def test_fail_safes_hold_on_a_stalled_camera_and_on_nan_frames(
    start_loop: Callable[..., Loop],
    subscribe: Callable[[Loop], Subscriber],
    default_frames: np.ndarray,
) -> None:
    port = free_port(socket.SOCK_DGRAM)
    with FakeAutopilot(f"udpin:127.0.0.1:{port}", heartbeat_period_s=0.2) as autopilot:
        loop = start_loop(mavlink_port=port, camera="zenoh:sim/camera")
        telemetry = subscribe(loop)
        telemetry.latest("state", START_TIMEOUT_S, lambda s: s["autopilot_link"] == "alive")
        publish_frames(telemetry.session, "sim/camera", default_frames, 3.0)
        stalled_at = time.monotonic()
        telemetry.drain()
        moving_before = [s for s in autopilot.setpoints(since=stalled_at - 2.0) if moving(s)]
        assert moving_before, "the loop never flew on the published frames"
        # The stall: every setpoint after the perception limit (plus one tick and the
        # loopback's slack) is zero velocity, and holds keep coming at the tick rate.
        time.sleep(1.0)
        limit = stalled_at + PERCEPTION_TIMEOUT_S + 0.05 + 0.1
        late = autopilot.setpoints(since=limit)
        assert len(late) >= 10, f"only {len(late)} setpoints while stalled"
        assert all(is_hold(s) for s in late), [s for s in late if not is_hold(s)][:3]
        state = telemetry.latest("state", 3.0, lambda s: s["failsafe"] is not None)
        assert state["failsafe"] in ("perception_stalled", "camera_stalled")

        nan_frames = default_frames.copy()
        nan_frames[:, 100:110, 200:210] = np.nan
        telemetry.drain()
        started = time.monotonic()
        publish_frames(telemetry.session, "sim/camera", nan_frames, 1.5)
        during = autopilot.setpoints(since=started + 0.1)
        assert during
        assert all(is_hold(s) for s in during)
        # Published while the NaN frames flowed (queued in order, read after).
        telemetry.latest("state", 3.0, lambda s: s["failsafe"] == "invalid_frame")

        publish_frames(telemetry.session, "sim/camera", default_frames, 1.5)
        assert [s for s in autopilot.setpoints(since=time.monotonic() - 1.0) if moving(s)]
        code, stderr = loop.stop()
        assert code == 0, stderr
        assert "panicked" not in stderr


def nan_depth_model(path: Path) -> Path:
    """An ONNX model with the shipped model's interface and metadata whose depth is NaN."""
    import onnx
    from onnx import TensorProto, helper

    shipped = onnx.load(str(MODEL))
    nan = helper.make_tensor("nan", TensorProto.FLOAT, [], [math.nan])
    zero = helper.make_tensor("zero", TensorProto.FLOAT, [], [0.0])
    graph = helper.make_graph(
        [
            helper.make_node("Mul", ["image", "nan"], ["depth"]),
            helper.make_node("Mul", ["image", "zero"], ["log_variance"]),
        ],
        "nan_depth",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 1, 288, 384])],
        [
            helper.make_tensor_value_info("depth", TensorProto.FLOAT, [1, 1, 288, 384]),
            helper.make_tensor_value_info("log_variance", TensorProto.FLOAT, [1, 1, 288, 384]),
        ],
        initializer=[nan, zero],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = shipped.ir_version
    for entry in shipped.metadata_props:
        model.metadata_props.add(key=entry.key, value=entry.value)
    onnx.save(model, str(path))
    return path


def test_nan_depth_holds_without_a_panic(
    start_loop: Callable[..., Loop], subscribe: Callable[[Loop], Subscriber], tmp_path: Path
) -> None:
    port = free_port(socket.SOCK_DGRAM)
    with FakeAutopilot(f"udpin:127.0.0.1:{port}", heartbeat_period_s=0.2) as autopilot:
        loop = start_loop(mavlink_port=port, model=nan_depth_model(tmp_path / "nan.onnx"))
        telemetry = subscribe(loop)
        state = telemetry.latest(
            "state", START_TIMEOUT_S, lambda s: s["failsafe"] == "invalid_depth"
        )
        assert state["camera"] == "ok"
        holds = wait_setpoints(autopilot, after=time.monotonic(), count=10, timeout_s=5.0)
        assert all(is_hold(s) for s in holds)
        depth = telemetry.latest("depth", 5.0, lambda d: d.failsafe)
        assert (depth.depth_m == 0).all(), "NaN depth is published as no return"
        code, stderr = loop.stop()
        assert code == 0, stderr
        assert "panicked" not in stderr


def mismatched_model(path: Path) -> Path:
    import onnx

    model = onnx.load(str(MODEL))
    for entry in model.metadata_props:
        if entry.key == "aperture":
            entry.value = "open"
    onnx.save(model, str(path))
    return path


@pytest.mark.parametrize(
    ("case", "expected"),
    [
        ("malformed_config", "rate_hx"),
        ("out_of_range", "control.rate_hz"),
        ("missing_model", "no such file"),
        ("mismatched_model", "trained for the open aperture"),
        ("missing_runtime", "/nonexistent/libonnxruntime.so"),
        ("unreadable_camera", "cannot open camera replay:"),
        ("bad_mavlink_url", "tcp:127.0.0.1:5760"),
        ("missing_config", "missing.toml"),
    ],
)
def test_bad_input_gets_one_clear_line_and_a_failure_exit(
    tmp_path: Path, case: str, expected: str
) -> None:
    sections: dict[str, dict[str, Any]] = {
        "perception": {"model": MODEL},
        "telemetry": {"enabled": False},
        "mavlink": {"url": f"udpout:127.0.0.1:{free_port(socket.SOCK_DGRAM)}"},
    }
    extra: list[str] = []
    if case == "malformed_config":
        sections["control"] = {"rate_hx": 20}
    elif case == "out_of_range":
        sections["control"] = {"rate_hz": 5.0}
    elif case == "missing_model":
        sections["perception"]["model"] = tmp_path / "absent.onnx"
    elif case == "mismatched_model":
        sections["perception"]["model"] = mismatched_model(tmp_path / "open.onnx")
    elif case == "missing_runtime":
        sections["perception"]["onnxruntime_library"] = "/nonexistent/libonnxruntime.so"
    elif case == "unreadable_camera":
        extra = ["--camera", f"replay:{tmp_path / 'no-frames-here'}"]
    elif case == "bad_mavlink_url":
        sections["mavlink"]["url"] = "tcp:127.0.0.1:5760"
    config = write_config(tmp_path / "onboard.toml", sections)
    if case == "missing_config":
        config = tmp_path / "missing.toml"
    result = subprocess.run(
        [str(onboard_binary()), "-c", str(config), "--check", *extra],
        capture_output=True,
        text=True,
        env=runtime_env(),
        timeout=120,
    )
    assert result.returncode == 1, (result.returncode, result.stderr)
    assert "panicked" not in result.stderr
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("asternav-onboard: error:"), result.stderr
    assert expected in last, result.stderr


def test_check_accepts_the_default_config() -> None:
    result = subprocess.run(
        [str(onboard_binary()), "-c", str(REPO / "config" / "onboard.toml"), "--check"],
        capture_output=True,
        text=True,
        env=runtime_env(),
        timeout=120,
    )
    assert result.returncode == 0, result.stderr


def test_systemd_notify_readiness_watchdog_and_stopping(tmp_path: Path) -> None:
    """The sd_notify protocol as systemd runs it: a datagram socket in NOTIFY_SOCKET."""
    path = tmp_path / "notify.sock"
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as listener:
        listener.bind(str(path))
        listener.settimeout(0.5)
        env = runtime_env()
        env["NOTIFY_SOCKET"] = str(path)
        env["WATCHDOG_USEC"] = "400000"
        config = write_config(
            tmp_path / "notify.toml",
            {
                "perception": {"model": MODEL, "threads": 1},
                "telemetry": {"enabled": False},
                "mavlink": {"url": f"udpout:127.0.0.1:{free_port(socket.SOCK_DGRAM)}"},
            },
        )
        process = subprocess.Popen(
            [str(onboard_binary()), "-c", str(config)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
        messages: list[str] = []
        try:
            deadline = time.monotonic() + START_TIMEOUT_S
            while messages.count("WATCHDOG=1") < 3 and time.monotonic() < deadline:
                try:
                    messages.append(listener.recv(256).decode())
                except TimeoutError:
                    continue
            process.send_signal(signal.SIGINT)
            _, stderr = process.communicate(timeout=15)
            while True:
                try:
                    messages.append(listener.recv(256).decode())
                except TimeoutError:
                    break
        finally:
            if process.poll() is None:
                process.kill()
                process.communicate()
    assert process.returncode == 0, stderr
    assert messages[0] == "READY=1", messages
    assert messages.count("WATCHDOG=1") >= 3, messages
    assert messages[-1] == "STOPPING=1", messages
