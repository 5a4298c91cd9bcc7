"""Safety and efficiency metrics of a run (ALGORITHM.md section 7.5), pure over arrays.

Pairs are those with at least one protected drone. Separation is horizontal
``h`` and vertical ``v`` at each recorded time. A loss of separation (LoS) is
``h < los_h`` and ``v < los_v``; an NMAC is ``h < 500 ft`` and ``v < 100 ft``
when a manned aircraft is in the pair, and ``h < drone_nmac_h`` and ``v <
drone_nmac_v`` (default: the 15 m emergency distance, 10 m) between drones,
whose 500 ft NMAC would be wider than their own LoS minima. Events are
counted as episodes: contiguous times in LoS (or NMAC) of one pair.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from services.common.geodesy import to_enu
from services.sim.scenarios import MetricsSpec


@dataclass(frozen=True)
class PairResult:
    a: str
    b: str
    kind: str
    """'drone-drone' or 'drone-manned' (manned, non-cooperative and hovering count as 'drone-<kind>')."""
    min_distance_m: float
    min_horizontal_m: float
    vertical_at_min_m: float
    t_cpa: float
    los_events: int
    nmac_events: int
    first_los_t: float | None


@dataclass(frozen=True)
class DroneResult:
    id: str
    path_m: float
    progress_m: float
    """Metres of its route covered by the end of the run."""
    manoeuvres: int
    """Avoidance commands (each IcRz repeat, lookahead resolution and renewal counts)."""
    avoidances: int
    """Times the drone entered the imminent state."""
    commands: int = 0
    """Every command sent to it (avoidance, return, resume, hold)."""
    reversals: int = 0
    """Changes of side between successive avoidance commands (:func:`reversals`)."""


def episodes(mask: np.ndarray) -> list[tuple[int, int]]:
    """Contiguous runs of True as (first, last) indices."""
    m = np.asarray(mask, dtype=bool)
    if not m.any():
        return []
    edges = np.diff(np.concatenate([[0], m.astype(np.int8), [0]]))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1) - 1
    return list(zip(starts.tolist(), ends.tolist(), strict=True))


def separation(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Horizontal and vertical separation of two ENU tracks ``[T, 3]`` (NaN where either is absent)."""
    h = np.hypot(a[:, 0] - b[:, 0], a[:, 1] - b[:, 1])
    v = np.abs(a[:, 2] - b[:, 2])
    return h, v


def pair_result(times: np.ndarray, a: np.ndarray, b: np.ndarray, ids: tuple[str, str], kind: str,
                m: MetricsSpec) -> PairResult:
    h, v = separation(a, b)
    d = np.hypot(h, v)
    valid = ~np.isnan(d)
    if not valid.any():
        return PairResult(ids[0], ids[1], kind, math.inf, math.inf, math.inf, math.nan, 0, 0, None)
    k = int(np.nanargmin(d))
    with np.errstate(invalid="ignore"):
        los = (h < m.los_h_m) & (v < m.los_v_m)
        if kind == "drone-manned":
            nmac = (h < m.nmac_h_m) & (v < m.nmac_v_m)
        else:
            nmac = (h < m.drone_nmac_h_m) & (v < m.drone_nmac_v_m)
    los_eps = episodes(los)
    return PairResult(ids[0], ids[1], kind, float(d[k]), float(np.nanmin(h)), float(v[k]), float(times[k]),
                      len(los_eps), len(episodes(nmac)), float(times[los_eps[0][0]]) if los_eps else None)


def path_length(track: np.ndarray) -> float:
    ok = track[~np.isnan(track).any(axis=1)]
    return float(np.linalg.norm(np.diff(ok, axis=0), axis=1).sum()) if len(ok) > 1 else 0.0


def progress_along(route: np.ndarray, point: np.ndarray) -> float:
    """Distance along a route (ENU polyline) to the point of it nearest ``point``."""
    if len(route) < 2:
        return 0.0
    a, b = route[:-1], route[1:]
    ab = b - a
    lengths = np.linalg.norm(ab, axis=1)
    frac = np.clip(np.einsum("ij,ij->i", point - a, ab) / np.maximum(lengths ** 2, 1e-9), 0, 1)
    foot = a + ab * frac[:, None]
    k = int(np.argmin(np.linalg.norm(foot - point, axis=1)))
    return float(lengths[:k].sum() + frac[k] * lengths[k])


def extra_path(track: np.ndarray, route: np.ndarray) -> tuple[float, float]:
    """(flown, progress): metres flown, and metres of the route covered by the end.

    ``flown - progress`` is the extra path, whether or not the drone reached the
    route's end within the run."""
    ok = track[~np.isnan(track).any(axis=1)]
    if len(ok) < 2:
        return 0.0, 0.0
    start = progress_along(route, ok[0])
    return path_length(ok), progress_along(route, ok[-1]) - start


