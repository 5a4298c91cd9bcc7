"""The merge's plausibility and priority rules, station health, quarantine and fair intake,
and a replay of real traffic as four overlapping virtual stations."""

from __future__ import annotations

import random
from collections import defaultdict

import pytest

from services.common.config import StationConfig
from services.common.geodesy import destination, haversine_m
from services.common.schemas import Observation
from services.ingest.merge import RESET_AFTER, Merger, MergeSettings
from services.ingest.parse import format_record, parse_record
from services.ingest.stations import Stations
from services.sim.feed import read_recording


def obs(t: float, lat: float, lon: float, alt: float = 3000.0, gs: float = 100.0,
        source: str = "adsb", ident: str = "A1", station: str = "s1") -> Observation:
    return Observation(t=t, id=ident, source=source, lat=lat, lon=lon, alt_m=alt, gs_ms=gs,
                       track_deg=90.0, stations=[station], rx_t=t)


def test_implied_speed_and_altitude_jumps_are_implausible() -> None:
    m = Merger(MergeSettings())
    assert m.offer(obs(100.0, 47.0, 8.0), 100.0) == "accepted"
    lat, lon = destination(47.0, 8.0, 90.0, 150.0)  # 150 m in 1 s at 100 m/s: fine
    assert m.offer(obs(101.0, float(lat), float(lon)), 101.0) == "accepted"
    far = destination(47.0, 8.0, 90.0, 5000.0)  # 4.85 km in 1 s: no
    assert m.offer(obs(102.0, *map(float, far)), 102.0) == "implausible_speed"
    lat2, lon2 = destination(float(lat), float(lon), 90.0, 200.0)
    assert m.offer(obs(103.0, float(lat2), float(lon2), alt=3000.0 + 600.0), 103.0) == "implausible_altitude"
    assert m.offer(obs(104.0, float(lat2), float(lon2)), 104.0) == "accepted"


def test_a_wild_first_report_does_not_own_the_track() -> None:
    """A faulty station that hears an aircraft first: the next report that disagrees with the
    tentative first one replaces it (nothing confirmed it)."""
    m = Merger(MergeSettings())
    assert m.offer(obs(100.0, 10.0, 10.0, station="bad"), 100.0) == "accepted"  # tentative
    assert m.offer(obs(101.0, 47.0, 8.0), 101.0) == "accepted"
    assert m.offer(obs(102.0, 47.0, 8.00132), 102.0) == "accepted"  # confirmed now
    assert m.offer(obs(103.0, 10.0, 10.0, station="bad"), 103.0) == "implausible_speed"


def test_a_track_moves_on_after_refused_time_steps_not_copies() -> None:
    """The rule counted refused copies: with 4 stations the 4th copy of one glitch was accepted
    and the good reports after it were blamed. It counts time steps that agree now."""
    m = Merger(MergeSettings())
    m.offer(obs(100.0, 47.0, 8.0), 100.0)
    m.offer(obs(101.0, 47.0, 8.00132), 101.0)  # confirmed
    glitch = obs(102.0, 47.0, 8.00264, alt=3000.0 + 11_600.0)  # a 38,000 ft altitude glitch
    for station in ("s1", "s2", "s3", "s4"):
        assert m.offer(obs(102.0, glitch.lat, glitch.lon, alt=glitch.alt_m, station=station),
                       102.0) == "implausible_altitude"
    assert m.offer(obs(103.0, 47.0, 8.00396), 103.0) == "accepted"  # the good one is taken
    far = [obs(104.0 + k, 47.5, 8.0 + 0.00132 * k) for k in range(RESET_AFTER)]
    assert [m.offer(o, o.t) for o in far] == ["implausible_speed"] * (RESET_AFTER - 1) + ["accepted"]


