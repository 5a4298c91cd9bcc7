"""The lookahead layer of section 7: exact conflict windows, the grid index, intent,
the resolution sweep with geofences, central coordination and the state machine."""

from __future__ import annotations

import math
import re

import msgspec
import numpy as np
import pytest

from services.common.config import DeconflictConfig
from services.common.geodesy import destination
from services.common.schemas import (
    Command,
    DroneInfo,
    Extent,
    FlightInfo,
    GeofenceInfo,
    Twin,
    Waypoint,
)
from services.deconflict.conflicts import conflict_times, first_conflict, straight_conflict
from services.deconflict.cycle import CycleStats, cycle, slot_of
from services.deconflict.failover import decode_state, encode_state
from services.deconflict.index import GridIndex
from services.deconflict.intent import (
    Intent,
    along,
    next_leg,
    route_intent,
    route_points,
    sample,
    sample_many,
)
from services.deconflict.policy import DroneState, Response, assess, step
from services.deconflict.resolve import icrz_target, sample_times, sweep

CFG = DeconflictConfig(clear_hold_s=1.0)
EVERY_CYCLE = CFG.model_copy(update={"resolve_hz": CFG.cycle_hz})
"""For one-cycle tests: every drone looked at in every cycle (no staggering)."""
LAT0, LON0 = 47.4, 8.5


def at(east: float, north: float = 0.0) -> tuple[float, float]:
    lat, lon = destination(LAT0, LON0, 90.0, east)
    lat, lon = destination(float(lat), float(lon), 0.0, north)
    return float(lat), float(lon)


def twin(ident: str, east: float, north: float = 0.0, ve: float = 0.0, vn: float = 0.0, alt: float = 100.0,
         t: float = 0.0, drone: str | None = None) -> Twin:
    lat, lon = at(east, north)
    return Twin(t=t, id=ident, lat=lat, lon=lon, alt_m=alt, ve=ve, vn=vn, vu=0.0, sigma_h_m=0.0,
                sigma_v_m=0.0, t_meas=t, source="ec", region="n47e008", drone=drone)


def info(ident: str, **kw) -> DroneInfo:
    return DroneInfo(**{"id": ident, "operator": "op", "transponder": f"T-{ident}", **kw})


def flight(ident: str, *points: tuple[float, float]) -> FlightInfo:
    return FlightInfo(id=f"f-{ident}", drone=ident, operator="op", speed_ms=10.0,
                      route=[Waypoint(lat=at(e, n)[0], lon=at(e, n)[1], alt_m=100.0) for e, n in points])


# -- exact conflict windows ----------------------------------------------------------------
def test_straight_conflict_times_head_on_and_vertical() -> None:
    t, min_h = straight_conflict(np.array([[100.0, 0.0, 0.0]]), np.array([[-10.0, 0.0, 0.0]]), 30.0, 50.0, 15.0)
    assert t[0] == pytest.approx(5.0) and min_h[0] == pytest.approx(0.0, abs=1e-9)
    t, _ = straight_conflict(np.array([[100.0, 0.0, 20.0]]), np.array([[-10.0, 0.0, 0.0]]), 30.0, 50.0, 15.0)
    assert np.isinf(t[0]), "20 m apart vertically is separated at 15 m"
    t, _ = straight_conflict(np.array([[100.0, 60.0, 0.0]]), np.array([[-10.0, 0.0, 0.0]]), 30.0, 50.0, 15.0)
    assert np.isinf(t[0]), "passes 60 m abeam"
    # Converging vertically: horizontally inside from the start, vertically inside after 1 s.
    t, _ = straight_conflict(np.array([[10.0, 0.0, 25.0]]), np.array([[0.0, 0.0, -10.0]]), 30.0, 50.0, 15.0)
    assert t[0] == pytest.approx(1.0)


def test_first_conflict_matches_dense_sampling_on_random_paths() -> None:
    rng = np.random.default_rng(7)
    rel = rng.uniform(-300, 300, (400, 16, 3))
    rel[..., 2] *= 0.1
    t, min_h = first_conflict(rel, 2.0, 50.0, 15.0)
    fine = np.linspace(0.0, 1.0, 401)
    for i in range(len(rel)):
        seg = rel[i, :-1, None, :] + (rel[i, 1:, None, :] - rel[i, :-1, None, :]) * fine[None, :, None]
        h = np.hypot(seg[..., 0], seg[..., 1])
        inside = (h < 50.0) & (np.abs(seg[..., 2]) < 15.0)
        times = (np.arange(15)[:, None] + fine[None, :]) * 2.0
        dense = times[inside].min() if inside.any() else np.inf
        if np.isinf(dense):
            assert np.isinf(t[i]) or t[i] >= dense - 0.02
        else:
            assert t[i] == pytest.approx(dense, abs=0.01)
        assert min_h[i] == pytest.approx(h.min(), abs=0.5)


def test_conflict_times_match_dense_sampling_with_still_and_level_segments() -> None:
    rng = np.random.default_rng(11)
    start = rng.uniform(-400, 400, (300, 1, 3))
    step = rng.uniform(-60, 60, (300, 1, 3))
    rel = start + step * np.arange(8)[None, :, None]
    rel[..., 2] *= 0.05
    rel[::5, :, 2] = rel[::5, :1, 2]          # level flight
    rel[::7, :, :2] = rel[::7, :1, :2]        # no horizontal motion (inside the disc or never)
    rel[::9, 3:, :] = rel[::9, 3:4, :]        # stops half way
    h, v = rng.uniform(30, 120, 300), rng.uniform(5, 30, 300)
    t = conflict_times(rel, 2.0, h, v)
    fine = np.linspace(0.0, 1.0, 801)
    seg = rel[:, :-1, None, :] + (rel[:, 1:, None, :] - rel[:, :-1, None, :]) * fine[None, None, :, None]
    inside = (np.hypot(seg[..., 0], seg[..., 1]) < h[:, None, None]) & (np.abs(seg[..., 2]) < v[:, None, None])
    times = (np.arange(7)[:, None] + fine[None, :]) * 2.0
    dense = np.where(inside, times[None], np.inf).reshape(300, -1).min(axis=1)
    assert np.isfinite(dense).sum() > 20 and np.isinf(dense).sum() > 100
    assert (np.isfinite(t) == np.isfinite(dense)).all()
    np.testing.assert_allclose(t[np.isfinite(t)], dense[np.isfinite(dense)], atol=0.01)
    np.testing.assert_array_equal(t, first_conflict(rel, 2.0, h, v)[0])


# -- spatial index -------------------------------------------------------------------------
def test_grid_index_finds_exactly_what_brute_force_finds() -> None:
    rng = np.random.default_rng(3)
    xy = rng.uniform(-20_000, 20_000, (5000, 2))
    centres = rng.uniform(-20_000, 20_000, (200, 2))
    radii = rng.uniform(100, 4000, 200)
    qi, ti = GridIndex.build(xy, 1500.0).query(centres, radii)
    got = set(zip(qi.tolist(), ti.tolist(), strict=True))
    d = np.linalg.norm(xy[None, :, :] - centres[:, None, :], axis=2)
    want = {(int(q), int(t)) for q, t in zip(*np.nonzero(d <= radii[:, None]), strict=True)}
    assert got == want and len(got) > 1000
    qi, ti, dist = GridIndex.build(xy, 1500.0).query_distances(centres, radii)
    np.testing.assert_allclose(dist, d[qi, ti], rtol=1e-12)


