"""A fake ArduCopter on MAVLink: the flight-controller peer of tests and the simulator.

ArduPilot SITL cannot be installed here, so :class:`FakeAutopilot` stands in for it on the
wire: a pymavlink endpoint whose thread announces a mode and an armed state in HEARTBEATs
and records what a companion computer sends it (velocity setpoints, heartbeats, obstacle
distances), with timestamps a test can check rates and timeouts against. It flies nothing.
pymavlink (the ``onboard`` extra) is imported when the first one is made.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar

from asternav.optics import AsterNavError

__all__ = [
    "AutopilotError",
    "CompanionHeartbeat",
    "FakeAutopilot",
    "ObstacleDistance",
    "Setpoint",
]

_Record = TypeVar("_Record", "Setpoint", "CompanionHeartbeat", "ObstacleDistance")


class AutopilotError(AsterNavError):
    """The fake autopilot was given a mode, id or address it cannot use."""


@dataclass(frozen=True)
class Setpoint:
    """A received SET_POSITION_TARGET_LOCAL_NED. ``time_s`` is ``time.monotonic()``."""

    time_s: float
    frame: int
    type_mask: int
    vx_mps: float
    vy_mps: float
    vz_mps: float
    yaw_rate_radps: float


@dataclass(frozen=True)
class CompanionHeartbeat:
    """A HEARTBEAT from a peer: its MAV_TYPE and its source component id."""

    time_s: float
    mav_type: int
    component: int


@dataclass(frozen=True)
class ObstacleDistance:
    """A received OBSTACLE_DISTANCE (distances in cm, angles in degrees, as on the wire)."""

    time_s: float
    frame: int
    distances_cm: tuple[int, ...]
    increment_deg: float
    angle_offset_deg: float
    min_distance_cm: int
    max_distance_cm: int


class FakeAutopilot:
    """An ArduCopter stand-in listening on ``listen`` (a pymavlink connection string).

    A background thread sends a HEARTBEAT every ``heartbeat_period_s`` (quadrotor,
    ArduPilotMega, custom mode = the ArduCopter number of ``mode``, SAFETY_ARMED per
    ``armed``) and records every message it receives. With ``udpin:HOST:PORT`` pymavlink
    answers the last sender, so a companion on ``udpout:HOST:PORT`` hears the heartbeats
    once it has sent its first message. Use it as a context manager, or call :meth:`close`.

    With ``signing_key`` (32 bytes) it signs what it sends with MAVLink 2 message signing,
    as ArduPilot does after ``SETUP_SIGNING``, and, like ArduPilot, drops every received
    message that is not signed with that key.
    """

    def __init__(
        self,
        listen: str = "udpin:127.0.0.1:14550",
        *,
        mode: str = "GUIDED",
        armed: bool = True,
        system_id: int = 1,
        heartbeat_period_s: float = 1.0,
        signing_key: bytes | None = None,
    ) -> None:
        # pymavlink picks MAVLink 1 or 2 from this variable when it is first imported.
        os.environ["MAVLINK20"] = "1"
        from pymavlink import mavutil

        self._mavlink: Any = mavutil.mavlink
        self._modes: dict[str, int] = mavutil.mode_mapping_byname(self._mavlink.MAV_TYPE_QUADROTOR)
        if not 1 <= system_id <= 255:
            raise AutopilotError(f"system_id must be in 1..255, got {system_id}")
        if not heartbeat_period_s > 0:
            raise AutopilotError(f"heartbeat_period_s must be > 0, got {heartbeat_period_s}")
        if signing_key is not None and len(signing_key) != 32:
            raise AutopilotError(f"signing_key must be 32 bytes, got {len(signing_key)}")
        self._custom_mode = self._mode_number(mode)
        self._armed = armed
        self._period_s = heartbeat_period_s
        self._paused = False
        self._next_heartbeat_s = 0.0
        try:
            self._connection: Any = mavutil.mavlink_connection(
                listen, dialect="ardupilotmega", source_system=system_id, source_component=1
            )
        except (OSError, ValueError) as err:
            raise AutopilotError(f"cannot open MAVLink endpoint {listen!r}: {err}") from err
        if signing_key is not None:
            self._connection.setup_signing(signing_key, sign_outgoing=True)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._setpoints: list[Setpoint] = []
        self._heartbeats: list[CompanionHeartbeat] = []
        self._obstacles: list[ObstacleDistance] = []
        self._thread = threading.Thread(target=self._run, name="fake-autopilot", daemon=True)
        self._thread.start()

    def __enter__(self) -> FakeAutopilot:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def _mode_number(self, mode: str) -> int:
        try:
            return self._modes[mode]
        except KeyError:
            known = ", ".join(sorted(self._modes))
            raise AutopilotError(f"unknown ArduCopter mode {mode!r}; known: {known}") from None

    def set_mode(self, mode: str) -> None:
        """Switches the announced mode; the next heartbeat goes out at once."""
        number = self._mode_number(mode)
        with self._lock:
            self._custom_mode = number
            self._next_heartbeat_s = 0.0

    def set_armed(self, armed: bool) -> None:
        """Switches the announced armed state; the next heartbeat goes out at once."""
        with self._lock:
            self._armed = armed
            self._next_heartbeat_s = 0.0

    def pause_heartbeat(self) -> None:
        """Stops sending heartbeats (a lost link, as the companion sees it); still receives."""
        with self._lock:
            self._paused = True

    def resume_heartbeat(self) -> None:
        """Sends heartbeats again, the first at once."""
        with self._lock:
            self._paused = False
            self._next_heartbeat_s = 0.0

    def setpoints(self, since: float | None = None) -> list[Setpoint]:
        """Setpoints received at or after ``since`` (``time.monotonic()``), oldest first."""
        return self._since(self._setpoints, since)

    def companion_heartbeats(self, since: float | None = None) -> list[CompanionHeartbeat]:
        """Heartbeats received at or after ``since``, oldest first."""
        return self._since(self._heartbeats, since)

    def obstacle_distances(self, since: float | None = None) -> list[ObstacleDistance]:
        """OBSTACLE_DISTANCE messages received at or after ``since``, oldest first."""
        return self._since(self._obstacles, since)

    def _since(self, records: list[_Record], since: float | None) -> list[_Record]:
        with self._lock:
            return [r for r in records if since is None or r.time_s >= since]

    def wait_for(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Polls ``predicate`` until it holds (True) or ``timeout_s`` passes (False)."""
        deadline = time.monotonic() + timeout_s
        while not predicate():
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.01)
        return True

    def close(self) -> None:
        """Stops the thread and closes the endpoint; safe to call twice."""
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._connection.close()

    def _run(self) -> None:
        # One thread both sends and receives: pymavlink connections are not thread-safe.
        while not self._stop.is_set():
            now = time.monotonic()
            with self._lock:
                due = not self._paused and now >= self._next_heartbeat_s
                if due:
                    self._next_heartbeat_s = now + self._period_s
                armed, custom_mode = self._armed, self._custom_mode
                wait_s = self._next_heartbeat_s - now if not self._paused else self._period_s
            if due:
                self._send_heartbeat(armed, custom_mode)
            message = self._connection.recv_match(blocking=True, timeout=min(wait_s, 0.05))
            if message is not None:
                self._record(message)

    def _send_heartbeat(self, armed: bool, custom_mode: int) -> None:
        mav = self._mavlink
        base_mode = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if armed:
            base_mode |= mav.MAV_MODE_FLAG_SAFETY_ARMED
        self._connection.mav.heartbeat_send(
            mav.MAV_TYPE_QUADROTOR,
            mav.MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode,
            custom_mode,
            mav.MAV_STATE_ACTIVE if armed else mav.MAV_STATE_STANDBY,
        )

    def _record(self, message: Any) -> None:
        now = time.monotonic()
        kind = message.get_type()
        with self._lock:
            if kind == "SET_POSITION_TARGET_LOCAL_NED":
                self._setpoints.append(
                    Setpoint(
                        time_s=now,
                        frame=message.coordinate_frame,
                        type_mask=message.type_mask,
                        vx_mps=message.vx,
                        vy_mps=message.vy,
                        vz_mps=message.vz,
                        yaw_rate_radps=message.yaw_rate,
                    )
                )
            elif kind == "HEARTBEAT":
                self._heartbeats.append(
                    CompanionHeartbeat(
                        time_s=now, mav_type=message.type, component=message.get_srcComponent()
                    )
                )
            elif kind == "OBSTACLE_DISTANCE":
                # MAVLink 2 added the float increment; 0 means "use the integer field".
                increment = message.increment_f or float(message.increment)
                self._obstacles.append(
                    ObstacleDistance(
                        time_s=now,
                        frame=message.frame,
                        distances_cm=tuple(message.distances),
                        increment_deg=increment,
                        angle_offset_deg=message.angle_offset,
                        min_distance_cm=message.min_distance,
                        max_distance_cm=message.max_distance,
                    )
                )
