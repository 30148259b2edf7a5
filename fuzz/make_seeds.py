"""Writes the seed corpora under fuzz/corpus/<target>/: small valid inputs of each format, so
that the fuzzers start from what the runtime really reads. Run from anywhere; it rewrites
the folders (``python3 fuzz/make_seeds.py``). Standard library only."""

from __future__ import annotations

import hashlib
import re
import shutil
import struct
import zlib
from pathlib import Path

FUZZ = Path(__file__).resolve().parent
ROOT = FUZZ.parent


def png(pixels: list[list[int]], bit_depth: int) -> bytes:
    """A grayscale PNG, written by hand."""
    height, width = len(pixels), len(pixels[0])
    fmt = ">" + ("H" if bit_depth == 16 else "B") * width
    raw = b"".join(b"\x00" + struct.pack(fmt, *row) for row in pixels)

    def chunk(kind: bytes, data: bytes) -> bytes:
        body = kind + data
        return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body))

    header = struct.pack(">IIBBBBB", width, height, bit_depth, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(raw))
        + chunk(b"IEND", b"")
    )


def onboard_config() -> dict[str, bytes]:
    documented = (ROOT / "config" / "onboard.toml").read_text()
    bare = "\n".join(line for line in documented.splitlines() if line and not line.startswith("#"))
    return {
        "documented.toml": documented.encode(),
        "bare.toml": bare.encode() + b"\n",
        "empty.toml": b"",
        "replay_dog.toml": (
            b'[camera]\nsource = "replay:frames"\nreplay_loop = false\n'
            b'[perception]\nbackend = "dog"\n[planner]\nforward_speed_mps = 1.5\n'
        ),
        "zenoh_v4l2.toml": (
            b'[camera]\nsource = "zenoh:sim/camera"\nv4l2_fourcc = "pRCC"\n'
            b'[telemetry]\nprefix = "drone7"\nconnect = ["tcp/10.0.0.2:7447"]\n'
            b'[mavlink]\nurl = "serial:/dev/ttyTHS1:921600"\ntarget_system = 1\n'
        ),
    }


def bank_hash(depths: list[float], planes: list[list[list[int]]]) -> str:
    """The content hash of a bank with the default encoding (as ``PsfBank::content_sha256``)."""
    digest = hashlib.sha256(b"asternav-psf-bank-v1")
    digest.update(struct.pack("<QQ", len(planes[0]), len(planes[0][0])))
    for depth, plane in zip(depths, planes, strict=True):
        digest.update(struct.pack("<d", depth))
        for row in plane:
            digest.update(struct.pack(f"<{len(row)}H", *row))
    return digest.hexdigest()


def bank_manifest() -> dict[str, bytes]:
    planes = [[[0, 1000, 65535], [7, 30000, 2]], [[65535, 0, 5], [300, 1, 60000]]]
    depths = [0.5, 1.25]
    files = ["00_z0.500m.png", "01_z1.250m.png"]

    def folder(manifest: str, pngs: dict[str, bytes]) -> bytes:
        return manifest.encode() + b"".join(
            b"\n%%file " + name.encode() + b"\n" + data for name, data in pngs.items()
        )

    pngs = {name: png(plane, 16) for name, plane in zip(files, planes, strict=True)}
    listing = ", ".join(f'"{name}"' for name in files)
    hashed = (
        f'{{"format_version": 1, "source": "captured", "depths_m": [0.5, 1.25], '
        f'"files": [{listing}], "width_px": 3, "height_px": 2, '
        f'"encoding": {{"black_level": 0, "white_level": 65535}}, '
        f'"content_sha256": "{bank_hash(depths, planes)}"}}'
    )
    plain = f'{{"depths_m": [0.5, 1.25], "files": [{listing}]}}'
    offset = (
        f'{{"depths_m": [2.0], "files": ["{files[0]}"], '
        f'"encoding": {{"black_level": 64, "white_level": 4095}}}}'
    )
    return {
        "hashed.bank": folder(hashed, pngs),
        "plain.bank": folder(plain, pngs),
        "black_level.bank": folder(offset, {files[0]: pngs[files[0]]}),
    }