# -- intent --------------------------------------------------------------------------------
def test_route_intent_turns_at_the_waypoint_and_legs_advance() -> None:
    f = flight("d1", (0, 0), (200, 0), (200, 300))
    here = (*at(100, 0), 100.0)
    intent = route_intent(f, 1, here, 10.0, 60.0)
    assert intent is not None and intent.bends_within(30.0) and not intent.bends_within(5.0)
    p = sample(intent, here, np.array([0.0, 10.0, 20.0]))
    assert p[1] == pytest.approx([100.0, 0.0, 0.0], abs=0.5)  # at the corner after 10 s
    assert p[2] == pytest.approx([100.0, 100.0, 0.0], abs=0.5)  # then north
    assert route_intent(f, 1, (*at(100, 80), 100.0), 10.0, 60.0) is None, "80 m off the route"
    # Conformance: along the leg, no faster than the registration allows.
    assert route_intent(f, 1, here, 10.0, 60.0, (10.0, 0.0), 15.0) is not None
    assert route_intent(f, 1, here, 10.0, 60.0, (0.0, -10.0), 15.0) is None, "flying across the leg"
    assert route_intent(f, 1, here, 10.0, 60.0, (-10.0, 0.0), 15.0) is None, "flying against it"
    assert route_intent(f, 1, here, 80.0, 60.0, (80.0, 0.0), 15.0) is None, "a manned aircraft's speed"
    assert next_leg(f.route, 1, *at(150, 0), 8.0) == 1
    assert next_leg(f.route, 1, *at(205, 5), 8.0) == 2, "reached"
    assert next_leg(f.route, 1, *at(230, 40), 8.0) == 2, "passed"


def test_intent_prediction_sees_a_conflict_after_a_turn_that_state_does_not() -> None:
    """A registered drone about to turn onto the protected drone's track."""
    me = twin("T-d1", 200, 0, ve=10.0, drone="d1")  # at (400, 0) in 20 s
    other = twin("T-d2", 300, -100, ve=10.0, drone="d2")  # east, north at (400, -100): (400, 0) in 20 s
    drones = {"d1": info("d1"), "d2": info("d2")}
    flights = {"d1": flight("d1", (-100, 0), (2000, 0)), "d2": flight("d2", (0, -100), (400, -100), (400, 2000))}
    states: dict[str, DroneState] = {}
    out = {o.drone: o for o in cycle(states, [me, other], drones, flights.get, EVERY_CYCLE, 0.0)}
    assert any(o.state.level == "manoeuvring" for o in out.values()), out
    # State-based only (both straight east, 100 m apart): no predicted loss of separation.
    pairs = assess(me, [twin("X", 300, -100, ve=10.0)], CFG, 0.0)
    assert not any(math.isfinite(p.t_conflict_s) for p in pairs)


# -- the sweep -----------------------------------------------------------------------------
def _head_on_paths(distance: float, speed: float = 10.0) -> np.ndarray:
    times = sample_times(CFG)
    return np.stack([distance - speed * times, 0 * times, 0 * times], axis=-1)[None]


def test_sweep_turns_right_by_the_least_that_keeps_separation() -> None:
    others = _head_on_paths(400.0)
    res = sweep(np.array([0.0, 10.0, 0.0]) * 0 + np.array([10.0, 0.0, 0.0]), 90.0, 10.0, info("d1"), others,
                np.array([65.0]), np.array([50.0]), CFG, (LAT0, LON0, 100.0), 0.0, [])
    assert res is not None and res.conflict_free
    assert res.offset_deg > 0, "of two equal turns, the right one"
    smaller = sweep(np.array([10.0, 0.0, 0.0]), 90.0, 10.0, info("d1"), others, np.array([65.0]),
                    np.array([50.0]), CFG.model_copy(update={"resolve_step_deg": 5.0}), (LAT0, LON0, 100.0), 0.0, [])
    assert smaller.offset_deg <= res.offset_deg
    # Every sampled point of the chosen path keeps the minimum from the intruder.
    gap = np.hypot(*(others[0][:, :2] - res.path[:, :2]).T)
    assert gap.min() >= 65.0 - 1.0


def test_inside_the_minimum_the_way_out_does_not_cross_the_front_of_the_drone_beside() -> None:
    """Two drones side by side, 72 m apart, inside their grown 75 m minimum: every candidate is
    "in conflict at 0 s". The way out must not come closer on the way (bluesky-500: g424 was
    sent at full speed across the front of g329 because that path ended farthest away)."""
    times = sample_times(CFG)
    # The other: 57 m east and 45 m south, flying north at 7.7 m/s (its plan).
    others = np.stack([57.0 + 0 * times, -45.0 + 7.7 * times, 0 * times], axis=-1)[None]
    now_m = math.hypot(57.0, 45.0)
    res = sweep(np.array([1.0, 7.6, 0.0]), 8.0, 15.4, info("d1", diversion_deg=60.0), others,
                np.array([75.0]), np.array([15.0]), CFG, (LAT0, LON0, 100.0), 0.0, [])
    assert res is not None and not res.conflict_free and res.t_first_s == 0.0
    gap = np.hypot(*(others[0][:, :2] - res.path[:, :2]).T)
    assert gap.min() >= now_m - 5.0, f"the way out came to {gap.min():.0f} m (now {now_m:.0f} m)"


def test_where_nothing_keeps_separation_the_way_out_does_not_give_away_the_height_it_has(monkeypatch) -> None:
    """A drone 30 m above another and 10 m beside it, inside their grown minima (76 m, 51 m: the
    ICTD spheres of two drones at 10 m/s), a third flight 200 m ahead and 50 m up: every
    candidate is "in conflict at 0 s". The way out must not descend through the one below
    (ring-16, seed 1: a drone sent 57 m down onto another 30 m below it, a loss of separation);
    judged by how far apart the paths end alone, it did. Where only height-giving candidates
    are left it still flies one of them."""
    import services.deconflict.resolve as resolve
    from services.deconflict.resolve import gives_height

    times = sample_times(CFG)

    def still(east: float, north: float, up: float) -> np.ndarray:
        return np.stack([east + 0 * times, north + 0 * times, up + 0 * times], axis=-1)

    below, above = still(0.0, 10.0, -30.0), still(-200.0, 0.0, 50.0)  # around the own drone
    step = np.minimum(times * 4.0, 57.0)
    level = np.stack([-10.0 * times, 0 * times, 0 * times], axis=-1)
    down, up = level.copy(), level.copy()
    down[:, 2], up[:, 2] = -step, step
    h_min, v_min = np.array([76.0]), np.array([51.0])
    assert gives_height(np.stack([level, down, up]), below[None], h_min, v_min, CFG).tolist() == [False, True, False]
    far = below[None].copy()
    far[..., 0] += 500.0  # beyond its horizontal minimum all the way: nothing to give away
    assert not gives_height(np.stack([level, down, up]), far, h_min, v_min, CFG).any()

    def way_out():
        return sweep(np.array([-10.0, 0.0, 0.0]), 270.0, 10.0, info("d1"), np.stack([below, above]),
                     np.full(2, 76.0), np.full(2, 51.0), CFG, (LAT0, LON0, 100.0), 0.0, [])

    res = way_out()
    assert res is not None and not res.conflict_free and res.climb_m >= 0.0, res
    monkeypatch.setattr(resolve, "gives_height", lambda paths, *_a: np.zeros(len(paths), bool))
    assert way_out().climb_m < -50.0  # the way out by its end alone: down through the one below
    monkeypatch.setattr(resolve, "gives_height", lambda paths, *_a: np.ones(len(paths), bool))
    assert way_out() is not None  # all of them give height: one is still flown


