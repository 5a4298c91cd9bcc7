"""The ground side of the MAVLink mission protocol: a route uploaded as a mission that starts
with a takeoff item, without ever blocking the link agent's loop.

The protocol (mavlink.io, "Mission Protocol"): MISSION_COUNT, then one MISSION_ITEM_INT for
each MISSION_REQUEST_INT (or the older MISSION_REQUEST) the autopilot sends, until its
MISSION_ACK. A booting ArduCopter answers MISSION_COUNT with MAV_MISSION_NO_SPACE and takes
the same upload 2 s later (SITL 4.7-dev), so a refused or silent upload is retried with a
backoff until it lands (:class:`MissionUpload`), and done again after every autopilot reboot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from services.common.autopilots import Autopilot
from services.common.mavlink import mavlink

Point = tuple[float, float, float]
ITEM_TIMEOUT_S = 2.0
"""No request or ack for this long: the attempt failed (the autopilot retries its requests
itself within about 1.5 s)."""
RETRY_S = (1.0, 2.0, 4.0, 8.0)
"""Backoff between attempts; the last one repeats until an upload lands."""


@dataclass(frozen=True)
class Item:
    seq: int
    command: int
    point: Point
    params: tuple[float, float, float, float] = (0.0, 2.0, 0.0, math.nan)
    """param1..4: for a waypoint hold time, acceptance radius, pass radius, yaw (NaN: keep)."""


def mission_items(route: list[Point], family: Autopilot) -> list[Item]:
    """Every item of the mission: ArduPilot's home item 0 (the first point: ArduPilot writes its
    own home over it), then a takeoff to the first point's altitude, then the route. Route point
    ``i`` is item ``i + family.mission_offset``."""
    if not route:
        return []
    items: list[Item] = []
    if family.name != "px4":
        items.append(Item(0, mavlink.MAV_CMD_NAV_WAYPOINT, route[0]))
    # NAV_TAKEOFF: param1 pitch (planes), param4 yaw; its point is the first route point.
    items.append(Item(len(items), mavlink.MAV_CMD_NAV_TAKEOFF, route[0], (0.0, 0.0, 0.0, math.nan)))
    for point in route:
        items.append(Item(len(items), mavlink.MAV_CMD_NAV_WAYPOINT, point))
    assert len(items) == len(route) + family.mission_offset
    return items


@dataclass
class MissionUpload:
    """One route's upload to one autopilot, driven by the agent's loop (no blocking).

    ``state``: ``pending`` (an attempt is due at ``next_try``), ``sending`` (MISSION_COUNT is
    out), ``ok`` (the autopilot's MISSION_ACK accepted it), with ``detail`` saying why the
    last attempt failed; ``attempts`` counts them.
    """

    route: list[Point]
    family: Autopilot
    state: str = "pending"
    detail: str = ""
    attempts: int = 0
    next_try: float = 0.0
    last_heard: float = 0.0
    items: list[Item] = field(default_factory=list)

    @property
    def status(self) -> str:
        """``LinkState.mission``: "ok", "failed" (the last attempt did; retrying) or "uploading"."""
        return "ok" if self.state == "ok" else "failed" if self.detail else "uploading"

    def due(self, now: float) -> bool:
        return self.state == "pending" and now >= self.next_try

    def start(self, conn, system: int, component: int, now: float) -> None:
        self.items = mission_items(self.route, self.family)
        self.state, self.last_heard = "sending", now
        self.attempts += 1
        conn.mav.mission_count_send(system, component, len(self.items),
                                    mavlink.MAV_MISSION_TYPE_MISSION)

    def on_message(self, conn, msg, system: int, component: int, now: float) -> str | None:
        """A MISSION_REQUEST(_INT) or MISSION_ACK; returns 'ok' or 'failed' when the attempt ends."""
        if self.state != "sending" or getattr(msg, "mission_type", 0) != mavlink.MAV_MISSION_TYPE_MISSION:
            return None
        self.last_heard = now
        if msg.get_type() == "MISSION_ACK":
            if msg.type == mavlink.MAV_MISSION_ACCEPTED:
                self.state, self.detail = "ok", ""
                return "ok"
            entry = mavlink.enums["MAV_MISSION_RESULT"].get(msg.type)
            return self._failed(f"refused: {entry.name if entry else msg.type}", now)
        if not 0 <= msg.seq < len(self.items):
            return self._failed(f"the autopilot asked for item {msg.seq} of {len(self.items)}", now)
        item = self.items[msg.seq]
        lat, lon, alt = item.point
        conn.mav.mission_item_int_send(
            system, component, item.seq, mavlink.MAV_FRAME_GLOBAL_INT, item.command,
            1 if item.seq == 0 else 0, 1, *item.params,
            int(round(lat * 1e7)), int(round(lon * 1e7)), alt, mavlink.MAV_MISSION_TYPE_MISSION)
        return None

    def tick(self, now: float) -> str | None:
        """'failed' when an attempt has gone silent."""
        if self.state == "sending" and now - self.last_heard > ITEM_TIMEOUT_S:
            return self._failed(f"no answer for {ITEM_TIMEOUT_S:.0f} s", now)
        return None

    def restart(self, now: float) -> None:
        """Upload again (after a reboot, or a new link)."""
        self.state, self.next_try, self.attempts = "pending", now, 0

    def _failed(self, why: str, now: float) -> str:
        self.state, self.detail = "pending", why
        self.next_try = now + RETRY_S[min(self.attempts, len(RETRY_S)) - 1]
        return "failed"
