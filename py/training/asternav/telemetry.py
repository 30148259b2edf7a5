"""The onboard runtime's Zenoh telemetry: decoders, the reference encoder, the subscriber.

This module owns the Python side of the contract in ``docs/telemetry.md``: the binary depth
frame (:func:`decode_depth`, :func:`encode_depth`), the JSON messages (:func:`decode_json`),
and :func:`subscribe`, which backs ``asternav telemetry``. The depth frame is decoded by the
runtime's own decoder in ``asternav._core`` (``asternav_core::wire``, the code the fuzzer
covers), so reader and runtime cannot disagree; the encoder here stays an independent
reference. ``eclipse-zenoh`` (the ``onboard`` extra) is imported when a session is opened.
"""

from __future__ import annotations

import json
import math
import queue
import signal
import struct
import sys
import threading
import time
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import numpy.typing as npt

from asternav import _core
from asternav.optics import AsterNavError

__all__ = [
    "DEPTH_HEADER_LEN",
    "DEPTH_MAGIC",
    "DEPTH_VERSION",
    "FRAME_MAGIC",
    "JSON_TOPICS",
    "TOPICS",
    "DepthFrame",
    "Summary",
    "TelemetryError",
    "decode_depth",
    "decode_json",
    "encode_depth",
    "encode_frame",
    "subscribe",
    "write_png16",
]

DEPTH_MAGIC = b"ANDP"
DEPTH_VERSION = 1
DEPTH_HEADER_LEN = 32
_HEADER = struct.Struct("<4sHHHHHHQQ")
_FLAG_FAILSAFE = 0x1
FRAME_MAGIC = b"ANFR"
_FRAME_F32 = 0
_U16_MAX = 0xFFFF
_U64_MAX = 2**64 - 1

TOPICS = ("depth", "cmd", "state", "stats")
"""The key suffixes under the prefix, in the order the contract lists them."""
JSON_TOPICS = ("cmd", "state", "stats")


class TelemetryError(AsterNavError):
    """A telemetry message breaks the contract, or the session cannot be opened."""


@dataclass(frozen=True)
class DepthFrame:
    """One ``<prefix>/depth`` message.

    ``depth_m`` and ``sigma_m`` are float32 ``[height, width]`` in metres, exactly the
    published millimetres / 1000; a depth of 0 means no return (invalid), and a sigma of
    65.535 m is saturated.
    """

    depth_m: npt.NDArray[np.float32]
    sigma_m: npt.NDArray[np.float32]
    sequence: int
    capture_time_unix_ns: int
    downsample: int
    failsafe: bool

    @property
    def depth_mm(self) -> npt.NDArray[np.uint16]:
        """The depth as published: millimetres, 0 = invalid."""
        depth_mm: npt.NDArray[np.uint16] = np.rint(self.depth_m * 1000.0).astype(np.uint16)
        return depth_mm


def decode_depth(payload: bytes) -> DepthFrame:
    """Decodes a ``<prefix>/depth`` payload; :class:`TelemetryError` says what is wrong."""
    try:
        depth_mm, sigma_mm, sequence, capture_ns, downsample, failsafe = _core.decode_depth(
            bytes(payload)
        )
    except _core.WireError as err:
        raise TelemetryError(f"depth: {err}") from err
    return DepthFrame(
        depth_m=depth_mm.astype(np.float32) / np.float32(1000.0),
        sigma_m=sigma_mm.astype(np.float32) / np.float32(1000.0),
        sequence=sequence,
        capture_time_unix_ns=capture_ns,
        downsample=downsample,
        failsafe=failsafe,
    )