def pairs_of(run, m: MetricsSpec) -> list[PairResult]:
    """Every pair with at least one protected drone, ordered by closest approach."""
    out = []
    drones = [i for i, k in enumerate(run.kinds) if k == "drone"]
    for ai in drones:
        for bi in range(len(run.ids)):
            if bi == ai or (run.kinds[bi] == "drone" and bi < ai):
                continue
            other = run.kinds[bi]
            kind = "drone-drone" if other == "drone" else f"drone-{other}"
            b_track = run.enu[bi]
            if other == "manned" and np.isnan(b_track).all():
                continue
            # Far-away recorded traffic cannot matter: skip pairs never within 10 km.
            h, _v = separation(run.enu[ai], b_track)
            if np.isnan(h).all() or np.nanmin(h) > 10_000:
                continue
            out.append(pair_result(run.times, run.enu[ai], b_track, (run.ids[ai], run.ids[bi]), kind, m))
    return sorted(out, key=lambda p: p.min_distance_m)


def is_avoidance(cmd: dict) -> bool:
    """A command that moves a drone away from a conflict (not a return or a resume)."""
    return cmd["type"] in ("reposition", "hold") and cmd["reason"].startswith(("IcRz", "conflict"))


SIDE_MIN_FRACTION = 0.1
"""A command whose move across the route is under this fraction of the move is on neither side."""


def command_side(route: np.ndarray, at: np.ndarray, target: np.ndarray) -> int:
    """Which side of its route a command sends a drone: +1 right, -1 left, 0 along it (or up).

    Measured on the geometry (the target against the nearest route segment's direction at
    the drone's true position), not on what the policy says of itself."""
    if len(route) < 2 or np.isnan(at).any():
        return 0
    a, b = route[:-1, :2], route[1:, :2]
    ab = b - a
    frac = np.clip(np.einsum("ij,ij->i", at[:2] - a, ab) / np.maximum((ab ** 2).sum(axis=1), 1e-9), 0, 1)
    k = int(np.argmin(np.linalg.norm(a + ab * frac[:, None] - at[:2], axis=1)))
    u = ab[k] / max(float(np.linalg.norm(ab[k])), 1e-9)
    move = target[:2] - at[:2]
    across = float(u[1] * move[0] - u[0] * move[1])  # east-north: positive to the right
    if abs(across) < SIDE_MIN_FRACTION * max(float(np.linalg.norm(move)), 1e-9):
        return 0
    return 1 if across > 0 else -1


def reversals(run, ident: str) -> int:
    """How often successive avoidance commands of one drone send it to opposite sides."""
    i = run.ids.index(ident)
    dt = float(run.times[1] - run.times[0]) if len(run.times) > 1 else 1.0
    sides = []
    for c in run.commands:
        if c["drone"] != ident or c["type"] != "reposition" or not is_avoidance(c):
            continue
        k = min(int(round(c["t"] / dt)), len(run.times) - 1)
        target = np.asarray(to_enu(c["lat"], c["lon"], c["alt_m"], *run.origin), dtype=float)
        side = command_side(run.routes[ident], run.enu[i, k], target)
        if side:
            sides.append(side)
    return sum(1 for x, y in zip(sides, sides[1:], strict=False) if x != y)


def drones_of(run) -> list[DroneResult]:
    out = []
    for i, k in enumerate(run.kinds):
        if k != "drone":
            continue
        ident = run.ids[i]
        manoeuvres = sum(1 for c in run.commands
                         if c["drone"] == ident and is_avoidance(c))
        sent = sum(1 for c in run.commands if c["drone"] == ident)
        avoid = sum(1 for a in run.alerts if a["drone"] == ident and a["level"] == "imminent")
        flown, progress = extra_path(run.enu[i], run.routes[ident])
        out.append(DroneResult(ident, flown, progress, manoeuvres if run.resolution else 0, avoid,
                               sent if run.resolution else 0, reversals(run, ident) if run.resolution else 0))
    return out


def decision_leads(resolved, unresolved_pairs: list[PairResult]) -> list[float]:
    """Per pair that loses separation without resolution: its closest approach then minus the
    first avoidance command to either of its drones (a decision, not the first alert: an
    advisory can be raised the moment a track appears)."""
    out = []
    for p in unresolved_pairs:
        if not p.los_events:
            continue
        sent = [c["t"] for c in resolved.commands if c["drone"] in (p.a, p.b) and is_avoidance(c)
                and c["t"] <= p.t_cpa]
        if sent:
            out.append(round(p.t_cpa - min(sent), 3))
    return out