def test_a_station_the_others_disagree_with_is_outvoted_whatever_its_time_stamp() -> None:
    """The rogue found: stamped a few seconds ahead, it won the merge (12 of 13 reports, the
    twin 4.2 km off). Now a future stamp is refused, and a lie that two others contradict is
    outvoted."""
    m = Merger(MergeSettings())
    assert m.offer(obs(100.0, 47.0, 8.0, station="s1"), 100.2) == "accepted"
    assert m.offer(obs(100.1, 47.0, 8.0, station="s2"), 100.3) == "duplicate"
    assert m.offer(obs(103.0, 47.0, 8.004, station="rogue"), 100.3) == "future"
    assert m.offer(obs(101.0, 47.0, 8.057, station="rogue"), 101.1) == "outvoted"  # 4.2 km off
    assert m.offer(obs(101.0, 47.0, 8.00132, station="s3"), 101.2) == "accepted"
    # Two stations only: no majority, the plausibility check decides.
    m2 = Merger(MergeSettings())
    m2.offer(obs(100.0, 47.0, 8.0, station="s1"), 100.0)
    assert m2.offer(obs(101.0, 47.0, 8.057, station="rogue"), 101.0) == "accepted"  # tentative


def test_a_velocity_not_yet_heard_does_not_make_a_fast_aircraft_implausible() -> None:
    m = Merger(MergeSettings())
    a = obs(100.0, 47.0, 8.0, gs=0.0)
    a.velocity_known = False
    m.offer(a, 100.0)
    lat, lon = destination(47.0, 8.0, 90.0, 250.0)  # 250 m/s
    b = obs(101.0, float(lat), float(lon), gs=0.0)
    b.velocity_known = False
    assert m.offer(b, 101.0) == "accepted"


def test_source_priority_adsb_over_mlat_over_others() -> None:
    m = Merger(MergeSettings(priority_window_s=3.0))
    assert m.offer(obs(100.0, 47.0, 8.0, source="adsb"), 100.0) == "accepted"
    assert m.offer(obs(101.0, 47.0, 8.001, source="mlat"), 101.0) == "lower_priority"
    assert m.offer(obs(102.0, 47.0, 8.002, source="other"), 102.0) == "lower_priority"
    assert m.offer(obs(104.5, 47.0, 8.004, source="mlat"), 104.5) == "accepted"  # ADS-B gone stale
    assert m.offer(obs(105.5, 47.0, 8.005, source="adsb"), 105.5) == "accepted"  # better always wins


def test_reports_beyond_a_stations_range_are_implausible() -> None:
    m = Merger(MergeSettings())
    assert m.offer(obs(100.0, 47.0, 8.0), 100.0, (47.0, 8.0), 50_000) == "accepted"
    assert m.offer(obs(100.0, 48.0, 8.0, ident="B"), 100.0, (47.0, 8.0), 50_000) == "out_of_range"


def stations(**kw) -> Stations:
    return Stations([StationConfig(id="a", source="10.0.0.1", insecure=True),
                     StationConfig(id="b", source="10.0.0.2", insecure=True),
                     StationConfig(id="c", source="", credential="s3cret", format="sbs")], **kw)


def test_a_flooding_station_overflows_only_its_own_queue() -> None:
    st = stations(queue_limit=100)
    assert st.enqueue("a", list(range(10_000)), 1.0) == 9_900
    assert st.enqueue("b", list(range(50)), 1.0) == 0
    taken, stale = st.drain(60)
    per = defaultdict(int)
    for s, _ in taken:
        per[s] += 1
    assert per["b"] == 30 and per["a"] == 30 and stale == 0  # round robin, not first come
    assert [e for s, e in taken if s == "a"][:3] == [9_900, 9_901, 9_902], "the newest are kept"
    rest, _stale = st.drain(1000)
    assert sum(1 for s, _ in rest if s == "b") == 20
    assert st.health["a"].dropped_flow == 9_900 and st.health["b"].dropped_flow == 0


def test_a_full_queue_drops_its_oldest_and_what_waited_too_long_is_shed_unmerged() -> None:
    """Under overload the newest reports win: a full queue makes room at its head, and entries
    that waited past the bound (from their arrival time) are dropped, not merged late."""
    st = stations(queue_limit=6)
    for k in range(5):  # five datagrams of two records, arriving 0.5 s apart
        st.enqueue("a", [("atom", [f"r{k}a", f"r{k}b"], 10.0 + 0.5 * k)], 10.0 + 0.5 * k, 2)
    assert st.health["a"].dropped_flow == 4  # the two oldest datagrams made room
    taken, stale = st.drain(10, now=12.4, max_wait_s=1.0)
    assert stale == 2, "r2 arrived at 11.0: waited 1.4 s"
    assert [e[1][0] for _s, e in taken] == ["r3a", "r4a"]
    assert st.queued["a"] == 0
    # Its reports did not reach the merge: not healthy (it covers no drone) until that is over.
    assert st.judge_health("a", 12.4, 1.25) == (False, "overload: ingest is behind, its reports waited too long "
                                                       "and were dropped")
    assert st.health["a"].shed == 2 and st.judge_health("b", 12.4, 1.25)[0] is False  # b: never heard
    st.enqueue("a", [("atom", ["r5a"], 13.5)], 13.5, 1)
    assert st.judge_health("a", 13.7, 1.25) == (True, "")


