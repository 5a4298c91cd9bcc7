"""The protected drone's state machine, the paper's layer: alerts, manoeuvres, waiting and return.

These run with the lookahead resolution off (``resolve_lookahead=False``), so that
each rule of sections 3, 5 and 6 is seen on its own; tests/test_resolution.py
covers the lookahead layer and the two together."""

from __future__ import annotations

import pytest

from services.common.config import DeconflictConfig
from services.common.geodesy import destination, haversine_m
from services.common.schemas import DroneInfo, FlightInfo, Twin, Waypoint
from services.deconflict.policy import DroneState, assess, rejoin_point, step

CFG = DeconflictConfig(response_time_s=0.0, clear_hold_s=1.0, resolve_lookahead=False)
ROUTE = [Waypoint(lat=47.4, lon=8.5, alt_m=600.0),
         Waypoint(lat=47.4, lon=float(destination(47.4, 8.5, 90, 2000)[1]), alt_m=600.0)]


def twin(ident: str, lat: float, lon: float, ve: float, t: float = 0.0, alt: float = 600.0,
         drone: str | None = None, sigma: float = 0.0) -> Twin:
    return Twin(t=t, id=ident, lat=lat, lon=lon, alt_m=alt, ve=ve, vn=0.0, vu=0.0, sigma_h_m=sigma,
                sigma_v_m=sigma, t_meas=t, source="adsb", region="n47e008", drone=drone)


def drone(**kw) -> DroneInfo:
    return DroneInfo(**{"id": "d1", "operator": "op", "transponder": "EC1", **kw})


FLIGHT = FlightInfo(id="f1", drone="d1", operator="op", route=ROUTE)


def at(distance_east: float) -> tuple[float, float]:
    lat, lon = destination(47.4, 8.5, 90.0, distance_east)
    return float(lat), float(lon)


def test_assess_bands_with_uncertainty_growth_and_moi() -> None:
    me = twin("EC1", *at(0), ve=10.0, drone="d1")  # ICTD 25, PCTD 50
    near = twin("X", *at(60), ve=-20.0)  # ICTD 50: sum 75 -> IcRz
    mid = twin("Y", *at(120), ve=-20.0)  # PCTD sum 150 -> PcRz
    far = twin("Z", *at(1500), ve=-20.0)
    # Beyond its reach (2 x 100 m PCTD + (10 + 20) m/s x 60 s = 2,000 m) nothing can come near in the lookahead.
    out_of_reach = twin("W", *at(2100), ve=-20.0)
    pairs = {p.other: p for p in assess(me, [near, mid, far, out_of_reach], CFG, 0.0)}
    assert pairs["X"].risk == 2 and pairs["X"].p_c > 0.5
    assert pairs["Y"].risk == 1 and 0 < pairs["Y"].p_c < 0.5
    assert pairs["Z"].risk == 0 and "W" not in pairs
    grown = assess(me, [twin("Y", *at(160), ve=-20.0, sigma=10.0)], CFG, 0.0)[0]
    assert grown.risk == 1  # 160 m is outside 150 m, but inside once grown by 2*(0+10) m


def test_lookahead_raises_risk_before_the_zones_meet() -> None:
    me = twin("EC1", *at(0), ve=10.0, drone="d1")
    other = twin("X", *at(200), ve=-20.0)
    assert assess(me, [other], CFG, 0.0)[0].risk == 0
    # Closing at 30 m/s: 2 s ahead they are 140 m apart (PcRz), 5 s ahead 50 m (IcRz).
    assert assess(me, [other], DeconflictConfig(response_time_s=2.0), 0.0)[0].risk == 1
    assert assess(me, [other], DeconflictConfig(response_time_s=5.0), 0.0)[0].risk == 2


def run_encounter(info: DroneInfo, flight: FlightInfo | None):
    """A head-on pass: the intruder approaches, passes and leaves."""
    state = DroneState()
    log = []
    for k in range(0, 200):
        t = k * 0.2
        me = twin("EC1", *at(10.0 * t), ve=10.0, t=t, drone="d1")
        other = twin("X", *at(600 - 20.0 * t), ve=-20.0, t=t, alt=610.0)
        state, transitions, responses = step(state, me, [other], info, flight, CFG, t)
        log += [(t, "alert", tr) for tr in transitions] + [(t, "cmd", r) for r in responses]
        if state.level == "returning" and state.return_target is not None:
            # the drone reaches its return target
            break
    return state, log


