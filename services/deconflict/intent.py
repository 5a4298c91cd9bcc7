"""Where each flight is expected to be over the horizon: intent for registered drones, state for the rest.

A registered drone that keeps to its route is predicted along it (its
remaining waypoints at its present speed), a manoeuvring one along its
commanded resolution, a returning one to its return target and on along the
route; any other track straight on its filtered velocity (section 7.1). All as
piecewise-linear paths sampled every ``sample_s`` so that
:func:`services.deconflict.conflicts.first_conflict` is exact between samples.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from services.common.geodesy import (
    from_enu,
    haversine_scalar_m,
    plane_offset_m,
    point_to_enu,
    points_to_enu,
)
from services.common.schemas import FlightInfo, Waypoint

STRAIGHT_S = 3600.0
"""A straight prediction is a polyline this long in time (longer than any horizon)."""


@dataclass(frozen=True)
class Intent:
    """A planned path: points (lat, lon, alt) from where the flight is now, flown at one speed."""

    points: np.ndarray
    speed_ms: float
    kind: str = "state"
    """'route', 'resolution', 'return', 'hover' or 'state' (straight on the filtered velocity)."""

    @cached_property
    def _first_leg(self) -> tuple[np.ndarray, float]:
        """The first leg in the frame of its start, and its length (once per intent: the
        cycle asks both :meth:`velocity` and :meth:`bends_within` of every plan)."""
        origin, point = self.points[:2].tolist()
        d = np.array(point_to_enu(point, origin))
        return d, math.sqrt(float(d @ d))

    def velocity(self) -> np.ndarray:
        """East, north, up velocity at the start of the path."""
        if len(self.points) < 2 or self.speed_ms <= 0:
            return np.zeros(3)
        d, length = self._first_leg
        return d * (self.speed_ms / max(length, 1e-9))

    def bends_within(self, seconds: float) -> bool:
        """Whether the path turns, or ends (the drone stops there: :func:`sample` holds at the
        last point), before ``seconds`` from now: either way it is no longer the straight line
        along its first leg that the cycle's straight check assumes."""
        if len(self.points) < 2 or self.speed_ms <= 0:
            return False
        return self._first_leg[1] < self.speed_ms * seconds


def straight(lat: float, lon: float, alt: float, vel: np.ndarray) -> Intent:
    speed = float(np.linalg.norm(vel))
    if speed < 1e-6:
        return Intent(np.array([[lat, lon, alt]]), 0.0)
    end = np.asarray(vel, dtype=float) * STRAIGHT_S
    lat2, lon2, alt2 = from_enu(end, lat, lon, alt)
    return Intent(np.array([[lat, lon, alt], [float(lat2), float(lon2), float(alt2)]]), speed)


def along(points: list[Waypoint] | np.ndarray, start: tuple[float, float, float], speed: float,
          kind: str) -> Intent:
    """From ``start`` through ``points`` (Waypoints, or (lat, lon, alt) rows) at ``speed``."""
    if not isinstance(points, np.ndarray):
        points = np.array([(w.lat, w.lon, w.alt_m) if isinstance(w, Waypoint) else tuple(w) for w in points])
    rows = points.reshape(-1, 3)
    pts = np.empty((len(rows) + 1, 3))
    pts[0], pts[1:] = start, rows
    return Intent(pts, speed, kind)


def sample(intent: Intent, origin: tuple[float, float, float], times: np.ndarray) -> np.ndarray:
    """``[K, 3]`` east-north-up positions around ``origin`` at ``times`` seconds from now."""
    pts = points_to_enu(intent.points, origin)
    times = np.asarray(times, dtype=float)
    if len(pts) == 1 or intent.speed_ms <= 0:
        return np.repeat(pts[:1], len(times), axis=0)
    if len(pts) == 2:
        return _along_legs(pts[None], np.array([intent.speed_ms]), times)[0]
    seg = np.sqrt((np.diff(pts, axis=0) ** 2).sum(axis=1))
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.minimum(times * intent.speed_ms, cum[-1])
    return np.stack([np.interp(s, cum, pts[:, c]) for c in range(3)], axis=-1)


