"""asternav.autopilot.FakeAutopilot against a second, independent pymavlink endpoint: the
companion computer, driven from the test over loopback UDP."""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Iterator
from typing import Any

import pytest

from asternav.autopilot import AutopilotError, FakeAutopilot

os.environ.setdefault("MAVLINK20", "1")
mavutil = pytest.importorskip("pymavlink.mavutil")
mavlink = mavutil.mavlink

PERIOD_S = 0.1
ONBOARD_COMPONENT = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
VELOCITY_AND_YAW_RATE = 0x05C7  # 1479: ignore position, acceleration and yaw


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


@pytest.fixture
def link() -> Iterator[tuple[FakeAutopilot, Any]]:
    port = free_udp_port()
    autopilot = FakeAutopilot(f"udpin:127.0.0.1:{port}", heartbeat_period_s=PERIOD_S)
    companion = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{port}",
        dialect="ardupilotmega",
        source_system=1,
        source_component=ONBOARD_COMPONENT,
    )
    try:
        yield autopilot, companion
    finally:
        companion.close()
        autopilot.close()


def send_companion_heartbeat(companion: Any) -> None:
    companion.mav.heartbeat_send(
        mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0
    )


def next_heartbeat(companion: Any, timeout_s: float = 3.0) -> Any:
    message = companion.recv_match(type="HEARTBEAT", blocking=True, timeout=timeout_s)
    assert message is not None, f"no autopilot heartbeat within {timeout_s} s"
    return message


def drain(companion: Any) -> None:
    while companion.recv_match(blocking=False) is not None:
        pass


def test_heartbeats_carry_mode_and_armed_state(link: tuple[FakeAutopilot, Any]) -> None:
    autopilot, companion = link
    # udpin answers the last sender, so the autopilot is silent until the companion speaks.
    send_companion_heartbeat(companion)
    beat = next_heartbeat(companion)
    assert beat.type == mavlink.MAV_TYPE_QUADROTOR
    assert beat.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    assert beat.custom_mode == 4  # ArduCopter's GUIDED
    assert beat.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert beat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert mavutil.mode_string_v10(beat) == "GUIDED"
    assert beat.get_srcSystem() == 1
    assert beat.get_msgbuf()[0] == 0xFD  # MAVLink 2's start byte

    autopilot.set_mode("LOITER")
    autopilot.set_armed(False)
    drain(companion)
    deadline = time.monotonic() + 3
    while (beat := next_heartbeat(companion)).custom_mode != 5:  # ArduCopter's LOITER
        assert time.monotonic() < deadline
    assert mavutil.mode_string_v10(beat) == "LOITER"
    assert not beat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert beat.system_status == mavlink.MAV_STATE_STANDBY


def test_pause_stops_heartbeats_and_resume_restarts_them(
    link: tuple[FakeAutopilot, Any],
) -> None:
    autopilot, companion = link
    send_companion_heartbeat(companion)
    next_heartbeat(companion)
    autopilot.pause_heartbeat()
    time.sleep(PERIOD_S)  # one in flight may still land
    drain(companion)
    assert companion.recv_match(type="HEARTBEAT", blocking=True, timeout=6 * PERIOD_S) is None
    autopilot.resume_heartbeat()
    assert mavutil.mode_string_v10(next_heartbeat(companion, timeout_s=2.0)) == "GUIDED"


def test_records_setpoints_with_their_fields(link: tuple[FakeAutopilot, Any]) -> None:
    autopilot, companion = link

    def send(vx: float, vy: float, vz: float, yaw_rate: float = 0.0) -> None:
        companion.mav.set_position_target_local_ned_send(
            0, 1, 1, mavlink.MAV_FRAME_BODY_OFFSET_NED, VELOCITY_AND_YAW_RATE,
            0, 0, 0, vx, vy, vz, 0, 0, 0, 0, yaw_rate,
        )  # fmt: skip

    send(1.5, -0.25, 0.125, yaw_rate=0.5)
    assert autopilot.wait_for(lambda: len(autopilot.setpoints()) == 1, timeout_s=3)
    [first] = autopilot.setpoints()
    assert first.frame == mavlink.MAV_FRAME_BODY_OFFSET_NED == 9
    assert first.type_mask == 1479
    assert (first.vx_mps, first.vy_mps, first.vz_mps) == (1.5, -0.25, 0.125)
    assert first.yaw_rate_radps == 0.5

    later = time.monotonic()
    assert first.time_s < later
    send(0.0, 0.0, -1.0)
    assert autopilot.wait_for(lambda: len(autopilot.setpoints(since=later)) == 1, timeout_s=3)
    assert [s.vz_mps for s in autopilot.setpoints()] == [0.125, -1.0]
    assert autopilot.setpoints(since=time.monotonic()) == []


