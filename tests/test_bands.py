"""Guidance bands (services/deconflict/bands.py): checked against closed-form geometry, against
the sweep that commands the drone, and across north."""

from __future__ import annotations

import math

import numpy as np

from services.common.config import DeconflictConfig
from services.common.geodesy import initial_bearing_deg
from services.common.schemas import DroneInfo, Twin
from services.deconflict.bands import (
    HEADING_STEP_DEG,
    compute,
    guidance_bands,
    in_band,
    ranges,
    summary,
)
from services.deconflict.policy import DroneState, situation, step
from services.deconflict.resolve import plan_horizon_s, sample_times, sweep
from tests.test_resolution import CFG, at, flight, info, twin

DRONE = DroneInfo(id="d1", operator="op", transponder="t1", max_speed_ms=15.0, climb_ms=3.0, descent_ms=2.0)


def straight(pos: tuple[float, float, float], vel: tuple[float, float, float], cfg: DeconflictConfig) -> np.ndarray:
    """A flight's path ``[K, 3]`` around the drone on the sweep's sample times."""
    t = sample_times(cfg)[:, None]
    return np.asarray(pos, float)[None, :] + np.asarray(vel, float)[None, :] * t


def entry_time(rel: np.ndarray, vrel: np.ndarray, h: float) -> float:
    """When straight relative motion ``rel + vrel t`` first comes within ``h`` (inf: never),
    in closed form: the oracle the bands are held to."""
    a = vrel[0] ** 2 + vrel[1] ** 2
    b = 2 * (rel[0] * vrel[0] + rel[1] * vrel[1])
    c = rel[0] ** 2 + rel[1] ** 2 - h * h
    if c <= 0:
        return 0.0
    disc = b * b - 4 * a * c
    if a < 1e-12 or disc < 0:
        return math.inf
    t = (-b - math.sqrt(disc)) / (2 * a)
    return t if t >= 0 else math.inf


def test_direction_bands_match_the_closed_form_geometry_of_every_heading() -> None:
    """Instant manoeuvres (no response delay, an unbounded turn rate): each heading's region
    is what the straight-line geometry gives (near: loss within the resolution horizon, far:
    within the lookahead, none: never)."""
    cfg = DeconflictConfig(response_time_s=0.0)
    drone = DroneInfo(id="d1", operator="op", transponder="t1", turn_rate_dps=1e9)
    # One intruder ahead, closing fast; one far to the west, slow.
    intruders = [(np.array([0.0, 400.0, 0.0]), np.array([0.0, -6.0, 0.0])),
                 (np.array([-700.0, 0.0, 0.0]), np.array([3.0, 0.0, 0.0]))]
    others = np.stack([straight(p, v, cfg) for p, v in intruders])
    h = cfg.separation_h_m
    dims = compute(np.array([0.0, 10.0, 0.0]), drone, others, np.full(2, h), np.full(2, 15.0), cfg)
    horizon = sample_times(cfg)[-1]
    seen = set()
    for heading, region in zip(dims["horizontal"].values, dims["horizontal"].regions, strict=True):
        mine = 10.0 * np.array([math.sin(math.radians(heading)), math.cos(math.radians(heading)), 0.0])
        t = min(entry_time(p, v - mine, h) for p, v in intruders)
        expected = "near" if t < cfg.resolve_horizon_s else ("far" if t <= horizon else "none")
        if abs(t - cfg.resolve_horizon_s) > 0.05 and abs(t - horizon) > 0.05:
            assert region == expected, (heading, t)
        seen.add(region)
    assert seen == {"near", "far", "none"}