def encode_depth(
    depth_m: npt.ArrayLike,
    sigma_m: npt.ArrayLike,
    *,
    sequence: int,
    capture_time_unix_ns: int,
    downsample: int = 1,
    failsafe: bool = False,
) -> bytes:
    """Encodes a ``<prefix>/depth`` payload: the reference implementation of the layout.

    Depths round to whole millimetres; NaN, infinite and zero depths are sent as 0 (no
    return). Sigma saturates at 65535 mm. Negative values, depths past 65.535 m and NaN
    sigma are errors.
    """
    depth = np.asarray(depth_m, dtype=np.float64)
    sigma = np.asarray(sigma_m, dtype=np.float64)
    if depth.ndim != 2 or depth.shape != sigma.shape:
        raise TelemetryError(
            f"depth_m and sigma_m must be 2-D arrays of one shape, got {depth.shape} "
            f"and {sigma.shape}"
        )
    height, width = depth.shape
    if not (1 <= width <= _U16_MAX and 1 <= height <= _U16_MAX):
        raise TelemetryError(f"frame size {width}x{height} is outside 1..{_U16_MAX} per side")
    for name, value, low, high in (
        ("downsample", downsample, 1, _U16_MAX),
        ("sequence", sequence, 0, _U64_MAX),
        ("capture_time_unix_ns", capture_time_unix_ns, 0, _U64_MAX),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
            raise TelemetryError(f"{name} must be an integer in {low}..{high}, got {value!r}")
    depth_mm = np.rint(np.where(np.isfinite(depth), depth, 0.0) * 1000.0)
    if (depth_mm < 0).any():
        raise TelemetryError("depth_m has negative values")
    if (depth_mm > _U16_MAX).any():
        raise TelemetryError(f"depth_m exceeds {_U16_MAX / 1000} m, the u16 millimetre range")
    if np.isnan(sigma).any() or (sigma < 0).any():
        raise TelemetryError("sigma_m has NaN or negative values")
    sigma_mm = np.minimum(np.rint(sigma * 1000.0), _U16_MAX)
    header = _HEADER.pack(
        DEPTH_MAGIC,
        DEPTH_VERSION,
        DEPTH_HEADER_LEN,
        width,
        height,
        downsample,
        _FLAG_FAILSAFE if failsafe else 0,
        sequence,
        capture_time_unix_ns,
    )
    return header + depth_mm.astype("<u2").tobytes() + sigma_mm.astype("<u2").tobytes()


def encode_frame(image: npt.ArrayLike, *, sequence: int, capture_time_unix_ns: int) -> bytes:
    """Encodes a camera frame for the runtime's Zenoh camera (``ANFR``, f32 pixels).

    ``image`` is ``[H, W]`` linear sensor values, exactly the generator's image; NaN and
    infinite pixels are sent as they are (the runtime's fail-safe judges them).
    """
    pixels = np.asarray(image, dtype="<f4")
    if pixels.ndim != 2:
        raise TelemetryError(f"a frame must be a 2-D array, got shape {pixels.shape}")
    height, width = pixels.shape
    if not (1 <= width <= _U16_MAX and 1 <= height <= _U16_MAX):
        raise TelemetryError(f"frame size {width}x{height} is outside 1..{_U16_MAX} per side")
    header = _HEADER.pack(
        FRAME_MAGIC,
        DEPTH_VERSION,
        DEPTH_HEADER_LEN,
        width,
        height,
        _FRAME_F32,
        0,
        sequence,
        capture_time_unix_ns,
    )
    return header + np.ascontiguousarray(pixels).tobytes()


# A JSON schema is a mapping of required keys to: a type (int and float refuse bool; float
# takes int, as JSON writers drop ".0"), a tuple of allowed strings, ``_OPTIONAL_STR`` or a
# nested schema. Readers ignore keys they do not know (docs/telemetry.md).
_OPTIONAL_STR = "str or null"
_PERCENTILES = {"p50": float, "p99": float}
_SCHEMAS: dict[str, Mapping[str, Any]] = {
    "cmd": {
        "sequence": int,
        "capture_time_unix_ns": int,
        "forward_mps": float,
        "right_mps": float,
        "down_mps": float,
        "yaw_rate_radps": float,
        "hold": bool,
        "sent": bool,
    },
    "state": {
        "mode": str,
        "armed": bool,
        "autopilot_link": ("never_seen", "alive", "lost"),
        "failsafe": _OPTIONAL_STR,
        "camera": ("starting", "ok", "stalled", "reconnecting"),
        "sending_setpoints": bool,
        "uptime_s": float,
    },
    "stats": {
        "uptime_s": float,
        "frames_captured": int,
        "frames_inferred": int,
        "frames_dropped": int,
        "control_ticks": int,
        "missed_ticks": int,
        "rates_hz": {"capture": float, "inference": float, "control": float},
        "latency_ms": {
            "frame_wait": _PERCENTILES,
            "inference": _PERCENTILES,
            "planner": _PERCENTILES,
            "frame_to_setpoint": _PERCENTILES,
            "loop_overhead": _PERCENTILES,
        },
    },
}


def decode_json(payload: bytes | str, topic: str) -> dict[str, Any]:
    """Decodes a ``cmd``, ``state`` or ``stats`` message and checks every required key.

    ``topic`` is the key suffix or the whole key expression (``asternav/stats``).
    """
    name = topic.rsplit("/", 1)[-1]
    schema = _SCHEMAS.get(name)
    if schema is None:
        raise TelemetryError(f"{topic}: not a JSON topic (expected one of {', '.join(_SCHEMAS)})")
    try:
        message = json.loads(payload)
    except ValueError as err:  # UnicodeDecodeError is one too
        raise TelemetryError(f"{name}: payload is not JSON: {err}") from err
    return _check_object(message, schema, name, "")


def _check_object(
    value: object, schema: Mapping[str, Any], topic: str, path: str
) -> dict[str, Any]:
    """Returns ``value`` once it is known to be an object holding every key of ``schema``."""
    if not isinstance(value, dict):
        where = f" {path.rstrip('.')}" if path else ""
        raise TelemetryError(f"{topic}:{where} must be a JSON object, got {_shown(value)}")
    for key, spec in schema.items():
        if key not in value:
            raise TelemetryError(f"{topic}: missing key {path + key!r}")
        item = value[key]
        if isinstance(spec, Mapping):
            _check_object(item, spec, topic, f"{path}{key}.")
            continue
        if spec is float:
            ok = isinstance(item, int | float) and not isinstance(item, bool)
            wanted = "a number"
        elif spec is int:
            ok = isinstance(item, int) and not isinstance(item, bool)
            wanted = "an integer"
        elif spec is _OPTIONAL_STR:
            ok = item is None or isinstance(item, str)
            wanted = "a string or null"
        elif isinstance(spec, tuple):
            ok = item in spec
            wanted = "one of " + ", ".join(repr(s) for s in spec)
        else:
            ok = isinstance(item, spec)
            wanted = f"a {spec.__name__}"
        if not ok:
            raise TelemetryError(f"{topic}: {path + key} must be {wanted}, got {_shown(item)}")
    return value


def _shown(value: object) -> str:
    text = json.dumps(value)
    return text if len(text) <= 40 else text[:37] + "..."


def write_png16(path: Path, pixels: npt.NDArray[np.uint16]) -> None:
    """Writes a 16-bit grayscale PNG, atomically (a viewer never sees half a file)."""
    height, width = pixels.shape
    rows = np.ascontiguousarray(pixels, dtype=">u2").view(np.uint8).reshape(height, width * 2)
    # Each PNG row starts with its filter type; 0 = none.
    raw = np.hstack([np.zeros((height, 1), dtype=np.uint8), rows]).tobytes()

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    staging = path.with_name(f".{path.name}.partial")
    staging.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", ihdr)
        + chunk(b"IDAT", zlib.compress(raw, 6))
        + chunk(b"IEND", b"")
    )
    staging.replace(path)