def test_fa_air_mission_full_cycle() -> None:
    state, log = run_encounter(drone(mission="air", control="FA"), FLIGHT)
    levels = [e.level for _t, kind, e in log if kind == "alert"]
    assert levels[:4] == ["advisory", "probable", "imminent", "probable"]
    assert levels[-1] == "returning"
    repos = [e for _t, kind, e in log if kind == "cmd" and e.type == "reposition"]
    assert len(repos) >= 2, "manoeuvre repeated while IcRz lasts"
    assert all(r.alt_m < 600.0 for r in repos[:-1])  # below the intruder at 610 m -> descend
    # The return goes to the nearest route point ahead, on the route line.
    back = repos[-1]
    assert "route ahead" in back.reason
    assert abs(back.lat - 47.4) < 1e-6 and back.alt_m == pytest.approx(600.0)


def test_returning_resumes_the_mission_on_arrival() -> None:
    info = drone(mission="air")
    state, _ = run_encounter(info, FLIGHT)
    tgt = state.return_target
    me = twin("EC1", tgt.lat, tgt.lon, ve=10.0, t=100.0, alt=tgt.alt_m, drone="d1")
    state, transitions, responses = step(state, me, [], info, FLIGHT, CFG, 100.0)
    assert [r.type for r in responses] == ["resume"] and responses[0].waypoint == 1
    assert transitions[-1].level == "clear" and state.manoeuvre_start is None


def test_ground_mission_returns_to_the_manoeuvre_start() -> None:
    state, log = run_encounter(drone(mission="ground"), FLIGHT)
    back = [e for _t, kind, e in log if kind == "cmd"][-1]
    assert back.type == "return_to_start" and "manoeuvre start" in back.reason
    start = state.manoeuvre_start
    assert (back.lat, back.lon) == (start.lat, start.lon)


def test_pilot_controlled_drone_gets_control_back() -> None:
    _state, log = run_encounter(drone(control="PC"), FLIGHT)
    cmds = [e for _t, kind, e in log if kind == "cmd"]
    assert cmds[-1].type == "hold" and "pilot" in cmds[-1].reason
    assert any(e.type == "reposition" for e in cmds)  # IcRz: autonomous manoeuvre


def test_no_route_means_hold_after_the_risk() -> None:
    _state, log = run_encounter(drone(), None)
    assert [e for _t, kind, e in log if kind == "cmd"][-1].type == "hold"


def test_probable_only_is_an_alert_without_command_and_clears_with_hysteresis() -> None:
    info = drone()
    state = DroneState()
    me = twin("EC1", *at(0), ve=10.0, drone="d1")
    other = twin("X", *at(120), ve=-20.0)
    state, tr, resp = step(state, me, [other], info, FLIGHT, CFG, 0.0)
    assert [t.level for t in tr] == ["probable"] and not resp
    gone = twin("X", *at(5000), ve=-20.0)
    state, tr, _ = step(state, me, [gone], info, FLIGHT, CFG, 0.5)
    assert not tr, "hysteresis: no flapping back to clear at once"
    state, tr, resp = step(state, me, [gone], info, FLIGHT, CFG, 1.6)
    assert [t.level for t in tr] == ["clear"] and not resp


def test_repeated_manoeuvres_keep_to_one_side() -> None:
    _state, log = run_encounter(drone(mission="air"), FLIGHT)
    repos = [e for _t, kind, e in log if kind == "cmd" and e.type == "reposition"][:-1]
    assert all(r.lat < 47.4 for r in repos)  # heading 90 + 60 = 150: always south of the track


def test_rejoin_point_is_ahead_on_the_route() -> None:
    lat, lon = destination(47.4, 8.5, 90.0, 500.0)
    off_lat, off_lon = destination(lat, lon, 180.0, 50.0)
    point, index = rejoin_point(ROUTE, float(off_lat), float(off_lon))
    assert index == 1
    assert abs(point.lat - 47.4) < 1e-6
    ahead = float(haversine_m(47.4, 8.5, point.lat, point.lon))
    assert ahead == pytest.approx(550.0, abs=1.0)


