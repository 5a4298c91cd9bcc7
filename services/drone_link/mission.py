"""The ground side of the MAVLink mission protocol: upload a route as a mission."""

from __future__ import annotations

import time

from services.common.autopilots import Autopilot
from services.common.mavlink import mavlink


class MissionError(RuntimeError):
    pass


def mission_items(route: list[tuple[float, float, float]], family: Autopilot,
                  home: tuple[float, float, float] | None = None) -> list[tuple[int, tuple[float, float, float]]]:
    """(seq, point) of every item; ArduPilot's item 0 is home (the first point if unknown)."""
    points = list(route)
    if family.mission_offset:
        points = [home or route[0]] + points
    return list(enumerate(points))


def upload(conn, target_system: int, target_component: int, route: list[tuple[float, float, float]],
           family: Autopilot, timeout_s: float = 10.0) -> None:
    """MISSION_COUNT, then a MISSION_ITEM_INT for each MISSION_REQUEST(_INT), until MISSION_ACK."""
    items = dict(mission_items(route, family))
    conn.mav.mission_count_send(target_system, target_component, len(items))
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        msg = conn.recv_match(type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"],
                              blocking=True, timeout=0.5)
        if msg is None:
            continue
        if msg.get_type() == "MISSION_ACK":
            if msg.type != mavlink.MAV_MISSION_ACCEPTED:
                raise MissionError(f"mission refused: {msg.type}")
            return
        lat, lon, alt = items[msg.seq]
        conn.mav.mission_item_int_send(
            target_system, target_component, msg.seq, mavlink.MAV_FRAME_GLOBAL_INT,
            mavlink.MAV_CMD_NAV_WAYPOINT, 1 if msg.seq == 0 else 0, 1, 0, 2.0, 0, float("nan"),
            int(round(lat * 1e7)), int(round(lon * 1e7)), alt)
    raise MissionError("mission upload timed out")
