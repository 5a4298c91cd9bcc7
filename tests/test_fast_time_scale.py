"""Fast time at scale: the vectorised fleet step, the batched telemetry fusion and the
BlueSky-geometry scenarios give what their one-at-a-time forms give."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from services.common.config import TrackerConfig
from services.common.geodesy import to_enu
from services.common.mavlink import mavlink
from services.common.schemas import Telemetry
from services.sim import study
from services.sim.autopilot import FlightLogic
from services.sim.fleet import Autopilots
from services.sim.kinematics import Fleet, VehicleModel, VehicleState, step_many, step_towards
from services.sim.scenarios import load
from services.tracker.twins import TwinTable

ROOT = Path(__file__).resolve().parents[1]


def test_one_vectorised_step_of_a_mixed_fleet_is_each_vehicle_s_own_step() -> None:
    rng = np.random.default_rng(3)
    models = [VehicleModel(), VehicleModel.fixed_wing(), VehicleModel(turn_rate_dps=30.0, accel_ms2=1.5)] * 40
    states = [VehicleState(47 + rng.uniform(-0.1, 0.1), 8 + rng.uniform(-0.1, 0.1), rng.uniform(50, 300),
                           *rng.normal(0, 8, 2), rng.normal(0, 1)) for _ in models]
    offsets = rng.normal(0, 1, (len(models), 3)) * np.array([[300, 300, 20]]) * rng.uniform(0, 2, (len(models), 1))
    targets = [(s.lat + o[1] / 111_000, s.lon + o[0] / 75_000, s.alt_m + o[2]) for s, o in zip(states, offsets, strict=True)]
    speeds = rng.uniform(0, 20, len(models))
    for dt in (0.05, 0.1, 1.0):
        fleet = Fleet.of(states, models)
        tg = np.array(targets)
        step_many(fleet, tg[:, 0], tg[:, 1], tg[:, 2], speeds, dt)
        for i, (s, m) in enumerate(zip(states, models, strict=True)):
            one = step_towards(s, targets[i], float(speeds[i]), m, dt)
            got = fleet.state(i)
            assert math.isclose(got.lat, one.lat, abs_tol=1e-12) and math.isclose(got.lon, one.lon, abs_tol=1e-12)
            assert np.allclose([got.alt_m, got.ve, got.vn, got.vu], [one.alt_m, one.ve, one.vn, one.vu], atol=1e-9)
    # A multirotor brakes onto its target and stops there; a fixed wing never drops below its minimum.
    rotor = VehicleState(47.0, 8.0, 100.0, 5.0, 0.0, 0.0)
    for _ in range(300):
        rotor = step_towards(rotor, (47.0, 8.0003, 100.0), 10.0, VehicleModel(), 0.1)
    assert float(np.hypot(*to_enu(47.0, 8.0003, 100.0, rotor.lat, rotor.lon, rotor.alt_m)[:2])) < 0.5
    assert math.hypot(rotor.ve, rotor.vn) < 0.5
    wing = VehicleState(47.0, 8.0, 100.0, 15.0, 0.0, 0.0)
    for _ in range(300):
        wing = step_towards(wing, (47.0, 8.0003, 100.0), 5.0, VehicleModel.fixed_wing(), 0.1)
    assert math.hypot(wing.ve, wing.vn) >= VehicleModel.fixed_wing().min_speed_ms - 1e-9


def test_the_fleet_tick_flies_each_autopilot_as_its_own_tick_does() -> None:
    """Autopilots.tick (missions and steady targets as arrays, the rest through each logic)
    against FlightLogic.tick one by one, through a mission, a GUIDED reposition, RTL, LAND to
    the ground and its disarm, a GUIDED takeoff, and a fixed wing's loiter."""
    route = [(47.0, 8.0, 100.0), (47.002, 8.0, 100.0), (47.002, 8.003, 100.0)]

    def fresh() -> list[FlightLogic]:
        out = []
        for k in range(6):
            model = VehicleModel.fixed_wing() if k == 5 else VehicleModel()
            lg = FlightLogic(VehicleState(47.0 + k * 1e-4, 8.0, 100.0), model, list(route), cruise_ms=10.0,
                             armed=True, mission_takeoff=True, loop=k == 4)
            lg.in_air()
            lg.set_mode(lg.family.mission_mode)
            out.append(lg)
        return out

    alone, together = fresh(), fresh()
    fleet = Autopilots(together)
    disarmed_at = None
    for step in range(1000):
        now = step * 0.1
        if step in (150, 700):
            for i, lg in enumerate(alone):
                order(lg, i, step)
                with fleet.editing(i) as edited:
                    order(edited, i, step)
        for lg in alone:
            lg.tick(0.1, now)
        fleet.tick(0.1, now)
        if disarmed_at is None and not fleet.logic(3).armed:
            disarmed_at = now
        for i, a in enumerate(alone):
            b = fleet.logic(i)
            assert (a.current, a.mode, a.armed, a.landed, a.takeoff_alt) == (b.current, b.mode, b.armed, b.landed,
                                                                             b.takeoff_alt), (step, i)
            assert abs(a.state.lat - b.state.lat) < 1e-10 and abs(a.state.lon - b.state.lon) < 1e-10, (step, i)
            assert abs(a.state.alt_m - b.state.alt_m) < 1e-9 and abs(a.battery_v - b.battery_v) < 1e-12
    assert alone[0].current == 2 and alone[4].current in (0, 1, 2)
    assert fleet.logic(1).landed and not fleet.logic(1).armed  # came down in GUIDED, then disarmed
    assert disarmed_at is not None and fleet.logic(3).takeoff_alt is None and not fleet.logic(3).landed
    assert fleet.logic(3).state.alt_m > fleet.logic(3).home[2] + 19.0  # the takeoff flew up


