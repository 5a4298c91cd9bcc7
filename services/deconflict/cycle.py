"""One deconfliction cycle over every protected drone: the functional core of the service.

The live service (zenoh in, signed commands out), the fast-time simulator and
``bench/deconflict.py`` call the same function with the same plain data, so
what is measured in simulation and benchmarks is what runs.

1. The picture: every fresh twin as arrays, each registered drone's intended
   velocity (towards its next waypoint, or its resolution or return).
2. Vectorised over all drones: neighbours from the grid index, then zones,
   CPA and predicted conflicts of every pair (:mod:`services.deconflict.picture`).
3. Per drone, only where something is going on (a pair with risk, advisory
   or predicted conflict, a path that turns with traffic near, or a state that
   is not clear): the state machine. Drones are taken most urgent first and
   each new plan is at once the path the later ones are checked against
   (central coordination, section 7.3).
"""

from __future__ import annotations

import copy
import functools
import math
import zlib
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from services.common.config import DeconflictConfig
from services.common.geodesy import near_any, to_enu
from services.common.schemas import DroneInfo, FlightInfo, GeofenceInfo, GuidanceBands, Twin
from services.deconflict.bands import ALERT_LEVELS
from services.deconflict.intent import CONFORM_HEADING_DEG, CONFORM_SPEED_FACTOR, Intent, next_leg
from services.deconflict.picture import (
    Picture,
    active_rows,
    assess_pairs,
    build_picture,
    may_be_urgent,
    neighbours,
    reach_m,
    urgent_rows,
    urgent_terms,
)
from services.deconflict.policy import (
    HOVER_MS,
    DroneState,
    Response,
    Situation,
    Transition,
    intent_of,
    nearest_route_index,
    step_situation,
    straight_paths,
)
from services.deconflict.resolve import plan_horizon_s, sample_times
from services.deconflict.shards import Wait, must_wait

FOLLOWING = ("clear", "advisory", "probable")


@dataclass(frozen=True)
class Outcome:
    drone: str
    me: Twin
    state: DroneState
    transitions: list[Transition]
    responses: list[Response]
    bands: GuidanceBands | None = None
    """The drone's guidance bands, when it is in an alert state and they were asked for."""


@dataclass
class CycleStats:
    """What one cycle did, for metrics and benchmarks."""

    twins: int = 0
    protected: int = 0
    pairs: int = 0
    """Pairs the neighbour search found (a protected drone and a track): every pair within reach,
    or, where the cycle staggers, those of the drones due within their full reach and those of
    the rest within their urgent reach (``SPLIT_SEARCH``)."""
    assessed: int = 0
    """Of those, the pairs assessed: the pairs of the drones looked at in the cycle."""
    active: int = 0
    waiting: int = 0
    """Drones that waited for another shard's drone to plan first (:mod:`services.deconflict.shards`)."""


def fresh_twins(twins: list[Twin], cfg: DeconflictConfig, now: float) -> list[Twin]:
    """Twins measured recently enough to act on."""
    return [tw for tw in twins if now - tw.t_meas <= cfg.twin_max_age_s]


REACH_SLACK_M = 1_000.0
"""Added to the reach in :func:`within_reach`: the picture's flat frame differs from the
tangent planes it is checked in by far less."""


def within_reach(twins: list[Twin], near: set[str], drones: dict[str, DroneInfo], cfg: DeconflictConfig,
                 now: float) -> list[Twin]:
    """The twins that can matter to the drones ``near`` this cycle: every twin within the
    farthest reach a pair of theirs can have (from the fastest twin and the registered
    drones' top speed), plus how far a twin moves while it is predicted to ``now``.

    A cycle of a few drones (the fast lane's) then builds the picture of their
    surroundings, not of the whole region: the same pairs, a fraction of the work.
    """
    mine = [tw for tw in twins if tw.drone in near]
    if not mine or not twins:
        return []
    cols = np.array([(tw.lat, tw.lon, tw.ve, tw.vn, tw.t) for tw in twins], dtype=float)
    top = max((d.max_speed_ms for d in drones.values()), default=0.0)
    vmax = max(float(np.hypot(cols[:, 2], cols[:, 3]).max()), top)
    mine_speed = max(float(np.hypot(tw.ve, tw.vn)) for tw in mine)
    ahead = max(0.0, now - float(cols[:, 4].min()))
    radius = float(reach_m(np.array([max(top, mine_speed)]), vmax, cfg)[0]) + vmax * ahead + REACH_SLACK_M
    keep = near_any(cols[:, 0], cols[:, 1], [tw.lat for tw in mine], [tw.lon for tw in mine], radius)
    return [tw for tw, k in zip(twins, keep.tolist(), strict=True) if k]


