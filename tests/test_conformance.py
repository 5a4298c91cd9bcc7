"""Conformance monitoring's pure core (services/deconflict/conformance.py): a twin against its
flight's 4D volumes with a tolerance from its own uncertainty, the hysteresis, Contingent when
the drone is no longer heard, and drone-class tracks that no flight accounts for."""

from __future__ import annotations

from services.common.config import ConformanceConfig
from services.common.extents import outside_by
from services.common.geodesy import destination
from services.common.schemas import Extent, FlightInfo, Twin
from services.deconflict.conformance import ConformanceMonitor, placement

T = 1_000_000.0
CENTER = (47.4, 8.5)
VOLUME = Extent(t0=T - 10, t1=T + 600, alt_lo=580.0, alt_hi=620.0, center=CENTER, radius_m=100.0)


def flight(state: str = "Activated", extents=(VOLUME,)) -> FlightInfo:
    return FlightInfo(id="f1", drone="d1", operator="o1", state=state, extents=list(extents))


def twin(east_m: float, alt_m: float = 600.0, t: float = T, sigma_h: float = 2.0, drone: str | None = "d1",
         source: str = "telemetry", speed: float = 5.0, ident: str = "drone:d1") -> Twin:
    lat, lon = destination(*CENTER, 90.0, east_m)
    return Twin(t=t, id=ident, lat=float(lat), lon=float(lon), alt_m=alt_m, ve=speed, vn=0.0, vu=0.0,
                sigma_h_m=sigma_h, sigma_v_m=2.0, t_meas=t, source=source, region="n47e008", drone=drone)


def test_outside_by_measures_the_distance_beyond_a_circle_and_a_polygon() -> None:
    lat, lon = destination(*CENTER, 0.0, 130.0)
    h, v = outside_by(VOLUME, float(lat), float(lon), 630.0)
    assert abs(h - 30.0) < 0.5 and abs(v - 10.0) < 1e-9
    square = Extent(t0=0, t1=1, alt_lo=0, alt_hi=100,
                    polygon=((47.40, 8.50), (47.40, 8.51), (47.41, 8.51), (47.41, 8.50)))
    assert outside_by(square, 47.405, 8.505, 50.0) == (0.0, 0.0)
    lat, lon = destination(47.405, 8.50, 270.0, 40.0)
    h, _ = outside_by(square, float(lat), float(lon), 50.0)
    assert abs(h - 40.0) < 0.5


def test_the_tolerance_grows_with_the_twins_uncertainty() -> None:
    cfg = ConformanceConfig()  # 10 m + 2 sigma
    assert not placement(flight(), twin(140.0, sigma_h=2.0), T, cfg).inside   # 40 m out > 14 m
    assert placement(flight(), twin(140.0, sigma_h=16.0), T, cfg).inside      # 40 m out < 42 m
    out = placement(flight(), twin(100.0, alt_m=640.0), T, cfg)
    assert not out.inside and abs(out.outside_v_m - 11.0) < 1e-6 and "vertically" in out.why


def test_volumes_not_active_now_do_not_hold_the_drone() -> None:
    cfg = ConformanceConfig()
    later = Extent(t0=T + 100, t1=T + 200, alt_lo=580.0, alt_hi=620.0, center=CENTER, radius_m=100.0)
    got = placement(flight(extents=[later]), twin(0.0), T, cfg)
    assert not got.inside and "not begun" in got.why
    ended = Extent(t0=T - 200, t1=T - 100, alt_lo=580.0, alt_hi=620.0, center=CENTER, radius_m=100.0)
    assert "ended" in placement(flight(extents=[ended]), twin(0.0), T, cfg).why
    assert placement(flight(extents=[ended]), twin(0.0), T, ConformanceConfig(time_slack_s=150)).inside


def test_leaving_is_nonconforming_after_the_hold_and_returning_is_activated_again() -> None:
    monitor = ConformanceMonitor(ConformanceConfig(nonconforming_after_s=1.0, conforming_after_s=1.0))
    f = flight()
    assert monitor.update(T, [f], {"d1": twin(0.0)}, {}) == []
    assert monitor.update(T + 0.5, [f], {"d1": twin(300.0, t=T + 0.5)}, {}) == []  # out, not yet long
    got = monitor.update(T + 1.5, [f], {"d1": twin(300.0, t=T + 1.5)}, {"d1": "n47e008"})
    assert [(v.state, v.previous, v.region) for v in got] == [("Nonconforming", "Activated", "n47e008")]
    assert got[0].outside_h_m > 150 and "left its volumes" in got[0].reason
    # Said again only after RESAY_S while the registry still shows Activated.
    assert monitor.update(T + 2.0, [f], {"d1": twin(300.0, t=T + 2.0)}, {}) == []
    assert [v.state for v in monitor.update(T + 3.6, [f], {"d1": twin(300.0, t=T + 3.6)}, {})] == ["Nonconforming"]
    nc = flight("Nonconforming")
    assert monitor.update(T + 4.0, [nc], {"d1": twin(0.0, t=T + 4.0)}, {}) == []
    back = monitor.update(T + 5.1, [nc], {"d1": twin(0.0, t=T + 5.1)}, {})
    assert [(v.state, v.previous) for v in back] == [("Activated", "Nonconforming")]


def test_an_operators_own_nonconforming_declaration_is_not_undone() -> None:
    monitor = ConformanceMonitor(ConformanceConfig())
    nc = flight("Nonconforming")
    for k in range(10):
        assert monitor.update(T + k, [nc], {"d1": twin(0.0, t=T + k)}, {}) == []


