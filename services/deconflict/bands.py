"""Guidance bands: which values of a drone's direction, speed and vertical speed are in conflict
within the lookahead, which are free, and the way back when none is (pure).

The idea and the names are DAIDALUS's (NASA, "DAIDALUS: Detect and Avoid Alerting Logic for
Unmanned Systems", Munoz et al., DASC 2015; its ``KinematicMultiBands``): each dimension is
varied alone, the other two held at their present values, and every value is flown from the
drone's present state (after the response delay, turning at the drone's turn rate) against
every neighbour's planned path over the plan horizon. A value whose path loses separation
within the resolution horizon is ``near`` (a manoeuvre is due), within the longer plan horizon
``far`` (an advisory), else ``none`` (free). Where no value of a dimension is free, the values
that postpone the loss of separation longest are marked ``recovery`` (DAIDALUS's recovery bands
regain well clear soonest; here, as in :func:`services.deconflict.resolve.sweep`'s fallback,
the longest time to the conflict, then the farthest apart at the end).

The candidate paths and the conflict test are the sweep's own
(:func:`services.deconflict.resolve.flown_paths`, :func:`services.deconflict.resolve.judge`):
a heading the sweep commands as conflict free lies in a ``none`` band of the same picture.
And the sweep uses the bands where its own candidates run out: when no manoeuvre within the
drone's diversion keeps separation and the loss comes within the resolution horizon,
:func:`beyond_diversion` takes the direction band's free heading nearest the preferred course
(at the resolution's speed, at most ``WIDEST_TURN_DEG`` off, on the side being flown, fences
respected), as a pilot reading the bands would, rather than only postponing the conflict.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.common.config import DeconflictConfig
from services.common.schemas import BandRange, DroneInfo, GeofenceInfo, GuidanceBands
from services.deconflict.resolve import (
    RIGHT_BIAS,
    Judgement,
    Resolution,
    fenced,
    flown_paths,
    judge,
    persistence_cost,
    plan_horizon_s,
    sample_times,
    way_out,
)

HEADING_STEP_DEG = 5.0
"""Direction bands' resolution (half the sweep's step, so every sweep heading is a band value)."""
SPEED_STEP_MS = 1.0
VERTICAL_STEP_MS = 0.5
WIDEST_TURN_DEG = 120.0
"""The widest turn :func:`beyond_diversion` takes: past it a drone flies back into the traffic
behind it (in five runs of the 32-drone ring, turns to 180 degrees on either side took the
median extra path from 28% to 62% and the most changes of side of one drone from 8 to 19, for
4 losses of separation against 6)."""
ALERT_LEVELS = ("advisory", "probable", "manoeuvring", "imminent")
"""The states in which a drone's bands are computed and published (DAIDALUS shows bands
whenever an alert is on)."""


@dataclass(frozen=True)
class Dimension:
    values: np.ndarray
    regions: list[str]


def _regions(j: Judgement, cfg: DeconflictConfig) -> list[str]:
    """One dimension's values as regions; where none is free, the recovery values (the sweep's
    own way out: :func:`services.deconflict.resolve.way_out`)."""
    t_first = j.t_first
    label = np.where(t_first < cfg.resolve_horizon_s, "near", np.where(np.isfinite(t_first), "far", "none"))
    if len(label) and not (label == "none").any():
        label = np.where(way_out(np.minimum(t_first, 1e6), j, cfg.separation_h_m), "recovery", label)
    return label.tolist()


def heading_now(vel: np.ndarray, fallback: float = 0.0) -> float:
    return math.degrees(math.atan2(vel[0], vel[1])) % 360.0 if math.hypot(vel[0], vel[1]) > 0.5 else fallback


def compute(vel_now: np.ndarray, drone: DroneInfo, others: np.ndarray, h_min: np.ndarray,
            v_min: np.ndarray, cfg: DeconflictConfig) -> dict[str, Dimension]:
    """Each dimension's values and their regions; ``others``: every neighbour's planned path
    ``[N, K, 3]`` around the drone on :func:`sample_times` (the sweep's)."""
    vel_now = np.asarray(vel_now, dtype=float)
    course = heading_now(vel_now)
    speed_now = max(math.hypot(vel_now[0], vel_now[1]), 0.5)
    vs_now = float(vel_now[2])
    heads = (course + np.arange(0.0, 360.0, HEADING_STEP_DEG)) % 360.0
    speeds = np.arange(0.0, drone.max_speed_ms + 1e-9, SPEED_STEP_MS)
    rates = np.arange(-drone.descent_ms, drone.climb_ms + 1e-9, VERTICAL_STEP_MS)
    n_h, n_s, n_v = len(heads), len(speeds), len(rates)
    # All three dimensions' candidates in one evaluation, each varying one value.
    heading = np.concatenate([heads, np.full(n_s + n_v, course)])
    speed = np.concatenate([np.full(n_h, speed_now), speeds, np.full(n_v, speed_now)])
    vs = np.concatenate([np.full(n_h + n_s, vs_now), rates])
    times = sample_times(cfg)
    paths = flown_paths(vel_now, heading, speed, vs * times[-1], vs, drone, cfg, times, course)
    j = judge(paths, others, h_min, v_min, cfg)
    cuts = {"horizontal": (heads, 0, n_h), "speed": (speeds, n_h, n_h + n_s),
            "vertical": (rates, n_h + n_s, n_h + n_s + n_v)}
    return {name: Dimension(values, _regions(j.part(lo, hi), cfg))
            for name, (values, lo, hi) in cuts.items()}


def ranges(values: np.ndarray, regions: list[str], step: float, circular: bool = False) -> list[BandRange]:
    """Runs of equal region as ``[lo, hi]`` ranges, each value standing for ``step`` around it
    (direction: clockwise from ``lo`` to ``hi``, a run across north joined into one)."""
    out: list[BandRange] = []
    for v, r in zip(values.tolist(), regions, strict=True):
        if out and out[-1].region == r:
            out[-1] = BandRange(lo=out[-1].lo, hi=v, region=r)
        else:
            out.append(BandRange(lo=v, hi=v, region=r))
    if circular and len(out) > 1 and out[0].region == out[-1].region:
        out[0] = BandRange(lo=out[-1].lo, hi=out[0].hi, region=out[0].region)
        out.pop()
    half = step / 2.0
    if circular:
        return [BandRange(lo=round((b.lo - half) % 360.0, 1), hi=round((b.hi + half) % 360.0, 1), region=b.region)
                for b in out]
    return [BandRange(lo=round(b.lo, 2), hi=round(b.hi, 2), region=b.region) for b in out]


def guidance_bands(vel_now: np.ndarray, drone: DroneInfo, others: np.ndarray, h_min: np.ndarray,
                   v_min: np.ndarray, cfg: DeconflictConfig, now: float, region: str = "") -> GuidanceBands:
    """The drone's bands as published (``dacm/bands/{region}/{drone}``) and advised to its pilot."""
    dims = compute(vel_now, drone, others, h_min, v_min, cfg)
    h, s, v = dims["horizontal"], dims["speed"], dims["vertical"]
    vel_now = np.asarray(vel_now, dtype=float)
    return GuidanceBands(
        t=now, drone=drone.id, region=region, heading_deg=round(heading_now(vel_now), 1),
        speed_ms=round(math.hypot(vel_now[0], vel_now[1]), 2), vs_ms=round(float(vel_now[2]), 2),
        lookahead_s=plan_horizon_s(cfg),
        horizontal=ranges(h.values, h.regions, HEADING_STEP_DEG, circular=True),
        speed=ranges(s.values, s.regions, SPEED_STEP_MS),
        vertical=ranges(v.values, v.regions, VERTICAL_STEP_MS))


def in_band(bands: list[BandRange], value: float, circular: bool = False) -> str:
    """The region of ``value`` (direction: degrees) in a dimension's ranges ('' when outside all)."""
    for b in bands:
        if circular:
            width = (b.hi - b.lo) % 360.0 or 360.0
            if (value - b.lo) % 360.0 <= width + 1e-9:
                return b.region
        elif b.lo - 1e-9 <= value <= b.hi + 1e-9:
            return b.region
    return ""


def summary(bands: GuidanceBands) -> str:
    """The free directions and speeds in a few words, for a pilot's advisory."""
    free = [b for b in bands.horizontal if b.region == "none"] or [b for b in bands.horizontal
                                                                   if b.region == "recovery"]
    label = "free" if any(b.region == "none" for b in bands.horizontal) else "recovery"
    heads = ", ".join(f"{b.lo:.0f}-{b.hi:.0f}" for b in free[:4]) or "none"
    speeds = [b for b in bands.speed if b.region == "none"]
    sp = ", ".join(f"{b.lo:.0f}-{b.hi:.0f}" for b in speeds[:3]) or "none"
    return f"{label} headings {heads}; free speeds {sp} m/s"




def beyond_diversion(vel_now: np.ndarray, pref_heading: float, speed_ms: float, drone: DroneInfo,
                     others: np.ndarray, h_min: np.ndarray, v_min: np.ndarray, cfg: DeconflictConfig,
                     origin: tuple[float, float, float], now: float, fences: list[GeofenceInfo],
                     keep_side: int = 0) -> Resolution | None:
    """The direction band's free heading beyond the drone's diversion nearest its preferred
    course, at ``speed_ms``, up to ``WIDEST_TURN_DEG`` off it and on the side being flown
    (``keep_side``; either side for a first manoeuvre); None when there is none free or all are
    fenced off. For the sweep when nothing within the diversion keeps separation and the loss
    comes within the resolution horizon (see the module's docstring)."""
    vel_now = np.asarray(vel_now, dtype=float)
    div = min(drone.diversion_deg, 90.0)
    offsets = np.arange(-WIDEST_TURN_DEG, WIDEST_TURN_DEG + 1e-9, HEADING_STEP_DEG)
    offsets = offsets[(np.abs(offsets) > div + 1e-9) & ((keep_side == 0) | (np.sign(offsets) == keep_side))]
    if not len(offsets):
        return None
    heading = (pref_heading + offsets) % 360.0
    times = sample_times(cfg)
    zero = np.zeros(len(offsets))
    paths = flown_paths(vel_now, heading, np.full(len(offsets), max(speed_ms, 0.5)), zero, zero, drone, cfg,
                        times, heading_now(vel_now, pref_heading))
    j = judge(paths, others, h_min, v_min, cfg)
    t_first, closest = j.t_first, j.closest
    blocked, names = fenced(paths, origin, now, times, fences)
    free = np.isinf(t_first) & ~blocked
    if not free.any():
        return None
    side = np.sign(offsets).astype(int)
    cost = np.abs(offsets) - RIGHT_BIAS * (offsets > 0) + persistence_cost(side, np.full(len(offsets), "turn"),
                                                                           keep_side, "")
    i = int(np.argmin(np.where(free, cost, np.inf)))
    return Resolution(float(heading[i]), max(speed_ms, 0.5), 0.0, float(offsets[i]), True, float(t_first[i]),
                      float(closest[i]), float(cost[i]), paths[i], tuple(names), int(side[i]), "turn",
                      beyond_diversion=True)