def _along_legs(pts: np.ndarray, speed: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Single legs ``pts`` ``[N, 2, 3]`` flown at ``speed`` ``[N]``, at ``times``: ``[N, K, 3]``,
    holding at each leg's end."""
    d = pts[:, 1] - pts[:, 0]
    length = np.sqrt(np.einsum("ij,ij->i", d, d))
    frac = np.minimum(times[None, :] * (speed / np.maximum(length, 1e-9))[:, None], 1.0)
    return pts[:, :1] + frac[..., None] * d[:, None, :]


def sample_many(intents: list[Intent], origin: tuple[float, float, float], times: np.ndarray) -> np.ndarray:
    """:func:`sample` of many intents around one origin at once, ``[N, K, 3]``: one pass over
    all of them padded to the longest (each padded with its last point, a segment of length 0
    that no distance flown reaches past), the segment found by counting the breakpoints below
    each distance, as ``np.interp`` does. A drone sees a few dozen planned neighbours in a
    cycle; one call each was the fast time's largest single cost at 1000 drones."""
    times = np.asarray(times, dtype=float)
    if not intents:
        return np.empty((0, len(times), 3))
    longest = max(len(it.points) for it in intents)
    geo = np.empty((len(intents), longest, 3))
    for i, it in enumerate(intents):
        n = len(it.points)
        geo[i, :n] = it.points
        geo[i, n:] = it.points[-1]
    pts = points_to_enu(geo, origin)
    if longest == 1:
        return np.repeat(pts, len(times), axis=1)
    speed = np.array([max(it.speed_ms, 0.0) for it in intents])
    if longest == 2:  # every one a single leg (a resolution, a return, a last leg)
        return _along_legs(pts, speed, times)
    seg = np.sqrt((np.diff(pts, axis=1) ** 2).sum(axis=2))  # [N, P-1]
    cum = np.concatenate([np.zeros((len(intents), 1)), np.cumsum(seg, axis=1)], axis=1)
    dist = np.minimum(times[None, :] * speed[:, None], cum[:, -1:])  # [N, K]
    j = np.minimum((cum[:, None, 1:] < dist[:, :, None]).sum(axis=2), longest - 2)  # segment of each sample
    rows = np.arange(len(intents))[:, None]
    start, length = cum[rows, j], seg[rows, j]
    frac = np.divide(dist - start, length, out=np.zeros_like(dist), where=length > 0)
    a = pts[rows, j]
    return a + frac[..., None] * (pts[rows, j + 1] - a)


def next_leg(route: list[Waypoint], leg: int, lat: float, lon: float, tolerance_m: float) -> int:
    """The waypoint a drone on its route flies to, advanced past those it has reached or passed."""
    leg = max(1, min(leg, len(route) - 1)) if len(route) > 1 else 0
    while 0 < leg < len(route) - 1:
        a, b = route[leg - 1], route[leg]
        if haversine_scalar_m(lat, lon, b.lat, b.lon) <= tolerance_m:
            leg += 1
            continue
        abe, abn = plane_offset_m(b.lat, b.lon, a.lat, a.lon)
        ape, apn = plane_offset_m(lat, lon, a.lat, a.lon)
        if ape * abe + apn * abn >= abe * abe + abn * abn:
            leg += 1
            continue
        break
    return leg


def cross_track_m(route: list[Waypoint], leg: int, lat: float, lon: float) -> float:
    """Distance from the leg ``leg - 1 -> leg`` of the route (the point itself for a 1-point route)."""
    if len(route) < 2 or leg < 1:
        w = route[0]
        return haversine_scalar_m(lat, lon, w.lat, w.lon)
    a, b = route[leg - 1], route[leg]
    abe, abn = plane_offset_m(b.lat, b.lon, a.lat, a.lon)
    ape, apn = plane_offset_m(lat, lon, a.lat, a.lon)
    frac = min(max((ape * abe + apn * abn) / max(abe * abe + abn * abn, 1e-9), 0.0), 1.0)
    return math.hypot(ape - abe * frac, apn - abn * frac)


CONFORM_HEADING_DEG = 45.0
CONFORM_SPEED_FACTOR = 1.25
"""A track conforms to its flight while it is near the route, flies along the leg (within this
angle) and no faster than its registration allows (by this factor): only then is the route its
intent. An operator who registers a manned aircraft's or an intruder's transponder as a drone
and files a route elsewhere does not get that aircraft predicted along the route (found: closest
approach 38 m instead of 110 m)."""


def route_intent(flight: FlightInfo | None, leg: int, here: tuple[float, float, float],
                 speed: float, on_route_m: float, vel: tuple[float, float] | None = None,
                 max_speed_ms: float = math.inf) -> Intent | None:
    """Along the rest of the route from ``leg`` at ``speed``; None when the track does not
    conform to it (off the route, across it, or faster than the drone can fly)."""
    if flight is None or len(flight.route) < 2 or leg < 1:
        return None
    if cross_track_m(flight.route, leg, here[0], here[1]) > on_route_m:
        return None
    if speed > max_speed_ms * CONFORM_SPEED_FACTOR:
        return None
    if vel is not None and speed > 1.0:
        a, b = flight.route[leg - 1], flight.route[leg]
        abe, abn = plane_offset_m(b.lat, b.lon, a.lat, a.lon)
        norm = math.hypot(abe, abn) * speed
        if norm > 0 and (abe * vel[0] + abn * vel[1]) / norm < math.cos(math.radians(CONFORM_HEADING_DEG)):
            return None
    return along(route_points(flight.route)[leg:], here, speed, "route")


_ROUTE_POINTS: dict[int, tuple[list[Waypoint], np.ndarray]] = {}
ROUTE_POINTS_KEPT = 20_000
"""Routes whose points are kept as arrays (far more than a shard's active flights)."""


def route_points(route: list[Waypoint]) -> np.ndarray:
    """A route's (lat, lon, alt) rows, made once per route list: every protected drone's intent
    and every neighbour's planned path is built along its route each cycle (at 1000 drones one
    array of Waypoints each was a tenth of fast time). Keyed by the list's identity, the list
    held with it (its id cannot be reused while it is here); a flight changed in the registry
    is a new list. Read only."""
    held = _ROUTE_POINTS.get(id(route))
    if held is not None and held[0] is route and len(held[1]) == len(route):
        return held[1]
    if len(_ROUTE_POINTS) >= ROUTE_POINTS_KEPT:
        _ROUTE_POINTS.clear()
    arr = np.array([(w.lat, w.lon, w.alt_m) for w in route], dtype=float).reshape(-1, 3)
    arr.flags.writeable = False
    _ROUTE_POINTS[id(route)] = (route, arr)
    return arr
