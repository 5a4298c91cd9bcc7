"""The whole traffic picture of one cycle as arrays, and every pair that can matter, assessed at once.

Stage one of a cycle, vectorised over all protected drones and all traffic:
the twins predicted to now, a grid index, the neighbours each protected
drone can meet within the lookahead (its *reach*: what is farther than the
advisory distance plus both speeds times the lookahead cannot come near, the
exact form of the paper's region of interest), and for each such pair the
zones, P_c, the closest point of approach and the first predicted loss of
separation. Only drones with something in that table get the per-drone state
machine; the rest of the region costs a few numpy calls.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.common.config import DeconflictConfig
from services.common.geodesy import EARTH_RADIUS_M, to_enu
from services.common.schemas import Twin
from services.deconflict.conflicts import straight_conflict
from services.deconflict.index import GridIndex
from services.deconflict.zones import ICRZ, NONE, classify, travel_distances, zone_settings

VERTICAL_RATE_MARGIN_MS = 2.5
"""A track may start climbing or descending at this rate within the lookahead."""
SPEED_CLASSES_MS = np.array([25.0, 45.0, 90.0])
"""Boundaries of the speed classes indexed apart, so that one airliner does not widen every
slow drone's search to its reach."""
ALT_BANDS_M = np.array([200.0, 500.0, 1000.0, 2000.0, 4000.0, 8000.0])
"""Height bands indexed apart (finer low down, where drones are)."""
RECOVERY_SLACK_M = 2.0
"""A pair inside its resolution minimum must keep the distance it has now less this (noise:
a twin's position jitters by a metre or two between cycles)."""


@dataclass
class Picture:
    """Every fresh twin at ``now``: positions predicted from each twin's own time."""

    now: float
    twins: list[Twin]
    lat: np.ndarray
    lon: np.ndarray
    alt: np.ndarray
    vel: np.ndarray
    """[N, 3] east, north, up m/s as the tracker estimates them."""
    intent: np.ndarray
    """[N, 3] the velocity each track is expected to fly: its own for unregistered traffic,
    the velocity towards its next planned point for a registered drone (section 7.1)."""
    bends: np.ndarray
    """Registered drones whose planned path turns within the resolution horizon."""
    sigma_h: np.ndarray
    age: np.ndarray
    """Seconds since each twin's last measurement (the data delay and any coasting)."""
    xy: np.ndarray
    """Plane coordinates of the region (binning only: pair geometry uses per-pair frames)."""
    row_of_drone: dict[str, int]
    registered: np.ndarray
    """Tracks that are registered drones (their plans are known)."""
    straight_plan: np.ndarray | None = None
    """Registered drones following their route on a leg longer than the planning horizon: their
    planned path over it is the straight line along ``intent`` (set by the cycle)."""
    cos_lat: np.ndarray | None = None
    """cos of each track's latitude: its east scale, once per track, not once per pair."""
    replanned: np.ndarray | None = None
    """Registered drones planned in this cycle, by row (kept by the cycle's plans)."""

    def __post_init__(self) -> None:
        if self.cos_lat is None:
            self.cos_lat = np.cos(np.radians(self.lat))


def build_picture(twins: list[Twin], now: float) -> Picture:
    n = len(twins)
    cols = np.array([(tw.lat, tw.lon, tw.alt_m, tw.ve, tw.vn, tw.vu, tw.t, tw.sigma_h_m, tw.t_meas)
                     for tw in twins], dtype=float).reshape(n, 9)
    lat, lon, alt = cols[:, 0], cols[:, 1], cols[:, 2]
    vel = np.ascontiguousarray(cols[:, 3:6])
    age = now - cols[:, 6]
    lat = lat + np.degrees(vel[:, 1] * age / EARTH_RADIUS_M)
    lon = lon + np.degrees(vel[:, 0] * age / (EARTH_RADIUS_M * np.cos(np.radians(lat))))
    alt = alt + vel[:, 2] * age
    sigma = cols[:, 7]
    lat0 = float(lat.mean()) if n else 0.0
    lon0 = float(lon.mean()) if n else 0.0
    xy = to_enu(lat, lon, 0.0, lat0, lon0)[:, :2] if n else np.empty((0, 2))
    rows = {tw.drone: i for i, tw in enumerate(twins) if tw.drone is not None}
    meas_age = np.maximum(now - cols[:, 8], 0.0)
    registered = np.zeros(n, bool)
    registered[list(rows.values())] = True
    return Picture(now, twins, lat, lon, alt, vel, vel.copy(), np.zeros(n, bool), sigma, meas_age, xy, rows,
                   registered)