def order(lg: FlightLogic, i: int, step: int) -> None:
    """The test above's orders: at 15 s, GUIDED to a point under the ground, RTL and LAND; at 70 s the landed
    one, armed again, takes off in GUIDED."""
    f = lg.family
    if step == 150:
        if i == 1:
            lg.reposition(47.001, 8.002, 60.0, 0.0, True)  # below the ground: a touchdown in GUIDED
        elif i == 2:
            lg.set_mode(f.rtl_mode)
        elif i == 3:
            lg.set_mode(f.land_mode)
    if step == 700 and i == 3:
        lg.arm(True, step * 0.1)
        lg.set_mode(f.takeoff_mode)
        assert lg.takeoff(lg.home[2] + 20.0) == mavlink.MAV_RESULT_ACCEPTED


def test_telemetry_in_one_batch_fuses_as_one_sample_at_a_time() -> None:
    a, b = TwinTable(TrackerConfig()), TwinTable(TrackerConfig())
    for table in (a, b):
        table.register_drone("d1", "EC1")
        table.register_drone("d2", "EC2")
    tels = [Telemetry(t=100.0 + k * 0.2, drone=d, lat=47.0 + k * 1e-5, lon=8.0 + (d == "d2") * 0.01, alt_m=100.0,
                      ve=0.0, vn=1.1, vu=0.0) for k in range(5) for d in ("d1", "d2")]
    for tel in tels:
        a.observe_telemetry(tel)
    assert b.observe_telemetry_batch(list(reversed(tels))) == len(tels)  # order within a batch does not matter
    ta = {tw.id: tw for ts in a.snapshot(101.0).values() for tw in ts}
    tb = {tw.id: tw for ts in b.snapshot(101.0).values() for tw in ts}
    assert ta.keys() == tb.keys() == {"EC1", "EC2"}
    for ident in ta:
        assert abs(ta[ident].lat - tb[ident].lat) < 1e-12 and ta[ident].drone == tb[ident].drone
        assert ta[ident].updates == tb[ident].updates == 5


def test_bluesky_geometry_uniform_positions_and_headings_all_in_the_air_at_the_start() -> None:
    sc = load(ROOT / "scenarios/scale/bluesky-500.toml")
    assert len(sc.drones) == 500 and all(d.start_s == 0.0 for d in sc.drones)
    first = np.array([to_enu(d.route[0][0], d.route[0][1], 0.0, sc.origin[0], sc.origin[1]) for d in sc.drones])
    half = math.sqrt(500) * 1000 / 2
    assert (np.abs(first[:, :2]) <= half + 1.0).all()
    # Uniform: each quadrant holds about a quarter; headings spread round the whole circle.
    quarter = np.histogram2d(first[:, 0], first[:, 1], bins=2)[0].ravel()
    assert (np.abs(quarter - 125) < 40).all(), quarter
    ends = np.array([to_enu(d.route[1][0], d.route[1][1], 0.0, d.route[0][0], d.route[0][1]) for d in sc.drones])
    headings = np.degrees(np.arctan2(ends[:, 0], ends[:, 1])) % 360
    assert (np.histogram(headings, bins=4, range=(0, 360))[0] > 90).all()
    assert {d.cruise_ms for d in sc.drones} == {15.4} and {round(d.route[0][2] - sc.origin[2], 1) for d in sc.drones} == {91.4}