class Plans:
    """Each registered drone's planned path, made when first asked for, replaced as drones are planned."""

    def __init__(self, pic: Picture, states: dict[str, DroneState], drones: dict[str, DroneInfo],
                 flight_of: Callable[[str], FlightInfo | None], cfg: DeconflictConfig) -> None:
        self.pic, self.states, self.drones, self.flight_of, self.cfg = pic, states, drones, flight_of, cfg
        self.made: dict[str, Intent] = {}
        pic.replanned = np.zeros(len(pic.twins), bool)  # the drones planned in this cycle, by row

    def get(self, drone: str, default: Intent | None = None) -> Intent | None:
        if drone in self.made:
            return self.made[drone]
        row = self.pic.row_of_drone.get(drone)
        info = self.drones.get(drone)
        if row is None or info is None:
            return default
        state = self.states.get(drone, DroneState())
        here = (float(self.pic.lat[row]), float(self.pic.lon[row]), float(self.pic.alt[row]))
        plan = intent_of(state, here, self.pic.vel[row], info, self.flight_of(drone), self.cfg)
        self.made[drone] = plan
        return plan

    def __setitem__(self, drone: str, plan: Intent) -> None:
        self.made[drone] = plan
        if drone in self.pic.row_of_drone:  # its plan is no longer the picture's intent
            self.pic.replanned[self.pic.row_of_drone[drone]] = True


def _intended_velocities(pic: Picture, rows: list[int], ids: list[str], states: dict[str, DroneState],
                         drones: dict[str, DroneInfo], flights: list[FlightInfo | None],
                         plans: Plans, cfg: DeconflictConfig) -> None:
    """Fill ``pic.intent`` and ``pic.bends`` for the protected drones.

    Drones following a route are done as arrays (their next waypoint gathered,
    then one vectorised direction); the few in a resolution or return ask
    their plan.
    """
    follow_rows, follow, follow_top = [], [], []
    speeds_all = np.hypot(pic.vel[:, 0], pic.vel[:, 1])
    speeds = speeds_all[np.asarray(rows, dtype=np.int64)].tolist() if rows else []
    get = states.get
    for row, drone, flight, speed in zip(rows, ids, flights, speeds, strict=True):
        state = get(drone)
        level = state.level if state else "clear"
        if level in FOLLOWING and flight is not None and len(flight.route) >= 2 and speed >= HOVER_MS:
            if state is None:
                state = states[drone] = DroneState(since=pic.now)
            if state.leg < 1:
                state.leg = nearest_route_index(flight.route, float(pic.lat[row]), float(pic.lon[row]))
            follow_rows.append(row)
            follow.append((state, flight))
            follow_top.append(drones[drone].max_speed_ms if drone in drones else math.inf)
            continue
        if level == "clear" and speed < HOVER_MS:
            pic.intent[row] = 0.0
            continue
        plan = plans.get(drone)
        if plan is not None:
            pic.intent[row] = plan.velocity()
            pic.bends[row] = plan.bends_within(cfg.resolve_horizon_s)
    if not follow_rows:
        return
    r = np.array(follow_rows)
    for _pass in range(2):
        legs = [(f.route[s.leg].lat, f.route[s.leg].lon, f.route[s.leg].alt_m,
                 f.route[s.leg - 1].lat, f.route[s.leg - 1].lon) for s, f in follow]
        arr = np.array(legs)
        to_target = to_enu(arr[:, 0], arr[:, 1], arr[:, 2], pic.lat[r], pic.lon[r], pic.alt[r])
        leg_start = to_enu(arr[:, 3], arr[:, 4], 0.0, pic.lat[r], pic.lon[r])[:, :2]
        ab = to_target[:, :2] - leg_start
        # Reached (within the tolerance) or passed (beyond the leg's end): on to the next leg.
        reached = np.hypot(to_target[:, 0], to_target[:, 1]) <= cfg.arrive_tolerance_m
        passed = np.einsum("ij,ij->i", -leg_start, ab) >= np.einsum("ij,ij->i", ab, ab)
        moved = False
        for k in np.flatnonzero(reached | passed):
            state, flight = follow[k]
            leg = next_leg(flight.route, state.leg, float(pic.lat[r[k]]), float(pic.lon[r[k]]),
                           cfg.arrive_tolerance_m)
            moved |= leg != state.leg
            state.leg = leg
        if not moved:
            break
    speeds = speeds_all[r]
    dist = np.linalg.norm(to_target, axis=1)
    frac = np.clip(np.einsum("ij,ij->i", -leg_start, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-9), 0, 1)
    cross = np.linalg.norm(leg_start + ab * frac[:, None], axis=1)
    # intent.route_intent's conformance, as arrays: near the leg, along it, not too fast.
    along_leg = np.einsum("ij,ij->i", ab, pic.vel[r, :2]) / np.maximum(np.linalg.norm(ab, axis=1) * speeds, 1e-9)
    on = ((cross <= cfg.on_route_m) & (speeds <= np.array(follow_top) * CONFORM_SPEED_FACTOR)
          & ((speeds <= 1.0) | (along_leg >= math.cos(math.radians(CONFORM_HEADING_DEG)))))
    v = to_target / np.maximum(dist, 1e-6)[:, None] * speeds[:, None]
    pic.intent[r[on]] = v[on]
    # A route that turns, or ends (the drone holds at its last point), within the horizon.
    pic.bends[r] = on & (dist < speeds * cfg.resolve_horizon_s)
    # Their route's plan is the line to the next waypoint at this speed (intent.route_intent,
    # on route): where that waypoint lies beyond the planning horizon, the line is the plan.
    pic.straight_plan = np.zeros(len(pic.twins), bool)
    pic.straight_plan[r] = on & (dist >= speeds * plan_horizon_s(cfg))


