"""How each command becomes MAVLink steps for an autopilot family, and what effect
confirms it (pure)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from services.common.autopilots import Autopilot
from services.common.mavlink import mavlink
from services.common.schemas import Command, Telemetry


@dataclass(frozen=True)
class Step:
    """One MAVLink command to send and see acknowledged."""

    command: int
    as_int: bool
    params: tuple[float, ...]
    """param1..param4 then x, y, z (COMMAND_INT) or param5..param7 (COMMAND_LONG)."""
    frame: int = mavlink.MAV_FRAME_GLOBAL_INT
    retry_rejected: bool = False
    """Retry on TEMPORARILY_REJECTED or FAILED within the arming window (pre-arm checks)."""


@dataclass(frozen=True)
class Plan:
    steps: list[Step]
    expect_mode: str | None = None
    """The mode a heartbeat after the last ack must show (ArduPilot re-executes every
    copy and acks it, so the ack alone does not prove the effect)."""
    expect_item: int | None = None
    expect_armed: bool | None = None


def set_mode(ap: Autopilot, mode: str) -> Step:
    return Step(mavlink.MAV_CMD_DO_SET_MODE, False, (*ap.set_mode_params(mode), 0, 0, 0, 0))


def _reposition(lat: float, lon: float, alt: float, speed: float) -> Step:
    if not (-90 <= lat <= 90 and -180 <= lon <= 180) or not math.isfinite(alt):
        raise ValueError("reposition target out of range")
    # DO_REPOSITION as COMMAND_INT (ArduCopter refuses COMMAND_LONG); param2 bit 0
    # switches to the guided mode (also out of AUTO); param4 NaN keeps the yaw.
    return Step(mavlink.MAV_CMD_DO_REPOSITION, True,
                (speed if speed > 0 else -1.0, mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0,
                 math.nan, int(round(lat * 1e7)), int(round(lon * 1e7)), alt))


def plan_for(cmd: Command, ap: Autopilot, here: Telemetry | None = None, airborne: bool = False) -> Plan:
    """The steps that carry out a command; ValueError for one that cannot be. ``airborne``: the
    link agent's judgement that the drone flies (armed, in the air)."""
    if cmd.type in ("reposition", "return_to_start"):
        return Plan([_reposition(cmd.lat, cmd.lon, cmd.alt_m, cmd.speed_ms)], ap.reposition_mode)
    if cmd.type == "altitude":
        # An altitude change is a reposition at the same lat/lon (DO_CHANGE_ALTITUDE is
        # unsupported in Copter).
        if here is None:
            raise ValueError("altitude change needs the drone's position: no telemetry yet")
        return Plan([_reposition(here.lat, here.lon, cmd.alt_m, cmd.speed_ms)], ap.reposition_mode)
    if cmd.type == "speed":
        if not cmd.speed_ms > 0:
            raise ValueError("speed must be positive (ArduPilot denies 0): use hold to stop")
        return Plan([Step(mavlink.MAV_CMD_DO_CHANGE_SPEED, False, (1, cmd.speed_ms, -1, 0, 0, 0, 0))])
    if cmd.type == "hold":
        if ap.name != "px4" and here is not None and airborne:
            # ArduPilot's LOITER follows the pilot's throttle stick: with no pilot a copter
            # sank 30 m to 12 m in 8 s in SITL (the drone-link issue). GUIDED holds the point
            # and altitude it is given (ArduPilot, "Guided Mode"), so hold is a reposition to
            # where the drone is now. PX4's Hold (AUTO.LOITER) holds its altitude itself.
            return Plan([_reposition(here.lat, here.lon, here.alt_m, 0.0)], ap.reposition_mode)
        return Plan([set_mode(ap, ap.hold_mode)], ap.hold_mode)
    if cmd.type == "resume":
        if cmd.waypoint < 0:
            raise ValueError("resume needs a waypoint")
        item = cmd.waypoint + ap.mission_offset
        return Plan([Step(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, False, (item, 0, 0, 0, 0, 0, 0)),
                     set_mode(ap, ap.mission_mode)], ap.mission_mode, expect_item=item)
    if cmd.type == "rtl":
        return Plan([Step(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, False, (0, 0, 0, 0, 0, 0, 0))],
                    ap.rtl_mode)
    if cmd.type == "arm":
        return Plan([Step(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, False, (1, 0, 0, 0, 0, 0, 0),
                          retry_rejected=True)], expect_armed=True)
    raise ValueError(f"unknown command type {cmd.type}")