def test_records_companion_heartbeats_and_obstacle_distances(
    link: tuple[FakeAutopilot, Any],
) -> None:
    autopilot, companion = link
    send_companion_heartbeat(companion)
    distances = [150, 65535, 40] + [65535] * 69
    companion.mav.obstacle_distance_send(
        0, mavlink.MAV_DISTANCE_SENSOR_UNKNOWN, distances, 0, 20, 1000, 2.5, -10.0,
        mavlink.MAV_FRAME_BODY_FRD,
    )  # fmt: skip
    assert autopilot.wait_for(
        lambda: autopilot.companion_heartbeats() and autopilot.obstacle_distances(), timeout_s=3
    )
    [beat] = autopilot.companion_heartbeats()
    assert beat.mav_type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
    assert beat.component == ONBOARD_COMPONENT
    [obstacle] = autopilot.obstacle_distances()
    assert obstacle.distances_cm == tuple(distances)
    assert obstacle.increment_deg == 2.5
    assert obstacle.angle_offset_deg == -10.0
    assert (obstacle.min_distance_cm, obstacle.max_distance_cm) == (20, 1000)
    assert obstacle.frame == mavlink.MAV_FRAME_BODY_FRD


def offer_setpoints(port: int, autopilot: FakeAutopilot, key: bytes | None) -> bool:
    """A companion signing with ``key`` (or not) sends setpoints; whether the autopilot kept
    them. When it did, the companion also checks the autopilot's heartbeat signature."""
    companion = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{port}",
        dialect="ardupilotmega",
        source_system=1,
        source_component=ONBOARD_COMPONENT,
    )
    if key is not None:
        companion.setup_signing(key, sign_outgoing=True)
    try:
        since = time.monotonic()
        for _ in range(3):
            companion.mav.set_position_target_local_ned_send(
                0, 1, 1, mavlink.MAV_FRAME_BODY_OFFSET_NED, VELOCITY_AND_YAW_RATE,
                0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0,
            )  # fmt: skip
            time.sleep(0.05)
        if not autopilot.wait_for(lambda: bool(autopilot.setpoints(since=since)), 1.0):
            return False
        assert next_heartbeat(companion).get_signed()
        return True
    finally:
        companion.close()


def test_a_signing_autopilot_signs_and_hears_only_its_key() -> None:
    key = bytes(range(100, 132))
    port = free_udp_port()
    with FakeAutopilot(
        f"udpin:127.0.0.1:{port}", heartbeat_period_s=PERIOD_S, signing_key=key
    ) as autopilot:
        # Unsigned and wrongly signed companions first, then the right key on the same autopilot.
        assert not offer_setpoints(port, autopilot, None)
        assert not offer_setpoints(port, autopilot, bytes([0xEE] * 32))
        assert offer_setpoints(port, autopilot, key)
    with pytest.raises(AutopilotError, match="signing_key must be 32 bytes, got 31"):
        FakeAutopilot(f"udpin:127.0.0.1:{port}", signing_key=bytes(31))


def test_wait_for_gives_up_at_its_timeout(link: tuple[FakeAutopilot, Any]) -> None:
    autopilot, _ = link
    start = time.monotonic()
    assert autopilot.wait_for(lambda: False, timeout_s=0.2) is False
    assert 0.2 <= time.monotonic() - start < 2


def test_bad_arguments_are_clear_errors() -> None:
    port = free_udp_port()
    with pytest.raises(AutopilotError, match=r"unknown ArduCopter mode 'HOVER'.*GUIDED"):
        FakeAutopilot(f"udpin:127.0.0.1:{port}", mode="HOVER")
    with pytest.raises(AutopilotError, match=r"system_id must be in 1\.\.255, got 0"):
        FakeAutopilot(f"udpin:127.0.0.1:{port}", system_id=0)
    with pytest.raises(AutopilotError, match=r"heartbeat_period_s must be > 0"):
        FakeAutopilot(f"udpin:127.0.0.1:{port}", heartbeat_period_s=0)
    with pytest.raises(AutopilotError, match=r"endpoint 'udpin:127\.0\.0\.1': UDP ports must"):
        FakeAutopilot("udpin:127.0.0.1")
    with (
        FakeAutopilot(f"udpin:127.0.0.1:{port}") as autopilot,
        pytest.raises(AutopilotError, match="unknown ArduCopter mode 'guided'"),
    ):
        autopilot.set_mode("guided")