def _fence(name: str, corners: list[tuple[float, float]]) -> GeofenceInfo:
    return GeofenceInfo(id=name, name=name, extents=[Extent(t0=-1e9, t1=1e9, alt_lo=0.0, alt_hi=500.0,
                                                            polygon=tuple(at(e, n) for e, n in corners))])


def test_geofence_cancels_the_turn_into_it_and_everything_fenced_means_none() -> None:
    others = _head_on_paths(400.0)
    south = _fence("school", [(0, -20), (600, -20), (600, -600), (0, -600)])  # right of an eastbound drone
    res = sweep(np.array([10.0, 0.0, 0.0]), 90.0, 10.0, info("d1"), others, np.array([65.0]), np.array([50.0]),
                CFG, (LAT0, LON0, 100.0), 0.0, [south])
    assert res is not None and res.offset_deg < 0 and "school" in res.blocked
    everywhere = _fence("all", [(-2000, -2000), (2000, -2000), (2000, 2000), (-2000, 2000)])
    assert sweep(np.array([10.0, 0.0, 0.0]), 90.0, 10.0, info("d1"), others, np.array([65.0]), np.array([50.0]),
                 CFG, (LAT0, LON0, 100.0), 0.0, [everywhere]) is None


def test_icrz_sweep_prefers_cfz_then_crlz_and_is_cancelled_by_geofences() -> None:
    me_origin = (LAT0, LON0, 100.0)
    rel = np.array([[40.0, 0.0, 0.0]])
    vel = np.array([[-20.0, 0.0, 0.0]])
    # In 2 s the intruder is where the drone was; every 30 m target is 30 m from it.
    args = (150.0, 100.0, 30.0, 15.0, 100.0, 90.0, rel, vel)
    assert icrz_target(*args, np.array([20.0]), np.array([25.0]), info("d1"), me_origin, 0.0, []).zone == "cFz"
    assert icrz_target(*args, np.array([20.0]), np.array([40.0]), info("d1"), me_origin, 0.0, []).zone == "cRLz"
    assert icrz_target(*args, np.array([50.0]), np.array([100.0]), info("d1"), me_origin, 0.0, []).zone == "Alg5"
    everywhere = _fence("all", [(-2000, -2000), (2000, -2000), (2000, 2000), (-2000, 2000)])
    assert icrz_target(150.0, 100.0, 30.0, 15.0, 100.0, 90.0, rel, vel, np.array([50.0]), np.array([100.0]),
                       info("d1"), me_origin, 0.0, [everywhere]) is None
    me = twin("T-d1", 0, 0, ve=10.0, drone="d1")
    intruder = twin("X", 40, 0, ve=-20.0)
    _state, _tr, resp = step(DroneState(), me, [intruder], info("d1"), None, CFG, 0.0, fences=[everywhere])
    assert resp and resp[0].type == "hold" and "cancelled" in resp[0].reason


# -- the state machine and coordination over a whole encounter -----------------------------
def fly(states, twins_at, drones, flights, seconds: float, dt: float = 0.2, fences=None,
        noise: tuple[np.random.Generator, float, float] | None = None,
        shards: list[set[str]] | None = None, wait_s: float = 0.5):
    """Advance a tiny world: each drone flies its last command's target at its speed.

    ``noise``: (generator, position sigma m, velocity sigma m/s) added to every twin, as a
    station's measurement noise reaches the twins. ``shards``: the drones each deconflict shard
    commands; each shard keeps its own states and sees the others' as they were published (on
    the wire, :mod:`services.deconflict.failover`) at the end of the step before, so two shards
    plan in the same step each from the other's last state (``waiting`` entries in the log)."""
    log = []
    own_states = [{} for _ in shards] if shards else []
    waiting = [{} for _ in shards] if shards else []
    published: dict[str, DroneState] = {}
    published_t: dict[str, float] = {}
    pos = {k: np.array(v[0], dtype=float) for k, v in twins_at.items()}
    vel = {k: np.array(v[1], dtype=float) for k, v in twins_at.items()}
    for step_k in range(int(seconds / dt)):
        t = step_k * dt
        seen_p, seen_v = dict(pos), dict(vel)
        if noise is not None:
            rng, sigma_p, sigma_v = noise
            seen_p = {k: p + np.r_[rng.normal(0.0, sigma_p, 2), 0.0] for k, p in pos.items()}
            seen_v = {k: v + np.r_[rng.normal(0.0, sigma_v, 2), 0.0] for k, v in vel.items()}
        twins = [twin(f"T-{k}" if k in drones else k, *seen_p[k][:2], ve=seen_v[k][0], vn=seen_v[k][1],
                      alt=pos[k][2], t=t, drone=k if k in drones else None) for k in pos]
        if shards is None:
            outcomes = cycle(states, twins, drones, flights.get, CFG, t, fences=fences)
        else:
            outcomes = []
            for k, own in enumerate(shards):
                stats = CycleStats()
                outcomes += cycle(own_states[k], twins, drones, flights.get, CFG, t, fences=fences, stats=stats,
                                  step=own, foreign={d: st for d, st in published.items() if d not in own},
                                  foreign_t=published_t, waiting=waiting[k], wait_s=wait_s,
                                  others=set(drones) - own)
                if stats.waiting:
                    log += [(t, d, "waiting", w.since) for d, w in waiting[k].items()]
            published = {d: decode_state(encode_state(st)) for mine in own_states for d, st in mine.items()}
            published_t = dict.fromkeys(published, t)
            states.update(published)
        for o in outcomes:
            log += [(t, o.drone, "alert", tr) for tr in o.transitions]
            for r in o.responses:
                log.append((t, o.drone, "cmd", r))
                if r.type in ("reposition", "return_to_start"):
                    lat, lon = r.lat, r.lon
                    e = (lon - LON0) * math.pi / 180 * 6_378_137.0 * math.cos(math.radians(LAT0))
                    n = (lat - LAT0) * math.pi / 180 * 6_378_137.0
                    d = np.array([e, n, r.alt_m]) - pos[o.drone]
                    speed = r.speed_ms or 10.0
                    vel[o.drone] = d / max(np.linalg.norm(d), 1e-6) * speed
                elif r.type == "resume":
                    route = flights[o.drone].route
                    w = route[r.waypoint]
                    e = (w.lon - LON0) * math.pi / 180 * 6_378_137.0 * math.cos(math.radians(LAT0))
                    n = (w.lat - LAT0) * math.pi / 180 * 6_378_137.0
                    d = np.array([e, n, w.alt_m]) - pos[o.drone]
                    vel[o.drone] = d / max(np.linalg.norm(d), 1e-6) * 10.0
        for k in pos:
            pos[k] = pos[k] + vel[k] * dt
        log.append((t, None, "pos", {k: pos[k].copy() for k in pos}))
    return log


