"""The ATOM-GRID parser and the first merge."""

from __future__ import annotations

import pytest

from services.common.geodesy import FT, KT
from services.ingest.merge import Merger, MergeSettings
from services.ingest.parse import RecordError, format_record, parse_record, split_datagram

PAPER = "1625226964, 40717A, ADB, 38.962361, 1.590027, 3150, 242, 202, EXS19TW"


def test_the_papers_example_record() -> None:
    obs = parse_record(PAPER, "st1", 1625226965.0)
    assert obs.t == 1625226964 and obs.id == "40717A" and obs.source == "adsb"
    assert (obs.lat, obs.lon) == (38.962361, 1.590027)
    assert obs.alt_m == pytest.approx(3150 * FT)
    assert obs.track_deg == 242 and obs.gs_ms == pytest.approx(202 * KT)
    assert obs.callsign == "EXS19TW" and obs.stations == ["st1"]


def test_round_trip_through_format_record() -> None:
    line = format_record(100.5, "ec01", "PAW", 47.1, 8.2, 1968.5, 90.0, 19.4, "DRONE1", -118.0)
    obs = parse_record(line, "s", 101.0)
    assert obs.id == "EC01" and obs.source == "ec"
    assert obs.alt_m == pytest.approx(600.0, abs=0.02)
    assert obs.vs_ms == pytest.approx(-118.0 * FT / 60, abs=1e-6)


@pytest.mark.parametrize("line,reason", [
    ("1, 2, 3", "field_count"),
    ("x, 40717A, ADB, 38.9, 1.5, 3150, 242, 202, EXS", "time"),
    ("nan, 40717A, ADB, 38.9, 1.5, 3150, 242, 202, EXS", "time"),
    ("-5, 40717A, ADB, 38.9, 1.5, 3150, 242, 202, EXS", "time"),
    ("1, 40/17A, ADB, 38.9, 1.5, 3150, 242, 202, EXS", "transponder"),
    ("1, 40717A, , 38.9, 1.5, 3150, 242, 202, EXS", "receiver"),
    ("1, 40717A, ADB, 91, 1.5, 3150, 242, 202, EXS", "latitude"),
    ("1, 40717A, ADB, 38.9, -180.5, 3150, 242, 202, EXS", "longitude"),
    ("1, 40717A, ADB, 38.9, 1.5, inf, 242, 202, EXS", "altitude"),
    ("1, 40717A, ADB, 38.9, 1.5, 3150, 361, 202, EXS", "heading"),
    ("1, 40717A, ADB, 38.9, 1.5, 3150, 242, -1, EXS", "speed"),
    ("1, 40717A, ADB, 38.9, 1.5, 3150, 242, 202, E\u00ffS", "callsign"),
    ("1, 40717A, ADB, 38.9, 1.5, 3150, 242, 202, EXS, fast", "vertical_rate"),
    ("1" * 600, "too_long"),
])
def test_bad_records_name_their_reason(line: str, reason: str) -> None:
    with pytest.raises(RecordError) as err:
        parse_record(line, "s", 2.0)
    assert err.value.reason == reason


def test_datagrams_split_on_newlines_and_refuse_binary() -> None:
    assert split_datagram(b"a\nb\r\n\n c \n") == ["a", "b", " c "]
    with pytest.raises(RecordError) as err:
        split_datagram(b"\xff\xfe\x00junk")
    assert err.value.reason == "encoding"


def _obs(t: float, ident: str = "A1", station: str = "s1", lat: float = 47.0, lon: float = 8.0):
    return parse_record(format_record(t, ident, "ADB", lat, lon, 1000, 90, 100, "CS"), station, t)


def test_one_observation_per_transponder_and_time_step_across_stations() -> None:
    m = Merger(MergeSettings(duplicate_window_s=0.5))
    assert m.offer(_obs(100.0, station="s1"), 100.2) == "accepted"
    assert m.offer(_obs(100.2, station="s2"), 100.3) == "duplicate"
    assert m.offer(_obs(100.0, station="s3"), 100.4) == "duplicate"
    assert m.offer(_obs(101.0, station="s2"), 101.1) == "accepted"
    batches = m.take_batches()
    assert list(batches) == ["n47e008"]
    first, second = batches["n47e008"]
    assert first.stations == ["s1", "s2", "s3"] and second.t == 101.0
    assert m.take_batches() == {}
    assert m.dropped["duplicate"] == 2


def test_out_of_order_stale_and_future_reports_are_dropped() -> None:
    m = Merger(MergeSettings(duplicate_window_s=0.5, max_age_s=30, max_future_s=5))
    assert m.offer(_obs(200.0), 200.1) == "accepted"
    assert m.offer(_obs(198.0), 200.2) == "out_of_order"
    assert m.offer(_obs(100.0, ident="B"), 200.3) == "stale"
    assert m.offer(_obs(300.0, ident="C"), 200.3) == "future"
    assert dict(m.dropped) == {"out_of_order": 1, "stale": 1, "future": 1}


def test_batches_are_per_region_and_memory_is_bounded() -> None:
    m = Merger(MergeSettings(max_age_s=10))
    m.offer(_obs(100.0, ident="A", lat=47.5, lon=8.5), 100.0)
    m.offer(_obs(100.0, ident="B", lat=46.5, lon=7.5), 100.0)
    assert set(m.take_batches()) == {"n47e008", "n46e007"}
    assert m.expire(105.0) == 0 and m.expire(111.0) == 2 and not m.last
    assert m.accepted == 2
