"""The conventions of each autopilot family, shared by the link agent and the simulator.

ArduCopter and ArduPlane number their flight modes in ``custom_mode`` (and
differently from each other); PX4 packs a main and a sub mode into it. Mission
item 0 is home on ArduPilot, so route point ``i`` is item ``i + 1``; PX4 has no
home item. (Facts checked against a real ArduCopter SITL are in the drone-link
issue; PX4's are its documented MAVLink conventions, not run here.)
"""

from __future__ import annotations

from dataclasses import dataclass

from services.common.mavlink import mavlink

ARDUCOPTER_MODES = {"STABILIZE": 0, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9,
                    "BRAKE": 17}
ARDUPLANE_MODES = {"MANUAL": 0, "AUTO": 10, "RTL": 11, "LOITER": 12, "GUIDED": 15}
# PX4: custom_mode = (sub << 24) | (main << 16); main 4 is AUTO.
PX4_MODES = {"MANUAL": (1, 0), "POSCTL": (3, 0), "HOLD": (4, 3), "MISSION": (4, 4),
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


ARDUCOPTER = Autopilot("arducopter", ARDUCOPTER_MODES, "GUIDED", "LOITER", "AUTO", "RTL", 1, False)
ARDUPLANE = Autopilot("arduplane", ARDUPLANE_MODES, "GUIDED", "LOITER", "AUTO", "RTL", 1, False)
PX4 = Autopilot("px4", _px4(PX4_MODES), "HOLD", "HOLD", "MISSION", "RTL", 0, True)
FAMILIES = {a.name: a for a in (ARDUCOPTER, ARDUPLANE, PX4)}


def from_heartbeat(autopilot: int, vehicle_type: int) -> Autopilot:
    """The family a HEARTBEAT announces."""
    if autopilot == mavlink.MAV_AUTOPILOT_PX4:
        return PX4
    if vehicle_type == mavlink.MAV_TYPE_FIXED_WING:
        return ARDUPLANE
    return ARDUCOPTER