def min_separation(log, a: str, b: str) -> float:
    return min(float(np.hypot(*(p[a][:2] - p[b][:2]))) for _t, _d, kind, p in log if kind == "pos")


def test_head_on_registered_pair_complementary_no_loss_and_return() -> None:
    drones = {"d1": info("d1"), "d2": info("d2")}
    flights = {"d1": flight("d1", (-100, 0), (1500, 0)), "d2": flight("d2", (1500, 0), (-100, 0))}
    states: dict[str, DroneState] = {}
    log = fly(states, {"d1": ((0, 0, 100), (10, 0, 0)), "d2": ((1400, 0, 100), (-10, 0, 0))},
              drones, flights, 120.0)
    assert min_separation(log, "d1", "d2") >= CFG.separation_h_m
    levels = {d: [e.level for _t, dd, k, e in log if k == "alert" and dd == d] for d in drones}
    first = min(((t, e) for t, _d, k, e in log if k == "alert"), key=lambda te: te[0])
    assert first[1].level == "advisory" and 70.0 - first[0] >= 40.0, "CPA at 70 s: alerted 40 s or more before"
    manoeuvred = [d for d in drones if "manoeuvring" in levels[d]]
    assert manoeuvred, levels
    for d in manoeuvred:
        assert levels[d][-1] == "clear" and "returning" in levels[d], levels[d]
    # Turns are complementary: both to their own right (south for d1, north for d2), never into each other.
    repos = [(d, e) for _t, d, k, e in log if k == "cmd" and e.type == "reposition" and e.reason.startswith("conflict")]
    for d, e in repos:
        north = (e.lat - LAT0) * 111_000
        assert (north < 0) if d == "d1" else (north > 0), (d, e.reason)
    # Alerts do not flap: no level is entered twice in a row and each drone has few changes.
    for d in drones:
        assert all(a != b for a, b in zip(levels[d], levels[d][1:], strict=False)), levels[d]
        assert len(levels[d]) <= 6, levels[d]


def test_a_head_on_pair_across_a_shard_border_decides_one_after_the_other() -> None:
    """d1 and d2 are commanded by two deconflict shards, each seeing the other's drone only as
    published a step before (services/deconflict/shards.py). d2 (the larger id), about to turn,
    waits until d1's owner has published its decision, then plans against d1's plan: the
    encounter goes as under one instance (d1 turns to its right, d2 holds its route), with as
    many commands. Without the wait both decide at once from each other's old path: both turn,
    both see the risk over, both turn back, over and over."""
    drones = {"d1": info("d1"), "d2": info("d2")}
    flights = {"d1": flight("d1", (-100, 0), (1500, 0)), "d2": flight("d2", (1500, 0), (-100, 0))}
    start = {"d1": ((0, 0, 100), (10, 0, 0)), "d2": ((1400, 0, 100), (-10, 0, 0))}

    def commands(log) -> list[tuple[str, Response]]:
        return [(d, e) for _t, d, k, e in log if k == "cmd"]

    one = fly({}, start, drones, flights, 120.0)
    log = fly({}, start, drones, flights, 120.0, shards=[{"d1"}, {"d2"}])
    assert min_separation(log, "d1", "d2") >= CFG.separation_h_m
    waits = [(t, d, since) for t, d, k, since in log if k == "waiting"]
    assert waits and {d for _t, d, _s in waits} == {"d2"}, "only the drone that decides second waits"
    assert max(t - since for t, _d, since in waits) <= 0.5 + 1e-9, "a wait is bounded"
    cmds = commands(log)
    assert len(cmds) <= len(commands(one)) + 1, [(d, e.reason) for d, e in cmds]
    for d, e in cmds:
        if e.type == "reposition" and e.reason.startswith("conflict"):  # to its own right
            assert (e.lat - LAT0) * 111_000 < 0 if d == "d1" else (e.lat - LAT0) * 111_000 > 0, (d, e.reason)
    levels = [e.level for _t, dd, k, e in log if k == "alert" and dd == "d1"]
    assert "manoeuvring" in levels and levels[-1] == "clear" and "returning" in levels, levels
    # The control: the same two shards without the wait chatter.
    blind = fly({}, start, drones, flights, 120.0, shards=[{"d1"}, {"d2"}], wait_s=0.0)
    assert len(commands(blind)) > 3 * len(cmds), len(commands(blind))


def test_no_resolution_walks_into_a_third_drone() -> None:
    """d1 meets d2 head-on while d3 flies beside d1 on its right: d1 must not turn into d3."""
    drones = {k: info(k) for k in ("d1", "d2", "d3")}
    flights = {"d1": flight("d1", (-100, 0), (1500, 0)), "d2": flight("d2", (1500, 0), (-100, 0)),
               "d3": flight("d3", (-100, -90), (1500, -90))}
    states: dict[str, DroneState] = {}
    log = fly(states, {"d1": ((0, 0, 100), (10, 0, 0)), "d2": ((1000, 0, 100), (-10, 0, 0)),
                       "d3": ((0, -90, 100), (10, 0, 0))}, drones, flights, 100.0)
    for a, b in (("d1", "d2"), ("d1", "d3"), ("d2", "d3")):
        assert min_separation(log, a, b) >= CFG.separation_h_m, (a, b)


def test_pilot_controlled_drone_is_advised_not_commanded() -> None:
    me = twin("T-d1", 0, 0, ve=10.0, drone="d1")
    other = twin("X", 350, 0, ve=-10.0)
    state, tr, resp = step(DroneState(), me, [other], info("d1", control="PC"), flight("d1", (-100, 0), (2000, 0)),
                           CFG, 0.0)
    assert [t.level for t in tr] == ["advisory"] and "pilot advised heading" in tr[0].reason and not resp
    # With the bands: head-on, the course flown is in conflict, so it is not among the free headings.
    free = re.search(r"free headings ([\d\-, ]+);", tr[0].reason)
    assert free, tr[0].reason
    runs = [tuple(float(x) for x in r.split("-")) for r in free.group(1).split(", ")]
    assert runs and not any(lo <= 90.0 <= hi if lo <= hi else (lo <= 90.0 or hi >= 90.0) for lo, hi in runs), runs
    advised = float(re.search(r"pilot advised heading (\d+)", tr[0].reason).group(1))
    assert any(lo <= advised <= hi if lo <= hi else (advised >= lo or advised <= hi) for lo, hi in runs), tr[0].reason


def test_fully_autonomous_drone_resolves_on_the_lookahead_before_any_zone() -> None:
    me = twin("T-d1", 0, 0, ve=10.0, drone="d1")
    other = twin("X", 350, 0, ve=-10.0)  # conflict in about 14 s, zones far apart
    state, tr, resp = step(DroneState(), me, [other], info("d1"), flight("d1", (-100, 0), (2000, 0)), CFG, 0.0)
    assert state.pairs[0].risk == 0
    assert [t.level for t in tr] == ["manoeuvring"] and "conflict with X in" in tr[0].reason
    assert resp[0].type == "reposition" and resp[0].reason.startswith("conflict with X")
    # A registered drone's resolution becomes its plan (the path others are checked against).
    assert state.plan is not None and state.plan.kind == "resolution"


