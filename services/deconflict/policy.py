"""One protected drone's risk state machine and responses (ALGORITHM.md sections 3 to 7).

Pure: it gets the drone's :class:`Situation` (the cycle's traffic picture, its
rows of the pair table, its registration and flight, the other registered
drones' plans and the geofences) and returns the new state, the alerts and
the commands. Two layers:

- the tactical lookahead (section 7): a predicted loss of separation within
  ``resolve_horizon_s`` on the planned paths starts a resolution from the
  sweep of :mod:`services.deconflict.resolve` (fully autonomous drones; a
  pilot gets it as an advisory), kept while needed and ended by the return
  once the way back is clear over the horizon;
- the paper's layer (sections 3, 5, 6), as the last line: IcRz starts the
  Alg. 5 manoeuvre (with the cFz/cRLz sweep), repeated while IcRz lasts; then
  the drone waits while PcRz lasts and returns (ground: to the manoeuvre
  start; air: to the route ahead) or hands control back to its pilot.

Levels: clear -> advisory -> manoeuvring | probable -> imminent -> returning,
each change an alert with its reason; every step down waits ``clear_hold_s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from services.common.config import DeconflictConfig
from services.common.geodesy import (
    from_enu,
    haversine_scalar_m,
    heading_offset_deg,
    plane_offset_m,
    to_enu,
)
from services.common.schemas import (
    DroneInfo,
    FlightInfo,
    GeofenceInfo,
    GuidanceBands,
    Level,
    Twin,
    Waypoint,
)
from services.deconflict.bands import beyond_diversion, guidance_bands
from services.deconflict.bands import summary as bands_summary
from services.deconflict.intent import (
    Intent,
    along,
    next_leg,
    route_intent,
    route_points,
    sample,
    sample_many,
    straight,
)
from services.deconflict.manoeuvre import Capability, Kinematics, manoeuvre
from services.deconflict.picture import (
    PairTable,
    Picture,
    assess_pairs,
    build_picture,
    neighbours,
    relative,
)
from services.deconflict.resolve import (
    detect_samples,
    icrz_target,
    path_conflicts,
    plan_horizon_s,
    sample_times,
    sweep,
)
from services.deconflict.zones import ICRZ, PCRZ, RISK_NAMES

STALLED_RANGE_RATE_MS = 0.3
"""A PcRz pair whose distance changes slower than this is a stalemate, not a passing flight."""
MANOEUVRE_REPEAT_S = 0.5
"""While IcRz lasts the manoeuvre is renewed at most this often."""
RENEW_AHEAD = 2.0
"""A resolution's target lies this many planning horizons ahead on its heading..."""
RENEW_BEFORE = 1.0
"""...and is moved ahead only once the drone is this many horizons from it: one renewal a
horizon at most, and none in most encounters (each is a MAVLink exchange and a log line)."""
REPLAN_COST_GAIN = 5.0
"""A resolution that still keeps separation is eased only to one this much cheaper (a sweep
step is 10 degrees: one step less counts; 3, 5 and 15 were measured, 3 and 5 alike and 15
gave back 10-60% less path; ``CHANGE_MARGIN_M`` and the review period keep it from flapping)."""
SAME_HEADING_DEG = 5.0
"""A new manoeuvre within this of the one flown (and of its speed and altitude)... (half the
sweep's 10 degree step: the next step is a different manoeuvre, where 10 here once kept a
blocked plan in the air for 7 s because its better neighbour counted as the same)"""
SAME_SPEED_MS = 1.0
SAME_ALT_M = 3.0
"""...is the same one: it is not sent again."""
HOVER_MS = 0.5
WAY_BACK_CHECK_S = 1.0
"""A manoeuvring drone looks for a clear way back this often (it must stay clear for clear_hold_s)..."""
WAY_BACK_MAX_S = 2.0
"""...and, while the way stays blocked, twice as long after each blocked look, up to this: most
looks find it blocked (the conflict is still ahead), and a look is a full path check."""
UNREACHABLE_SLACK_M = 1.0
"""Slack on :meth:`Situation.paths_among`'s reach bound (the bound's start point and the
plan's sampled start differ by rounding)."""
CHANGE_MARGIN_M = 10.0
"""A return or a cheaper replan must keep this much more than the minimum: no flapping at the edge."""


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
    """Time to the closest point of approach on the intended velocities (0: it is behind)."""
    cpa_h_m: float = 0.0
    """Horizontal distance at that closest approach (within the lookahead)."""
    advisory: bool = False
    """The closest approach within the lookahead comes inside the advisory distances."""
    t_conflict_s: float = math.inf
    """First predicted loss of separation on straight intended velocities (inf: none)."""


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
    leg: int = -1
    """The route waypoint the drone is flying to (-1: not known yet)."""
    plan: Intent | None = None
    """The resolution being flown (lookahead layer)."""
    plan_cost: float = 0.0
    plan_t: float = -math.inf
    way_back_clear_since: float | None = None
    way_back_checked_t: float = -math.inf
    way_back_wait_s: float = WAY_BACK_CHECK_S
    suggested: str = ""
    """The last resolution advised to a pilot (so it is said once)."""
    side: int = 0
    """The side of the manoeuvre in progress (+1 right, -1 left, 0 none yet): kept while it
    still resolves the conflict (``resolve.SIDE_CHANGE_COST``)."""
    kind: str = ""
    """The kind of the resolution in progress ('turn', 'slow', 'climb', ...)."""
    side_changes: int = 0
    """Times the manoeuvre changed side (each said in the command's reason)."""
    icrz_heading: float | None = None
    """The last IcRz target sent: its heading, altitude and position (a repeat that would send
    the same target again is not sent)."""
    icrz_alt_m: float = 0.0
    icrz_lat: float = 0.0
    icrz_lon: float = 0.0
    pairs: list[Pair] = field(default_factory=list)