@functools.lru_cache(maxsize=65_536)
def slot_of(drone: str, slots: int) -> int:
    """The cycle (of ``slots``) on which a quiet drone is looked at: a stable hash of its id."""
    return zlib.crc32(drone.encode()) % slots


@functools.lru_cache(maxsize=4)
def slots_of(ids: tuple[str, ...], slots: int) -> np.ndarray:
    """:func:`slot_of` of each drone (kept while the protected drones stay the same)."""
    return np.array([slot_of(d, slots) for d in ids], dtype=np.int64)


LOOKED_LEVELS = ("imminent", "returning")
"""States looked at every cycle whatever their slot: an IcRz is answered at once, and a return
ends (the mission resumed) as the drone arrives. A returning drone's sampled check of its way
back waits for its slot like every other drone's sampled check (``Situation.on_slot``)."""


SPLIT_SEARCH = True
"""Search the drones not due only within their urgent reach (``neighbours(urgent=...)``);
off only to check that it steps the same drones the same way as the full search."""


def _due(ids: list[str], states: dict[str, DroneState], waiting: dict | None, slots: int, slot: int) -> np.ndarray:
    """Per protected drone: due this cycle whatever its pairs (its slot, imminent or returning,
    or waiting for another shard's drone)."""
    due = slots_of(tuple(ids), slots) == slot
    get = states.get
    due[[k for k, drone in enumerate(ids)
         if (st := get(drone)) is not None and st.level in LOOKED_LEVELS or (waiting and drone in waiting)]] = True
    return due


def _looked_at(pic: Picture, me: np.ndarray, other: np.ndarray, ids: list[str], rows: list[int],
               states: dict[str, DroneState], foreign_rows: dict[int, str], waiting: dict | None,
               slots: int, slot: int, cfg: DeconflictConfig) -> np.ndarray:
    """Per track row: the protected drones this cycle may step, whose pairs are assessed.

    A drone is stepped only when due: on its own slot, in an IcRz or a predicted conflict
    within half the horizon (``urgent_rows``), imminent or returning, or in a pair across a
    shard border. The others' pairs would be assessed for nothing; a pair that cannot be
    urgent is known without assessing it (:func:`may_be_urgent`). Drones waiting for another
    shard's drone and those with a neighbour of another shard are looked at, as before."""
    looked = np.zeros(len(pic.twins), bool)
    protected = np.asarray(rows, dtype=np.int64)
    looked[protected[_due(ids, states, waiting, slots, slot)]] = True
    if len(me):
        looked[me[may_be_urgent(pic, me, other, cfg)]] = True
        if foreign_rows:
            looked[me[np.isin(other, np.fromiter(foreign_rows, np.int64, len(foreign_rows)))]] = True
    return looked