def test_staggering_looks_at_each_quiet_drone_once_per_resolve_period() -> None:
    """Drones with only an advisory are stepped on their own slot; a zone risk every cycle."""
    drones = {f"d{k}": info(f"d{k}") for k in range(20)}
    twins = [twin(f"T-d{k}", 5000.0 * k, 0, ve=10.0, drone=f"d{k}") for k in range(20)]
    twins += [twin(f"X{k}", 5000.0 * k + 1200, 30, ve=-10.0) for k in range(19)]  # advisory, CPA in 60 s
    twins.append(twin("X19", 5000.0 * 19 + 40, 0, ve=-10.0))  # IcRz for d19
    seen: dict[str, int] = {}
    states: dict[str, DroneState] = {}
    for k in range(5):
        for o in cycle(states, twins, drones, lambda _d: None, CFG, k / CFG.cycle_hz):
            seen[o.drone] = seen.get(o.drone, 0) + 1
    assert seen.pop("d19") == 5
    assert set(seen.values()) == {1} and len(seen) == 19


def test_a_returning_drone_is_stepped_every_cycle_but_its_way_back_sampled_on_its_slot() -> None:
    """A drone returning to its route (to the bend at (100, 0), then north) with a hovering track
    on the route 150 m past the bend: the loss of separation lies beyond the bend, 25 s ahead,
    so the cycle's straight check along its intent (due east) does not see it and it is not
    urgent. The drone is stepped in every cycle (to see it arrive), its sampled way back only on
    its own slot: there, and not before, it is found blocked and resolved."""
    ident = next(f"d{k}" for k in range(100) if slot_of(f"d{k}", 5) == 3)
    route = flight(ident, (-500, 0), (100, 0), (100, 1000))
    drones = {ident: info(ident)}
    back = route.route[1]
    twins = [twin(f"T-{ident}", 0, 0, ve=10.0, drone=ident), twin("X", 100, 150)]
    states = {ident: DroneState(level="returning", return_target=back, resume_waypoint=2, leg=1,
                                manoeuvre_start=route.route[0])}
    assert CFG.cycle_hz / CFG.resolve_hz == 5
    seen = []
    for k in range(4):
        out = cycle(states, twins, drones, lambda _d: route, CFG, k / CFG.cycle_hz)
        [o] = [o for o in out if o.drone == ident]  # stepped in every cycle while returning
        seen.append((o.state.level, [tr.reason for tr in o.transitions], [r.type for r in o.responses]))
    assert seen[:3] == [("returning", [], [])] * 3, seen
    assert seen[3] == ("manoeuvring", ["the way back is not clear"], ["reposition"]), seen


def test_cycle_only_steps_drones_with_something_near_and_matches_single_drone_assessment() -> None:
    rng = np.random.default_rng(11)
    twins = []
    for k in range(400):
        e, n = rng.uniform(-15_000, 15_000, 2)
        speed, track = rng.uniform(5, 60), rng.uniform(0, 2 * math.pi)
        twins.append(twin(f"X{k}", e, n, ve=speed * math.sin(track), vn=speed * math.cos(track),
                          alt=float(rng.uniform(50, 400)), drone=f"d{k}" if k < 40 else None))
    drones = {f"d{k}": info(f"d{k}") for k in range(40)}
    stats = CycleStats()
    states: dict[str, DroneState] = {}
    outcomes = cycle(states, twins, drones, lambda _d: None, EVERY_CYCLE, 0.0, stats=stats)
    assert stats.protected == 40 and stats.active == len(outcomes) < 40
    by_drone = {o.drone: o for o in outcomes}
    for k in range(40):
        me = twins[k]
        single = {p.other: p for p in assess(me, [tw for tw in twins if tw is not me], CFG, 0.0)}
        if f"d{k}" in by_drone:
            batch = {p.other: p for p in by_drone[f"d{k}"].state.pairs}
            assert batch.keys() == single.keys()
            for other, p in batch.items():
                assert p.risk == single[other].risk and p.t_cpa_s == pytest.approx(single[other].t_cpa_s)
        else:
            assert not any(p.risk or p.advisory or math.isfinite(p.t_conflict_s) for p in single.values())


def test_return_to_start_is_a_typed_command_the_link_carries_out() -> None:
    from services.common.autopilots import ARDUCOPTER
    from services.drone_link.translate import plan_for

    cmd = Command(id="c1", drone="d1", seq=1, t=0.0, expires=5.0, type="return_to_start", lat=47.4, lon=8.5,
                  alt_m=100.0, speed_ms=5.0)
    plan = plan_for(cmd, ARDUCOPTER)
    assert plan.steps[0].params[4] == round(47.4 * 1e7) and plan.expect_mode == ARDUCOPTER.reposition_mode


def test_along_samples_constant_speed() -> None:
    here = (LAT0, LON0, 100.0)
    intent = along([Waypoint(lat=at(100)[0], lon=at(100)[1], alt_m=100.0)], here, 10.0, "resolution")
    p = sample(intent, here, np.array([0.0, 5.0, 20.0]))
    assert p[1][0] == pytest.approx(50.0, abs=0.1) and p[2][0] == pytest.approx(100.0, abs=0.1)


def _avoidance(log, d: str) -> list:
    return [e for _t, dd, k, e in log if k == "cmd" and dd == d and e.type == "reposition"
            and e.reason.startswith("conflict")]


def _sides_east_west(log, d: str, eastbound: bool) -> list[int]:
    """The side of each avoidance command of a drone flying along the y = 0 line (+1 right)."""
    sides = []
    for e in _avoidance(log, d):
        north = (e.lat - LAT0) * 111_000
        if abs(north) > 5.0:
            sides.append((-1 if north > 0 else 1) * (1 if eastbound else -1))
    return sides


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_head_on_under_noise_keeps_its_side_and_says_it_few_times(seed: int) -> None:
    """White noise (5 m, 0.5 m/s, new every 0.2 s cycle: harsher than a filtered twin) on
    every twin: the side chosen first is kept, the manoeuvre is not re-sent every review, and
    separation holds. Before decisive resolution this world cost 12-23 avoidance commands per
    manoeuvring drone and lost separation in two of these five seeds (36 m, 41 m)."""
    drones = {"d1": info("d1"), "d2": info("d2")}
    flights = {"d1": flight("d1", (-100, 0), (1500, 0)), "d2": flight("d2", (1500, 0), (-100, 0))}
    states: dict[str, DroneState] = {}
    log = fly(states, {"d1": ((0, 0, 100), (10, 0, 0)), "d2": ((1400, 0, 100), (-10, 0, 0))},
              drones, flights, 120.0, noise=(np.random.default_rng(seed), 5.0, 0.5))
    assert min_separation(log, "d1", "d2") >= CFG.separation_h_m
    for d, eastbound in (("d1", True), ("d2", False)):
        sides = _sides_east_west(log, d, eastbound)
        changes = sum(a != b for a, b in zip(sides, sides[1:], strict=False))
        assert changes <= 1 and states[d].side_changes <= 1, (d, sides)
        assert len(_avoidance(log, d)) <= 5, [e.reason for e in _avoidance(log, d)]
    cmds = [e for _t, _d, k, e in log if k == "cmd"]
    assert len(cmds) <= 12, [(e.type, e.reason) for e in cmds]


