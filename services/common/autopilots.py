"""The conventions of each autopilot family, shared by the link agent and the simulator.

ArduCopter and ArduPlane number their flight modes in ``custom_mode`` (and
differently from each other); PX4 packs a main and a sub mode into it.

Missions start with a takeoff item, as each family expects (ArduCopter refuses AUTO on
the ground without one: "Auto: Missing Takeoff Cmd", seen in SITL 4.7-dev; PX4's
MIS_TKO_LAND_REQ asks for one). Mission item 0 is home on ArduPilot and item 1 the
takeoff, so route point ``i`` is item ``i + 2``; PX4 has no home item, so its takeoff is
item 0 and route point ``i`` is item ``i + 1``.

Where each fact comes from:

- ArduCopter ``GCS_MAVLINK_Copter::handle_command_int_do_reposition`` ignores param1
  (the speed) of DO_REPOSITION: asking 6 m/s flew 10.1 m/s in SITL. Its speed is set with
  DO_CHANGE_SPEED (``handle_MAV_CMD_DO_CHANGE_SPEED``: ``flightmode->set_speed_xy_cms``,
  which only AUTO, GUIDED and RTL take: MAV_RESULT_FAILED in LOITER), and a mode change
  resets it to WPNAV_SPEED (5 m/s became 9.9 in AUTO in SITL).
- ArduCopter ``handle_MAV_CMD_NAV_TAKEOFF``: frame GLOBAL_RELATIVE_ALT (COMMAND_LONG is
  mapped to it), param7 the height above home; ``do_user_takeoff`` needs the motors armed,
  the copter landed and a mode with a user takeoff (GUIDED), else MAV_RESULT_FAILED.
- ArduCopter ``MAV_CMD_NAV_LAND``/LAND mode; LOITER follows the pilot's throttle stick, so
  with no pilot it sinks (30 m to 12 m in 8 s in SITL): hold is GUIDED at the current point.
- PX4 (its MAVLink command handling in ``Commander`` and ``Navigator``, not run here):
  DO_REPOSITION reads param1 as the ground speed and flies in Hold (AUTO.LOITER), which
  holds its altitude; NAV_TAKEOFF takes param7 as an AMSL altitude and switches to
  AUTO.TAKEOFF; NAV_LAND switches to AUTO.LAND.
- ArduPlane (not run here): takeoff is the mission's takeoff item in AUTO; LOITER circles
  at its altitude; a landing is the mission's landing sequence (DO_LAND_START).
"""

from __future__ import annotations

from dataclasses import dataclass

from services.common.mavlink import mavlink

ARDUCOPTER_MODES = {"STABILIZE": 0, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9,
                    "BRAKE": 17}
ARDUPLANE_MODES = {"MANUAL": 0, "AUTO": 10, "RTL": 11, "LOITER": 12, "TAKEOFF": 13, "GUIDED": 15}
# PX4: custom_mode = (sub << 24) | (main << 16); main 4 is AUTO.
PX4_MODES = {"MANUAL": (1, 0), "POSCTL": (3, 0), "TAKEOFF": (4, 2), "HOLD": (4, 3), "MISSION": (4, 4),
             "RTL": (4, 5), "LAND": (4, 6), "OFFBOARD": (6, 0)}


@dataclass(frozen=True)
class Autopilot:
    """One family's modes and numbering; ``hold`` etc. are our names for its modes."""

    name: str
    modes: dict[str, int]
    """Our mode name to the family's ``custom_mode`` value."""
    reposition_mode: str
    hold_mode: str
    mission_mode: str
    rtl_mode: str
    mission_offset: int
    """Mission item of route point 0."""
    reposition_as_long: bool
    """Whether DO_REPOSITION is accepted as COMMAND_LONG (ArduPilot: only COMMAND_INT)."""
    land_mode: str
    """The mode a landing shows (ArduPlane lands in AUTO, along its mission's landing)."""
    takeoff_mode: str
    """The mode a takeoff is flown in."""
    reposition_reads_speed: bool
    """Whether DO_REPOSITION's param1 sets the speed (PX4); else DO_CHANGE_SPEED follows it."""
    speed_modes: frozenset[str]
    """The modes in which DO_CHANGE_SPEED is taken."""

    def mode_name(self, custom_mode: int) -> str:
        for name, value in self.modes.items():
            if value == custom_mode:
                return name
        return str(custom_mode)

    def set_mode_params(self, mode: str) -> tuple[float, float, float]:
        """DO_SET_MODE param1..3 for a mode."""
        value = self.modes[mode]
        if self.name == "px4":
            return (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, (value >> 16) & 0xFF, (value >> 24) & 0xFF)
        return (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, value, 0)

    def mode_from_params(self, p2: float, p3: float) -> int:
        if self.name == "px4":
            return (int(p3) << 24) | (int(p2) << 16)
        return int(p2)


def _px4(modes: dict[str, tuple[int, int]]) -> dict[str, int]:
    return {k: (sub << 24) | (main << 16) for k, (main, sub) in modes.items()}


ARDUCOPTER = Autopilot("arducopter", ARDUCOPTER_MODES, "GUIDED", "LOITER", "AUTO", "RTL", 2, False,
                        "LAND", "GUIDED", False, frozenset({"AUTO", "GUIDED", "RTL"}))
ARDUPLANE = Autopilot("arduplane", ARDUPLANE_MODES, "GUIDED", "LOITER", "AUTO", "RTL", 2, False,
                       "AUTO", "AUTO", False, frozenset({"AUTO", "GUIDED", "RTL", "LOITER"}))
PX4 = Autopilot("px4", _px4(PX4_MODES), "HOLD", "HOLD", "MISSION", "RTL", 1, True,
                "LAND", "TAKEOFF", True, frozenset({"MISSION", "HOLD"}))
FAMILIES = {a.name: a for a in (ARDUCOPTER, ARDUPLANE, PX4)}


def from_heartbeat(autopilot: int, vehicle_type: int) -> Autopilot:
    """The family a HEARTBEAT announces."""
    if autopilot == mavlink.MAV_AUTOPILOT_PX4:
        return PX4
    if vehicle_type == mavlink.MAV_TYPE_FIXED_WING:
        return ARDUPLANE
    return ARDUCOPTER
