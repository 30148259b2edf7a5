"""asternav.telemetry: the depth layout against hand-packed bytes, the JSON checks, and the
``asternav telemetry`` command against a real Zenoh publisher."""

from __future__ import annotations

import json
import math
import queue
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from asternav import telemetry
from asternav.telemetry import TelemetryError, decode_depth, decode_json, encode_depth

SEQUENCE = 2**40 + 5
CAPTURE_NS = 1_700_000_000_123_456_789
DEPTH_MM = np.array([[0, 500, 1234], [2750, 65535, 1]], dtype=np.uint16)
SIGMA_MM = np.array([[65535, 10, 0], [300, 7, 65535]], dtype=np.uint16)


def hand_packed(
    *,
    magic: bytes = b"ANDP",
    version: int = 1,
    header_len: int = 32,
    width: int = 3,
    height: int = 2,
    downsample: int = 4,
    flags: int = 1,
    body: bytes | None = None,
) -> bytes:
    header = struct.pack(
        "<4sHHHHHHQQ",
        magic,
        version,
        header_len,
        width,
        height,
        downsample,
        flags,
        SEQUENCE,
        CAPTURE_NS,
    )
    assert len(header) == 32
    if body is None:
        body = b"".join(struct.pack("<H", int(v)) for v in [*DEPTH_MM.flat, *SIGMA_MM.flat])
    return header + body


STATS: dict[str, Any] = {
    "uptime_s": 12.5,
    "frames_captured": 250,
    "frames_inferred": 248,
    "frames_dropped": 2,
    "control_ticks": 625,
    "missed_ticks": 0,
    "rates_hz": {"capture": 20.0, "inference": 19.8, "control": 50},
    "latency_ms": {
        name: {"p50": 1.5, "p99": 4.25}
        for name in ("frame_wait", "inference", "planner", "frame_to_setpoint", "loop_overhead")
    },
}
STATE: dict[str, Any] = {
    "mode": "GUIDED",
    "armed": True,
    "autopilot_link": "alive",
    "failsafe": None,
    "camera": "ok",
    "sending_setpoints": True,
    "uptime_s": 12.5,
}
CMD: dict[str, Any] = {
    "sequence": 41,
    "capture_time_unix_ns": CAPTURE_NS,
    "forward_mps": 1.0,
    "right_mps": -0.25,
    "down_mps": 0,
    "yaw_rate_radps": 0.125,
    "hold": False,
    "sent": True,
}


def test_decode_hand_packed_frame() -> None:
    frame = decode_depth(hand_packed())
    assert frame.sequence == SEQUENCE
    assert frame.capture_time_unix_ns == CAPTURE_NS
    assert frame.downsample == 4
    assert frame.failsafe is True
    assert frame.depth_m.dtype == np.float32
    assert frame.depth_m.shape == (2, 3)
    assert frame.depth_m[0].tolist() == pytest.approx([0.0, 0.5, 1.234])
    assert frame.depth_m[1].tolist() == pytest.approx([2.75, 65.535, 0.001])
    assert frame.sigma_m[0].tolist() == pytest.approx([65.535, 0.01, 0.0])
    np.testing.assert_array_equal(frame.depth_mm, DEPTH_MM)
    assert decode_depth(hand_packed(flags=0)).failsafe is False


def test_encode_gives_the_hand_packed_bytes() -> None:
    payload = encode_depth(
        DEPTH_MM / 1000.0,
        SIGMA_MM / 1000.0,
        sequence=SEQUENCE,
        capture_time_unix_ns=CAPTURE_NS,
        downsample=4,
        failsafe=True,
    )
    assert payload == hand_packed()
    assert len(payload) == 32 + 4 * 3 * 2


def test_encode_marks_no_return_and_saturates_sigma() -> None:
    depth = [[math.nan, math.inf, 0.0, 1.0004]]
    sigma = [[0.0, 70.0, math.inf, 0.0015]]
    frame = decode_depth(encode_depth(depth, sigma, sequence=0, capture_time_unix_ns=0))
    np.testing.assert_array_equal(frame.depth_mm, [[0, 0, 0, 1000]])
    assert frame.sigma_m[0].tolist() == pytest.approx([0.0, 65.535, 65.535, 0.002])
    assert frame.downsample == 1
    assert frame.failsafe is False