@dataclass
class Summary:
    """What :func:`subscribe` received: messages per topic, rejected ones, dropped ones."""

    received: dict[str, int] = field(default_factory=lambda: dict.fromkeys(TOPICS, 0))
    rejected: int = 0
    dropped: int = 0
    elapsed_s: float = 0.0
    interrupted: bool = False
    saved: list[Path] = field(default_factory=list)


def subscribe(
    *,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    prefix: str = "asternav",
    save_depth: Path | None = None,
    count: int | None = None,
    duration_s: float | None = None,
    json_lines: bool = False,
    out: TextIO | None = None,
    err: TextIO | None = None,
) -> Summary:
    """Subscribes to the four telemetry keys and reports each message until a stop condition.

    Stops after ``count`` depth frames, after ``duration_s`` seconds, or on Ctrl-C
    (``Summary.interrupted``). Prints one line per stats message and one per change of state
    (``json_lines``: one JSON object per message, ``{"topic": ..., "data": ...}``), and saves
    each depth frame as ``save_depth/depth_SEQUENCE.png`` (16-bit, millimetres). A message
    that breaks the contract is reported on ``err`` (default stderr) and skipped; a frame
    that cannot be saved is an error.
    """
    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    if not connect and not listen:
        raise TelemetryError("give at least one endpoint to connect to or listen on")
    if count is not None and count < 1:
        raise TelemetryError(f"count must be >= 1, got {count}")
    if duration_s is not None and not (duration_s > 0 and math.isfinite(duration_s)):
        raise TelemetryError(f"duration must be a positive number of seconds, got {duration_s}")
    prefix = prefix.strip("/")
    if not prefix or any(c in prefix for c in "*$?#"):
        raise TelemetryError(f"bad prefix {prefix!r}: need a plain key expression like 'asternav'")
    if save_depth is not None:
        try:
            save_depth.mkdir(parents=True, exist_ok=True)
        except OSError as error:
            raise TelemetryError(f"cannot create --save-depth folder: {error}") from error

    summary = Summary()
    # Zenoh calls back on its own threads; a bounded queue hands samples to this thread so
    # that printing and PNG writing never stall the network, and a slow disk drops samples
    # (counted) rather than growing memory.
    samples: queue.Queue[tuple[str, bytes]] = queue.Queue(maxsize=256)

    def enqueue(topic: str, payload: bytes) -> None:
        try:
            samples.put_nowait((topic, payload))
        except queue.Full:
            summary.dropped += 1

    # Ctrl-C sets a flag that the loop checks between samples, so that the interrupt never
    # lands inside a Zenoh call (where it could leave the session half closed).
    interrupted = threading.Event()
    previous_handler = None
    if threading.current_thread() is threading.main_thread():
        previous_handler = signal.signal(signal.SIGINT, lambda *_: interrupted.set())
    start = time.monotonic()
    deadline = None if duration_s is None else start + duration_s
    session = None
    # Any: the zenoh stubs leave undeclare() and close() untyped.
    subscribers: list[Any] = []
    last_state: dict[str, Any] | None = None
    try:
        session = _open_session(connect, listen)
        for topic in TOPICS:
            subscribers.append(
                session.declare_subscriber(
                    f"{prefix}/{topic}",
                    lambda sample, topic=topic: enqueue(topic, sample.payload.to_bytes()),
                )
            )
        while (count is None or summary.received["depth"] < count) and not interrupted.is_set():
            wait_s = 0.2 if deadline is None else deadline - time.monotonic()
            if wait_s <= 0:
                break
            try:
                topic, payload = samples.get(timeout=min(wait_s, 0.2))
            except queue.Empty:
                continue
            try:
                record, frame = _decode(topic, payload)
            except TelemetryError as error:
                summary.rejected += 1
                print(f"asternav telemetry: skipped a message: {error}", file=err, flush=True)
                continue
            if frame is not None and save_depth is not None:
                path = save_depth / f"depth_{frame.sequence:08d}.png"
                try:
                    write_png16(path, frame.depth_mm)
                except OSError as error:
                    raise TelemetryError(f"cannot save {path}: {error}") from error
                summary.saved.append(path)
                record["saved"] = str(path)
            summary.received[topic] += 1
            if json_lines:
                print(json.dumps({"topic": topic, "data": record}), file=out, flush=True)
            elif topic == "stats":
                print(_stats_line(record), file=out, flush=True)
            elif topic == "state" and record != last_state:
                print(_state_line(record), file=out, flush=True)
            if topic == "state":
                last_state = record
    except KeyboardInterrupt:
        interrupted.set()
    finally:
        if previous_handler is not None:
            signal.signal(signal.SIGINT, previous_handler)
        # Undeclaring first stops the callbacks before the session goes away.
        for subscriber in subscribers:
            subscriber.undeclare()
        if session is not None:
            session.close()
    summary.interrupted = interrupted.is_set()
    summary.elapsed_s = time.monotonic() - start
    return summary