@dataclass
class Situation:
    """Everything one drone's step reads, prepared by the cycle."""

    now: float
    pic: Picture
    row: int
    table: PairTable
    rows: np.ndarray
    """This drone's rows of ``table``."""
    drone: DroneInfo
    flight: FlightInfo | None
    cfg: DeconflictConfig
    plans: dict[str, Intent] = field(default_factory=dict)
    """Other registered drones' planned paths (updated as the cycle plans them)."""
    fences: list[GeofenceInfo] = field(default_factory=list)
    straight: tuple[np.ndarray, np.ndarray] | None = None
    """This drone's rows of the cycle's batched straight paths and their prefilter."""
    on_slot: bool = True
    """Whether the drone's sampled path checks are due in this cycle: its own slot, a near
    conflict or IcRz (``cycle.urgent_rows``), or a pair across a shard border. A returning drone
    is stepped every cycle to see it arrive, but its way back is sampled only when due, as every
    other drone's path is: between slots the cycle's straight check along its intent still
    runs, and any conflict it finds within half the horizon makes the drone due at once."""
    _paths: tuple | None = None
    _bands: GuidanceBands | None = None

    def guidance(self) -> GuidanceBands:
        """This drone's guidance bands against the same neighbours' paths its sweep uses
        (computed once per step: the pilot's advisory and the published bands are one)."""
        if self._bands is None:
            paths, h_min, v_min, _ids = self.others_paths()
            self._bands = guidance_bands(self.pic.vel[self.row], self.drone, paths, h_min, v_min, self.cfg,
                                         self.now, self.pic.twins[self.row].region)
        return self._bands

    @property
    def may_conflict(self) -> bool:
        """Whether the sampled path check can find anything the straight check did not: a
        predicted conflict already, or a planned path (its own or a neighbour's) that turns."""
        t, r = self.table, self.rows
        return bool(np.isfinite(t.t_conflict_s[r]).any() or self.pic.bends[self.row]
                    or self.pic.bends[t.other[r]].any())

    @property
    def here(self) -> tuple[float, float, float]:
        p = self.pic
        return float(p.lat[self.row]), float(p.lon[self.row]), float(p.alt[self.row])

    @property
    def pair_rows(self) -> np.ndarray:
        """The rows of ``table`` with something to say: a risk, an advisory or a predicted conflict."""
        t, r = self.table, self.rows
        return r[(t.risk[r] > 0) | t.advisory[r] | np.isfinite(t.t_conflict_s[r])]

    def advisory_held(self) -> bool:
        """Whether a pair without a risk still meets the wider condition that keeps an advisory
        raised (:func:`services.deconflict.picture.advisory_distance_m`)."""
        t, r = self.table, self.rows
        return bool((t.advisory_held[r] & (t.risk[r] == 0)).any())

    def pairs(self) -> list[Pair]:
        t, r = self.table, self.pair_rows
        return [Pair(self.pic.twins[int(t.other[i])].id, int(t.risk[i]), float(t.p_c[i]),
                     float(t.distance_m[i]), float(t.me_ictd[i]), float(t.me_pctd[i]),
                     float(t.other_ictd[i]), float(t.other_pctd[i]), float(t.range_rate_ms[i]),
                     float(t.t_cpa_s[i]), float(t.cpa_h_m[i]), bool(t.advisory[i]),
                     float(t.t_conflict_s[i])) for i in r]

    def others_paths(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
        """The planned path around this drone ``[N, K, 3]`` of every neighbour that any of its
        own paths could meet, the minima, the ids (computed once per step)."""
        if self._paths is None:
            self._paths = self.paths_among(np.arange(len(self.rows)))
        return self._paths

    def changed_neighbours(self) -> np.ndarray | None:
        """For a drone flying the plan the cycle's intents were made from (its route, its
        resolution or its return: what ``pic.intent`` holds for it), whose own path does not bend
        and whose straight check found no conflict: the neighbours (indices into ``rows``) whose
        planned paths are not the straight lines along their intents the cycle's straight check
        used (bending, or replanned in this cycle). Only they can hold a conflict that check did
        not see. None where every neighbour must be sampled."""
        t, r = self.table, self.rows
        other = t.other[r]
        replanned = self._replanned(other)
        if (replanned is None or self.pic.bends[self.row] or np.isfinite(t.t_conflict_s[r]).any()):
            return None
        return np.flatnonzero(self.pic.bends[other] | replanned)

    def _replanned(self, other: np.ndarray) -> np.ndarray | None:
        """Which of these tracks are drones planned in this cycle (so not on the picture's
        intent); None outside a cycle (``plans`` a plain dict, no straight plans known)."""
        if self.pic.replanned is None or self.pic.straight_plan is None:
            return None  # (cycle.Plans keeps pic.replanned; policy.situation passes a dict)
        return self.pic.replanned[other]

    def paths_among(self, sel: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
        """:meth:`others_paths` of the neighbours ``sel`` (indices into ``rows``) alone."""
        times = sample_times(self.cfg)
        rows = self.rows[sel]
        other = self.table.other[rows]
        h_min, v_min = self.table.h_min_m[rows], self.table.v_min_m[rows]
        if self.straight is not None:
            paths, keep = self.straight[0][sel], self.straight[1][sel]
        else:
            paths, keep = straight_paths(self.pic, np.full(len(other), self.row), other, h_min,
                                         np.array([self.drone.max_speed_ms]), times)
        registered = np.flatnonzero(self.pic.registered[other])
        # A drone on a long straight leg, not replanned in this cycle, flies the line along its
        # intent: that is its plan's sample, without making and sampling the plan.
        replanned = self._replanned(other[registered]) if len(registered) else None
        if replanned is not None:
            straight = self.pic.straight_plan[other[registered]] & ~replanned
            on_line = registered[straight]
            paths[on_line] += (self.pic.intent[other[on_line]] - self.pic.vel[other[on_line]])[:, None, :] \
                * times[None, :, None]
            registered_planned = registered[~straight]
        else:
            registered_planned = registered
        planned = [(int(k), self.plans.get(self.pic.twins[int(other[k])].drone or "")) for k in registered_planned]
        planned = [(k, plan) for k, plan in planned if plan is not None]
        mine = max(self.drone.max_speed_ms, float(np.linalg.norm(self.pic.vel[self.row]))) * times
        beyond: list[int] = []
        if planned:
            # A plan flown at s m/s is never farther than s t from where its drone is now, so a
            # neighbour that cannot come within the minimum even so (at the horizon's end, where
            # both reaches are largest) is not kept whatever its plan: it is not sampled.
            at = np.array([k for k, _p in planned])
            d0 = np.hypot(paths[at, 0, 0], paths[at, 0, 1])
            far = d0 - np.array([max(p.speed_ms, 0.0) for _k, p in planned]) * times[-1] - mine[-1] \
                > h_min[at] + UNREACHABLE_SLACK_M
            beyond = at[far].tolist()
            near = [(k, p) for (k, p), f in zip(planned, far.tolist(), strict=True) if not f]
            if near:
                paths[[k for k, _p in near]] = sample_many([p for _k, p in near], self.here, times)
        if len(registered):
            gap = np.hypot(paths[registered, :, 0], paths[registered, :, 1]) - mine[None, :]
            keep[registered] = (gap <= h_min[registered, None]).any(axis=1)
            keep[beyond] = False
        return paths[keep], h_min[keep], v_min[keep], [self.pic.twins[int(o)].id for o in other[keep]]


def straight_paths(pic: Picture, me: np.ndarray, other: np.ndarray, h_min: np.ndarray,
                   max_speed: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every pair's straight relative path ``[P, K, 3]`` (the other around ``me``), and which
    can meet any path of ``me``: none of them gets farther than its top speed allows, so a
    flight that never comes within that (plus the minimum) of where it is now cannot."""
    rel = relative(pic, me, other)
    v = pic.vel[other]
    # By column: contiguous [P, K] arrays, not strided views of [P, K, 3].
    px, py = rel[:, 0, None] + v[:, 0, None] * times[None, :], rel[:, 1, None] + v[:, 1, None] * times[None, :]
    paths = np.empty((len(other), len(times), 3))
    paths[..., 0], paths[..., 1] = px, py
    paths[..., 2] = rel[:, 2, None] + v[:, 2, None] * times[None, :]
    reach = np.maximum(max_speed, np.linalg.norm(pic.vel[me], axis=1))[:, None] * times[None, :]
    return paths, (np.sqrt(px * px + py * py) - reach <= h_min[:, None]).any(axis=1)


def _kin(sit: Situation) -> Kinematics:
    v = sit.pic.vel[sit.row]
    lat, lon, alt = sit.here
    return Kinematics(lat, lon, alt, math.degrees(math.atan2(v[0], v[1])) % 360.0, math.hypot(v[0], v[1]))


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
    # Plain floats: routes are short and this runs for every drone that returns.
    pts = [(*plane_offset_m(w.lat, w.lon, lat, lon), w.alt_m) for w in route]
    best = None
    for k in range(len(pts) - 1):
        (ae, an, au), (be, bn, bu) = pts[k], pts[k + 1]
        de, dn = be - ae, bn - an
        length2 = max(de * de + dn * dn, 1e-9)
        frac = min(max(-(ae * de + an * dn) / length2, 0.0), 1.0)
        dist = math.hypot(ae + de * frac, an + dn * frac)
        if best is None or dist < best[0]:
            best = (dist, k, frac, length2)
    dist, seg, frac, length2 = best
    (ae, an, au), (be, bn, bu) = pts[seg], pts[seg + 1]
    ahead = min(1.0, frac + dist / math.sqrt(length2))
    plat, plon, palt = from_enu(np.array([ae + (be - ae) * ahead, an + (bn - an) * ahead, au + (bu - au) * ahead]),
                                lat, lon, 0.0)
    return Waypoint(lat=float(plat), lon=float(plon), alt_m=float(palt)), seg + 1


def cruise_speed(drone: DroneInfo, flight: FlightInfo | None) -> float:
    return min(flight.speed_ms if flight else drone.max_speed_ms, drone.max_speed_ms)


def track_leg(state: DroneState, sit: Situation) -> None:
    """Keep ``state.leg`` on the waypoint the drone is flying to, while it follows its route."""
    f = sit.flight
    if f is None or len(f.route) < 2 or state.level not in ("clear", "advisory", "probable"):
        return
    lat, lon, _alt = sit.here
    if state.leg < 1:
        state.leg = nearest_route_index(f.route, lat, lon)
    state.leg = next_leg(f.route, state.leg, lat, lon, sit.cfg.arrive_tolerance_m)


def intent_of(state: DroneState, here: tuple[float, float, float], vel: np.ndarray, drone: DroneInfo,
              flight: FlightInfo | None, cfg: DeconflictConfig) -> Intent:
    """Where the drone is expected to fly, given what it was told (section 7.1, intent)."""
    if state.level == "manoeuvring" and state.plan is not None:
        points = state.plan.points.copy()  # from here on (an Intent made directly: a hot path)
        points[0] = here
        return Intent(points, state.plan.speed_ms, state.plan.kind)
    if state.level == "returning" and state.return_target is not None:
        tgt = state.return_target
        tail = route_points(flight.route)[max(state.resume_waypoint, 0):] if flight and flight.route else ()
        points = np.empty((len(tail) + 1, 3))
        points[0], points[1:] = (tgt.lat, tgt.lon, tgt.alt_m), tail
        return along(points, here, cruise_speed(drone, flight), "return")
    speed = math.hypot(vel[0], vel[1])
    if state.level in ("clear", "advisory", "probable"):
        if speed < HOVER_MS:
            return Intent(np.array([here]), 0.0, "hover")
        planned = route_intent(flight, state.leg, here, speed, cfg.on_route_m, (float(vel[0]), float(vel[1])),
                               drone.max_speed_ms)
        if planned is not None:
            return planned
    return straight(*here, vel)


def _heading_to(here: tuple[float, float, float], target: Waypoint) -> float:
    e, n, _u = to_enu(target.lat, target.lon, target.alt_m, here[0], here[1], here[2])
    return math.degrees(math.atan2(e, n)) % 360.0


def preferred(state: DroneState, sit: Situation, kin: Kinematics) -> float:
    """The course resolutions are measured from: the route leg's, or the drone's own without a route."""
    f = sit.flight
    if f is not None and len(f.route) >= 2:
        leg = state.resume_waypoint if state.resume_waypoint >= 1 else state.leg
        if leg < 1:
            leg = nearest_route_index(f.route, *sit.here[:2])
        a, b = f.route[leg - 1], f.route[min(leg, len(f.route) - 1)]
        return _heading_to((a.lat, a.lon, a.alt_m), b)
    return kin.heading_deg


def step_situation(state: DroneState, sit: Situation) -> tuple[DroneState, list[Transition], list[Response]]:
    """Advance one drone's state by one cycle."""
    cfg, now, drone = sit.cfg, sit.now, sit.drone
    pairs = sit.pairs()
    state.pairs = pairs
    track_leg(state, sit)
    imminent = [p for p in pairs if p.risk == ICRZ]
    # After a manoeuvre the drone waits while PcRz lasts, but not with a flight whose
    # distance no longer changes: two drones holding near each other would wait for ever.
    probable = [p for p in pairs if p.risk == PCRZ
                and (state.manoeuvre_start is None or abs(p.range_rate_ms) >= STALLED_RANGE_RATE_MS)]
    worst = max(pairs, key=lambda p: (p.risk, p.p_c), default=None)
    advisories = [p for p in pairs if p.advisory and p.risk == 0]
    if advisories or (state.level == "advisory" and sit.advisory_held()):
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

    kin = _kin(sit)
    if imminent:
        _imminent(state, sit, kin, imminent, responses, go)
        return state, transitions, responses

    lookahead = cfg.resolve_lookahead and len(sit.rows) > 0
    quiet_imminent = now - state.last_imminent_t >= cfg.clear_hold_s
    quiet_all = now - state.last_risk_t >= cfg.clear_hold_s
    if state.level == "imminent" and quiet_imminent:
        if not quiet_all:
            go("probable", "IcRz over; waiting while PcRz lasts")
        else:
            _way_back(state, sit, kin, responses, go)
    elif state.level == "probable" and state.manoeuvre_start is not None:
        if quiet_all:
            _way_back(state, sit, kin, responses, go)
    elif state.level == "manoeuvring":
        _resolving(state, sit, kin, responses, go)
    elif state.level == "returning":
        if lookahead and sit.on_slot and sit.may_conflict and _blocked(state, sit, among=sit.changed_neighbours()):
            _resolve(state, sit, kin, responses, go, "the way back is not clear")
            return state, transitions, responses
        tgt = state.return_target
        reach = arrive_radius(drone, kin.speed_ms, cfg)
        if tgt is None or (
            haversine_scalar_m(kin.lat, kin.lon, tgt.lat, tgt.lon) <= reach
            and abs(kin.alt_m - tgt.alt_m) <= max(cfg.arrive_tolerance_m, reach / 4)
        ):
            responses.append(Response("resume", waypoint=state.resume_waypoint,
                                      reason="back on the route: mission resumed"))
            state.leg = state.resume_waypoint
            _end_manoeuvre(state)
            go("clear", "back on the route, mission resumed", None)
    elif lookahead and sit.may_conflict and _blocked(state, sit, among=sit.changed_neighbours()):
        if drone.control == "FA":
            _resolve(state, sit, kin, responses, go, "")
        else:
            _advise_pilot(state, sit, kin, go)
    elif probable and state.level in ("clear", "advisory"):
        go("probable", f"PcRz with {worst.other}" if worst else "PcRz")
    elif state.level == "probable" and quiet_all:
        go("clear", "PcRz over")
    elif advisories and state.level == "clear":
        first = min(advisories, key=lambda p: p.t_cpa_s)
        transitions.append(Transition("advisory", state.level,
                                      f"closest approach with {first.other} in {first.t_cpa_s:.0f} s "
                                      f"at {first.cpa_h_m:.0f} m", first.other, first.p_c, first.distance_m))
        state.level, state.since = "advisory", now
    elif state.level == "advisory" and now - state.last_advisory_t >= cfg.clear_hold_s:
        go("clear", "no conflict within the lookahead", None)
        state.suggested = ""
    return state, transitions, responses


# -- the paper's layer ---------------------------------------------------------------------
def _imminent(state: DroneState, sit: Situation, kin: Kinematics, imminent: list[Pair],
              responses: list[Response], go) -> None:
    """IcRz: the Alg. 5 manoeuvre, its target swept for cFz/cRLz, repeated while IcRz lasts."""
    cfg, now, drone, flight = sit.cfg, sit.now, sit.drone, sit.flight
    target_pair = max(imminent, key=lambda p: p.p_c)
    if state.level != "imminent":
        if state.manoeuvre_start is None:
            state.manoeuvre_start = Waypoint(lat=kin.lat, lon=kin.lon, alt_m=kin.alt_m)
            state.reference_heading = kin.heading_deg
            if flight and flight.route:
                state.resume_waypoint = nearest_route_index(flight.route, kin.lat, kin.lon)
        state.plan = None
        state.icrz_heading = None  # a new IcRz episode always commands
        go("imminent", f"IcRz with {target_pair.other}", target_pair)
    if now - state.last_manoeuvre_t < MANOEUVRE_REPEAT_S:
        return
    state.last_manoeuvre_t = now
    k = next(i for i, p in enumerate(state.pairs) if p.other == target_pair.other)
    o_row = int(sit.table.other[sit.pair_rows[k]])
    o_vel = sit.pic.vel[o_row]
    other = Kinematics(float(sit.pic.lat[o_row]), float(sit.pic.lon[o_row]), float(sit.pic.alt[o_row]),
                       math.degrees(math.atan2(o_vel[0], o_vel[1])) % 360.0, math.hypot(o_vel[0], o_vel[1]))
    cap = Capability(drone.diversion_deg, drone.climb_ms, drone.descent_ms, drone.max_speed_ms)
    course = replace(kin, heading_deg=state.reference_heading if state.reference_heading is not None
                     else kin.heading_deg)
    tgt = manoeuvre(course, other, target_pair.me_ictd, target_pair.other_ictd,
                    target_pair.distance_m, cap, cfg.t_imminent_s, cfg.min_move_m, state.side)
    t = sit.table
    rows = sit.rows
    rel = relative(sit.pic, np.full(len(rows), sit.row), t.other[rows])
    vel_rel = sit.pic.vel[t.other[rows]] - sit.pic.vel[sit.row]
    choice = icrz_target(tgt.heading_deg, tgt.alt_m, tgt.move_m, tgt.speed_ms, kin.alt_m, course.heading_deg,
                         rel, vel_rel, t.me_ictd[rows] + t.other_ictd[rows] + t.grow_m[rows],
                         t.me_pctd[rows] + t.other_pctd[rows] + t.grow_m[rows], drone, sit.here, now,
                         sit.fences, keep_side=state.side)
    if choice is None:
        responses.append(Response("hold", reason=f"IcRz with {target_pair.other}: manoeuvre cancelled, "
                                                 "every target would enter a geofence; holding"))
        return
    lat, lon, _alt = from_enu(np.array([choice.east_m, choice.north_m, 0.0]), kin.lat, kin.lon, 0.0)
    if _same_icrz_target(state, choice, kin, cfg):
        return  # the target in flight still stands: a repeat would be the same command again
    flipped = _take_side(state, choice.side)
    state.icrz_heading, state.icrz_alt_m = choice.heading_deg, choice.alt_m
    state.icrz_lat, state.icrz_lon = float(lat), float(lon)
    fenced = f"; geofence {', '.join(choice.blocked)} avoided" if choice.blocked else ""
    responses.append(Response("reposition", float(lat), float(lon), choice.alt_m, tgt.speed_ms,
                              reason=f"IcRz with {target_pair.other}: heading {choice.heading_deg:.0f}, "
                                     f"move {tgt.move_m:.0f} m, target in {choice.zone}{fenced}{flipped}"))


def _same_icrz_target(state: DroneState, choice, kin: Kinematics, cfg: DeconflictConfig) -> bool:
    """Whether an IcRz repeat would send what the drone is already flying to, and it is not there."""
    if state.icrz_heading is None:
        return False
    turn = abs(float(heading_offset_deg(choice.heading_deg, state.icrz_heading)))
    away = haversine_scalar_m(kin.lat, kin.lon, state.icrz_lat, state.icrz_lon)
    return turn < SAME_HEADING_DEG and abs(choice.alt_m - state.icrz_alt_m) < SAME_ALT_M \
        and away > cfg.arrive_tolerance_m


def _take_side(state: DroneState, side: int) -> str:
    """Record the side a manoeuvre is flown to; a change of side is counted and said."""
    if not side:
        return ""
    if state.side and side != state.side:
        state.side_changes += 1
        state.side = side
        return f"; changes side to the {'right' if side > 0 else 'left'} (nothing on the other side is clear)"
    state.side = side
    return ""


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
    state.plan = None
    state.side, state.kind, state.icrz_heading = 0, "", None
    state.way_back_clear_since = None
    state.way_back_wait_s = WAY_BACK_CHECK_S


def _return_target(state: DroneState, sit: Situation, here: Kinematics) -> tuple[Waypoint, str]:
    """Ground-based: the manoeuvre start; air-based: the nearest route point ahead (section 5)."""
    flight = sit.flight
    if sit.drone.mission == "ground" and state.manoeuvre_start is not None:
        return state.manoeuvre_start, "the manoeuvre start"
    # Air-based: the nearest route point ahead, never behind the waypoint it was flying to.
    target, index = rejoin_point(flight.route, here.lat, here.lon)
    if index < state.resume_waypoint:
        target, index = flight.route[state.resume_waypoint], state.resume_waypoint
    state.resume_waypoint = index
    return target, f"the route ahead (before waypoint {index})"


def _way_back(state: DroneState, sit: Situation, here: Kinematics, responses: list[Response], go) -> None:
    """After the risk: hand back to the pilot, or return to the route if the way is clear."""
    drone, flight = sit.drone, sit.flight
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
    target, why = _return_target(state, sit, here)
    state.return_target = target
    if sit.cfg.resolve_lookahead and _blocked(replace(state, level="returning"), sit):
        state.return_target = None
        _resolve(state, sit, here, responses, go, f"the way back to {why} is not clear")
        return
    kind = "return_to_start" if why == "the manoeuvre start" else "reposition"
    # Flown at the speed its plan says (:func:`intent_of`): others predict this drone on that
    # plan, and a faster return grew its zones over the traffic it had just passed.
    responses.append(Response(kind, target.lat, target.lon, target.alt_m,
                              cruise_speed(drone, flight), reason=f"risk over: back to {why}"))
    state.plan = None
    go("returning", f"risk over, returning to {why}", None)


# -- the lookahead layer -------------------------------------------------------------------
def _blocked(state: DroneState, sit: Situation, extra_m: float = 0.0, among: np.ndarray | None = None) -> bool:
    """Whether the drone's own planned path loses separation within the horizon
    (``extra_m`` wider: a change of plan must clear with room to spare; ``among``: against
    these neighbours alone, :meth:`Situation.changed_neighbours`)."""
    paths, h_min, v_min, _ids = sit.others_paths() if among is None else sit.paths_among(among)
    h_min = h_min + extra_m
    if len(paths) == 0:
        return False
    k = detect_samples(sit.cfg)
    paths = paths[:, :k]
    own = sample(intent_of(state, sit.here, sit.pic.vel[sit.row], sit.drone, sit.flight, sit.cfg),
                 sit.here, sample_times(sit.cfg)[:k])
    return bool(np.isfinite(path_conflicts(own, paths, h_min, v_min, sit.cfg)).any())


def _first_conflict_with(state: DroneState, sit: Situation) -> tuple[str, float]:
    paths, h_min, v_min, ids = sit.others_paths()
    k = detect_samples(sit.cfg)
    paths = paths[:, :k]
    own = sample(intent_of(state, sit.here, sit.pic.vel[sit.row], sit.drone, sit.flight, sit.cfg),
                 sit.here, sample_times(sit.cfg)[:k])
    t = path_conflicts(own, paths, h_min, v_min, sit.cfg)
    if len(t) == 0 or not np.isfinite(t).any():
        return "", math.inf
    k = int(np.argmin(t))
    return ids[k], float(t[k])


def _sweep(state: DroneState, sit: Situation, kin: Kinematics, easing: bool = False):
    """The resolution sweep against every neighbour's plan, keeping the side being flown.

    A new or replaced plan aims ``CHANGE_MARGIN_M`` beyond the minimum where any candidate can,
    else at the minimum: the minimum breathes by ten metres or more with each twin's age and
    sigma, and a plan at its very edge is blocked again within seconds. Its kind may change
    (a blocked turn may become a slow-down). Easing (``easing``) must keep the margin and the
    kind: it replaces a plan that still works, so only a clearly better one of the same sort.
    """
    paths, h_min, v_min, _ids = sit.others_paths()
    heading = preferred(state, sit, kin)

    def swept(extra_m: float):
        return sweep(sit.pic.vel[sit.row], heading, cruise_speed(sit.drone, sit.flight), sit.drone, paths,
                     h_min + extra_m, v_min, sit.cfg, sit.here, sit.now, sit.fences, state.side,
                     state.kind if easing else "")

    wide = swept(CHANGE_MARGIN_M)
    if easing or (wide is not None and wide.conflict_free):
        return wide
    res = swept(0.0)
    if res is not None and not res.conflict_free and res.t_first_s < sit.cfg.resolve_horizon_s:
        # Nothing within the diversion keeps separation, and the loss is near: the bands'
        # nearest free direction beyond it.
        for extra_m in (CHANGE_MARGIN_M, 0.0):
            out = beyond_diversion(sit.pic.vel[sit.row], heading, cruise_speed(sit.drone, sit.flight), sit.drone,
                                   paths, h_min + extra_m, v_min, sit.cfg, sit.here, sit.now, sit.fences, state.side)
            if out is not None:
                return out
    return res


def _ahead(here: tuple[float, float, float], heading_deg: float, speed_ms: float, climb_m: float,
           cfg: DeconflictConfig) -> Waypoint:
    """The target of a resolution: ``RENEW_AHEAD`` planning horizons out on its heading."""
    reach = speed_ms * plan_horizon_s(cfg) * RENEW_AHEAD
    rad = math.radians(heading_deg)
    lat, lon, alt = from_enu(np.array([reach * math.sin(rad), reach * math.cos(rad), climb_m]), *here)
    return Waypoint(lat=float(lat), lon=float(lon), alt_m=float(alt))


def _fly(state: DroneState, sit: Situation, res, responses: list[Response], why: str) -> None:
    """Command a resolution and make it this drone's plan (the path others are checked against)."""
    up_m = float(res.path[-1][2])
    target = _ahead(sit.here, res.heading_deg, res.speed_ms, up_m, sit.cfg)
    state.plan = along([target], sit.here, res.speed_ms, "resolution")
    state.plan_cost, state.plan_t = res.cost, sit.now
    state.icrz_heading = None
    flipped = _take_side(state, res.side)
    state.kind = res.kind
    sit.plans[sit.drone.id] = state.plan
    if res.speed_ms <= 0:
        responses.append(Response("hold", reason=f"{why}: stop and hold"))
        state.plan = Intent(np.array([sit.here]), 0.0, "resolution")
        sit.plans[sit.drone.id] = state.plan
        return
    turn = f"{res.offset_deg:+.0f}" if res.offset_deg else "0"
    climb = f", {res.climb_m:+.0f} m" if res.climb_m else ""
    safe = "" if res.conflict_free else " (no conflict-free path: latest conflict)"
    if res.beyond_diversion:
        safe = " (beyond its diversion: nothing within it keeps separation)"
    fence = f"; geofence {', '.join(res.blocked)} avoided" if res.blocked else ""
    responses.append(Response("reposition", target.lat, target.lon, target.alt_m, res.speed_ms,
                              reason=f"{why}: heading {res.heading_deg:.0f} ({turn}), "
                                     f"{res.speed_ms:.1f} m/s{climb}{safe}{fence}{flipped}"))


def _resolve(state: DroneState, sit: Situation, kin: Kinematics, responses: list[Response], go,
             why: str) -> None:
    """Start (or restart) a lookahead resolution."""
    other, t_first = _first_conflict_with(state, sit)
    res = _sweep(state, sit, kin)
    reason = why or (f"conflict with {other} in {t_first:.0f} s" if other else "conflict predicted")
    if res is None:
        responses.append(Response("hold", reason=f"{reason}: every resolution would enter a geofence; holding"))
        state.plan = Intent(np.array([sit.here]), 0.0, "resolution")
        sit.plans[sit.drone.id] = state.plan
    else:
        _fly(state, sit, res, responses, f"conflict with {other} in {t_first:.0f} s" if other else reason)
    if state.manoeuvre_start is None:
        state.manoeuvre_start = Waypoint(lat=kin.lat, lon=kin.lon, alt_m=kin.alt_m)
        if sit.flight and sit.flight.route:
            state.resume_waypoint = max(state.leg, nearest_route_index(sit.flight.route, kin.lat, kin.lon))
    state.return_target = None
    state.way_back_clear_since = None
    if state.level != "manoeuvring":
        pair = next((p for p in state.pairs if p.other == other), None)
        go("manoeuvring", reason, pair)


def _way_back_clear(state: DroneState, sit: Situation, kin: Kinematics) -> bool:
    """Whether the return (to the manoeuvre start or the route ahead, then on along the
    route) keeps separation over the detection horizon against every plan."""
    if sit.drone.control == "PC" or sit.flight is None or not sit.flight.route:
        return not _blocked(replace(state, level="clear", plan=None), sit, CHANGE_MARGIN_M)
    trial = replace(state, level="returning")
    trial.return_target, _why = _return_target(trial, sit, kin)
    return not _blocked(trial, sit, CHANGE_MARGIN_M)


def _resolving(state: DroneState, sit: Situation, kin: Kinematics, responses: list[Response], go) -> None:
    """While manoeuvring: keep, renew or replace the resolution; return once the way back is clear."""
    cfg, now = sit.cfg, sit.now
    if now - state.plan_t < MANOEUVRE_REPEAT_S * 2:
        return  # a plan just made (or renewed) is flown a moment before it is judged again
    if now - state.way_back_checked_t >= state.way_back_wait_s - 1e-6:
        state.way_back_checked_t = now
        if _way_back_clear(state, sit, kin):
            state.way_back_wait_s = WAY_BACK_CHECK_S
            if state.way_back_clear_since is None:
                state.way_back_clear_since = now
        else:
            state.way_back_wait_s = min(2.0 * state.way_back_wait_s, WAY_BACK_MAX_S)
            state.way_back_clear_since = None
    if state.way_back_clear_since is not None and now - state.way_back_clear_since >= cfg.clear_hold_s:
        _way_back(state, sit, kin, responses, go)
        return
    # The cycle's straight check already covers the plan (it is this drone's intended
    # velocity); the sampled one is needed only where a path turns or that check found one.
    if not (sit.may_conflict and _blocked(state, sit, among=sit.changed_neighbours())):
        if not (now - state.plan_t >= cfg.resolve_refresh_s and _relaxed(state, sit, kin, responses)):
            _renew_if_due(state, sit, responses)
        return
    res = _sweep(state, sit, kin)
    if res is None or _same_resolution(state, sit, res):
        return  # what is flown is still the best there is: sending it again changes nothing
    other, t_first = _first_conflict_with(state, sit)
    _fly(state, sit, res, responses, f"conflict with {other} in {t_first:.0f} s" if other else
         "conflict resolution replanned")


def _relaxed(state: DroneState, sit: Situation, kin: Kinematics, responses: list[Response]) -> bool:
    """Replace a resolution that still keeps separation by a clearly cheaper one on its side.

    As the encounter unfolds the first (cautious) manoeuvre is often more than is needed; a
    cheaper one of at least ``REPLAN_COST_GAIN`` less (and ``CHANGE_MARGIN_M`` more than the
    minimum) gives back the path, on the same side only, and at most once a review period.
    """
    state.plan_t = sit.now  # reviewed: the next review is a period away
    res = _sweep(state, sit, kin, easing=True)
    if (res is None or not res.conflict_free or res.cost + REPLAN_COST_GAIN >= state.plan_cost
            or (state.side and res.side == -state.side) or _same_resolution(state, sit, res)):
        return False
    _fly(state, sit, res, responses, "conflict resolution eased")
    return True


def _same_resolution(state: DroneState, sit: Situation, res) -> bool:
    """Whether ``res`` is the resolution being flown (heading, speed and altitude)."""
    plan = state.plan
    if plan is None or len(plan.points) < 2:
        return False
    end = plan.points[-1]
    heading = _heading_to(sit.here, Waypoint(lat=float(end[0]), lon=float(end[1]), alt_m=float(end[2])))
    turn = abs(float(heading_offset_deg(res.heading_deg, heading)))
    return (turn < SAME_HEADING_DEG and abs(res.speed_ms - plan.speed_ms) < SAME_SPEED_MS
            and abs(sit.here[2] + float(res.path[-1][2]) - float(end[2])) < SAME_ALT_M)


def _renew_if_due(state: DroneState, sit: Situation, responses: list[Response]) -> None:
    """Move a resolution's target ahead on its heading before the drone would reach it."""
    plan = state.plan
    if plan is None or plan.speed_ms <= 0 or len(plan.points) < 2:
        return
    end = plan.points[-1]
    left_s = haversine_scalar_m(sit.here[0], sit.here[1], float(end[0]), float(end[1])) / plan.speed_ms
    if left_s > RENEW_BEFORE * plan_horizon_s(sit.cfg):
        return
    heading = _heading_to(sit.here, Waypoint(lat=float(end[0]), lon=float(end[1]), alt_m=float(end[2])))
    target = _ahead(sit.here, heading, plan.speed_ms, float(end[2]) - sit.here[2], sit.cfg)
    state.plan = along([target], sit.here, plan.speed_ms, "resolution")
    state.plan_t = sit.now
    sit.plans[sit.drone.id] = state.plan
    responses.append(Response("reposition", target.lat, target.lon, target.alt_m, plan.speed_ms,
                              reason=f"conflict resolution renewed: heading {heading:.0f}"))


def _advise_pilot(state: DroneState, sit: Situation, kin: Kinematics, go) -> None:
    """A pilot-controlled drone: the resolution is advice, said once (section 5: inform the pilot)."""
    other, t_first = _first_conflict_with(state, sit)
    res = _sweep(state, sit, kin)
    advice = f"heading {res.heading_deg:.0f}" if res is not None else "hold"
    if advice == state.suggested and state.level == "advisory":
        return
    state.suggested = advice
    state.last_advisory_t = sit.now
    pair = next((p for p in state.pairs if p.other == other), None)
    guidance = bands_summary(sit.guidance())
    go("advisory", f"conflict with {other} in {t_first:.0f} s: pilot advised {advice} ({guidance})", pair)


# -- one drone against a list of twins (tests, tools) --------------------------------------
def situation(me: Twin, others: list[Twin], drone: DroneInfo | None, flight: FlightInfo | None,
              cfg: DeconflictConfig, now: float, fences: list[GeofenceInfo] | None = None) -> Situation:
    pic = build_picture([me, *others], now)
    protected = np.array([0])
    exclude = np.array([next((i for i, o in enumerate([me, *others]) if drone and i and o.id == drone.transponder), -1)])
    info = drone or DroneInfo(id=me.drone or me.id, operator="", transponder=me.id)
    a, b = neighbours(pic, protected, exclude, cfg, top_speed=np.array([info.max_speed_ms]) if drone else None)
    table = assess_pairs(pic, a, b, cfg)
    return Situation(now, pic, 0, table, np.arange(len(table)), info, flight, cfg, {}, fences or [])


def assess(me: Twin, others: list[Twin], cfg: DeconflictConfig, now: float) -> list[Pair]:
    """Zones and risk of ``me`` against every other twin with a risk, an advisory or a predicted
    conflict (the others within its reach are assessed too, and have nothing to say)."""
    return situation(me, others, None, None, cfg, now).pairs()


def step(state: DroneState, me: Twin, others: list[Twin], drone: DroneInfo, flight: FlightInfo | None,
         cfg: DeconflictConfig, now: float, fences: list[GeofenceInfo] | None = None
         ) -> tuple[DroneState, list[Transition], list[Response]]:
    """:func:`step_situation` for one drone against a list of twins."""
    return step_situation(state, situation(me, others, drone, flight, cfg, now, fences))


__all__ = ["DroneState", "Pair", "Response", "Situation", "Transition", "assess", "step",
           "step_situation", "RISK_NAMES"]
