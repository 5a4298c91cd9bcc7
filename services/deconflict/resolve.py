"""Choosing a manoeuvre: the lookahead resolution sweep (section 7.3) and the IcRz target sweep (section 6).

Both are sweeps over candidate manoeuvres scored against every flight at once
(numpy over candidates x flights x samples), and both drop any candidate that
would take the drone into a geofence (the paper's geofencing module).

- :func:`sweep` (lookahead): candidate velocities (heading offsets from the
  preferred course, a slower speed, a climb or descent, a stop for a
  multirotor) flown after the response delay, checked over the resolution
  horizon against every other flight's *planned* path; the cheapest one that
  keeps separation wins, else the one that postpones the conflict longest.
  Drones are planned one after the other in a cycle and each plan becomes the
  path the next ones are checked against, so two registered drones get
  complementary manoeuvres and no plan walks into another's.
- :func:`icrz_target` (the paper's Alg. 5 sweep): candidate targets around
  the Alg. 5 target, the nearest in cFz of all flights, else in cRLz, else the
  Alg. 5 target itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.common.config import DeconflictConfig
from services.common.extents import contains
from services.common.geodesy import from_enu, heading_offset_deg
from services.common.schemas import DroneInfo, GeofenceInfo
from services.deconflict.conflicts import conflict_times, first_conflict

RIGHT_BIAS = 0.5
"""Cost taken off a turn to the right: of two equal turns the right one wins (rules of the air)."""
SLOW_FACTOR = 0.5
SLOW_COST = 25.0
CLIMB_COST_PER_M = 1.2
STOP_COST = 150.0
MAX_CLIMB_M = 60.0
"""The largest altitude change a resolution proposes."""
SIDE_CHANGE_COST = 100.0
"""Added to a candidate on the other side of the one being flown: more than any turn costs, so
a drone changes side only when nothing on its side keeps separation (DAIDALUS keeps a preferred
direction for the same reason: with noisy tracks the cheapest side flips from cycle to cycle)."""
KIND_CHANGE_COST = 30.0
"""Added to a candidate of another kind (turn, slow, climb, descend, stop, none) than the one
being flown: a turning drone keeps turning rather than swapping to a climb for a small gain."""
SIDE_CHANGE_GAIN_S = 10.0
"""Where nothing keeps separation, the other side must postpone the conflict this much longer."""
WAY_OUT_TIE_M = 10.0
"""Distances this close count as equal in choosing the way out (:func:`way_out`)."""


@dataclass(frozen=True)
class Resolution:
    heading_deg: float
    speed_ms: float
    climb_m: float
    offset_deg: float
    conflict_free: bool
    t_first_s: float
    """Earliest predicted loss of separation on this path (inf: none within the horizon)."""
    min_h_m: float
    cost: float
    path: np.ndarray
    """[K, 3] east-north-up around the drone, at the sample times."""
    blocked: tuple[str, ...] = ()
    """Geofences that cancelled candidates (for the reason text)."""
    side: int = 0
    """+1 right of the preferred course, -1 left, 0 neither (straight on, vertical, a stop)."""
    kind: str = "none"
    """'turn', 'slow', 'climb', 'descend', 'stop' or 'none' (the preferred course as it is)."""
    beyond_diversion: bool = False
    """A turn past the drone's diversion, taken from the bands because nothing within it keeps
    separation (:func:`services.deconflict.bands.beyond_diversion`)."""


def plan_horizon_s(cfg: DeconflictConfig) -> float:
    """How far ahead a resolution must keep separation: longer than the detection horizon, or a
    resolution would only push the conflict just beyond it (and the other drone would then
    resolve the same conflict again)."""
    return max(cfg.lookahead_s, 2.0 * cfg.resolve_horizon_s)


def sample_times(cfg: DeconflictConfig, horizon_s: float | None = None) -> np.ndarray:
    horizon = plan_horizon_s(cfg) if horizon_s is None else horizon_s
    k = max(2, int(math.ceil(horizon / cfg.sample_s)) + 1)
    return np.arange(k) * cfg.sample_s


def detect_samples(cfg: DeconflictConfig) -> int:
    """How many of the samples lie within the detection horizon."""
    return len(sample_times(cfg, cfg.resolve_horizon_s))


def _heading_of(v: np.ndarray) -> float:
    return math.degrees(math.atan2(v[0], v[1])) % 360.0


def candidates(vel_now: np.ndarray, pref_heading: float, pref_speed: float, drone: DroneInfo,
               cfg: DeconflictConfig, times: np.ndarray, climb: float) -> dict[str, np.ndarray]:
    """Every candidate manoeuvre as arrays, with its path ``[C, K, 3]`` from the drone (origin)."""
    div = min(drone.diversion_deg, 90.0)
    step = cfg.resolve_step_deg
    offsets = np.arange(-math.floor(div / step), math.floor(div / step) + 1) * step
    speed = max(pref_speed, 0.5)
    rows = [(o, 1.0, 0.0) for o in offsets]
    if drone.model == "multirotor":
        rows += [(o, SLOW_FACTOR, 0.0) for o in offsets]
    rows += [(0.0, 1.0, climb), (0.0, 1.0, -climb)]
    if drone.model == "multirotor":
        rows.append((0.0, 0.0, 0.0))
    off = np.array([r[0] for r in rows])
    factor = np.array([r[1] for r in rows])
    dz = np.array([r[2] for r in rows])
    heading = (pref_heading + off) % 360.0
    v_c = speed * factor
    current = _heading_of(vel_now) if math.hypot(vel_now[0], vel_now[1]) > 0.5 else pref_heading
    rate = np.where(dz > 0, drone.climb_ms, np.where(dz < 0, -drone.descent_ms, 0.0))
    path = flown_paths(vel_now, heading, v_c, dz, rate, drone, cfg, times, current)
    cost = (np.abs(off) - RIGHT_BIAS * (off > 0) + SLOW_COST * (factor == SLOW_FACTOR)
            + CLIMB_COST_PER_M * np.abs(dz) + STOP_COST * (factor == 0.0))
    kind = np.select([factor == 0.0, dz > 0, dz < 0, factor == SLOW_FACTOR, off != 0],
                     ["stop", "climb", "descend", "slow", "turn"], "none")
    return {"offset": off, "heading": heading, "speed": v_c, "climb": dz, "cost": cost,
            "side": np.sign(off).astype(int), "kind": kind, "path": path}


def flown_paths(vel_now: np.ndarray, heading: np.ndarray, speed: np.ndarray, dz: np.ndarray, rate: np.ndarray,
                drone: DroneInfo, cfg: DeconflictConfig, times: np.ndarray, current: float) -> np.ndarray:
    """Each candidate's path ``[C, K, 3]`` from the drone (origin): its present velocity for the
    response delay plus the turn from ``current`` at its turn rate, then ``heading`` at ``speed``,
    climbing at ``rate`` until it has changed altitude by ``dz`` (the sweep's and the bands' model)."""
    turn = np.abs(heading_offset_deg(heading, current))
    delay = cfg.response_time_s + turn / max(drone.turn_rate_dps, 1.0)
    t = times[None, :]
    before = np.minimum(t, delay[:, None])
    after = np.maximum(t - delay[:, None], 0.0)
    rad = np.radians(heading)[:, None]
    east = vel_now[0] * before + speed[:, None] * np.sin(rad) * after
    north = vel_now[1] * before + speed[:, None] * np.cos(rad) * after
    up = vel_now[2] * before + np.clip(rate[:, None] * after, np.minimum(dz, 0)[:, None], np.maximum(dz, 0)[:, None])
    return np.stack([east, north, up], axis=-1)


@dataclass(frozen=True)
class Judgement:
    """How each candidate path fares against every other flight (arrays over candidates)."""

    t_first: np.ndarray
    """Earliest predicted loss of separation (inf: none within the horizon)."""
    closest: np.ndarray
    """Least horizontal distance to any flight along the path."""
    least_apart: np.ndarray
    """Least :func:`apart` to any flight at any sample: how close the way out comes."""
    exit_m: np.ndarray
    """:func:`apart` from the nearest flight where the path ends."""

    def part(self, lo: int, hi: int) -> Judgement:
        """The judgement of candidates ``lo`` to ``hi`` alone."""
        return Judgement(self.t_first[lo:hi], self.closest[lo:hi], self.least_apart[lo:hi], self.exit_m[lo:hi])


def apart(rel: np.ndarray, v_min: np.ndarray) -> np.ndarray:
    """Horizontal distance plus three times the vertical distance beyond the vertical minimum:
    one figure for how far apart two aircraft are, where either separation counts."""
    return np.hypot(rel[..., 0], rel[..., 1]) + np.maximum(np.abs(rel[..., 2]) - v_min, 0.0) * 3.0


def judge(paths: np.ndarray, others: np.ndarray, h_min: np.ndarray, v_min: np.ndarray, cfg: DeconflictConfig
          ) -> Judgement:
    """Each candidate path's earliest loss of separation against ``others`` ``[N, K, 3]``, its
    least horizontal distance, the least and the final distance from the nearest flight (the
    way out of a conflict that can no longer be avoided)."""
    if not len(others):
        never = np.full(len(paths), np.inf)
        return Judgement(never, never, never, never)
    v_min = np.asarray(v_min, dtype=float)
    rel = others[None, :, :, :] - paths[:, None, :, :]
    t_first, min_h = first_conflict(rel, cfg.sample_s, np.asarray(h_min)[None, :], v_min[None, :])
    every = apart(rel, v_min[None, :, None])
    return Judgement(t_first.min(axis=1), min_h.min(axis=1), every.min(axis=(1, 2)), every[:, :, -1].min(axis=1))


def persistence_cost(side: np.ndarray, kind: np.ndarray, keep_side: int, keep_kind: str) -> np.ndarray:
    """What leaving the manoeuvre being flown costs each candidate (0 for the first one).

    The preferred course itself ('none') is never penalised: easing back to it is the
    manoeuvre ending, not a new one."""
    cost = np.zeros(len(side))
    if keep_side:
        cost += SIDE_CHANGE_COST * (side == -keep_side)
    if keep_kind:
        cost += KIND_CHANGE_COST * ((kind != keep_kind) & (kind != "none"))
    return cost


def fenced(paths: np.ndarray, origin: tuple[float, float, float], now: float, times: np.ndarray,
           fences: list[GeofenceInfo]) -> tuple[np.ndarray, list[str]]:
    """Which candidate paths ``[C, K, 3]`` enter a geofence at the time they would be there."""
    blocked = np.zeros(paths.shape[0], bool)
    names: list[str] = []
    if not fences:
        return blocked, names
    lat, lon, alt = from_enu(paths, *origin)
    for fence in fences:
        hit = np.zeros_like(blocked)
        for ext in fence.extents:
            hit |= contains(ext, lat, lon, alt, now + times[None, :]).any(axis=1)
        if hit.any():
            names.append(fence.name or fence.id)
        blocked |= hit
    return blocked, names


def sweep(vel_now: np.ndarray, pref_heading: float, pref_speed: float, drone: DroneInfo,
          others: np.ndarray, h_min: np.ndarray, v_min: np.ndarray, cfg: DeconflictConfig,
          origin: tuple[float, float, float], now: float, fences: list[GeofenceInfo],
          keep_side: int = 0, keep_kind: str = "") -> Resolution | None:
    """The resolution to fly; ``others``: every flight's planned path ``[N, K, 3]`` around the drone.

    ``keep_side``/``keep_kind``: the manoeuvre being flown, kept while anything on its side
    and of its kind still keeps separation (:func:`persistence_cost`). None when every
    candidate is fenced off.
    """
    times = sample_times(cfg)
    v_min = np.asarray(v_min, dtype=float)
    climb = float(min(v_min.max() + 5.0, MAX_CLIMB_M)) if v_min.size else cfg.separation_v_m + cfg.resolve_margin_v_m + 5.0
    c = candidates(vel_now, pref_heading, pref_speed, drone, cfg, times, climb)
    paths = c["path"]
    j = judge(paths, others, h_min, v_min, cfg)
    earliest, closest = j.t_first, j.closest
    blocked, names = fenced(paths, origin, now, times, fences)
    free = np.isinf(earliest) & ~blocked
    keep = persistence_cost(c["side"], c["kind"], keep_side, keep_kind)
    if free.any():
        pick = int(np.argmin(np.where(free, c["cost"] + keep, np.inf)))
    elif (~blocked).any():
        gives = gives_height(paths, others, h_min, v_min, cfg) & ~blocked
        pick = _way_out(earliest, j, blocked | gives if (~blocked & ~gives).any() else blocked, c["side"],
                        keep_side, cfg.separation_h_m)
    else:
        return None
    return Resolution(float(c["heading"][pick]), float(c["speed"][pick]), float(c["climb"][pick]),
                      float(c["offset"][pick]), bool(free[pick]), float(earliest[pick]),
                      float(closest[pick]), float(c["cost"][pick]), paths[pick], tuple(names),
                      int(c["side"][pick]), str(c["kind"][pick]))


def way_out(later: np.ndarray, j: Judgement, floor_m: float) -> np.ndarray:
    """Where nothing keeps separation, the candidates that are the way out (a mask): of those
    whose loss comes latest (``later``: each candidate's loss time, -inf where it is ruled out;
    they tie where every one is "in conflict at 0 s"), the ones that come no closer on the way than ``floor_m``
    (the separation itself) or, where none keeps that, within ``WAY_OUT_TIE_M`` of the least
    close; and of those the ones that end within it of the farthest apart.

    The distance on the way is a floor, not a goal: a pair already inside its grown minimum has
    every candidate "in conflict at 0 s", and the farthest end alone sent a drone at full speed
    across the front of the one beside it, within 40 m (bluesky-500, g424 and g329). With the
    floor at the separation (50 m) the rings keep more room than with the farthest end alone
    (ring-16 least separation 64.4 m against 43.2, ring-32 no loss against one, for 14.4%
    extra path against 10.7% and 36.1% against 35.6%). Losses within 1 s of the latest counted
    as tied, tried, let the farthest end choose among later losses too: ring-16's extra path
    went from 14.4% to 22.2% and ring-32 kept a loss (``dacm sim run scenarios/ring-16.toml``).
    DAIDALUS's recovery bands likewise keep a reduced cylinder along the whole way out (Munoz
    et al., DASC 2015). The sweep flies the farthest-ending of them; the bands call them all
    recovery."""
    ok = later > -np.inf
    if not ok.any():
        return ok
    late = ok & (later >= later[ok].max())
    least = np.minimum(j.least_apart, 900.0)
    late &= least >= min(floor_m, least[late].max() - WAY_OUT_TIE_M)
    end = np.minimum(j.exit_m, 900.0)
    return late & (end >= end[late].max() - WAY_OUT_TIE_M)


HEIGHT_GIVEN_M = 2.0
"""Metres of an existing vertical separation a way out may lose before it counts as given away
(a twin's height jitters by a metre or so)."""


def gives_height(paths: np.ndarray, others: np.ndarray, h_min: np.ndarray, v_min: np.ndarray,
                 cfg: DeconflictConfig) -> np.ndarray:
    """Per candidate path: whether it gives away height it has over (or under) a flight that is
    vertically separated now: at some sample within that flight's horizontal minimum, the height
    between them is less than it is now (by ``HEIGHT_GIVEN_M``) and inside its vertical minimum.

    Where nothing keeps separation every candidate is "in conflict at 0 s" against a pair inside
    its grown minimum, and the way out (:func:`way_out`) judged only how far apart the paths end:
    a drone 30 m above another, 40 m beside it, was sent 57 m down through its level, a loss of
    separation (ring-16, seed 1). The way out is chosen among the others while any is left."""
    if not len(others):
        return np.zeros(len(paths), bool)
    dz0 = np.abs(others[:, 0, 2])  # the paths all start where the drone is
    separated = dz0 >= cfg.separation_v_m
    if not separated.any():
        return np.zeros(len(paths), bool)
    rel = others[None, separated] - paths[:, None, :, :]  # [C, N separated, K, 3]
    h = np.hypot(rel[..., 0], rel[..., 1])
    dz = np.abs(rel[..., 2])
    hm, vm, d0 = (np.asarray(x, dtype=float)[separated][None, :, None] for x in (h_min, v_min, dz0))
    return ((h < hm) & (dz < d0 - HEIGHT_GIVEN_M) & (dz < vm)).any(axis=(1, 2))


def _way_out(earliest: np.ndarray, j: Judgement, blocked: np.ndarray, side: np.ndarray, keep_side: int,
             floor_m: float) -> int:
    """The candidate to fly when none keeps separation (:func:`way_out`; the other side only
    when it postpones the loss clearly longer): the one of them that ends farthest apart."""
    flip = SIDE_CHANGE_GAIN_S * (side == -keep_side) if keep_side else 0.0
    later = np.where(blocked, -np.inf, np.minimum(earliest, 1e6) - flip)
    return int(np.argmax(np.where(way_out(later, j, floor_m), j.exit_m, -np.inf)))


def path_conflicts(path: np.ndarray, others: np.ndarray, h_min: np.ndarray, v_min: np.ndarray,
                   cfg: DeconflictConfig) -> np.ndarray:
    """First conflict time of one path ``[K, 3]`` against each of ``others`` ``[N, K, 3]``."""
    if len(others) == 0:
        return np.empty(0)
    return conflict_times(others - path[None, :, :], cfg.sample_s, h_min, v_min)


@dataclass(frozen=True)
class IcrzChoice:
    heading_deg: float
    alt_m: float
    east_m: float
    north_m: float
    zone: str
    """'cFz', 'cRLz' or 'Alg5' (no safe space found: the paper's target as it is)."""
    blocked: tuple[str, ...] = ()
    side: int = 0
    """+1 right of the drone's course, -1 left, 0 straight on."""


def icrz_target(heading_alg5: float, alt_alg5: float, move_m: float, speed_ms: float, me_alt: float,
                me_heading: float, rel: np.ndarray, vel_rel: np.ndarray, ictd_sum: np.ndarray,
                pctd_sum: np.ndarray, drone: DroneInfo, origin: tuple[float, float, float], now: float,
                fences: list[GeofenceInfo], step_deg: float = 15.0, keep_side: int = 0) -> IcrzChoice | None:
    """The nearest target to the Alg. 5 one that is in cFz of every flight, else in cRLz.

    ``rel``/``vel_rel``: every flight's position and velocity relative to the
    drone ``[N, 3]``; zone sums per flight. Candidate headings sweep either side
    of the Alg. 5 heading within the drone's diversion of its own course, at the
    Alg. 5 altitude and at its present one; each is judged where the flights
    will be when the drone gets there. ``keep_side`` (+1 right of ``me_heading``,
    -1 left): the side already flown, left only when nothing on it is safe. None
    when all are fenced off.
    """
    div = max(drone.diversion_deg, step_deg)
    k = np.arange(-math.floor(2 * div / step_deg), math.floor(2 * div / step_deg) + 1)
    heads = (heading_alg5 + k * step_deg) % 360.0
    off_own = np.abs(heading_offset_deg(heads, me_heading))
    heads = heads[off_own <= div + 1e-9]
    alts = np.array([alt_alg5, me_alt]) if abs(alt_alg5 - me_alt) > 0.5 else np.array([alt_alg5])
    hh, aa = np.meshgrid(heads, alts, indexing="ij")
    hh, aa = hh.ravel(), aa.ravel()
    move = max(move_m, 1.0)
    tgt = np.stack([move * np.sin(np.radians(hh)), move * np.cos(np.radians(hh)), aa - origin[2]], axis=-1)
    t_arrive = move / max(speed_ms, 0.5)
    others_then = rel + vel_rel * t_arrive
    d = np.linalg.norm(tgt[:, None, :] - others_then[None, :, :], axis=-1) if len(rel) else np.full((len(tgt), 0), np.inf)
    cfz = (d > pctd_sum[None, :]).all(axis=1)
    crlz = (d > ictd_sum[None, :]).all(axis=1)
    line = np.linspace(0.0, 1.0, 6)[None, :, None] * tgt[:, None, :]
    blocked, names = fenced(line, origin, now, line[0, :, 0] * 0 + t_arrive * np.linspace(0, 1, 6), fences)
    cost = np.abs(heading_offset_deg(hh, heading_alg5)) + np.abs(aa - alt_alg5)
    if keep_side:
        cost = cost + SIDE_CHANGE_COST * (np.sign(heading_offset_deg(hh, me_heading)) == -keep_side)
    for mask, zone in ((cfz & ~blocked, "cFz"), (crlz & ~blocked, "cRLz")):
        if mask.any():
            i = int(np.argmin(np.where(mask, cost, np.inf)))
            return IcrzChoice(float(hh[i]), float(aa[i]), float(tgt[i, 0]), float(tgt[i, 1]), zone, tuple(names),
                              _side_of(float(hh[i]), me_heading))
    base = np.isclose(cost, 0.0) & ~blocked
    if base.any():
        i = int(np.flatnonzero(base)[0])
        return IcrzChoice(float(hh[i]), float(aa[i]), float(tgt[i, 0]), float(tgt[i, 1]), "Alg5", tuple(names),
                          _side_of(float(hh[i]), me_heading))
    return None


def _side_of(heading: float, course: float) -> int:
    off = float(heading_offset_deg(heading, course))
    return 0 if abs(off) < 1e-6 else (1 if off > 0 else -1)