def test_a_resolution_is_not_sent_again_while_it_still_holds() -> None:
    """Without noise a head-on encounter is a manoeuvre and its easings (one sweep step each,
    on its side) per drone: no renewals (the target lies two horizons ahead), no identical
    re-sends, no side change."""
    drones = {"d1": info("d1"), "d2": info("d2")}
    flights = {"d1": flight("d1", (-100, 0), (1500, 0)), "d2": flight("d2", (1500, 0), (-100, 0))}
    states: dict[str, DroneState] = {}
    log = fly(states, {"d1": ((0, 0, 100), (10, 0, 0)), "d2": ((1400, 0, 100), (-10, 0, 0))},
              drones, flights, 120.0)
    assert any(_avoidance(log, d) for d in drones)
    for d in drones:
        sent = _avoidance(log, d)
        assert len(sent) <= 3, [e.reason for e in sent]
        assert all("eased" in e.reason for e in sent[1:]), [e.reason for e in sent]
        assert all((a.lat, a.lon) != (b.lat, b.lon) for a, b in zip(sent, sent[1:], strict=False))
        assert states[d].side_changes == 0


def _meet(distance: float, closing: bool, steps: int = 3) -> tuple[DroneState, list]:
    """Drone d1 eastbound at 10 m/s and an intruder on its line, ``distance`` ahead coming at it
    or the same behind it going away, for a few cycles."""
    state, sent = DroneState(), []
    x0 = distance if closing else -distance
    for k in range(steps):
        t = 0.2 * k
        me = twin("T-d1", 10 * t, 0, ve=10.0, drone="d1", t=t)
        other = twin("X", x0 - 10 * t, 0, ve=-10.0, t=t)
        state, _tr, resp = step(state, me, [other], info("d1"), flight("d1", (-100, 0), (2000, 0)), EVERY_CYCLE, t)
        sent += resp
    return state, sent


def test_a_pair_inside_the_minimum_but_going_apart_is_not_a_conflict() -> None:
    """Just after a close pass (60 m, diverging) nothing is commanded: the full minimum (the
    ICTZone sum and margin, about 85 m here) once turned the drone 60 degrees away from
    traffic it had already passed. The same pair closing is an immediate manoeuvre."""
    state, sent = _meet(60.0, closing=False)
    assert state.level != "manoeuvring" and not sent, [r.reason for r in sent]
    state, sent = _meet(60.0, closing=True)
    assert state.level in ("manoeuvring", "imminent") and sent and sent[0].type == "reposition"


def test_persistence_costs_a_change_of_side_or_kind_but_never_the_way_back() -> None:
    from services.deconflict.resolve import KIND_CHANGE_COST, SIDE_CHANGE_COST, persistence_cost

    side = np.array([1, -1, 0, 1, 0])
    kind = np.array(["turn", "turn", "climb", "slow", "none"])
    assert persistence_cost(side, kind, 0, "").tolist() == [0.0] * 5, "the first manoeuvre is free"
    cost = persistence_cost(side, kind, 1, "turn")
    assert cost.tolist() == [0.0, SIDE_CHANGE_COST, KIND_CHANGE_COST, KIND_CHANGE_COST, 0.0]


def test_a_long_manoeuvre_is_renewed_only_before_the_autopilot_would_reach_its_target() -> None:
    """Overtaking slow traffic takes minutes: the resolution's target is moved ahead on the same
    heading only when the drone is a horizon from it, not every review (once every 3 s)."""
    from services.deconflict.policy import RENEW_AHEAD, RENEW_BEFORE
    from services.deconflict.resolve import plan_horizon_s

    drones, flights, states = {"d1": info("d1")}, {"d1": flight("d1", (-100, 0), (3000, 0))}, {}
    log = fly(states, {"d1": ((0, 0, 100), (10, 0, 0)), "X": ((250, 0, 100), (8, 0, 0))}, drones, flights, 200.0)
    assert min_separation(log, "d1", "X") >= CFG.separation_h_m
    sent = [(t, e) for t, d, k, e in log if k == "cmd" and e.reason.startswith("conflict")]
    period = (RENEW_AHEAD - RENEW_BEFORE) * plan_horizon_s(CFG)  # seconds of flight between them
    renewed = [k for k, (_t, e) in enumerate(sent) if "renewed" in e.reason]
    assert renewed and len(sent) <= len(renewed) + 3, [e.reason for _t, e in sent]
    for k in renewed:  # the same heading as what it renews, and a horizon after it
        (t0, before), (t1, renewal) = sent[k - 1], sent[k]
        heading = before.reason.split("heading ")[1].split(" ")[0].rstrip(",")
        assert renewal.reason.endswith(f"heading {heading}") and t1 - t0 >= period - 1.0, (before, renewal)


# -- alert times against DAIDALUS's levels, from the geometry ------------------------------
LIBRARY_GEOMETRIES = {  # own speed, intruder course from the own's, intruder speed, its climb (m/s)
    "head-on": (15.0, 180.0, 15.0, 0.0), "crossing-45": (12.0, 45.0, 15.0, 0.0),
    "crossing-90": (12.0, 90.0, 15.0, 0.0), "crossing-135": (12.0, 135.0, 15.0, 0.0),
    "overtaking": (12.0, 0.0, 25.0, 0.0), "climbing-through": (12.0, 90.0, 12.0, 2.5),
    "light-aircraft-100kt": (12.0, 180.0, 51.4, 0.0), "paper-138kt-vs-125kt": (71.0, 180.0, 64.3, 0.0),
    "paper-138kt-vs-138kt": (71.0, 180.0, 71.0, 0.0), "paper-fa-noncooperative": (12.0, 90.0, 11.0, 0.0),
}
"""The library's encounters (``scenarios/*.toml``): both on their courses meet at the CPA."""


def cylinder_entry_s(rel: np.ndarray, vel: np.ndarray, dz: float, vz: float, d_m: float, h_m: float) -> float:
    """When a straight relative track first enters the cylinder ``d_m`` x ``h_m`` (closed form:
    the horizontal quadratic and the vertical slab intersected)."""
    a, b, c = vel @ vel, 2.0 * rel @ vel, rel @ rel - d_m * d_m
    disc = b * b - 4.0 * a * c
    if a == 0.0 or disc <= 0.0:
        return math.inf
    h_in, h_out = (-b - math.sqrt(disc)) / (2 * a), (-b + math.sqrt(disc)) / (2 * a)
    if vz == 0.0:
        v_in, v_out = (-math.inf, math.inf) if abs(dz) < h_m else (math.inf, -math.inf)
    else:
        v_in, v_out = sorted(((-h_m - dz) / vz, (h_m - dz) / vz))
    t_in = max(h_in, v_in, 0.0)
    return t_in if t_in < min(h_out, v_out) else math.inf