def test_speed_and_vertical_bands_each_vary_one_value() -> None:
    """Head-on at one height: every speed still meets the intruder within the lookahead (it
    comes on whatever the drone does), so the slowest speeds are the recovery band; climbing
    or descending fast enough is free."""
    cfg = DeconflictConfig(response_time_s=0.0)
    others = straight((0.0, 500.0, 0.0), (0.0, -10.0, 0.0), cfg)[None]
    dims = compute(np.array([0.0, 10.0, 0.0]), DRONE, others, np.array([50.0]), np.array([15.0]), cfg)
    speed = dict(zip(dims["speed"].values.tolist(), dims["speed"].regions, strict=True))
    assert "none" not in speed.values()
    assert speed[0.0] == "recovery" and speed[15.0] == "near"
    vertical = dict(zip(dims["vertical"].values.tolist(), dims["vertical"].regions, strict=True))
    assert vertical[0.0] == "near"
    assert vertical[3.0] == "none" and vertical[-2.0] == "none"  # 15 m gained well before 42 s


def test_with_no_traffic_everything_is_free_and_north_is_one_band() -> None:
    cfg = DeconflictConfig()
    b = guidance_bands(np.array([3.0, 3.0, 0.0]), DRONE, np.empty((0, len(sample_times(cfg)), 3)),
                       np.empty(0), np.empty(0), cfg, 100.0, "r1")
    assert [(r.lo, r.hi, r.region) for r in b.horizontal] == [(42.5, 42.5, "none")]  # the whole circle
    assert in_band(b.horizontal, 270.0, circular=True) == "none"
    assert [r.region for r in b.speed] == ["none"] and [r.region for r in b.vertical] == ["none"]
    assert b.lookahead_s == plan_horizon_s(cfg) and b.heading_deg == 45.0


def test_ranges_join_a_run_across_north() -> None:
    values = np.arange(0.0, 360.0, HEADING_STEP_DEG)
    regions = ["near" if (v < 20 or v >= 340) else "none" for v in values]
    out = ranges(values, regions, HEADING_STEP_DEG, circular=True)
    assert [(r.lo, r.hi, r.region) for r in out] == [(337.5, 17.5, "near"), (17.5, 337.5, "none")]
    assert in_band(out, 5.0, circular=True) == "near" and in_band(out, 350.0, circular=True) == "near"
    assert in_band(out, 180.0, circular=True) == "none"


def test_surrounded_every_direction_is_in_conflict_and_the_recovery_band_says_where_out() -> None:
    cfg = DeconflictConfig()
    # Sixteen hovering drones on a ring 200 m out: no gap between them is 100 m wide.
    ring = np.radians(np.arange(16) * 22.5 + 11.25)
    others = np.stack([straight((200 * math.sin(a), 200 * math.cos(a), 0.0), (0.0, 0.0, 0.0), cfg) for a in ring])
    b = guidance_bands(np.array([0.0, 8.0, 0.0]), DRONE, others, np.full(16, 50.0), np.full(16, 15.0), cfg, 0.0)
    regions = {r.region for r in b.horizontal}
    assert "none" not in regions and "recovery" in regions
    assert summary(b).startswith("recovery headings")
    # The way out is between two of them, where the loss comes last.
    for r in b.horizontal:
        if r.region == "recovery":
            mid = (r.lo + ((r.hi - r.lo) % 360) / 2) % 360
            assert min(abs((mid - math.degrees(a) + 180) % 360 - 180) for a in ring) >= 5.0


