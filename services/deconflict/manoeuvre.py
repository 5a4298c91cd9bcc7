"""The paper's Alg. 5 (MenouevreCA): heading, vertical change and target of one manoeuvre."""

from __future__ import annotations

from dataclasses import dataclass

from services.common.geodesy import destination, wrap_deg


@dataclass(frozen=True)
class Kinematics:
    lat: float
    lon: float
    alt_m: float
    heading_deg: float
    speed_ms: float


@dataclass(frozen=True)
class Capability:
    diversion_deg: float
    climb_ms: float
    descent_ms: float
    max_speed_ms: float


@dataclass(frozen=True)
class Target:
    lat: float
    lon: float
    alt_m: float
    heading_deg: float
    speed_ms: float
    move_m: float
    up_m: float
    down_m: float


def vertical_change(move_m: float, cap: Capability, window_s: float) -> tuple[float, float]:
    """(up, down): how far the drone can climb or descend while it moves ``move_m``.

    Bounded by the move itself and by what the climb and descent rates allow in
    the time the move takes at full speed (never less than the imminent window).
    """
    duration = max(move_m / max(cap.max_speed_ms, 0.1), window_s)
    return min(move_m, cap.climb_ms * duration), min(move_m, cap.descent_ms * duration)


def diverted_heading(me_heading: float, other_heading: float, diversion_deg: float, side: int = 0) -> float:
    """``me - diversion`` when the other's heading minus ours is negative, else ``me + diversion``.

    ``side`` (+1 right, -1 left), our addition: the side the drone already turned to is kept.
    The paper's rule reads the other's heading, and in a head-on encounter that difference sits
    at 180 degrees, where station noise flips its sign from one report to the next.
    """
    if side:
        return float(wrap_deg(me_heading + side * diversion_deg))
    diff = other_heading - me_heading
    heading = me_heading - diversion_deg if diff < 0 else me_heading + diversion_deg
    return float(wrap_deg(heading))


def manoeuvre(me: Kinematics, other: Kinematics, me_ictd: float, other_ictd: float,
              distance_m: float, cap: Capability, window_s: float = 2.5,
              min_move_m: float = 0.0, side: int = 0) -> Target:
    """The Alg. 5 target: move by the depth of the ICTZone overlap on the diverted heading.

    ``min_move_m`` puts a floor under the move so that an overlap that has only
    just begun still separates the zones (with a move of ~0 it would not); ``side``: the
    side kept (:func:`diverted_heading`).
    """
    heading = diverted_heading(me.heading_deg, other.heading_deg, cap.diversion_deg, side)
    move = max((me_ictd + other_ictd) - distance_m, min_move_m, 0.0)
    up, down = vertical_change(move, cap, window_s)
    alt = me.alt_m - down if me.alt_m < other.alt_m else me.alt_m + up
    lat, lon = destination(me.lat, me.lon, heading, move)
    return Target(float(lat), float(lon), float(alt), heading, cap.max_speed_ms, move, up, down)