def relative(pic: Picture, me: np.ndarray, other: np.ndarray) -> np.ndarray:
    """``[P, 3]`` position of ``other`` in the east-north-up frame of ``me`` (per pair):
    :func:`to_enu` term for term, with each track's east scale computed once."""
    out = np.empty((len(other), 3))
    out[:, 0] = np.radians(pic.lon[other] - pic.lon[me]) * EARTH_RADIUS_M * pic.cos_lat[me]
    out[:, 1] = np.radians(pic.lat[other] - pic.lat[me]) * EARTH_RADIUS_M
    out[:, 2] = pic.alt[other] - pic.alt[me]
    return out


def reach_m(speed_me: np.ndarray, speed_other_max: float, cfg: DeconflictConfig) -> np.ndarray:
    """Farthest horizontal distance from which a track can reach the advisory distance
    within the lookahead, never beyond the map of interest (``moi_radius_m``)."""
    horizon = max(cfg.lookahead_s, cfg.resolve_horizon_s, cfg.response_time_s + cfg.t_probable_s)
    floor = 2 * travel_distances(np.array([speed_other_max]), zone_settings(cfg))[1][0]
    reach = np.maximum(cfg.advisory_h_m + cfg.separation_h_m, floor) + (speed_me + speed_other_max) * horizon
    return np.minimum(reach, cfg.moi_radius_m)


def _groups(speed: np.ndarray, alt: np.ndarray) -> list[np.ndarray]:
    """Tracks in groups of like speed and height, each searched with its own reach."""
    band = np.searchsorted(ALT_BANDS_M, alt)
    speed_class = np.searchsorted(SPEED_CLASSES_MS, speed)
    key = speed_class * 1_000_000 + band
    order = np.argsort(key, kind="stable")
    cuts = np.flatnonzero(np.diff(key[order])) + 1
    return np.split(order, cuts)