def test_float_metres_survive_the_round_trip_to_millimetres() -> None:
    rng = np.random.default_rng(0)
    depth_mm = rng.integers(0, 65536, size=(17, 23), dtype=np.uint16)
    payload = encode_depth(
        depth_mm / 1000.0, np.zeros((17, 23)), sequence=9, capture_time_unix_ns=1
    )
    np.testing.assert_array_equal(decode_depth(payload).depth_mm, depth_mm)


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (b"ANDP\x01\x00", "6 bytes, shorter than the 32-byte header"),
        (hand_packed(magic=b"ANDQ"), "bad magic b'ANDQ'"),
        (hand_packed(version=2), "unsupported version 2"),
        (hand_packed(header_len=40), "header_len is 40, expected 32"),
        (hand_packed(width=0, body=b""), "empty frame (0x2)"),
        (hand_packed(downsample=0), "downsample is 0"),
        (hand_packed(flags=0b110), "unknown flag bits 0x0006"),
        (hand_packed()[:-1], "payload is 55 bytes; a 3x2 frame needs 56"),
        (hand_packed() + b"\x00\x00", "payload is 58 bytes; a 3x2 frame needs 56"),
        (hand_packed(width=4), "a 4x2 frame needs 64"),
    ],
)
def test_decode_rejects(payload: bytes, message: str) -> None:
    with pytest.raises(TelemetryError, match=r"^depth: ") as err:
        decode_depth(payload)
    assert message in str(err.value)


@pytest.mark.parametrize(
    ("depth", "sigma", "options", "message"),
    [
        (np.ones((2, 3)), np.ones((3, 2)), {}, "one shape, got (2, 3) and (3, 2)"),
        (np.ones(4), np.ones(4), {}, "2-D arrays"),
        (np.zeros((0, 3)), np.zeros((0, 3)), {}, "frame size 3x0"),
        (-np.ones((1, 1)), np.ones((1, 1)), {}, "depth_m has negative values"),
        (np.full((1, 1), 65.6), np.ones((1, 1)), {}, "depth_m exceeds 65.535 m"),
        (np.ones((1, 1)), np.full((1, 1), math.nan), {}, "sigma_m has NaN or negative"),
        (np.ones((1, 1)), -np.ones((1, 1)), {}, "sigma_m has NaN or negative"),
        (
            np.ones((1, 1)),
            np.ones((1, 1)),
            {"downsample": 0},
            "downsample must be an integer in 1..65535",
        ),
        (np.ones((1, 1)), np.ones((1, 1)), {"sequence": -1}, "sequence must be an integer in 0.."),
        (np.ones((1, 1)), np.ones((1, 1)), {"sequence": 2**64}, "sequence must be an integer"),
        (np.ones((1, 1)), np.ones((1, 1)), {"sequence": 1.5}, "sequence must be an integer"),
    ],
)
def test_encode_rejects(
    depth: np.ndarray, sigma: np.ndarray, options: dict[str, int], message: str
) -> None:
    kwargs: dict[str, Any] = {"sequence": 0, "capture_time_unix_ns": 0, **options}
    with pytest.raises(TelemetryError) as err:
        encode_depth(depth, sigma, **kwargs)
    assert message in str(err.value)


@pytest.mark.parametrize(
    ("topic", "message"), [("stats", STATS), ("asternav/state", STATE), ("cmd", CMD)]
)
def test_decode_json_accepts_the_documented_messages(topic: str, message: dict[str, Any]) -> None:
    extended = {**message, "added_later": [1, 2]}
    assert decode_json(json.dumps(extended).encode(), topic) == extended


def _without(message: dict[str, Any], *path: str) -> dict[str, Any]:
    copy = json.loads(json.dumps(message))
    inner = copy
    for key in path[:-1]:
        inner = inner[key]
    del inner[path[-1]]
    return copy


@pytest.mark.parametrize(
    ("topic", "payload", "message"),
    [
        ("stats", b"{", "stats: payload is not JSON"),
        ("stats", b"\xff\xfe\x00", "stats: payload is not JSON"),
        ("state", b"[1, 2]", "state: must be a JSON object, got [1, 2]"),
        ("state", _without(STATE, "camera"), "state: missing key 'camera'"),
        ("state", {**STATE, "autopilot_link": "up"}, "autopilot_link must be one of"),
        ("state", {**STATE, "failsafe": 3}, "failsafe must be a string or null, got 3"),
        ("state", {**STATE, "armed": 1}, "armed must be a bool, got 1"),
        ("state", {**STATE, "mode": None}, "mode must be a str, got null"),
        ("cmd", {**CMD, "sequence": True}, "sequence must be an integer, got true"),
        ("cmd", {**CMD, "sequence": 4.0}, "sequence must be an integer, got 4.0"),
        ("cmd", {**CMD, "forward_mps": "1"}, 'forward_mps must be a number, got "1"'),
        (
            "stats",
            _without(STATS, "latency_ms", "planner", "p99"),
            "stats: missing key 'latency_ms.planner.p99'",
        ),
        ("stats", {**STATS, "rates_hz": 20}, "stats: rates_hz must be a JSON object, got 20"),
        ("depth", b"{}", "depth: not a JSON topic"),
    ],
)
def test_decode_json_rejects(topic: str, payload: Any, message: str) -> None:
    data = payload if isinstance(payload, bytes) else json.dumps(payload).encode()
    with pytest.raises(TelemetryError) as err:
        decode_json(data, topic)
    assert message in str(err.value)