def _open_session(connect: Sequence[str], listen: Sequence[str]) -> Any:
    """A peer session with scouting off: it talks only to the endpoints it is given."""
    try:
        import zenoh
    except ImportError as err:
        raise TelemetryError(
            "asternav telemetry needs eclipse-zenoh: pip install 'asternav[onboard]'"
        ) from err
    config = zenoh.Config()
    settings = {
        "mode": "peer",
        "connect/endpoints": list(connect),
        "listen/endpoints": list(listen),
        "scouting/multicast/enabled": False,
        "scouting/gossip/enabled": False,
    }
    try:
        for key, value in settings.items():
            config.insert_json5(key, json.dumps(value))
        return zenoh.open(config)
    except zenoh.ZError as err:
        endpoints = ", ".join([*connect, *listen])
        raise TelemetryError(f"cannot open a Zenoh session on {endpoints}: {err}") from err


def _decode(topic: str, payload: bytes) -> tuple[dict[str, Any], DepthFrame | None]:
    """Decodes one message into the record to print; a depth frame is summarised."""
    if topic != "depth":
        return decode_json(payload, topic), None
    frame = decode_depth(payload)
    valid = frame.depth_m > 0
    return {
        "sequence": frame.sequence,
        "capture_time_unix_ns": frame.capture_time_unix_ns,
        "width": frame.depth_m.shape[1],
        "height": frame.depth_m.shape[0],
        "downsample": frame.downsample,
        "failsafe": frame.failsafe,
        "valid_fraction": float(valid.mean()),
        "median_depth_m": float(np.median(frame.depth_m[valid])) if valid.any() else None,
        "saved": None,
    }, frame


def _stats_line(stats: Mapping[str, Any]) -> str:
    rates, latency = stats["rates_hz"], stats["latency_ms"]
    return (
        f"t {stats['uptime_s']:.1f} s | Hz capture {rates['capture']:.1f} inference "
        f"{rates['inference']:.1f} control {rates['control']:.1f} | frames "
        f"{stats['frames_captured']} captured {stats['frames_inferred']} inferred "
        f"{stats['frames_dropped']} dropped | ticks {stats['control_ticks']} missed "
        f"{stats['missed_ticks']} | ms p50/p99 "
        + " ".join(
            f"{name} {latency[name]['p50']:.1f}/{latency[name]['p99']:.1f}"
            for name in _SCHEMAS["stats"]["latency_ms"]
        )
    )


def _state_line(state: Mapping[str, Any]) -> str:
    return (
        f"state: {state['mode']} {'armed' if state['armed'] else 'disarmed'}, autopilot "
        f"{state['autopilot_link']}, camera {state['camera']}, fail-safe "
        f"{state['failsafe'] or 'none'}, setpoints {'on' if state['sending_setpoints'] else 'off'}"
    )