def test_lookahead_advisory_comes_long_before_the_zones() -> None:
    """A head-on pair at 15 m/s each, 1,500 m apart: CPA in 50 s, an advisory now;
    the same pair passing 300 m apart laterally: none."""
    info = drone()
    me = twin("EC1", *at(0), ve=15.0, drone="d1")
    head_on = twin("X", *at(1500), ve=-15.0)
    state, tr, resp = step(DroneState(), me, [head_on], info, FLIGHT, CFG, 0.0)
    assert [t.level for t in tr] == ["advisory"] and not resp
    assert "in 50 s" in tr[0].reason and state.pairs[0].t_cpa_s == pytest.approx(50.0)
    lat, lon = destination(*at(1500), 0.0, 300.0)
    beside = twin("X", float(lat), float(lon), ve=-15.0)
    _state, tr, _ = step(DroneState(), me, [beside], info, FLIGHT, CFG, 0.0)
    assert tr == []
    # Out of the lookahead (CPA in 100 s): nothing yet; diverging after the pass: the advisory clears.
    far = twin("X", *at(3000), ve=-15.0)
    assert step(DroneState(), me, [far], info, FLIGHT, CFG, 0.0)[1] == []
    passed = twin("X", *at(-500), ve=-15.0, t=2.0)
    state, tr, _ = step(state, twin("EC1", *at(0), ve=15.0, t=2.0, drone="d1"), [passed], info, FLIGHT, CFG, 2.0)
    assert [t.level for t in tr] == ["clear"] and "lookahead" in tr[0].reason


def abeam(distance_east: float, north: float, ve: float, sigma: float, t: float = 0.0) -> Twin:
    """A twin ``north`` m to the side of the own drone's line, ``distance_east`` m ahead."""
    lat, lon = destination(*at(distance_east), 0.0, north)
    return Twin(t=t, id="X", lat=float(lat), lon=float(lon), alt_m=600.0, ve=ve, vn=0.0, vu=0.0,
                sigma_h_m=sigma, sigma_v_m=sigma, t_meas=t, source="other", region="n47e008")


def test_the_advisory_distance_covers_the_growth_up_to_its_width_and_grows_beyond_it() -> None:
    """Advised under max(advisory 100 m, separation 50 m + margin 15 m + growth): a 20 m growth
    (sigma 10 m) is inside the 100 m buffer, a 60 m one (sigma 30 m) widens it to 125 m. The
    old rule (100 m plus the growth) advised the 110 m miss at sigma 10 m too: a noisy
    non-cooperative crossing was advised 5.5 s before DAIDALUS's own uncertainty-grown alert."""
    me = twin("EC1", *at(0), ve=10.0, drone="d1")
    for north, sigma, advised in ((90.0, 10.0, True), (110.0, 10.0, False), (110.0, 30.0, True),
                                  (130.0, 30.0, False), (90.0, 0.0, True), (105.0, 0.0, False)):
        pairs = assess(me, [abeam(1500.0, north, -20.0, sigma)], CFG, 0.0)  # only pairs with something to say
        assert [(p.risk, p.advisory) for p in pairs] == ([(0, True)] if advised else []), (north, sigma, pairs)


def test_an_advisory_raised_is_kept_while_the_miss_stays_within_the_grown_advisory_distance() -> None:
    """Hysteresis: a noisy track's predicted miss wanders; an advisory raised at 90 m stays while
    the miss is within 100 m plus the growth (110 m at sigma 10 m), and ends, after the hold, once
    it is beyond that; a drone not yet advised at 110 m is not advised."""
    info = drone(mission="air", control="FA")
    state = DroneState()
    seen = []
    for k in range(40):
        t = k * 0.2
        north = 90.0 if t < 1.0 else 110.0 if t < 5.0 else 160.0
        me = twin("EC1", *at(10.0 * t), ve=10.0, t=t, drone="d1")
        state, transitions, _responses = step(state, me, [abeam(1500.0 - 20.0 * t, north, -20.0, 10.0, t)],
                                              info, FLIGHT, CFG, t)
        seen += [(round(t, 1), tr.level) for tr in transitions]
    assert [level for _t, level in seen] == ["advisory", "clear"], seen
    assert seen[1][0] >= 5.0 + CFG.clear_hold_s - 0.2, seen  # kept at 110 m, ended only past 5 s
    fresh = DroneState()
    fresh, transitions, _r = step(fresh, twin("EC1", *at(0), ve=10.0, drone="d1"),
                                  [abeam(1500.0, 110.0, -20.0, 10.0)], info, FLIGHT, CFG, 0.0)
    assert fresh.level == "clear" and not transitions
