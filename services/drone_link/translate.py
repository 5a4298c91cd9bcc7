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
    """One MAVLink command to send and see acknowledged, or (``wait_alt_m``) a wait, sending
    nothing, until the drone is this high (AMSL): a takeoff climbs before the route starts."""

    command: int
    as_int: bool
    params: tuple[float, ...]
    """param1..param4 then x, y, z (COMMAND_INT) or param5..param7 (COMMAND_LONG)."""
    frame: int = mavlink.MAV_FRAME_GLOBAL_INT
    retry_rejected: bool = False
    """Retry on TEMPORARILY_REJECTED or FAILED within the arming window (pre-arm checks)."""
    wait_alt_m: float | None = None


@dataclass(frozen=True)
class Plan:
    steps: list[Step]
    expect_mode: str | None = None
    """The mode a heartbeat after the last ack must show (ArduPilot re-executes every
    copy and acks it, so the ack alone does not prove the effect)."""
    expect_item: int | None = None
    expect_armed: bool | None = None
    expect_target: tuple[float, float, float] | None = None
    """Where the autopilot must then be going: its POSITION_TARGET_GLOBAL_INT where it sends one,
    else its motion (towards it, or there). A target replaced by someone else fails the check."""
    expect_alt_m: float | None = None
    """An altitude the drone must keep (hold): losing more than the tolerance fails the check."""
    speed_ms: float | None = None
    """The speed in force after the command (0: the autopilot's own; None: unchanged). The agent
    sends it again after each mode change while it lasts (a mode change resets it on ArduCopter)."""


def set_mode(ap: Autopilot, mode: str) -> Step:
    return Step(mavlink.MAV_CMD_DO_SET_MODE, False, (*ap.set_mode_params(mode), 0, 0, 0, 0))


def change_speed(speed: float) -> Step:
    """DO_CHANGE_SPEED, ground speed (param1 1), throttle unchanged (-1)."""
    return Step(mavlink.MAV_CMD_DO_CHANGE_SPEED, False, (1, speed, -1, 0, 0, 0, 0))


def _reposition(lat: float, lon: float, alt: float, speed: float) -> Step:
    if not (-90 <= lat <= 90 and -180 <= lon <= 180) or not math.isfinite(alt):
        raise ValueError("reposition target out of range")
    # DO_REPOSITION as COMMAND_INT (ArduCopter refuses COMMAND_LONG); param2 bit 0
    # switches to the guided mode (also out of AUTO); param4 NaN keeps the yaw.
    return Step(mavlink.MAV_CMD_DO_REPOSITION, True,
                (speed if speed > 0 else -1.0, mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE, 0,
                 math.nan, int(round(lat * 1e7)), int(round(lon * 1e7)), alt))


def _go_to(ap: Autopilot, lat: float, lon: float, alt: float, speed: float) -> Plan:
    """A reposition whose speed takes effect: ArduPilot ignores DO_REPOSITION's param1, so a
    DO_CHANGE_SPEED follows it, once the guided mode is in (entering it resets the speed)."""
    steps = [_reposition(lat, lon, alt, speed)]
    if speed > 0 and not ap.reposition_reads_speed:
        steps.append(change_speed(speed))
    return Plan(steps, ap.reposition_mode, expect_target=(lat, lon, alt), speed_ms=max(speed, 0.0))


def _resume_steps(ap: Autopilot, waypoint: int) -> tuple[list[Step], int]:
    item = waypoint + ap.mission_offset
    return [Step(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, False, (item, 0, 0, 0, 0, 0, 0)),
            set_mode(ap, ap.mission_mode)], item


def _takeoff(cmd: Command, ap: Autopilot, here: Telemetry | None, airborne: bool) -> Plan:
    """Arm and climb to ``alt_m`` (AMSL), then fly the route from ``waypoint`` when one is given."""
    if airborne:
        raise ValueError("takeoff: the drone is already flying")
    if here is None:
        raise ValueError("takeoff needs the drone's position: no telemetry yet")
    home_alt = here.alt_m - here.relative_alt_m
    height = cmd.alt_m - home_alt
    if not 1.0 <= height <= 500.0:
        raise ValueError(f"takeoff height {height:.1f} m above home is outside 1..500 m")
    arm = Step(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, False, (1, 0, 0, 0, 0, 0, 0), retry_rejected=True)
    if ap.name == "px4":  # NAV_TAKEOFF: param7 AMSL, lat/lon NaN (here); it enters AUTO.TAKEOFF
        steps = [arm, Step(mavlink.MAV_CMD_NAV_TAKEOFF, False, (-1, 0, 0, math.nan, math.nan, math.nan,
                                                                 cmd.alt_m))]
    elif ap.name == "arduplane":  # the mission's takeoff item (item 1), flown in AUTO
        steps = [Step(mavlink.MAV_CMD_DO_SET_MISSION_CURRENT, False, (1, 0, 0, 0, 0, 0, 0)),
                 set_mode(ap, ap.mission_mode), arm]
    else:  # ArduCopter: GUIDED, arm, NAV_TAKEOFF with the height above home in param7
        steps = [set_mode(ap, ap.takeoff_mode), arm,
                 Step(mavlink.MAV_CMD_NAV_TAKEOFF, False, (0, 0, 0, 0, 0, 0, height),
                      frame=mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT)]
    steps.append(Step(0, False, (), wait_alt_m=cmd.alt_m - TAKEOFF_MARGIN_M))
    if cmd.waypoint >= 0:
        more, item = _resume_steps(ap, cmd.waypoint)
        return Plan(steps + more, ap.mission_mode, expect_item=item, expect_armed=True, speed_ms=0.0)
    return Plan(steps, None, expect_armed=True, speed_ms=0.0)