def test_the_study_judges_ours_and_unresolved_on_one_set_of_metrics_and_says_when_bluesky_is_absent(tmp_path) -> None:
    out = tmp_path / "study.md"
    assert study.main(["--scenarios", "scenarios/head-on.toml", "--out", str(out)]) == 0
    text = out.read_text()
    row = next(line for line in text.splitlines() if line.startswith("| head-on "))
    cells = [c.strip() for c in row.strip("|").split("|")]
    los = cells[2].split(" / ")
    assert cells[1] == "2" and los[0] == "1" and los[1] == "0", row  # unresolved 1, ours 0
    assert los[2].startswith("-" if study.bluesky_python(None) is None else "0"), row
    assert float(cells[4].split(" / ")[0]) > 50.0  # ours keeps the 50 m separation
    if study.bluesky_python(None) is None:
        assert "BlueSky: not installed here" in text


def test_bluesky_flies_only_all_drone_straight_scenarios_and_its_tracks_stop_at_the_route_end() -> None:
    assert study.flyable_in_bluesky(load(ROOT / "scenarios/ring-8.toml"))
    assert not study.flyable_in_bluesky(load(ROOT / "scenarios/light-aircraft-100kt.toml"))  # a manned intruder
    route = np.array([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]])
    track = np.array([[np.nan] * 3, [0.0, 0.0, 0.0], [60.0, 5.0, 0.0], [100.0, 30.0, 0.0], [160.0, 30.0, 0.0]])
    assert len(study.until_route_end(track, route)) == 4  # up to the first sample as far along as the end


def test_checking_a_clear_drone_only_against_changed_neighbours_gives_the_full_checks_answer(monkeypatch) -> None:
    """``Situation.changed_neighbours`` narrows a drone's sampled check of the plan it flies (its
    route, its resolution, its return) to the neighbours whose plans are not their straight
    intents; the rest the cycle's straight check already cleared. Over a whole random-20 flight
    (turns, route ends, resolutions, returns) every such narrowed check must say what the full
    one says (a route's end not counted as a bend made them differ once), in every state."""
    from services.deconflict import policy
    from services.sim import fasttime

    full_check = policy._blocked
    narrowed = []

    def both(state, sit, extra_m=0.0, among=None):
        full = full_check(state, sit, extra_m)
        if among is not None:
            narrowed.append((full_check(state, sit, extra_m, among), full, state.level))
        return full

    monkeypatch.setattr(policy, "_blocked", both)
    fasttime.run(load(ROOT / "scenarios/random-20.toml"), True)
    levels = {level for _n, _f, level in narrowed}
    assert len(narrowed) > 1000 and {"advisory", "manoeuvring", "returning"} <= levels, (len(narrowed), levels)
    assert [pair for pair in narrowed if pair[0] != pair[1]] == []


def test_neighbours_left_unsampled_by_the_reach_bound_are_those_sampling_would_drop(monkeypatch) -> None:
    """``Situation.paths_among`` does not sample a registered neighbour's plan when it cannot
    come within the minimum even flown straight at this drone at the plan's speed. Over 20 s of
    100 BlueSky drones, every step's paths must be what sampling every plan gives, and the bound
    must have spared a quarter of the samples or more (else this test shows nothing)."""
    import dataclasses

    from services.deconflict import policy
    from services.sim import fasttime

    bounded, sample_many = policy.Situation.paths_among, policy.sample_many
    sampled = {1.0: 0, math.inf: 0}
    slack = [1.0]

    def counted(intents, origin, times):
        sampled[slack[0]] += len(intents)
        return sample_many(intents, origin, times)

    def both(self, sel):
        got = bounded(self, sel)
        slack[0] = math.inf  # every plan sampled
        monkeypatch.setattr(policy, "UNREACHABLE_SLACK_M", math.inf)
        want = bounded(self, sel)
        slack[0] = 1.0
        monkeypatch.setattr(policy, "UNREACHABLE_SLACK_M", 1.0)
        # (to a micrometre: a step's plans of one leg each are sampled by sample_many's one-leg pass)
        assert got[3] == want[3] and np.array_equal(got[1], want[1])
        assert np.allclose(got[0], want[0], rtol=0.0, atol=1e-6)
        return got

    monkeypatch.setattr(policy, "sample_many", counted)
    monkeypatch.setattr(policy.Situation, "paths_among", both)
    sc = load(ROOT / "scenarios/scale/bluesky-100.toml")
    fasttime.run(dataclasses.replace(sc, duration_s=20.0), True)
    assert sampled[math.inf] > 200 and sampled[1.0] <= 0.75 * sampled[math.inf], sampled