@dataclass
class Comparison:
    """One scenario with and without resolution, on the same traffic and seed."""

    scenario: str
    seed: int
    nmacs: int
    nmacs_unresolved: int
    los: int
    los_unresolved: int
    los_reduction: float | None
    """1 - los / los_unresolved; None when nothing to reduce."""
    min_separation_m: float
    min_separation_unresolved_m: float
    lead_times_s: list[float]
    """Per pair that lost separation without resolution: its CPA then minus the first alert."""
    median_lead_s: float | None
    extra_path_m: dict[str, float]
    """Per drone: metres flown beyond the route covered, over the same without resolution."""
    extra_path_ratio: dict[str, float]
    """The same over the route covered."""
    median_extra_ratio: float | None
    """Over the drones that manoeuvred."""
    manoeuvres: int
    commands: int
    """Every command sent (avoidance, return, resume, hold)."""
    reversals: int
    """Changes of side of avoidance commands, over all drones (:func:`reversals`)."""
    max_reversals: int
    """The most of one drone."""
    decision_leads_s: list[float]
    """Per pair that lost separation without resolution: its CPA then minus the first avoidance
    command (:func:`decision_leads`)."""
    median_decision_lead_s: float | None
    induced_conflicts: list[tuple[str, str]]
    """Pairs in LoS with resolution that were not without it."""
    pairs: list[dict]
    pairs_unresolved: list[dict]

    def summary(self) -> dict:
        return {k: v for k, v in asdict(self).items() if k not in ("pairs", "pairs_unresolved")}


def compare(resolved, unresolved, m: MetricsSpec, twin_ids: dict[str, str]) -> Comparison:
    """``twin_ids``: the id a twin has (transponder) -> the aircraft id, to read alerts."""
    pr, pu = pairs_of(resolved, m), pairs_of(unresolved, m)
    by_pair_u = {(p.a, p.b): p for p in pu}
    los_pairs_r = {(p.a, p.b) for p in pr if p.los_events}
    los_pairs_u = {(p.a, p.b) for p in pu if p.los_events}
    leads = []
    for key in sorted(los_pairs_u):
        t_cpa = by_pair_u[key].t_cpa
        alerts = [a["t"] for a in resolved.alerts
                  if a["level"] in ("advisory", "probable", "imminent")
                  and {a["drone"], twin_ids.get(a["other"], a["other"])} == set(key) and a["t"] <= t_cpa]
        if alerts:
            leads.append(round(t_cpa - min(alerts), 3))
    dr = {d.id: d for d in drones_of(resolved)}
    du = {d.id: d for d in drones_of(unresolved)}
    # Extra path: flown minus route covered, less the same without resolution (the
    # turns at waypoints), so that only what the manoeuvres added counts.
    extra = {i: round((dr[i].path_m - dr[i].progress_m) - (du[i].path_m - du[i].progress_m), 3) for i in dr}
    ratio = {i: round(extra[i] / dr[i].progress_m, 5) if dr[i].progress_m > 0 else 0.0 for i in dr}
    moved = [ratio[i] for i in dr if dr[i].manoeuvres > 0]
    decisions = decision_leads(resolved, pu)
    los_r = sum(p.los_events for p in pr)
    los_u = sum(p.los_events for p in pu)
    return Comparison(
        scenario=resolved.scenario, seed=resolved.seed,
        nmacs=sum(p.nmac_events for p in pr), nmacs_unresolved=sum(p.nmac_events for p in pu),
        los=los_r, los_unresolved=los_u, los_reduction=(1 - los_r / los_u) if los_u else None,
        min_separation_m=min((p.min_distance_m for p in pr), default=math.inf),
        min_separation_unresolved_m=min((p.min_distance_m for p in pu), default=math.inf),
        lead_times_s=leads, median_lead_s=float(np.median(leads)) if leads else None,
        extra_path_m=extra, extra_path_ratio=ratio,
        median_extra_ratio=float(np.median(moved)) if moved else None,
        manoeuvres=sum(d.manoeuvres for d in dr.values()),
        commands=sum(d.commands for d in dr.values()),
        reversals=sum(d.reversals for d in dr.values()),
        max_reversals=max((d.reversals for d in dr.values()), default=0),
        decision_leads_s=decisions, median_decision_lead_s=float(np.median(decisions)) if decisions else None,
        induced_conflicts=sorted(los_pairs_r - los_pairs_u),
        pairs=[asdict(p) for p in pr], pairs_unresolved=[asdict(p) for p in pu])