def test_png16_reads_back_in_opencv(tmp_path: Path) -> None:
    pixels = np.arange(0, 65536, 4369, dtype=np.uint16).reshape(2, 8)[:, :7].copy()
    pixels[1, 6] = 65535
    path = tmp_path / "d.png"
    telemetry.write_png16(path, pixels)
    read = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert read.dtype == np.uint16
    np.testing.assert_array_equal(read, pixels)
    assert [p.name for p in tmp_path.iterdir()] == ["d.png"]


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def asternav_command(*args: str) -> list[str]:
    return [str(Path(sys.executable).parent / "asternav"), "telemetry", *args]


def lines_of(process: subprocess.Popen[str]) -> tuple[queue.Queue[str], threading.Thread]:
    """Hands the child's stdout lines to the test, so that every read can have a deadline."""
    lines: queue.Queue[str] = queue.Queue()

    def pump() -> None:
        assert process.stdout is not None
        for line in process.stdout:
            lines.put(line)

    thread = threading.Thread(target=pump, daemon=True)
    thread.start()
    return lines, thread


@pytest.fixture
def zenoh_publishers() -> Iterator[tuple[str, dict[str, Any]]]:
    """A peer session listening on a free loopback port, with a publisher per test/TOPIC."""
    zenoh = pytest.importorskip("zenoh")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    config = zenoh.Config()
    for key, value in {
        "mode": "peer",
        "listen/endpoints": [endpoint],
        "connect/endpoints": [],
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
    }.items():
        config.insert_json5(key, json.dumps(value))
    with zenoh.open(config) as session:
        yield endpoint, {t: session.declare_publisher(f"test/{t}") for t in telemetry.TOPICS}


def wait_until_matched(publishers: dict[str, Any], deadline: float) -> None:
    while not all(p.matching_status.matching for p in publishers.values()):
        assert time.monotonic() < deadline, "the CLI's subscribers never matched"
        time.sleep(0.05)


def test_cli_receives_a_real_publisher(
    tmp_path: Path, zenoh_publishers: tuple[str, dict[str, Any]]
) -> None:
    endpoint, publishers = zenoh_publishers
    out = tmp_path / "frames"
    command = asternav_command(
        "--connect", endpoint, "--prefix", "test", "--count", "2", "--duration", "60",
        "--save-depth", str(out), "--json",
    )  # fmt: skip
    with subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    ) as process:
        try:
            lines, pump = lines_of(process)
            deadline = time.monotonic() + 45
            wait_until_matched(publishers, deadline)
            # Until the CLI prints a stats line, nothing else is sent: a sample published
            # before its route is complete would be lost.
            received: list[dict[str, Any]] = []
            while not any(r["topic"] == "stats" for r in received):
                assert time.monotonic() < deadline, "the CLI printed no stats line"
                publishers["stats"].put(json.dumps(STATS))
                try:
                    received.append(json.loads(lines.get(timeout=0.5)))
                except queue.Empty:
                    continue
            publishers["state"].put(json.dumps(STATE))
            publishers["cmd"].put(json.dumps(CMD))
            # Zenoh runs each subscriber's callback on its own thread, so keys may overtake
            # each other; the CLI stops at the second depth frame, so those go last.
            while not {"state", "cmd"} <= {r["topic"] for r in received}:
                assert time.monotonic() < deadline, f"the CLI printed only {received}"
                try:
                    received.append(json.loads(lines.get(timeout=0.5)))
                except queue.Empty:
                    continue
            publishers["depth"].put(hand_packed(magic=b"PNDA"))  # reported and skipped
            publishers["depth"].put(hand_packed(width=3, height=2))
            second_mm = DEPTH_MM[::-1].copy()
            publishers["depth"].put(
                encode_depth(
                    second_mm / 1000.0,
                    SIGMA_MM / 1000.0,
                    sequence=SEQUENCE + 1,
                    capture_time_unix_ns=CAPTURE_NS,
                )
            )
            process.wait(timeout=30)
            pump.join(timeout=5)
            assert process.stderr is not None
            stderr = process.stderr.read()
        finally:
            process.kill()
    assert process.returncode == 0, stderr
    while not lines.empty():
        received.append(json.loads(lines.get()))
    by_topic: dict[str, list[Any]] = {t: [] for t in telemetry.TOPICS}
    for record in received:
        by_topic[record["topic"]].append(record["data"])
    assert by_topic["stats"][0] == STATS
    assert by_topic["state"] == [STATE]
    assert by_topic["cmd"] == [CMD]
    assert [d["sequence"] for d in by_topic["depth"]] == [SEQUENCE, SEQUENCE + 1]
    assert by_topic["depth"][0]["failsafe"] is True
    assert by_topic["depth"][0]["valid_fraction"] == pytest.approx(5 / 6)
    for sequence, expected in ((SEQUENCE, DEPTH_MM), (SEQUENCE + 1, second_mm)):
        png = cv2.imread(str(out / f"depth_{sequence:08d}.png"), cv2.IMREAD_UNCHANGED)
        assert png.dtype == np.uint16
        np.testing.assert_array_equal(png, expected)
    assert "2 depth, 1 cmd, 1 state" in stderr
    assert "(1 rejected, 0 dropped); saved 2 PNGs" in stderr
    assert "skipped a message: depth: bad magic b'PNDA'" in stderr


