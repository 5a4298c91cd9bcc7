"""How each command becomes MAVLink steps, by ArduPilot's conventions (pure)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from services.common.mavlink import COPTER_MODES, mavlink
from services.common.schemas import Command


@dataclass(frozen=True)
class Step:
    """One MAVLink command to send and see acknowledged."""

    command: int
    as_int: bool
    params: tuple[float, ...]
    """param1..param4 then x, y, z (COMMAND_INT) or param5..param7 (COMMAND_LONG)."""
    frame: int = mavlink.MAV_FRAME_GLOBAL_INT


def set_mode(mode: str) -> Step:
    return Step(mavlink.MAV_CMD_DO_SET_MODE, False,
                (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, COPTER_MODES[mode], 0, 0, 0, 0, 0))


def steps_for(cmd: Command) -> list[Step]:
    """The MAVLink steps that carry out a command; ValueError for one that cannot be."""
    if cmd.type == "reposition":
        if not (-90 <= cmd.lat <= 90 and -180 <= cmd.lon <= 180):
            raise ValueError("reposition target out of range")
        # ArduCopter accepts DO_REPOSITION only as COMMAND_INT; param2 bit 0 switches to
        # GUIDED (also out of AUTO); param4 NaN keeps the yaw.
        speed = cmd.speed_ms if cmd.speed_ms > 0 else -1.0
        return [Step(mavlink.MAV_CMD_DO_REPOSITION, True,
                     (speed, mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0, math.nan,
                      int(round(cmd.lat * 1e7)), int(round(cmd.lon * 1e7)), cmd.alt_m))]
    if cmd.type == "resume":
        if cmd.waypoint < 0:
            raise ValueError("resume needs a waypoint")
        return [Step(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, False, (cmd.waypoint + 1, 0, 0, 0, 0, 0, 0)),
                set_mode("AUTO")]
    if cmd.type == "hold":
        return [set_mode("LOITER")]
    raise ValueError(f"unknown command type {cmd.type}")