def frame_decoders() -> dict[str, bytes]:
    def raw(selector: int, width: int, height: int, black: int, buffer: bytes) -> bytes:
        # Decoder 0 (raw), a FourCC index, small size, no slack beyond the minimum stride.
        return bytes([0, selector, 0, width, height, 8]) + struct.pack("<H", black) + buffer

    ramp = bytes(range(256)) * 8
    seeds = {
        "grey.raw": raw(0, 8, 4, 16, ramp[:32]),
        "y10.raw": raw(1, 4, 2, 64, struct.pack("<8H", *(0, 64, 100, 1023, 512, 3, 900, 65535))),
        "y10p.raw": raw(4, 8, 2, 0, ramp[:20]),
        "rg10.raw": raw(5, 4, 4, 64, ramp[:32]),
        "prcc.raw": raw(17, 4, 2, 240, ramp[:12]),
        "gray8.png": b"\x01" + png([[0, 128, 255], [1, 2, 3]], 8),
        "gray16.png": b"\x01" + png([[0, 40000], [65535, 7]], 16),
    }
    return seeds


def telemetry_decoder() -> dict[str, bytes]:
    def header(magic: bytes, width: int, height: int, third: int, flags: int) -> bytes:
        return struct.pack(
            "<4sHHHHHHQQ", magic, 1, 32, width, height, third, flags, 2**40 + 5, 1_700_000_000
        )

    depth = struct.pack("<6H", 0, 500, 1234, 2750, 65535, 1)
    sigma = struct.pack("<6H", 65535, 10, 0, 300, 7, 65535)
    return {
        "depth.andp": header(b"ANDP", 3, 2, 4, 1) + depth + sigma,
        "frame_f32.anfr": header(b"ANFR", 2, 2, 0, 0) + struct.pack("<4f", 0.0, 0.25, 1.0, 0.5),
        "frame_u16.anfr": header(b"ANFR", 3, 1, 1, 0) + struct.pack("<3H", 0, 32768, 65535),
    }


def mavlink_stream() -> dict[str, bytes]:
    """Operations of the harness (fuzz/src/mavlink_stream.rs): 1 = MAVLink 2 frame, 2 =
    MAVLink 1 frame, 3 = end of datagram, 4 = read timeout, 5 = clock jump."""

    def v2(system: int, component: int, selector: int, payload: bytes, flags: int = 0) -> bytes:
        return bytes([1, flags, 0, 0, system, component, selector, len(payload)]) + payload

    def heartbeat(custom_mode: int, mavtype: int, armed: bool) -> bytes:
        base_mode = 0x01 | (0x80 if armed else 0)
        return struct.pack("<IBBBBB", custom_mode, mavtype, 3, base_mode, 4, 3)

    copter = v2(1, 1, 0, heartbeat(4, 2, True))
    gcs = v2(255, 190, 0, heartbeat(0, 6, False))
    setpoint = v2(1, 1, 9, bytes(range(51)))
    v1_heartbeat = bytes([2, 0, 1, 1, 0, 9]) + heartbeat(5, 2, False)
    jump = bytes([5]) + struct.pack("<H", 4000)
    return {
        "udp_copter.ops": bytes([0, 0, 0, 8]) + copter + b"\x03" + setpoint + b"\x03" + gcs,
        "udp_lost_and_back.ops": bytes([0, 0, 0, 8]) + copter + b"\x03" + jump + copter,
        "serial_mixed.ops": bytes([1, 0x81, 0x81, 4]) + v1_heartbeat + b"\x04" + copter,
        "udp_garbage.ops": bytes([0, 0, 0, 8, 0, 5]) + b"\xfd\x09\x00\x00\x00" + b"\x03" + copter,
    }


def main() -> None:
    for target, seeds in {
        "onboard_config": onboard_config(),
        "bank_manifest": bank_manifest(),
        "frame_decoders": frame_decoders(),
        "mavlink_stream": mavlink_stream(),
        "telemetry_decoder": telemetry_decoder(),
    }.items():
        folder = FUZZ / "corpus" / target
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        for name, data in seeds.items():
            assert re.fullmatch(r"[a-z0-9_.]+", name), name
            (folder / name).write_bytes(data)


if __name__ == "__main__":
    main()
