"""MAVLink 2 through pymavlink, and the ArduPilot conventions both sides share.

Import pymavlink only through this module: MAVLink 2 must be chosen before
pymavlink is first imported.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

mavlink = mavutil.mavlink

COPTER_MODES: dict[str, int] = {
    "STABILIZE": 0, "AUTO": 3, "GUIDED": 4, "LOITER": 5, "RTL": 6, "LAND": 9, "BRAKE": 17,
}
COPTER_MODE_NAMES = {v: k for k, v in COPTER_MODES.items()}

GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = mavlink.MAV_COMP_ID_MISSIONPLANNER

RESULT_NAMES = {
    mavlink.MAV_RESULT_ACCEPTED: "accepted",
    mavlink.MAV_RESULT_TEMPORARILY_REJECTED: "temporarily_rejected",
    mavlink.MAV_RESULT_DENIED: "denied",
    mavlink.MAV_RESULT_UNSUPPORTED: "unsupported",
    mavlink.MAV_RESULT_FAILED: "failed",
    mavlink.MAV_RESULT_IN_PROGRESS: "in_progress",
}


def connect(uri: str, system_id: int, component_id: int) -> mavutil.mavfile:
    """A MAVLink 2 connection (``udpin:``, ``udpout:``, ``tcp:``, ``tcpin:``, a serial device)."""
    return mavutil.mavlink_connection(uri, source_system=system_id, source_component=component_id,
                                      dialect="ardupilotmega", autoreconnect=True)