@pytest.mark.parametrize("name", sorted(LIBRARY_GEOMETRIES))
def test_advisory_and_manoeuvre_are_within_5_s_before_daidalus_levels(name: str) -> None:
    """DAIDALUS with the project's minima (DTHR 50 m, ZTHR 15 m, no TCOA, lookahead 60 s)
    raises level 1 when the loss of well clear is 60 s away and level 2 at 30 s (its alerting
    times; larcfm ``AlertThresholds``): expected times from the straight geometry. Ours must be
    never later (an alert late is a risk) and at most 5 s earlier (an early one costs path)."""
    v_own, course, v_int, climb = LIBRARY_GEOMETRIES[name]
    t_cpa = 120.0
    vi = np.array([v_int * math.cos(math.radians(course)), v_int * math.sin(math.radians(course))])
    own0, int0, z0 = np.array([-v_own * t_cpa, 0.0]), -vi * t_cpa, -climb * t_cpa
    t_in = cylinder_entry_s(int0 - own0, vi - np.array([v_own, 0.0]), z0, climb,
                            CFG.separation_h_m, CFG.separation_v_m)
    level_1, level_2 = t_in - CFG.lookahead_s, t_in - CFG.resolve_horizon_s
    drone = info("d1", max_speed_ms=max(15.0, v_own + 4.0))
    route = flight("d1", (-v_own * t_cpa - 100.0, 0.0), (v_own * t_cpa + 2000.0, 0.0))
    state, advisory, manoeuvre, dt = DroneState(), None, None, 0.2
    for k in range(int(t_cpa / dt)):
        t = k * dt
        me = twin("T-d1", *(own0 + np.array([v_own, 0.0]) * t), ve=v_own, drone="d1", t=t)
        other = msgspec.structs.replace(
            twin("X", *(int0 + vi * t), ve=float(vi[0]), vn=float(vi[1]), alt=100.0 + z0 + climb * t, t=t), vu=climb)
        state, _tr, sent = step(state, me, [other], drone, route, CFG, t)
        advisory = t if advisory is None and state.level != "clear" else advisory
        if sent:
            manoeuvre = t
            break
    assert advisory is not None and manoeuvre is not None, (advisory, manoeuvre)
    assert level_1 - 5.0 <= advisory <= level_1 + dt, (name, level_1, advisory)
    assert level_2 - 5.0 <= manoeuvre <= level_2 + dt, (name, level_2, manoeuvre)


def test_sampling_many_plans_at_once_is_sampling_each() -> None:
    """``sample_many`` (the neighbours' plans of a step in one pass) against ``sample`` one plan
    at a time: hovering, straight and multi-leg plans, repeated points, speeds from 0 to 60 m/s;
    half the trials of single legs and hovers alone (its one-leg pass)."""
    rng = np.random.default_rng(7)
    times = sample_times(CFG)
    origin = (47.4, 8.5, 90.0)
    for _trial in range(200):
        plans = []
        for _k in range(int(rng.integers(1, 25))):
            n = int(rng.integers(1, 6 if _trial % 2 else 3))
            pts = np.column_stack([47.4 + rng.normal(0, 0.01, n), 8.5 + rng.normal(0, 0.01, n),
                                   100 + rng.normal(0, 20, n)])
            if n > 2 and rng.random() < 0.3:
                pts[2] = pts[1]
            plans.append(Intent(pts, float(rng.choice([0.0, 5.0, 15.0, 60.0]))))
        want = np.stack([sample(p, origin, times) for p in plans])
        assert np.abs(sample_many(plans, origin, times) - want).max() < 1e-6
    assert sample_many([], origin, times).shape == (0, len(times), 3)


def test_a_route_intent_is_the_route_ahead_from_here_and_a_new_route_is_read_anew() -> None:
    f = flight("d1", (0.0, 0.0), (1000.0, 0.0))
    f = msgspec.structs.replace(f, route=[*f.route, Waypoint(lat=f.route[-1].lat + 0.01, lon=f.route[-1].lon,
                                                             alt_m=120.0)])
    here = (f.route[0].lat, f.route[0].lon + 0.001, 100.0)
    got = route_intent(f, 1, here, 10.0, CFG.on_route_m)
    assert np.array_equal(got.points, along(f.route[1:], here, 10.0, "route").points) and got.kind == "route"
    moved = msgspec.structs.replace(f, route=[msgspec.structs.replace(w, alt_m=w.alt_m + 50) for w in f.route])
    assert route_points(moved.route)[:, 2].tolist() == [w.alt_m for w in moved.route]
    assert not route_points(f.route).flags.writeable


def test_the_cycles_intended_velocity_is_the_plan_a_neighbour_is_checked_against() -> None:
    """The cycle's vectorised intent (its straight check) and the plan each neighbour is sampled
    on (``route_intent``) apply one conformance rule: a drone flying across its route is
    predicted straight on by both (the cycle used to aim it at its next waypoint), and one on a
    leg longer than the planning horizon has the straight line along its intent as its plan."""
    from services.deconflict.cycle import Plans, _intended_velocities
    from services.deconflict.picture import build_picture
    from services.deconflict.resolve import plan_horizon_s

    far = 10.0 * plan_horizon_s(CFG) * 2
    north = FlightInfo(id="f", drone="x", operator="op", state="Activated", speed_ms=10.0,
                       route=[Waypoint(lat=at(0, -100)[0], lon=at(0, -100)[1], alt_m=100.0),
                              Waypoint(lat=at(0, far)[0], lon=at(0, far)[1], alt_m=100.0)])
    flights = {d: msgspec.structs.replace(north, id=f"f-{d}", drone=d) for d in ("along", "across")}
    twins = [twin("T-along", 0, 0, vn=10.0, drone="along"), twin("T-across", 5, 0, ve=10.0, drone="across")]
    pic = build_picture(twins, 0.0)
    drones = {d: info(d, max_speed_ms=15.0) for d in flights}
    states: dict[str, DroneState] = {}
    plans = Plans(pic, states, drones, flights.get, CFG)
    rows = [pic.row_of_drone[d] for d in ("along", "across")]
    _intended_velocities(pic, rows, ["along", "across"], states, drones, [flights["along"], flights["across"]],
                         plans, CFG)
    for drone, row in zip(("along", "across"), rows, strict=True):
        plan = plans.get(drone)
        np.testing.assert_allclose(pic.intent[row], plan.velocity(), atol=1e-6)
    assert pic.straight_plan[rows[0]] and not pic.straight_plan[rows[1]]
    np.testing.assert_allclose(pic.intent[rows[1]], [10.0, 0.0, 0.0], atol=1e-9)


def test_a_drone_about_to_stop_at_its_route_end_is_no_straight_line() -> None:
    """b reaches the end of its route in 10 s and holds there; a will pass that point in 30 s.
    Straight on, b would be 200 m past by then (no conflict); its plan holds it at the end, so
    a route that ends within the horizon counts as bending, the sampled check runs and the
    conflict is resolved (it was missed by both: only a turn counted, not the stop)."""
    drones = {k: info(k) for k in ("a", "b")}
    flights = {"a": flight("a", (0, -400), (0, 2000)), "b": flight("b", (-300, 0), (0, 0))}
    twins = [twin("T-a", 0, -300, vn=10.0, drone="a"), twin("T-b", -100, 0, ve=10.0, drone="b")]
    out = cycle({}, twins, drones, flights.get, EVERY_CYCLE, 0.0)
    moves = [(o.drone, tr.reason) for o in out for tr in o.transitions if tr.level == "manoeuvring"]
    assert moves and all("conflict with T-" in why for _d, why in moves), out


