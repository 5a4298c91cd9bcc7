"""A return to the route flown by repositions, for a drone whose autopilot has no mission (pure).

The link agent says in its state whether the route is uploaded (``LinkState.mission``). A
booting autopilot refuses the upload (MAV_MISSION_NO_SPACE) and a mission can be lost in a
reboot; until it is back a ``resume`` cannot work (DO_SET_MISSION_CURRENT is denied). So a
resume to such a drone becomes a reposition to the route point, and the next point follows
each time one is reached; once the mission is there again the drone is handed back to it.
"""

from __future__ import annotations

from dataclasses import dataclass

from services.common.geodesy import haversine_scalar_m
from services.common.schemas import FlightInfo, LinkState

REACHED_M = 10.0
"""A route point counts as reached this close (a reposition settles within a few metres)."""


def mission_missing(link: LinkState | None) -> bool:
    """The link agent has a route to upload and the autopilot does not have it yet."""
    return link is not None and link.mission in ("uploading", "failed")


@dataclass
class Following:
    """A drone being flown along its route by repositions: the route index it is sent to."""

    flight: str
    index: int


def next_point(flight: FlightInfo, following: Following, lat: float, lon: float) -> int | None:
    """The index to send the drone to now (None: it is still on its way to the current one, or
    it is past the last point and stays there)."""
    route = flight.route
    if not 0 <= following.index < len(route):
        return None
    here = route[following.index]
    if haversine_scalar_m(lat, lon, here.lat, here.lon) > REACHED_M:
        return None
    return following.index + 1 if following.index + 1 < len(route) else None