def neighbours(pic: Picture, protected: np.ndarray, exclude: np.ndarray, cfg: DeconflictConfig,
               index: type = GridIndex, top_speed: np.ndarray | None = None, ask: np.ndarray | None = None,
               urgent: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(me, other) rows of every pair that can matter: within reach horizontally and vertically.

    ``protected``: rows of the protected drones; ``exclude``: per protected
    drone a row that is the same aircraft (its transponder's own twin), or -1.
    Tracks are grouped by speed class and height band; each group gets its own
    grid, searched only by the drones that can reach its heights, with a radius
    from the group's fastest track; then every candidate is checked with both
    actual speeds. ``index``: the spatial index class (``build(xy, cell)`` then
    ``query_distances(centres, radii)``); another one only in benchmarks. ``top_speed``: per
    protected drone the fastest it may be sent (its registered top speed): its reach is searched
    at that speed, since a resolution, a return or a pilot reading its speed bands may fly it so
    (the picture's own speeds only say how fast it goes now).

    ``ask``: per protected drone, whether to search for it at all (None: all). The others still
    count as protected (their top speed widens the reach of the drones searched for), so the
    pairs found for a drone are the same whoever else is searched for. ``urgent`` (the picture's
    :func:`urgent_terms`): only the pairs :func:`may_be_urgent` could find urgent, within
    :func:`urgent_reach_m` (a few hundred metres where the full reach is kilometres): every pair
    of the full search within it, with the same checks, and no other.
    """
    if len(protected) == 0 or len(pic.twins) < 2:
        return np.empty(0, np.int64), np.empty(0, np.int64)
    speed = np.maximum(np.hypot(pic.intent[:, 0], pic.intent[:, 1]), np.hypot(pic.vel[:, 0], pic.vel[:, 1]))
    if top_speed is not None:
        speed = speed.copy()
        speed[protected] = np.maximum(speed[protected], top_speed)
    horizon = max(cfg.lookahead_s, cfg.resolve_horizon_s)
    v_floor = max(cfg.advisory_v_m, cfg.separation_v_m)
    mine = speed[protected]
    my_vz = np.abs(pic.vel[protected, 2])
    mes, others, dists = [], [], []
    for rows in _groups(speed, pic.alt):
        vmax = float(speed[rows].max())
        lo, hi = float(pic.alt[rows].min()), float(pic.alt[rows].max())
        vz = float(np.abs(pic.vel[rows, 2]).max())
        gap = np.maximum(lo - pic.alt[protected], 0.0) + np.maximum(pic.alt[protected] - hi, 0.0)
        can = gap <= v_floor + (my_vz + vz + 2 * VERTICAL_RATE_MARGIN_MS) * horizon
        if ask is not None:
            can &= ask
        if not can.any():
            continue
        q = np.flatnonzero(can)
        radius = reach_m(mine[q], vmax, cfg)
        if urgent is None:
            cell = float(max(300.0, min(reach_m(np.array([0.0]), vmax, cfg)[0] / 2, 20_000.0)))
        else:
            radius = np.minimum(radius, urgent_reach_m(urgent, protected[q], rows, cfg))
            cell = float(max(100.0, min(float(radius.max()) / 2, 20_000.0)))
        qi, ti, d = index.build(pic.xy[rows], cell).query_distances(pic.xy[protected[q]], radius)
        me_rows, other_rows = protected[q[qi]], rows[ti]
        keep = (other_rows != me_rows) & (other_rows != exclude[q[qi]])
        mes.append(me_rows[keep])
        others.append(other_rows[keep])
        dists.append(d[keep])
    if not mes:
        return np.empty(0, np.int64), np.empty(0, np.int64)
    me = np.concatenate(mes)
    other = np.concatenate(others)
    # Exact reach with both speeds, and the vertical reach with both climb rates.
    d = np.concatenate(dists)
    near_h = d <= reach_pair_m(speed[me], speed[other], cfg)
    climb = (np.abs(pic.vel[me, 2]) + np.abs(pic.vel[other, 2]) + 2 * VERTICAL_RATE_MARGIN_MS) * horizon
    near_v = np.abs(pic.alt[me] - pic.alt[other]) <= v_floor + climb
    keep = near_h & near_v
    return me[keep], other[keep]


def reach_pair_m(speed_me: np.ndarray, speed_other: np.ndarray, cfg: DeconflictConfig) -> np.ndarray:
    """:func:`reach_m` with the other's own speed (and its own zone floor)."""
    horizon = max(cfg.lookahead_s, cfg.resolve_horizon_s, cfg.response_time_s + cfg.t_probable_s)
    floor = 2 * travel_distances(speed_other, zone_settings(cfg))[1]
    reach = np.maximum(cfg.advisory_h_m + cfg.separation_h_m, floor) + (speed_me + speed_other) * horizon
    return np.minimum(reach, cfg.moi_radius_m)


@dataclass
class PairTable:
    """Per pair (protected drone ``me``, track ``other``), the quantities of sections 3 and 7."""

    me: np.ndarray
    other: np.ndarray
    risk: np.ndarray
    p_c: np.ndarray
    distance_m: np.ndarray
    me_ictd: np.ndarray
    me_pctd: np.ndarray
    other_ictd: np.ndarray
    other_pctd: np.ndarray
    range_rate_ms: np.ndarray
    t_cpa_s: np.ndarray
    cpa_h_m: np.ndarray
    advisory: np.ndarray
    t_conflict_s: np.ndarray
    """First predicted loss of separation on the intended velocities, ``inf`` when none
    within the resolution horizon."""
    grow_m: np.ndarray
    h_min_m: np.ndarray
    v_min_m: np.ndarray
    advisory_held: np.ndarray
    """The wider condition that keeps an advisory already raised: the closest approach within
    the advisory distance plus the whole growth (:func:`advisory_distance_m`'s hysteresis)."""

    def __len__(self) -> int:
        return len(self.me)


def growth_m(pic: Picture, me: np.ndarray, other: np.ndarray, cfg: DeconflictConfig) -> np.ndarray:
    """How much every zone and minimum grows for a pair (section 7.2): two sigmas of each
    twin's position, and how far either could have strayed from its straight prediction
    since its last measurement (half the manoeuvre acceleration times the age squared)."""
    share = growth_share_m(pic, cfg)
    return share[me] + share[other]


def growth_share_m(pic: Picture, cfg: DeconflictConfig) -> np.ndarray:
    """Each track's own term of :func:`growth_m` (a pair's growth is its two tracks' added)."""
    return 2.0 * pic.sigma_h + 0.5 * cfg.manoeuvre_accel_ms2 * pic.age ** 2


def advisory_distance_m(cfg: DeconflictConfig, grow_m: np.ndarray) -> np.ndarray:
    """The predicted miss distance under which a pair is advised, per pair: the advisory
    distance, or the grown separation with its margin where that is wider.

    The advisory distance (100 m) is already a buffer of 50 m over the separation: it covers
    the growth (two sigmas of each twin and their age) up to its width, and grows only beyond
    it, so the advisory volume always holds the grown minimum a resolution keeps. Once raised,
    an advisory is kept while the closest approach stays within the advisory distance plus the
    whole growth (``PairTable.advisory_held``): a noisy track's predicted miss wanders by tens
    of metres from one second to the next, and without that hysteresis the advisory flickered
    off and on (the same threshold for raising and keeping it did, 4 s after it was raised). It also
    always holds DAIDALUS's sensor-uncertainty-mitigated volume (DO-365A: the separation plus
    1.5 sigmas of the relative position; 2 (s1 + s2) >= 1.5 sqrt(s1^2 + s2^2), and 100 m holds
    50 m plus up to 33 m of sigma). Adding the growth on top of the 100 m, as until
    2026-12-24, advised a noisy non-cooperative drone's crossing 5.5 s before DAIDALUS's own
    uncertainty-grown alert (``docs/deconfliction.md``, "DAIDALUS"). Growth: :func:`growth_m`."""
    return np.maximum(cfg.advisory_h_m, cfg.separation_h_m + cfg.resolve_margin_m + grow_m)


def separation_minima(cfg: DeconflictConfig, grow_m: np.ndarray | float, ictd_sum_m: np.ndarray | float
                      ) -> tuple[np.ndarray, np.ndarray]:
    """(horizontal, vertical) distances a resolution keeps, per pair.

    The separation and its margin, grown like the zones; and never less than
    the pair's ICTZone sum (a cylinder around the paper's spheres), so that a
    resolution that works never lets the IcRz of section 3 begin.
    """
    grow = np.asarray(grow_m, dtype=float)
    sphere = np.asarray(ictd_sum_m, dtype=float) + grow
    h = np.maximum(cfg.separation_h_m + cfg.resolve_margin_m + grow, sphere + cfg.resolve_margin_m)
    v = np.maximum(np.full_like(sphere, cfg.separation_v_m + cfg.resolve_margin_v_m), sphere)
    return h, v


def assess_pairs(pic: Picture, me: np.ndarray, other: np.ndarray, cfg: DeconflictConfig) -> PairTable:
    """Zones, P_c, CPA, advisory and predicted conflict of every pair, vectorised.

    Zones are evaluated now and ``response_time_s`` ahead (the worse counts, so
    that a response lands before the zones meet); they grow by the twins'
    position uncertainty and by the distance the data delay hides (section 7.2).

    Written over contiguous columns (x, y, z apart), not ``[P, 3]`` rows: tens of thousands
    of pairs a cycle, where each strided column of a row array costs as much as its arithmetic.
    """
    rx = np.radians(pic.lon[other] - pic.lon[me]) * EARTH_RADIUS_M * pic.cos_lat[me]  # relative(), by column
    ry = np.radians(pic.lat[other] - pic.lat[me]) * EARTH_RADIUS_M
    rz = pic.alt[other] - pic.alt[me]
    ve, vn, vu = (np.ascontiguousarray(pic.vel[:, c]) for c in range(3))
    ie, in_, iu = (np.ascontiguousarray(pic.intent[:, c]) for c in range(3))
    ictd, pctd = travel_distances(np.hypot(ve, vn), zone_settings(cfg))  # per track, then per pair
    me_ictd, me_pctd, o_ictd, o_pctd = ictd[me], pctd[me], ictd[other], pctd[other]
    grow = growth_m(pic, me, other, cfg)
    isum, psum = me_ictd + o_ictd + grow, me_pctd + o_pctd + grow
    wx, wy, wz = ve[other] - ve[me], vn[other] - vn[me], vu[other] - vu[me]
    d_h2 = rx * rx + ry * ry
    d_now = np.sqrt(d_h2 + rz * rz)
    T = cfg.response_time_s
    ax, ay, az = rx + wx * T, ry + wy * T, rz + wz * T
    d_ahead = np.sqrt(ax * ax + ay * ay + az * az)
    risk_now, p_now = classify(d_now, isum, psum)
    risk_ahead, p_ahead = classify(d_ahead, isum, psum)
    risk = np.maximum(risk_now, risk_ahead)
    p_c = np.maximum(p_now, p_ahead)
    range_rate = (rx * wx + ry * wy + rz * wz) / np.maximum(d_now, 1e-6)
    # Lookahead on intended velocities: state-based CPA for traffic, intent for registered drones.
    jx, jy, jz = ie[other] - ie[me], in_[other] - in_[me], iu[other] - iu[me]
    j_h2 = jx * jx + jy * jy
    t_cpa = np.clip(-(rx * jx + ry * jy + rz * jz) / np.maximum(j_h2 + jz * jz, 1e-9), 0.0, cfg.lookahead_s)
    cx, cy = rx + jx * t_cpa, ry + jy * t_cpa
    cpa_h = np.sqrt(cx * cx + cy * cy)
    closing = (t_cpa > 0) & (np.abs(rz + jz * t_cpa) < cfg.advisory_v_m) & (cfg.lookahead_s > 0)
    advisory = closing & (cpa_h < advisory_distance_m(cfg, grow))
    advisory_held = closing & (cpa_h < cfg.advisory_h_m + grow)
    h_min, v_min = separation_minima(cfg, grow, me_ictd + o_ictd)
    # A pair already closer than its minimum (it passed just outside the separation, or came
    # into the picture close) keeps at least the distance it has now, never less than the
    # separation itself: diverging it is no conflict (its distance only grows, where the full
    # minimum sent a useless "conflict in 0 s" after every close pass), closing it is one at
    # once, and the sweep looks for the way out. DAIDALUS's recovery bands likewise resolve
    # against a reduced minimum once the full one is lost.
    d_h = np.sqrt(d_h2)
    h_min = np.where(d_h < h_min, np.maximum(d_h - RECOVERY_SLACK_M, cfg.separation_h_m + grow), h_min)
    # Only pairs whose horizontal closest approach within the horizon is inside the minimum
    # can lose separation; the exact window is computed for those alone.
    t_h = np.clip(-(rx * jx + ry * jy) / np.maximum(j_h2, 1e-9), 0.0, cfg.resolve_horizon_s)
    hx, hy = rx + jx * t_h, ry + jy * t_h
    near = hx * hx + hy * hy < h_min * h_min
    t_conflict = np.full(len(rx), np.inf)
    if near.any():
        rel = np.column_stack([rx[near], ry[near], rz[near]])
        vint = np.column_stack([jx[near], jy[near], jz[near]])
        t_conflict[near] = straight_conflict(rel, vint, cfg.resolve_horizon_s, h_min[near], v_min[near])[0]
    return PairTable(me, other, risk.astype(np.int8), p_c, d_now, me_ictd, me_pctd, o_ictd, o_pctd,
                     range_rate, t_cpa, cpa_h, advisory, t_conflict, grow, h_min, v_min,
                     advisory_held)


def may_be_urgent(pic: Picture, me: np.ndarray, other: np.ndarray, cfg: DeconflictConfig,
                  terms: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Per pair: whether :func:`urgent_rows` could find it urgent (False: it cannot), for a
    third of the operations :func:`assess_pairs` takes, so that a cycle assesses only the pairs
    of the drones it will look at.

    Both bounds use the pair's ICTD sum and growth (:func:`growth_share_m` per track),
    the most either minimum can be (:func:`separation_minima`: never more than the separation,
    its margin, the ICTD sum and the growth):

    - **no IcRz** now or ``response_time_s`` ahead: the horizontal distance now is beyond the
      ICTD sum and growth plus how far the two tracks (their speeds added) move meanwhile;
    - **no conflict within half the horizon**: the closest the pair's straight relative intent
      brings it horizontally within half the horizon (the line :func:`assess_pairs` checks)
      is beyond the largest horizontal minimum, reduced or not."""
    own, moves, _intent_h = urgent_terms(pic, cfg) if terms is None else terms
    rx = np.radians(pic.lon[other] - pic.lon[me]) * EARTH_RADIUS_M * pic.cos_lat[me]  # as assess_pairs
    ry = np.radians(pic.lat[other] - pic.lat[me]) * EARTH_RADIUS_M
    ie, in_ = np.ascontiguousarray(pic.intent[:, 0]), np.ascontiguousarray(pic.intent[:, 1])
    jx, jy = ie[other] - ie[me], in_[other] - in_[me]
    t = np.clip(-(rx * jx + ry * jy) / np.maximum(jx * jx + jy * jy, 1e-9), 0.0, cfg.resolve_horizon_s / 2)
    cx, cy = rx + jx * t, ry + jy * t
    sums = own[me] + own[other] + URGENT_BOUND_SLACK_M
    icrz = sums + moves[me] + moves[other]
    conflict = sums + (cfg.separation_h_m + cfg.resolve_margin_m)
    return (rx * rx + ry * ry <= icrz * icrz) | (cx * cx + cy * cy <= conflict * conflict)


URGENT_BOUND_SLACK_M = 1.0
"""Metres added to :func:`may_be_urgent`'s reach: rounding never decides it."""
URGENT_SEARCH_SLACK = (1.01, 5.0)
""":func:`urgent_reach_m` times this plus these metres: the search measures in the picture's
plane (``Picture.xy``), :func:`may_be_urgent` on each pair's own east-north offsets, which differ
by well under a metre per kilometre within a region."""


def urgent_terms(pic: Picture, cfg: DeconflictConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per track, the terms of :func:`may_be_urgent`'s bounds: its ICTD and growth, how far it
    moves in ``response_time_s``, and its horizontal intended speed (computed once a cycle, for
    the urgent-reach search and the bound alike)."""
    speed_h = np.hypot(pic.vel[:, 0], pic.vel[:, 1])
    ictd, _pctd = travel_distances(speed_h, zone_settings(cfg))
    own = ictd + growth_share_m(pic, cfg)
    moves = np.sqrt(speed_h * speed_h + pic.vel[:, 2] * pic.vel[:, 2]) * cfg.response_time_s
    return own, moves, np.hypot(pic.intent[:, 0], pic.intent[:, 1])


def urgent_reach_m(terms: tuple[np.ndarray, np.ndarray, np.ndarray], me: np.ndarray, rows: np.ndarray,
                   cfg: DeconflictConfig) -> np.ndarray:
    """Per drone ``me``: the farthest any of the tracks ``rows`` can be now and still make a pair
    :func:`may_be_urgent` keeps, from the largest of their terms. An IcRz bound holds the
    distance now within both tracks' ICTD and growth plus their moves; a conflict within half
    the horizon holds the closest approach on the relative intent within both plus the
    separation and margin, and the distance now is at most that plus both intended speeds times
    half the horizon (the relative intended speed is never more than the two added)."""
    own, moves, intent_h = terms
    sums = own[me] + float(own[rows].max()) + URGENT_BOUND_SLACK_M
    icrz = moves[me] + float(moves[rows].max())
    conflict = cfg.separation_h_m + cfg.resolve_margin_m + (intent_h[me] + float(intent_h[rows].max())) \
        * cfg.resolve_horizon_s / 2
    factor, metres = URGENT_SEARCH_SLACK
    return (sums + np.maximum(icrz, conflict)) * factor + metres


def active_rows(table: PairTable, n: int) -> list[bool]:
    """Per track row (``n`` of them): whether it is a protected drone with any risk, advisory,
    or predicted conflict in the table (a mask: no sort of the whole table to find them)."""
    hot = (table.risk > NONE) | table.advisory | np.isfinite(table.t_conflict_s)
    mask = np.zeros(n, bool)
    mask[table.me[hot]] = True
    return mask.tolist()


def urgent_rows(table: PairTable, cfg: DeconflictConfig, n: int) -> list[bool]:
    """Per track row: whether it is a protected drone that must be looked at this very cycle:
    an IcRz, or a loss of separation predicted within half the resolution horizon (a PcRz, a
    warning, can wait for the drone's own slot)."""
    hot = (table.risk >= ICRZ) | (table.t_conflict_s <= cfg.resolve_horizon_s / 2)
    mask = np.zeros(n, bool)
    mask[table.me[hot]] = True
    return mask.tolist()