def test_cli_stops_cleanly_on_ctrl_c(zenoh_publishers: tuple[str, dict[str, Any]]) -> None:
    endpoint, publishers = zenoh_publishers
    command = asternav_command("--connect", endpoint, "--prefix", "test", "--duration", "60")
    with subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    ) as process:
        try:
            wait_until_matched(publishers, time.monotonic() + 45)
            process.send_signal(signal.SIGINT)
            _, stderr = process.communicate(timeout=30)
        finally:
            process.kill()
    assert process.returncode == 0, stderr
    assert "0 depth, 0 cmd, 0 state, 0 stats" in stderr
    assert "interrupted" in stderr
    assert "Traceback" not in stderr


def test_cli_without_a_publisher_times_out_with_an_error() -> None:
    done = subprocess.run(
        asternav_command(
            "--connect", f"tcp/127.0.0.1:{free_tcp_port()}", "--count", "1", "--duration", "0.5"
        ),
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2
    assert "error: got 0 of 1 depth frames in 0.5 s" in done.stderr
    assert "Traceback" not in done.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--connect", "nonsense", "--duration", "1"], "cannot open a Zenoh session on nonsense"),
        (["--prefix", "a/*", "--duration", "1"], "bad prefix 'a/*'"),
    ],
)
def test_cli_bad_arguments_are_one_clear_error(args: list[str], message: str) -> None:
    done = subprocess.run(
        asternav_command(*args), capture_output=True, text=True, timeout=60, check=False
    )
    assert done.returncode == 2
    assert message in done.stderr
    assert "Traceback" not in done.stderr


def test_subscribe_checks_its_arguments(tmp_path: Path) -> None:
    with pytest.raises(TelemetryError, match="at least one endpoint"):
        telemetry.subscribe()
    with pytest.raises(TelemetryError, match="count must be >= 1"):
        telemetry.subscribe(connect=["tcp/127.0.0.1:7447"], count=0)
    not_a_folder = tmp_path / "file"
    not_a_folder.write_text("")
    with pytest.raises(TelemetryError, match="cannot create --save-depth folder"):
        telemetry.subscribe(connect=["tcp/127.0.0.1:7447"], save_depth=not_a_folder)


def test_camera_frames_encode_to_the_documented_anfr_layout() -> None:
    image = np.array([[0.0, 0.5, 1.0], [0.25, np.nan, 0.125]], dtype=np.float32)
    payload = telemetry.encode_frame(image, sequence=9, capture_time_unix_ns=CAPTURE_NS)
    header = struct.pack("<4sHHHHHHQQ", b"ANFR", 1, 32, 3, 2, 0, 0, 9, CAPTURE_NS)
    assert payload[:32] == header
    pixels = struct.unpack("<6f", payload[32:])
    assert pixels[:3] == (0.0, 0.5, 1.0)
    assert pixels[3] == 0.25
    assert math.isnan(pixels[4])
    with pytest.raises(TelemetryError, match="2-D"):
        telemetry.encode_frame(image[None], sequence=0, capture_time_unix_ns=0)