def test_station_lookup_by_address_and_credential() -> None:
    st = stations()
    assert st.by_address("10.0.0.1", "atom").id == "a"
    assert st.by_address("10.0.0.1", "sbs") is None and st.by_address("10.9.9.9", "atom") is None
    assert st.by_credential("s3cret", "sbs").id == "c"
    assert st.by_credential("wrong", "sbs") is None and st.by_credential("s3cret", "atom") is None


def test_too_many_implausible_reports_quarantine_a_station() -> None:
    st = stations(quarantine_ratio=0.2, quarantine_min=20, quarantine_s=60.0)
    for k in range(15):
        st.judged("a", "accepted", 1.0, float(k))
    assert not st.quarantined("a", 15.0)
    for k in range(5):
        st.judged("a", "implausible_speed", 1.0, 15.0 + k)
    assert st.quarantined("a", 20.0) and not st.quarantined("a", 80.0)
    status = {s["id"]: s for s in st.status(20.0)}
    assert status["a"]["quarantined"] and status["a"]["implausible"] == 5
    assert status["a"]["delay_s"] == pytest.approx(1.0) and not status["b"]["quarantined"]


def test_a_released_station_is_on_probation_and_quarantined_again_for_longer() -> None:
    st = stations(quarantine_ratio=0.2, quarantine_min=20, quarantine_s=60.0)
    for k in range(20):
        st.judged("a", "implausible_speed" if k % 2 else "accepted", 1.0, float(k))
    assert st.quarantined("a", 20.0) and st.judge_health("a", 20.0, 3.0) == (False, "quarantined")
    st.heard("a", 80.0)
    assert not st.quarantined("a", 80.0) and st.on_probation("a", 80.0)
    assert st.judge_health("a", 80.0, 3.0) == (False, "on probation")
    for k in range(5):  # a few bad reports suffice now, and the next quarantine is twice as long
        st.judged("a", "outvoted", 1.0, 80.0 + k)
    h = st.health["a"]
    assert st.quarantined("a", 85.0) and h.quarantined_until == pytest.approx(84.0 + 120.0)
    assert h.quarantines == 2 and st.status(85.0)[0]["quarantines"] == 2
    st.heard("a", 400.0)
    assert st.judge_health("a", 400.0, 3.0) == (True, "")


def test_a_station_stamping_ahead_of_its_own_measured_delay_is_caught() -> None:
    """Per station: the lower envelope of arrival minus stamp (clock offset and least delay)."""
    st = stations()
    for k in range(50):
        st.judged("a", "accepted", 1.0 + 0.1 * (k % 3), float(k))  # 1.0-1.2 s late: its habit
    assert st.health["a"].delay_floor == pytest.approx(1.0, abs=0.01)
    assert not st.stamped_ahead("a", 0.8)       # within the jitter
    assert st.stamped_ahead("a", 0.3)           # 0.7 s ahead of what this station does
    assert not st.stamped_ahead("b", -0.3)      # no habit measured yet: the global bound decides
    st.judged("a", "future", 0.3, 51.0)
    assert st.health["a"].implausible == 1       # held against the station