TAKEOFF_MARGIN_M = 1.0
"""A takeoff is done this close below its altitude (ArduCopter ends it within about 1 m)."""


def plan_for(cmd: Command, ap: Autopilot, here: Telemetry | None = None, airborne: bool = False,
             target: tuple[float, float, float] | None = None) -> Plan:
    """The steps that carry out a command; ValueError for one that cannot be. ``airborne``: the
    link agent's judgement that the drone flies (armed, in the air); ``target``: where the
    autopilot is going now (its own target, or the last one the agent set), if known."""
    if cmd.type in ("reposition", "return_to_start"):
        return _go_to(ap, cmd.lat, cmd.lon, cmd.alt_m, cmd.speed_ms)
    if cmd.type == "altitude":
        # A reposition to the target it has (DO_CHANGE_ALTITUDE is unsupported in Copter): a
        # drone in transit keeps going where it went, at the new altitude.
        if target is not None:
            return _go_to(ap, target[0], target[1], cmd.alt_m, cmd.speed_ms)
        if here is None:
            raise ValueError("altitude change needs the drone's position: no telemetry yet")
        return _go_to(ap, here.lat, here.lon, cmd.alt_m, cmd.speed_ms)
    if cmd.type == "speed":
        if not cmd.speed_ms > 0:
            raise ValueError("speed must be positive (ArduPilot denies 0): use hold to stop")
        return Plan([change_speed(cmd.speed_ms)], speed_ms=cmd.speed_ms)
    if cmd.type == "hold":
        if ap.name != "px4" and here is not None and airborne:
            # ArduPilot's LOITER follows the pilot's throttle stick: with no pilot a copter
            # sank 30 m to 12 m in 8 s in SITL (the drone-link issue). GUIDED holds the point
            # and altitude it is given (ArduPilot, "Guided Mode"), so hold is a reposition to
            # where the drone is now. PX4's Hold (AUTO.LOITER) holds its altitude itself.
            plan = _go_to(ap, here.lat, here.lon, here.alt_m, 0.0)
            return Plan(plan.steps, plan.expect_mode, expect_target=plan.expect_target,
                        expect_alt_m=here.alt_m, speed_ms=0.0)
        return Plan([set_mode(ap, ap.hold_mode)], ap.hold_mode,
                    expect_alt_m=here.alt_m if here is not None and airborne else None, speed_ms=0.0)
    if cmd.type == "resume":
        if cmd.waypoint < 0:
            raise ValueError("resume needs a waypoint")
        steps, item = _resume_steps(ap, cmd.waypoint)
        if cmd.speed_ms > 0:
            steps.append(change_speed(cmd.speed_ms))
        return Plan(steps, ap.mission_mode, expect_item=item, speed_ms=max(cmd.speed_ms, 0.0))
    if cmd.type == "rtl":
        return Plan([Step(mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH, False, (0, 0, 0, 0, 0, 0, 0))],
                    ap.rtl_mode, speed_ms=0.0)
    if cmd.type == "takeoff":
        return _takeoff(cmd, ap, here, airborne)
    if cmd.type == "land":
        if ap.name == "arduplane":  # the mission's landing sequence, flown in AUTO
            return Plan([Step(mavlink.MAV_CMD_DO_LAND_START, False, (0, 0, 0, 0, 0, 0, 0))],
                        ap.land_mode, speed_ms=0.0)
        if ap.name == "px4":  # NAV_LAND here (lat/lon NaN): AUTO.LAND
            return Plan([Step(mavlink.MAV_CMD_NAV_LAND, False, (0, 0, 0, math.nan, math.nan, math.nan,
                                                                math.nan))], ap.land_mode, speed_ms=0.0)
        return Plan([set_mode(ap, ap.land_mode)], ap.land_mode, speed_ms=0.0)
    if cmd.type == "arm":
        return Plan([Step(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, False, (1, 0, 0, 0, 0, 0, 0),
                          retry_rejected=True)], expect_armed=True)
    raise ValueError(f"unknown command type {cmd.type}")