def cycle(states: dict[str, DroneState], twins: list[Twin], drones: dict[str, DroneInfo],
          flight_of: Callable[[str], FlightInfo | None], cfg: DeconflictConfig, now: float,
          on_error: Callable[[str, Exception], None] | None = None,
          fences: list[GeofenceInfo] | None = None, stats: CycleStats | None = None,
          stagger: bool = True, step: set[str] | None = None, foreign: dict[str, DroneState] | None = None,
          foreign_t: dict[str, float] | None = None, waiting: dict[str, Wait] | None = None,
          wait_s: float = 0.0, others: set[str] | None = None, bands: bool = False) -> list[Outcome]:
    """Advance every protected drone that has a twin; ``states`` is updated in place.

    A shard (:mod:`services.deconflict.shards`) steps only the drones it commands (``step``;
    None: all of ``drones``). The other registered drones in its picture fly as their own
    shard published (``foreign``: their states; ``foreign_t``: each one's record stamp), so
    each plan is checked against theirs; ``waiting`` (drone -> its :class:`Wait`, kept by the caller)
    holds the drones that wait for such a drone to decide first, at most ``wait_s``; ``others``:
    the registered drones other shards command (default: those in ``foreign``), published state
    or not (one not published yet has decided nothing yet either).

    ``bands``: each stepped drone in an alert state gets its guidance bands
    (:mod:`services.deconflict.bands`) against the same neighbours' paths its sweep used.

    ``stagger``: quiet drones only on their own slot (``resolve_hz``); off for the
    fast lane's cycles of a few drones, where a new threat must not wait for it.

    A drone whose step raises is reported to ``on_error`` and skipped, so that one
    drone's failure never leaves the others unprotected.
    """
    pic = build_picture(twins, now)
    known = [d for d in drones if d in pic.row_of_drone]
    ids = known if step is None else [d for d in known if d in step]
    rows = [pic.row_of_drone[d] for d in ids]
    flights = [flight_of(d) for d in ids]
    foreign = {d: st for d, st in (foreign or {}).items() if d not in states and (step is None or d not in step)}
    view = states if step is None else {**foreign, **states}  # a shard's own states hold only its drones
    plans = Plans(pic, view, drones, flight_of, cfg)
    if step is None:
        _intended_velocities(pic, rows, ids, view, drones, flights, plans, cfg)
    else:  # the other shards' drones fly their intents too (their legs kept in a throwaway view)
        rows_all = [pic.row_of_drone[d] for d in known]
        _intended_velocities(pic, rows_all, known, view, drones, [flight_of(d) for d in known], plans, cfg)
        for d in ids:
            if d in view and d not in states:
                states[d] = view[d]
    foreign_rows = {pic.row_of_drone[d]: d for d in (foreign if others is None else others)
                    if d in pic.row_of_drone and (step is None or d not in step)}
    waited = 0
    protected = np.array(rows, dtype=np.int64)
    # A drone's transponder is normally its own twin (fused with its telemetry); only where a
    # separate twin carries it is the whole picture searched for it.
    apart = {drones[d].transponder for d, r in zip(ids, rows, strict=True)
             if drones[d].transponder and twins[r].id != drones[d].transponder}
    row_of_id = {tw.id: i for i, tw in enumerate(twins) if tw.id in apart} if apart else {}
    exclude = np.array([row_of_id.get(drones[d].transponder, -1) for d in ids], dtype=np.int64)
    top_speed = np.array([drones[d].max_speed_ms for d in ids], dtype=float)
    slots = max(1, int(round(cfg.cycle_hz / cfg.resolve_hz))) if stagger else 1
    slot = int(math.floor(now * cfg.cycle_hz + 1e-6)) % slots
    looked = None
    if slots > 1 and not foreign_rows and SPLIT_SEARCH:
        # The drones due are searched at their full reach; the rest only near enough to be
        # urgent (a fraction of the pairs), and those found so are searched in full as well.
        due = _due(ids, states, waiting, slots, slot)
        terms = urgent_terms(pic, cfg)
        me, other = neighbours(pic, protected, exclude, cfg, top_speed=top_speed, ask=~due, urgent=terms)
        found = len(me)
        looked = np.zeros(len(pic.twins), bool)
        looked[protected[due]] = True
        looked[me[may_be_urgent(pic, me, other, cfg, terms)]] = True
        me, other = neighbours(pic, protected, exclude, cfg, top_speed=top_speed, ask=looked[protected])
        found += len(me)
    else:
        me, other = neighbours(pic, protected, exclude, cfg, top_speed=top_speed)
        found = len(me)
        if slots > 1:
            looked = _looked_at(pic, me, other, ids, rows, states, foreign_rows, waiting, slots, slot, cfg)
            keep = looked[me]
            me, other = me[keep], other[keep]
    table = assess_pairs(pic, me, other, cfg)
    order = np.argsort(table.me, kind="stable")
    starts = np.searchsorted(table.me[order], protected, side="left")
    ends = np.searchsorted(table.me[order], protected, side="right")
    hot = active_rows(table, len(twins))
    urgent = urgent_rows(table, cfg, len(twins))
    candidates = []
    # The others are not due and cannot be urgent: each keeps what its last look saw.
    looked_at = range(len(ids)) if looked is None else np.flatnonzero(looked[protected]).tolist()
    has_pairs, bends = (ends > starts).tolist(), pic.bends.tolist()
    for k in looked_at:
        drone_id, row = ids[k], rows[k]
        state = states.get(drone_id)
        busy = state is not None and state.level != "clear"
        if hot[row] or busy or (has_pairs[k] and bends[row]):
            mine = order[starts[k]:ends[k]]
            partners: set[str] = set()
            if foreign_rows and len(mine):  # a pair across a shard border: every cycle, on both sides
                live = (table.risk[mine] > 0) | table.advisory[mine] | np.isfinite(table.t_conflict_s[mine])
                partners = {foreign_rows[r] for r in table.other[mine][live].tolist() if r in foreign_rows}
            # Zones, IcRz and near conflicts every cycle; the rest on the drone's own slot.
            on_slot = urgent[row] or slots == 1 or slot_of(drone_id, slots) == slot or bool(partners)
            if not (on_slot or (state is not None and state.level in LOOKED_LEVELS)):
                continue
            urgency = float(table.t_conflict_s[mine].min()) if len(mine) else math.inf
            candidates.append((urgency, drone_id, k, mine, partners, on_slot))
        else:
            if state is not None and state.pairs:
                state.pairs = []
            if waiting:
                waiting.pop(drone_id, None)
    candidates.sort(key=lambda c: (c[0], c[1]))
    if stats is not None:
        stats.twins, stats.protected, stats.pairs, stats.active = len(twins), len(ids), found, len(candidates)
        stats.assessed = len(table)
    out = []
    # The straight paths of every stepped drone's neighbours in one pass (plans replace
    # the registered ones' per drone, as the cycle makes them).
    batch = [c[3] for c in candidates]
    if batch:
        every = np.concatenate(batch)
        top = np.array([drones[c[1]].max_speed_ms for c in candidates for _ in range(len(c[3]))])
        paths, keep = straight_paths(pic, table.me[every], table.other[every], table.h_min_m[every], top,
                                     sample_times(cfg))
        cuts = np.cumsum([0, *(len(b) for b in batch)])
    for n, (_urgency, drone_id, k, mine, partners, on_slot) in enumerate(candidates):
        state = states.get(drone_id, DroneState(since=now))
        before = copy.deepcopy(state) if partners else None
        sit = Situation(now, pic, rows[k], table, mine, drones[drone_id], flights[k], cfg, plans, fences or [],
                        (paths[cuts[n]:cuts[n + 1]], keep[cuts[n]:cuts[n + 1]]), on_slot=on_slot)
        try:
            state, transitions, responses = step_situation(state, sit)
        except Exception as exc:  # noqa: BLE001 - isolation is the point
            if on_error is None:
                raise
            on_error(drone_id, exc)
            continue
        if waiting is not None:
            if before is not None and responses and not urgent[rows[k]] and must_wait(
                    drone_id, partners, foreign_t or {}, waiting.get(drone_id), now, wait_s):
                states[drone_id] = before  # not yet: the other shard's drone decides first
                if drone_id not in waiting:
                    waiting[drone_id] = Wait.begin(now, partners, foreign_t or {})
                waited += 1
                continue
            waiting.pop(drone_id, None)
        states[drone_id] = state
        plans.made.pop(drone_id, None)
        if state.plan is not None and state.level == "manoeuvring":
            plans[drone_id] = state.plan
        guidance = sit.guidance() if bands and state.level in ALERT_LEVELS else None
        out.append(Outcome(drone_id, twins[rows[k]], state, transitions, responses, guidance))
    if stats is not None:
        stats.waiting = waited
    return out