def test_replay_as_four_overlapping_stations_gives_one_track_per_aircraft() -> None:
    """The bundled real traffic heard by four overlapping stations with drops, jitter and
    duplicates: one track per aircraft, one observation per time step, positions exact."""
    rng = random.Random(7)
    points = read_recording(None)
    sites = [(47.8, 7.3), (47.8, 9.2), (46.4, 7.3), (46.4, 9.2)]
    reach_m = 160_000.0
    arrivals = []
    heard_by = defaultdict(set)
    for p in points:
        for k, (slat, slon) in enumerate(sites):
            if float(haversine_m(slat, slon, p.lat, p.lon)) > reach_m or rng.random() < 0.1:
                continue  # out of range, or dropped
            line = format_record(p.t, p.icao24, "ADB", p.lat, p.lon, p.alt_ft, p.track_deg, p.gs_kt,
                                 p.callsign or "NONE", p.vrate_fpm)
            for _copy in range(2 if rng.random() < 0.1 else 1):  # duplicates
                arrivals.append((p.t + rng.uniform(0.2, 1.5), f"st{k}", line))
            heard_by[(p.icao24, p.t)].add(k)
    arrivals.sort()
    m = Merger(MergeSettings(duplicate_window_s=0.5, max_age_s=30.0))
    out = defaultdict(list)
    for rx_t, station, line in arrivals:
        o = parse_record(line, station, rx_t)
        if m.offer(o, rx_t) == "accepted":
            out[o.id].append(o)
    truth = {(p.icao24, p.t): p for p in points}
    heard_ids = {ident for ident, _t in heard_by}
    assert set(out) == heard_ids and len(out) >= 30  # exactly one track per aircraft heard
    steps = 0
    for ident, track in out.items():
        times = [o.t for o in track]
        assert times == sorted(times) and len(times) == len(set(times))  # no duplicate steps
        for o in track:
            p = truth[(ident, o.t)]
            assert float(haversine_m(o.lat, o.lon, p.lat, p.lon)) < 0.05  # within 5 cm
        steps += len(track)
    # Every heard time step once, but for what the plausibility checks refuse in the recording.
    refused = sum(v for k, v in m.dropped.items() if k.startswith("implausible"))
    assert steps + refused >= len(heard_by) and refused <= 0.01 * len(heard_by), dict(m.dropped)
    assert m.dropped["duplicate"] > 1000


def test_a_faulty_fifth_station_does_not_move_the_twins() -> None:
    """The replay again (20% drop, 0.3-0.5 s latency), with a fifth station beside the first that
    puts one report in five 2-4 km off or 11,000 m high. Found before: such glitches put a twin
    3.3 km off in altitude for 20 s and others 0.9-2 km off for seconds. Through the merge and
    the tracker's gate now, no twin is ever 500 m off the truth, the faulty station is held to
    account (outvoted, overturned, implausible) and the honest ones are not."""
    from services.common.config import TrackerConfig
    from services.sim.tracking_accuracy import resample
    from services.tracker.twins import TwinTable

    rng = random.Random(11)
    recording = read_recording(None)
    start = min(p.t for p in recording)
    points = resample([p for p in recording if p.t < start + 400], 1.0)  # 400 s at 1 Hz, as heard
    sites = [(47.8, 7.3), (47.8, 9.2), (46.4, 7.3), (46.4, 9.2), (47.8, 7.3)]
    arrivals = []
    for p in points:
        for k, (slat, slon) in enumerate(sites):
            if float(haversine_m(slat, slon, p.lat, p.lon)) > 160_000.0 or rng.random() < 0.2:
                continue
            lat, lon, alt = p.lat, p.lon, p.alt_ft
            if k == 4 and rng.random() < 0.2:
                if rng.random() < 0.5:
                    lat, lon = (float(v) for v in destination(p.lat, p.lon, rng.uniform(0, 360),
                                                              rng.uniform(2000, 4000)))
                else:
                    alt += 36_000
            line = format_record(p.t, p.icao24, "ADB", lat, lon, alt, p.track_deg, p.gs_kt,
                                 p.callsign or "NONE", p.vrate_fpm)
            arrivals.append((p.t + 0.3 + rng.uniform(0, 0.2), f"st{k}", line))
    arrivals.sort()
    m = Merger(MergeSettings(duplicate_window_s=0.5, max_age_s=30.0))
    st = Stations([StationConfig(id=f"st{k}", source=f"10.0.0.{k}", insecure=True) for k in range(5)])
    table = TwinTable(TrackerConfig())
    truth = {(p.icao24, p.t): p for p in points}
    worst_h = worst_v = 0.0
    for rx_t, station, line in arrivals:
        o = parse_record(line, station, rx_t)
        outcome = m.offer(o, rx_t)
        st.judged(station, outcome, rx_t - o.t, rx_t)
        for blamed in m.overturned:
            st.judged(blamed, "outvoted", 0.0, rx_t)
        m.overturned.clear()
        if outcome != "accepted":
            continue
        table.observe(o)
        tw, p = table.twin(o.id, o.t), truth[(o.id, o.t)]
        if tw.updates >= 3:  # the twin of an aircraft heard a few times
            worst_h = max(worst_h, float(haversine_m(tw.lat, tw.lon, p.lat, p.lon)))
            worst_v = max(worst_v, abs(tw.alt_m - p.alt_ft * 0.3048))
    print(f"\nworst twin error with a faulty station: {worst_h:.0f} m horizontal, {worst_v:.0f} m vertical; "
          f"gated {table.gated}, restarted {table.restarted}, merge {dict(m.dropped)}")
    assert worst_h < 500 and worst_v < 300, (worst_h, worst_v)
    faulty, honest = st.health["st4"], [st.health[f"st{k}"] for k in range(4)]
    assert faulty.implausible > 50 and all(h.implausible * 10 < faulty.implausible for h in honest), (
        faulty.implausible, [h.implausible for h in honest])