def test_a_heading_the_sweep_commands_as_free_lies_in_a_free_band() -> None:
    """The sweep and the bands share one model: what the sweep flies as conflict free, a
    pilot reading the bands sees as free, and where no turn of the sweep's is free, the bands
    show none free within the drone's diversion either."""
    cfg = DeconflictConfig()
    turned = blocked = 0
    for seed in range(40):
        rng = np.random.default_rng(seed)
        heading, speed = float(rng.uniform(0, 360)), 10.0
        vel = speed * np.array([math.sin(math.radians(heading)), math.cos(math.radians(heading)), 0.0])
        n = int(rng.integers(1, 8))
        bearing = np.radians(rng.uniform(-60, 60, n) + heading)
        dist = rng.uniform(250, 700, n)
        pos = np.stack([dist * np.sin(bearing), dist * np.cos(bearing), np.zeros(n)], axis=1)
        hit = rng.uniform(6, 40, n)  # each aims at where the drone will be then
        vin = (vel[None, :] * hit[:, None] - pos) / hit[:, None]
        others = np.stack([straight(p, v, cfg) for p, v in zip(pos, vin, strict=True)])
        h_min, v_min = np.full(n, 50.0), np.full(n, 15.0)
        res = sweep(vel, heading, speed, DRONE, others, h_min, v_min, cfg, (47.0, 8.0, 100.0), 0.0, [])
        b = guidance_bands(vel, DRONE, others, h_min, v_min, cfg, 0.0)
        assert res is not None
        if res.conflict_free and res.kind == "turn":
            turned += 1
            assert in_band(b.horizontal, res.heading_deg, circular=True) == "none", (seed, res.heading_deg)
        if not res.conflict_free:
            blocked += 1
            for off in np.arange(-DRONE.diversion_deg, DRONE.diversion_deg + 1, cfg.resolve_step_deg):
                assert in_band(b.horizontal, (heading + off) % 360, circular=True) != "none", (seed, off)
    print(f"sweep turns checked {turned}, blocked cases {blocked}")
    assert turned >= 5 and blocked >= 1, (turned, blocked)  # both branches were exercised


def test_where_nothing_within_the_diversion_is_free_the_sweep_takes_the_bands_free_direction() -> None:
    """A wall of hovering traffic 200 m ahead, wider than any turn within the drone's 60 degree
    diversion can clear, and a fixed-wing drone that can neither stop nor climb in time: the
    resolution turns past the diversion to the bands' nearest free direction (it used to fly
    the candidate that only postponed the conflict)."""
    me = twin("T-d1", 0, 0, vn=10.0, drone="d1")
    wall: list[Twin] = [twin(f"W{k}", x, 200.0) for k, x in enumerate(range(-800, 801, 50))]
    drone = info("d1", model="fixed_wing", climb_ms=0.1, descent_ms=0.1, diversion_deg=60.0)
    _state, transitions, responses = step(DroneState(), me, wall, drone, flight("d1", (0, -100), (0, 3000)), CFG, 0.0)
    assert "manoeuvring" in [t.level for t in transitions], transitions
    turn = next(r for r in responses if r.type == "reposition")
    assert "beyond its diversion" in turn.reason, turn.reason
    lat, lon = at(0, 0)
    bearing = float(initial_bearing_deg(lat, lon, turn.lat, turn.lon))
    off = (bearing + 180) % 360 - 180
    assert 60.0 < abs(off) <= 120.0, (bearing, turn.reason)
    # The bands agree: that direction is free, the drone's own course is not.
    b = guidance_bands(np.array([0.0, 10.0, 0.0]), drone, np.stack([straight((x, 200.0, 0.0), (0, 0, 0), CFG)
                                                                      for x in range(-800, 801, 50)]),
                       np.full(33, 65.0), np.full(33, 20.0), CFG, 0.0)
    assert in_band(b.horizontal, 0.0, circular=True) == "near"
    assert not any(in_band(b.horizontal, h % 360, circular=True) == "none" for h in range(-60, 61, 5))


def test_traffic_only_the_drone_s_top_speed_can_reach_is_in_its_speed_bands() -> None:
    """A drone creeping at 5 m/s (top speed 15) with a hovering drone 800 m ahead: at its present
    speed that traffic is beyond its reach in the lookahead, at 15 m/s it is met in about 50 s.
    The neighbours are searched at the top speed, so the speed band says so instead of calling
    the fast speeds free."""
    me = twin("T-d1", 0, 0, vn=5.0, drone="d1")
    ahead = twin("H1", 0, 800.0)
    b = situation(me, [ahead], info("d1", max_speed_ms=15.0), None, CFG, 0.0).guidance()
    assert in_band(b.speed, 15.0) == "far", b.speed
    assert in_band(b.speed, 5.0) == "none", b.speed
