"""MAVLink 2 through pymavlink (the autopilot families are in ``autopilots.py``).

Import pymavlink only through this module: MAVLink 2 must be chosen before
pymavlink is first imported.
"""

from __future__ import annotations

import contextlib
import os

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

mavlink = mavutil.mavlink

RESULT_NAMES = {
    mavlink.MAV_RESULT_ACCEPTED: "accepted",
    mavlink.MAV_RESULT_TEMPORARILY_REJECTED: "temporarily_rejected",
    mavlink.MAV_RESULT_DENIED: "denied",
    mavlink.MAV_RESULT_UNSUPPORTED: "unsupported",
    mavlink.MAV_RESULT_FAILED: "failed",
    mavlink.MAV_RESULT_IN_PROGRESS: "in_progress",
}


def connect(uri: str, system_id: int, component_id: int) -> mavutil.mavfile:
    """A MAVLink 2 connection (``udpin:``, ``udpout:``, ``tcp:``, ``tcpin:``, a serial device).

    One connection attempt and no sleeping inside pymavlink: a TCP or serial link
    that fails raises OSError, and the caller retries on its own schedule without
    blocking its loop.
    """
    return mavutil.mavlink_connection(uri, source_system=system_id, source_component=component_id,
                                      dialect="ardupilotmega", autoreconnect=True, retries=0,
                                      reconnect_delay=0.1)


def close_quietly(conn: mavutil.mavfile) -> None:
    # pymavlink's TCP close fails once its port is gone.
    with contextlib.suppress(OSError, AttributeError):
        conn.close()