def test_a_station_that_keeps_sending_but_relays_no_aircraft_while_others_hear_them_is_deaf() -> None:
    """Its keep-alives keep it 'heard', but its receiver is dead: three aircraft others heard
    within half its range over 15 s, none from it, so it is not healthy and covers no drone.
    What it sends but the merge does not take (junk, stale reports) is no hearing (late ones
    are held against it and quarantine it soon enough).
    One aircraft is not enough evidence (an empty-sky station is not deaf), nor is a quiet sky,
    nor are aircraft far out at its range's edge; one record of its own and it is itself again."""
    import numpy as np

    from services.common.geodesy import destination

    cfg = [StationConfig(id="deaf", source="10.0.0.1", insecure=True, lat=47.4, lon=8.5, range_m=40_000),
           StationConfig(id="good", source="10.0.0.2", insecure=True, lat=47.5, lon=8.6, range_m=40_000)]
    st = Stations(cfg, deaf_after_s=15.0, deaf_aircraft=3, deaf_radius_fraction=0.5)
    near = [destination(47.4, 8.5, b, 10_000.0) for b in (0.0, 120.0, 240.0)]  # 10 km: well inside
    edge = destination(47.4, 8.5, 90.0, 30_000.0)  # 30 km: beyond half its range

    def tick(t: float, which: list[int], far: bool = False) -> None:
        st.enqueue("good", ["r"], t)
        st.judged("good", "accepted", 0.1, t)
        st.heard("deaf", t)  # its keep-alive
        st.enqueue("deaf", ["junk"], t)  # and what its dead receiver emits: received, never taken
        st.judged("deaf", "stale", 40.0, t)  # or a report of long ago
        ids = [f"AC{k}" for k in which] + (["EDGE"] if far else [])
        pts = [near[k] for k in which] + ([edge] if far else [])
        st.check_hearing(t, ids, np.array([float(p[0]) for p in pts]), np.array([float(p[1]) for p in pts]),
                         [["good"]] * len(ids))

    assert not st.quiet(99.0)  # (the first look starts its clock)
    assert st.quiet(99.5) is False and st.quiet(100.0)  # quiet a second: worth a look
    for t in range(100, 117):  # one aircraft only, and one at the edge, for 16 s
        tick(float(t), [0], far=True)
    assert st.judge_health("deaf", 116.0, 1.25) == (True, "")
    for t in range(117, 121):  # the two others fly in
        tick(float(t), [0, 1, 2])
    # An aircraft whose last report was its own is no evidence against it.
    st.check_hearing(121.0, ["OWN"], np.array([47.4]), np.array([8.5]), [["deaf", "good"]])
    assert "OWN" not in st.health["deaf"].nearby
    healthy, why = st.judge_health("deaf", 120.0, 1.25)
    assert not healthy and why == "deaf: relayed no aircraft for 21 s while other stations heard 3 within 20 km of it"
    assert st.judge_health("good", 120.0, 1.25) == (True, "")  # it relays: never looked at
    st.judged_many("deaf", [], [], 121.0, copies=1)  # a copy of a report the merge took: it hears
    assert st.judge_health("deaf", 121.0, 1.25) == (True, "")
    # With the check off (deaf_after_s 0), never judged so.
    off = Stations(cfg)
    off.check_hearing(200.0, ["A", "B", "C"], np.full(3, 47.4), np.full(3, 8.5), [["good"]] * 3)
    assert off.deaf("deaf", 500.0) == ""