def test_a_pair_said_not_possibly_urgent_is_never_urgent_and_most_far_pairs_are_said_so() -> None:
    """The cycle assesses only the pairs of drones it may step; a pair :func:`may_be_urgent`
    rules out must be neither an IcRz now or ``response_time_s`` ahead nor a conflict within
    half the horizon, whatever the speeds, intents, uncertainties and ages."""
    from services.deconflict.picture import assess_pairs, build_picture, may_be_urgent
    from services.deconflict.zones import ICRZ

    rng = np.random.default_rng(5)
    twins = []
    for k in range(600):
        e, n = rng.uniform(-4_000, 4_000, 2)
        speed, track = rng.uniform(0, 70), rng.uniform(0, 2 * math.pi)
        tw = twin(f"X{k}", e, n, ve=speed * math.sin(track), vn=speed * math.cos(track),
                  alt=float(rng.uniform(80, 140)), t=10.0)
        twins.append(msgspec.structs.replace(tw, vu=float(rng.uniform(-3, 3)), sigma_h_m=float(rng.uniform(0, 30)),
                                             t_meas=10.0 - float(rng.uniform(0, 3))))
    pic = build_picture(twins, 10.0)
    pic.intent[:] = pic.vel + rng.normal(0, 15, pic.vel.shape) * (rng.random((len(twins), 1)) < 0.5)
    me = np.repeat(np.arange(60), len(twins))
    other = np.tile(np.arange(len(twins)), 60)
    me, other = me[me != other], other[me != other]
    maybe = may_be_urgent(pic, me, other, CFG)
    table = assess_pairs(pic, me, other, CFG)
    urgent = (table.risk >= ICRZ) | (table.t_conflict_s <= CFG.resolve_horizon_s / 2)
    assert urgent.sum() > 100  # the trial has urgent pairs to miss
    assert not (urgent & ~maybe).any(), np.flatnonzero(urgent & ~maybe)[:5]
    assert (~maybe).mean() > 0.9  # and it spares nearly all the others
    # 100 m tighter, the bound lets urgent pairs through: it is not much wider than it must be.
    import services.deconflict.picture as picture
    near_edge = picture.URGENT_BOUND_SLACK_M
    try:
        picture.URGENT_BOUND_SLACK_M = -100.0
        assert (urgent & ~may_be_urgent(pic, me, other, CFG)).any()
    finally:
        picture.URGENT_BOUND_SLACK_M = near_edge


def test_the_urgent_reach_search_finds_every_pair_the_full_search_may_find_urgent() -> None:
    """``neighbours(urgent=urgent_terms(...))`` searches within :func:`urgent_reach_m`, a fraction of the
    full reach: of the pairs the full search finds, it must keep every one :func:`may_be_urgent`
    keeps (a drone not due is looked at only through them), and nothing the full search does not
    find; over random speeds (drones to airliners), intents, sigmas, ages and heights."""
    from services.deconflict.picture import build_picture, may_be_urgent, neighbours, urgent_terms

    rng = np.random.default_rng(11)
    for trial in range(4):
        twins = []
        for k in range(800):
            e, n = rng.uniform(-6_000, 6_000, 2)
            speed = rng.uniform(0, 20) if k % 5 else rng.uniform(0, 120)
            track = rng.uniform(0, 2 * math.pi)
            tw = twin(f"X{k}", e, n, ve=speed * math.sin(track), vn=speed * math.cos(track),
                      alt=float(rng.uniform(60, 600)), t=10.0, drone=f"d{k}" if k < 200 else None)
            twins.append(msgspec.structs.replace(tw, vu=float(rng.uniform(-4, 4)), sigma_h_m=float(rng.uniform(0, 40)),
                                                 t_meas=10.0 - float(rng.uniform(0, 4))))
        pic = build_picture(twins, 10.0)
        pic.intent[:] = pic.vel + rng.normal(0, 15, pic.vel.shape) * (rng.random((len(twins), 1)) < 0.5)
        protected = np.arange(200)
        exclude = np.full(200, -1)
        top = rng.uniform(10, 30, 200)
        ask = rng.random(200) < 0.8
        me, other = neighbours(pic, protected, exclude, CFG, top_speed=top, ask=ask)
        near_me, near_other = neighbours(pic, protected, exclude, CFG, top_speed=top, ask=ask,
                                         urgent=urgent_terms(pic, CFG))
        full = set(zip(me.tolist(), other.tolist(), strict=True))
        near = set(zip(near_me.tolist(), near_other.tolist(), strict=True))
        urgent = {p for p, u in zip(zip(me.tolist(), other.tolist(), strict=True),
                                    may_be_urgent(pic, me, other, CFG).tolist(), strict=True) if u}
        assert near <= full and urgent <= near, (trial, len(urgent - near), len(near - full))
        assert len(urgent) > 20 and len(near) < 0.3 * len(full), (len(urgent), len(near), len(full))
        assert not (set(near_me.tolist()) - set(protected[ask].tolist()))  # only those asked for


def test_staggered_cycles_step_the_same_drones_as_assessing_every_pair(monkeypatch) -> None:
    """Over twenty staggered cycles of 60 drones among 300 tracks, sparing the pairs of drones
    not due changes no step: the same drones stepped, with the same transitions and responses.
    Searching the drones not due only within their urgent reach (``cycle.SPLIT_SEARCH``) finds
    the same drones to look at, so assesses exactly the same pairs, from fewer pairs searched."""
    import services.deconflict.cycle as cycle_module

    rng = np.random.default_rng(8)
    tracks = []
    for _k in range(300):
        e, n = rng.uniform(-10_000, 10_000, 2)
        speed, track = rng.uniform(3, 15), rng.uniform(0, 2 * math.pi)
        tracks.append((e, n, speed * math.sin(track), speed * math.cos(track), float(rng.uniform(80, 130))))
    drones = {f"d{k}": info(f"d{k}") for k in range(60)}

    def run() -> tuple[list[tuple], int, int]:
        states: dict[str, DroneState] = {}
        seen, pairs, assessed = [], 0, 0
        for c in range(20):
            t = c / CFG.cycle_hz
            twins = [twin(f"T-d{k}" if k < 60 else f"X{k}", e + ve * t, n + vn * t, ve=ve, vn=vn, alt=alt, t=t,
                          drone=f"d{k}" if k < 60 else None) for k, (e, n, ve, vn, alt) in enumerate(tracks)]
            stats = CycleStats()
            for o in cycle(states, twins, drones, lambda _d: None, CFG, t, stats=stats):
                seen.append((c, o.drone, o.state.level, [tr.level for tr in o.transitions],
                             [(r.type, r.lat, r.lon) for r in o.responses]))
            pairs, assessed = pairs + stats.pairs, assessed + stats.assessed
        return seen, pairs, assessed

    split, searched, split_assessed = run()
    monkeypatch.setattr(cycle_module, "SPLIT_SEARCH", False)
    spared, pairs, assessed = run()
    assert assessed < 0.6 * pairs, (assessed, pairs)
    assert split == spared and split_assessed == assessed and searched < 0.8 * pairs, (searched, pairs)
    monkeypatch.setattr(cycle_module, "may_be_urgent", lambda pic, me, other, cfg: np.ones(len(me), bool))
    every, _pairs, _assessed = run()
    assert spared == every and len(spared) > 20 and any(s[3] for s in spared) and any(s[4] for s in spared), spared
