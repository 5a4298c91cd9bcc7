"""One protected drone's risk state machine and responses (ALGORITHM.md sections 3, 5, 6).

Pure: it gets the drone's twin, the other twins, the drone's registration and
flight and the time, and returns the new state, the alerts and the commands.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from services.common.config import DeconflictConfig
from services.common.geodesy import from_enu, haversine_m, speed_track, to_enu
from services.common.schemas import DroneInfo, FlightInfo, Level, Twin, Waypoint
from services.deconflict.manoeuvre import Capability, Kinematics, manoeuvre
from services.deconflict.zones import (
    ICRZ,
    PCRZ,
    RISK_NAMES,
    ZoneSettings,
    classify,
    travel_distances,
)

STALLED_RANGE_RATE_MS = 0.3
"""A PcRz pair whose distance changes slower than this is a stalemate, not a passing flight."""
MANOEUVRE_REPEAT_S = 0.5
"""While IcRz lasts the manoeuvre is renewed at most this often."""


@dataclass(frozen=True)
class Pair:
    """The risk between the protected drone and one other flight."""

    other: str
    risk: int
    p_c: float
    distance_m: float
    me_ictd: float
    me_pctd: float
    other_ictd: float
    other_pctd: float
    range_rate_ms: float = 0.0
    """How fast the distance changes (negative: closing)."""
    t_cpa_s: float = 0.0
    """Time to the closest point of approach on the present velocities (0: it is behind)."""
    cpa_h_m: float = 0.0
    """Horizontal distance at that closest approach (within the lookahead)."""
    advisory: bool = False
    """The closest approach within the lookahead comes inside the advisory distances."""


@dataclass(frozen=True)
class Response:
    """An intent to command the drone; the service turns it into a signed Command."""

    type: str
    lat: float = 0.0
    lon: float = 0.0
    alt_m: float = 0.0
    speed_ms: float = 0.0
    waypoint: int = -1
    reason: str = ""


@dataclass(frozen=True)
class Transition:
    level: Level
    previous: Level
    reason: str
    other: str = ""
    p_c: float = 0.0
    distance_m: float = 0.0


@dataclass
class DroneState:
    level: Level = "clear"
    since: float = 0.0
    last_risk_t: float = -math.inf
    """Last time any risk (PcRz or IcRz) was seen."""
    last_imminent_t: float = -math.inf
    last_manoeuvre_t: float = -math.inf
    last_advisory_t: float = -math.inf
    manoeuvre_start: Waypoint | None = None
    reference_heading: float | None = None
    """The drone's course when the manoeuvre began: every repeat diverts from it, so
    that repeated manoeuvres keep to one side instead of turning the drone in circles."""
    resume_waypoint: int = -1
    return_target: Waypoint | None = None
    """Where the drone is sent before its mission resumes (start point or rejoin point)."""
    pairs: list[Pair] = field(default_factory=list)


def zone_settings(cfg: DeconflictConfig) -> ZoneSettings:
    return ZoneSettings(cfg.t_imminent_s, cfg.t_probable_s, cfg.emergency_distance_m)


def assess(me: Twin, others: list[Twin], cfg: DeconflictConfig, now: float) -> list[Pair]:
    """Zones and risk of ``me`` against every other twin within the map of interest.

    Both are evaluated at ``now`` and at ``now + response_time`` (straight-line
    prediction from the filtered velocities); the worse of the two counts, so
    that the response lands before the zones meet (ALGORITHM.md section 1).
    """
    if not others:
        return []
    lat = np.array([o.lat for o in others])
    lon = np.array([o.lon for o in others])
    ground = haversine_m(me.lat, me.lon, lat, lon)
    near = ground <= cfg.moi_radius_m
    if not near.any():
        return []
    sel = [o for o, keep in zip(others, near, strict=True) if keep]
    pos = to_enu(lat[near], lon[near], np.array([o.alt_m for o in sel]), me.lat, me.lon, 0.0)
    vel = np.array([[o.ve, o.vn, o.vu] for o in sel])
    dt_other = np.array([now - o.t for o in sel])[:, None]
    pos_now = pos + vel * dt_other
    me_pos = np.array([0.0, 0.0, me.alt_m]) + np.array([me.ve, me.vn, me.vu]) * (now - me.t)
    me_vel = np.array([me.ve, me.vn, me.vu])
    s = zone_settings(cfg)
    me_ictd, me_pctd = travel_distances(math.hypot(me.ve, me.vn), s)
    o_ictd, o_pctd = travel_distances(np.hypot(vel[:, 0], vel[:, 1]), s)
    # Zones grow with the twins' position uncertainty (ALGORITHM.md section 7.2).
    grow = 2.0 * (me.sigma_h_m + np.array([o.sigma_h_m for o in sel]))
    isum, psum = me_ictd + o_ictd + grow, me_pctd + o_pctd + grow
    h = cfg.response_time_s
    d_now = np.linalg.norm(pos_now - me_pos, axis=1)
    d_ahead = np.linalg.norm((pos_now + vel * h) - (me_pos + me_vel * h), axis=1)
    risk_now, p_now = classify(d_now, isum, psum)
    risk_ahead, p_ahead = classify(d_ahead, isum, psum)
    risk = np.maximum(risk_now, risk_ahead)
    p_c = np.maximum(p_now, p_ahead)
    rel = pos_now - me_pos
    vrel = vel - me_vel
    range_rate = np.einsum("ij,ij->i", rel, vrel) / np.maximum(d_now, 1e-6)
    # Lookahead (ALGORITHM.md 7.1): state-based closest point of approach.
    t_cpa = np.clip(-np.einsum("ij,ij->i", rel, vrel) / np.maximum(np.einsum("ij,ij->i", vrel, vrel), 1e-9),
                    0.0, cfg.lookahead_s)
    at_cpa = rel + vrel * t_cpa[:, None]
    cpa_h = np.hypot(at_cpa[:, 0], at_cpa[:, 1])
    advisory = ((t_cpa > 0) & (cpa_h < cfg.advisory_h_m + grow) & (np.abs(at_cpa[:, 2]) < cfg.advisory_v_m)
                & (cfg.lookahead_s > 0))
    return [Pair(o.id, int(risk[i]), float(p_c[i]), float(d_now[i]), float(me_ictd),
                 float(me_pctd), float(o_ictd[i]), float(o_pctd[i]), float(range_rate[i]),
                 float(t_cpa[i]), float(cpa_h[i]), bool(advisory[i]))
            for i, o in enumerate(sel)]


def _route_enu(route: list[Waypoint], lat0: float, lon0: float) -> np.ndarray:
    return to_enu(np.array([w.lat for w in route]), np.array([w.lon for w in route]),
                  np.array([w.alt_m for w in route]), lat0, lon0)


def nearest_route_index(route: list[Waypoint], lat: float, lon: float) -> int:
    """Index of the end of the route segment nearest to a point: the next point ahead."""
    return rejoin_point(route, lat, lon)[1]


def rejoin_point(route: list[Waypoint], lat: float, lon: float) -> tuple[Waypoint, int]:
    """The nearest point of the route ahead, and the index of the waypoint after it.

    The point is the projection on the nearest segment moved ahead along the
    route by the drone's distance from it (a 45 degree rejoin), never past the
    segment's end.
    """
    if len(route) < 2:
        return route[0], 0
    pts = _route_enu(route, lat, lon)
    a, b = pts[:-1], pts[1:]
    ab = b - a
    length2 = np.maximum(np.einsum("ij,ij->i", ab[:, :2], ab[:, :2]), 1e-9)
    frac = np.clip(np.einsum("ij,ij->i", -a[:, :2], ab[:, :2]) / length2, 0, 1)
    foot = a + ab * frac[:, None]
    dist = np.linalg.norm(foot[:, :2], axis=1)
    seg = int(np.argmin(dist))
    length = math.sqrt(length2[seg])
    frac_ahead = min(1.0, frac[seg] + dist[seg] / length)
    point = a[seg] + ab[seg] * frac_ahead
    plat, plon, palt = from_enu(point, lat, lon, 0.0)
    return Waypoint(lat=float(plat), lon=float(plon), alt_m=float(palt)), seg + 1


def _heading(tw: Twin) -> float:
    return float(speed_track(tw.ve, tw.vn)[1])


def _kin(tw: Twin, now: float) -> Kinematics:
    lat, lon, alt = from_enu(np.array([tw.ve, tw.vn, tw.vu]) * (now - tw.t), tw.lat, tw.lon, tw.alt_m)
    return Kinematics(float(lat), float(lon), float(alt), _heading(tw), math.hypot(tw.ve, tw.vn))


def step(state: DroneState, me: Twin, others: list[Twin], drone: DroneInfo,
         flight: FlightInfo | None, cfg: DeconflictConfig, now: float
         ) -> tuple[DroneState, list[Transition], list[Response]]:
    """Advance one drone's state by one cycle."""
    pairs = assess(me, others, cfg, now)
    state = replace(state, pairs=pairs)
    imminent = [p for p in pairs if p.risk == ICRZ]
    # After a manoeuvre the drone waits while PcRz lasts, but not with a flight whose
    # distance no longer changes: two drones holding near each other would wait for ever.
    probable = [p for p in pairs if p.risk == PCRZ
                and (state.manoeuvre_start is None or abs(p.range_rate_ms) >= STALLED_RANGE_RATE_MS)]
    worst = max(pairs, key=lambda p: (p.risk, p.p_c), default=None)
    advisories = [p for p in pairs if p.advisory and p.risk == 0]
    if advisories:
        state.last_advisory_t = now
    if imminent or probable:
        state.last_risk_t = now
    if imminent:
        state.last_imminent_t = now
    transitions: list[Transition] = []
    responses: list[Response] = []

    def go(level: Level, reason: str, pair: Pair | None = worst) -> None:
        transitions.append(Transition(level, state.level, reason,
                                      pair.other if pair else "", pair.p_c if pair else 0.0,
                                      pair.distance_m if pair else 0.0))
        state.level, state.since = level, now

    me_kin = _kin(me, now)
    if imminent:
        target_pair = max(imminent, key=lambda p: p.p_c)
        if state.level != "imminent":
            if state.manoeuvre_start is None:
                state.manoeuvre_start = Waypoint(lat=me_kin.lat, lon=me_kin.lon, alt_m=me_kin.alt_m)
                state.reference_heading = me_kin.heading_deg
                if flight and flight.route:
                    state.resume_waypoint = nearest_route_index(flight.route, me_kin.lat, me_kin.lon)
            go("imminent", f"IcRz with {target_pair.other}", target_pair)
        if now - state.last_manoeuvre_t >= MANOEUVRE_REPEAT_S:
            other = next(o for o in others if o.id == target_pair.other)
            cap = Capability(drone.diversion_deg, drone.climb_ms, drone.descent_ms, drone.max_speed_ms)
            course = replace(me_kin, heading_deg=state.reference_heading
                             if state.reference_heading is not None else me_kin.heading_deg)
            tgt = manoeuvre(course, _kin(other, now), target_pair.me_ictd, target_pair.other_ictd,
                            target_pair.distance_m, cap, cfg.t_imminent_s, cfg.min_move_m)
            responses.append(Response("reposition", tgt.lat, tgt.lon, tgt.alt_m, tgt.speed_ms,
                                      reason=f"IcRz with {target_pair.other}: heading {tgt.heading_deg:.0f}, move {tgt.move_m:.0f} m"))
            state.last_manoeuvre_t = now
        return state, transitions, responses

    quiet_imminent = now - state.last_imminent_t >= cfg.clear_hold_s
    quiet_all = now - state.last_risk_t >= cfg.clear_hold_s
    if state.level == "imminent" and quiet_imminent:
        if not quiet_all:
            go("probable", "IcRz over; waiting while PcRz lasts")
        else:
            _start_return(state, drone, flight, me_kin, responses, go)
    elif state.level == "probable":
        if quiet_all:
            if state.manoeuvre_start is not None:
                _start_return(state, drone, flight, me_kin, responses, go)
            else:
                go("clear", "PcRz over")
    elif state.level == "returning":
        tgt = state.return_target
        reach = arrive_radius(drone, me_kin.speed_ms, cfg)
        if tgt is None or (
            haversine_m(me_kin.lat, me_kin.lon, tgt.lat, tgt.lon) <= reach
            and abs(me_kin.alt_m - tgt.alt_m) <= max(cfg.arrive_tolerance_m, reach / 4)
        ):
            responses.append(Response("resume", waypoint=state.resume_waypoint,
                                      reason="back on the route: mission resumed"))
            _end_manoeuvre(state)
            go("clear", "back on the route, mission resumed", None)
    elif probable and state.level in ("clear", "advisory"):
        go("probable", f"PcRz with {worst.other}" if worst else "PcRz")
    elif advisories and state.level == "clear":
        first = min(advisories, key=lambda p: p.t_cpa_s)
        transitions.append(Transition("advisory", state.level,
                                      f"closest approach with {first.other} in {first.t_cpa_s:.0f} s "
                                      f"at {first.cpa_h_m:.0f} m", first.other, first.p_c, first.distance_m))
        state.level, state.since = "advisory", now
    elif state.level == "advisory" and now - state.last_advisory_t >= cfg.clear_hold_s:
        go("clear", "no conflict within the lookahead", None)
    return state, transitions, responses