def test_a_drone_no_longer_heard_makes_its_flight_contingent() -> None:
    monitor = ConformanceMonitor(ConformanceConfig(contingent_after_s=10.0, unheard_after_s=30.0))
    f = flight()
    monitor.hear([twin(0.0, t=T)])
    assert monitor.update(T + 1, [f], {"d1": twin(0.0, t=T)}, {}) == []
    assert monitor.update(T + 9, [f], {}, {}) == []
    got = monitor.update(T + 10.5, [f], {}, {})
    assert [v.state for v in got] == ["Contingent"] and "not been heard for 10 s" in got[0].reason
    # Never heard at all: Contingent only after the longer unheard_after_s.
    other = ConformanceMonitor(ConformanceConfig(contingent_after_s=10.0, unheard_after_s=30.0))
    assert other.update(T, [f], {}, {}) == [] and other.update(T + 20, [f], {}, {}) == []
    assert [v.state for v in other.update(T + 30, [f], {}, {})] == ["Contingent"]
    # A Contingent flight is judged no more (F3548: only Ended after it).
    assert other.update(T + 40, [flight("Contingent")], {}, {}) == []


def test_a_flight_with_no_volumes_is_judged_only_on_being_heard() -> None:
    monitor = ConformanceMonitor(ConformanceConfig())
    f = flight(extents=[])
    monitor.hear([twin(5_000.0, t=T)])
    assert monitor.update(T + 5, [f], {"d1": twin(5_000.0, t=T + 5)}, {}) == []


def test_drone_class_tracks_without_a_flight_are_said_once_per_repeat() -> None:
    monitor = ConformanceMonitor(ConformanceConfig(unknown_after_s=5.0, unknown_repeat_s=60.0))
    tracks = [twin(0.0, drone="d2", ident="drone:d2"),                        # registered, no flight
              twin(500.0, drone=None, source="rid", ident="RID123"),          # Remote ID, unregistered
              twin(900.0, drone=None, source="adsb", ident="4B1234", speed=60.0),  # manned: not a drone
              twin(0.0, drone="d1"),                                          # has its flight
              twin(50.0, drone="d3", ident="drone:d3", speed=0.0)]            # standing on the ground
    assert monitor.unknown(T, tracks, {"d1"}) == []
    got = monitor.unknown(T + 5, tracks, {"d1"})
    assert sorted(u.track for u in got) == ["RID123", "drone:d2"]
    assert next(u for u in got if u.track == "drone:d2").drone == "d2"
    assert monitor.unknown(T + 30, tracks, {"d1"}) == []
    assert len(monitor.unknown(T + 66, tracks, {"d1"})) == 2
    # A track gone and back starts its wait again.
    assert monitor.unknown(T + 70, [], {"d1"}) == []
    assert monitor.unknown(T + 71, tracks[:1], {"d1"}) == []


def test_not_heard_is_said_only_while_the_drones_tracker_publishes() -> None:
    """A dead or frozen tracker (or deconflict cut off) silences every drone of its region: that
    is the service's blindness, and a Contingent flight can only end (F3548)."""
    monitor = ConformanceMonitor(ConformanceConfig(contingent_after_s=10.0, unheard_after_s=30.0))
    f = flight()
    monitor.hear([twin(0.0, t=T)])
    regions = {"d1": "n47e008"}
    assert monitor.update(T + 20, [f], {}, regions, tracking={"n46e007"}) == []  # its tracker silent
    assert monitor.update(T + 60, [f], {}, regions, tracking=set()) == []
    got = monitor.update(T + 61, [f], {}, regions, tracking={"n47e008"})
    assert [v.state for v in got] == ["Contingent"]
    never = ConformanceMonitor(ConformanceConfig(unheard_after_s=30.0))
    assert never.update(T, [f], {}, {}, tracking=set()) == []
    assert never.update(T + 40, [f], {}, {}, tracking=set()) == []  # no tracker heard at all
    assert [v.state for v in never.update(T + 41, [f], {}, {}, tracking={"n47e008"})] == ["Contingent"]


def test_an_empty_region_a_live_tracker_says_it_tracks_is_one_where_a_drone_can_be_not_heard() -> None:
    """No batch comes from a region without twins, yet its shard's status says it is tracked:
    a drone never heard there is said not heard; with that status stale, or its shard dropping
    observations, it is not (our blindness, not its silence)."""
    from services.common.schemas import Tracking
    from services.common.shards import Ownership
    from services.deconflict.protection import RegionWatch, TrackedRegions

    def tracked(received: float, shedding: bool = False) -> TrackedRegions:
        st = Tracking(t=received, instance="t1", group="all", regions=["*"], shedding=shedding)
        return TrackedRegions(frozenset(), RegionWatch(T + 41, [(received, st, Ownership.of(st.regions))], 1.0))

    f = flight()
    for status, said in ((tracked(T + 40.5), ["Contingent"]), (tracked(T + 38.0), []),
                         (tracked(T + 40.5, shedding=True), [])):
        monitor = ConformanceMonitor(ConformanceConfig(unheard_after_s=30.0))
        assert monitor.update(T, [f], {}, {}, tracking=status) == []
        assert [v.state for v in monitor.update(T + 41, [f], {}, {"d1": "n47e008"}, tracking=status)] == said
    assert "n47e008" in tracked(T + 40.5) and bool(tracked(T + 40.5))
    assert "n47e008" not in tracked(T + 38.0) and not tracked(T + 38.0)