def arrive_radius(drone: DroneInfo, speed_ms: float, cfg: DeconflictConfig) -> float:
    """How near the return target counts as there: a fixed wing circles a point at
    its turn radius (speed / turn rate) and would otherwise never arrive."""
    if drone.model != "fixed_wing":
        return cfg.arrive_tolerance_m
    radius = speed_ms / max(math.radians(drone.turn_rate_dps), 1e-3)
    return max(cfg.arrive_tolerance_m, 1.2 * radius)


def _end_manoeuvre(state: DroneState) -> None:
    state.manoeuvre_start = None
    state.return_target = None
    state.reference_heading = None
    state.resume_waypoint = -1


def _start_return(state: DroneState, drone: DroneInfo, flight: FlightInfo | None,
                  here: Kinematics, responses: list[Response], go) -> None:
    """After the risk: hand back to the pilot, or return to the route (section 5)."""
    if drone.control == "PC":
        responses.append(Response("hold", reason="risk over: control handed back to the pilot"))
        _end_manoeuvre(state)
        go("clear", "risk over, pilot has control", None)
        return
    if flight is None or not flight.route:
        responses.append(Response("hold", reason="risk over: no route to return to"))
        _end_manoeuvre(state)
        go("clear", "risk over, holding (no route)", None)
        return
    if drone.mission == "ground" and state.manoeuvre_start is not None:
        target = state.manoeuvre_start
        why = "the manoeuvre start"
    else:
        # Air-based: the nearest route point ahead, never behind the waypoint it was flying to.
        target, index = rejoin_point(flight.route, here.lat, here.lon)
        if index < state.resume_waypoint:
            target, index = flight.route[state.resume_waypoint], state.resume_waypoint
        state.resume_waypoint = index
        why = f"the route ahead (before waypoint {index})"
    responses.append(Response("reposition", target.lat, target.lon, target.alt_m,
                              drone.max_speed_ms, reason=f"risk over: back to {why}"))
    state.return_target = target
    go("returning", f"risk over, returning to {why}", None)


__all__ = ["DroneState", "Pair", "Response", "Transition", "assess", "step", "RISK_NAMES"]
