"""The station feed formats: SBS-1 BaseStation, readsb aircraft.json and ATOM-GRID,
their correct parsing, and a fuzz of 100,000 malformed or random lines in each."""

from __future__ import annotations

import json
import random
from collections import Counter

import pytest

from services.common.geodesy import FT, KT
from services.ingest.aircraft_json import parse_document
from services.ingest.parse import RecordError, format_record, parse_record
from services.ingest.sbs import SbsDecoder

FUZZ_LINES = 100_000


def test_sbs_velocity_then_position_makes_one_observation() -> None:
    dec = SbsDecoder("st")
    assert dec.feed("MSG,1,1,1,4CA2D6,1,2024/05/01,12:00:00.000,2024/05/01,12:00:00.000,RYR12AB,,,,,,,,,,,", 1.0) is None
    assert dec.feed("MSG,4,1,1,4CA2D6,1,2024/05/01,12:00:00.500,2024/05/01,12:00:00.500,,,420,275,,,-640,,,,,0", 1.0) is None
    obs = dec.feed("MSG,3,1,1,4CA2D6,1,2024/05/01,12:00:01.000,2024/05/01,12:00:01.000,,36000,,,47.123,8.456,,,0,0,0,0", 2.0)
    assert obs is not None and obs.id == "4CA2D6" and obs.callsign == "RYR12AB"
    assert obs.t == pytest.approx(1714564801.0)
    assert obs.alt_m == pytest.approx(36000 * FT) and obs.gs_ms == pytest.approx(420 * KT)
    assert obs.track_deg == 275 and obs.vs_ms < 0 and (obs.lat, obs.lon) == (47.123, 8.456)


def test_sbs_unknowns_stay_unknown() -> None:
    """A position before any velocity is a position only (it was fused as ground speed 0: speed
    error p50 83 m/s); an empty altitude is the last one heard, or no report (it was 0 ft)."""
    from services.ingest.parse import RecordError

    dec = SbsDecoder("st")
    with pytest.raises(RecordError, match="no altitude heard yet"):
        dec.feed("MSG,3,1,1,4CA2D6,1,2024/05/01,12:00:00.000,2024/05/01,12:00:00.000,,,,,47.1,8.4,,,0,0,0,0", 1.0)
    obs = dec.feed("MSG,3,1,1,4CA2D6,1,2024/05/01,12:00:01.000,2024/05/01,12:00:01.000,,36000,,,47.1,8.4,,,0,0,0,0", 2.0)
    assert obs is not None and not obs.velocity_known and obs.alt_m == pytest.approx(36000 * FT)
    dec.feed("MSG,4,1,1,4CA2D6,1,2024/05/01,12:00:01.500,2024/05/01,12:00:01.500,,,420,275,,,-640,,,,,0", 2.0)
    obs = dec.feed("MSG,3,1,1,4CA2D6,1,2024/05/01,12:00:02.000,2024/05/01,12:00:02.000,,,,,47.1,8.39,,,0,0,0,0", 3.0)
    assert obs.velocity_known and obs.gs_ms == pytest.approx(420 * KT)
    assert obs.alt_m == pytest.approx(36000 * FT)  # the last altitude, not 0 ft


def test_a_position_only_report_is_fused_as_position_only() -> None:
    from services.common.config import TrackerConfig
    from services.common.schemas import Observation
    from services.tracker.twins import TwinTable

    table = TwinTable(TrackerConfig())
    o = Observation(t=1.0, id="A", source="adsb", lat=47.0, lon=8.0, alt_m=10_000.0, gs_ms=0.0,
                    track_deg=0.0, velocity_known=False)
    assert not table.measurements([o]).has_vel[0]


def test_aircraft_json_document() -> None:
    doc = {"now": 1714564801.5, "aircraft": [
        {"hex": "4ca2d6", "flight": "RYR12AB ", "lat": 47.1, "lon": 8.4, "alt_baro": 36000,
         "gs": 420.0, "track": 275.0, "baro_rate": -640, "seen_pos": 0.5, "nac_p": 9,
         "type": "adsb_icao"},
        {"hex": "3c6444", "lat": 47.2, "lon": 8.5, "alt_baro": "ground", "gs": 12, "track": 90,
         "seen_pos": 1.0, "type": "mlat"},
        {"hex": "440000", "alt_baro": 1000},  # no position
        {"hex": "440001", "lat": 147.0, "lon": 8.0},
    ]}
    obs, skipped = parse_document(json.dumps(doc).encode(), "st", 1714564802.0)
    assert [o.id for o in obs] == ["4CA2D6", "3C6444"]
    assert obs[0].t == pytest.approx(1714564801.0) and obs[0].accuracy_m == 30.0
    assert obs[0].callsign == "RYR12AB" and obs[0].source == "adsb"
    assert obs[1].source == "mlat" and obs[1].alt_m == 0.0
    assert skipped == ["latitude", "latitude"]
    with pytest.raises(RecordError):
        parse_document(b"{not json", "st", 1.0)


def junk_line(rng: random.Random, good: str) -> str:
    """A truncated, mangled, random, huge, binary-ish or odd-unicode line."""
    kind = rng.randrange(9)
    if kind == 0:
        return good[: rng.randrange(len(good))]
    if kind == 1:
        fields = good.split(",")
        fields[rng.randrange(len(fields))] = rng.choice(
            ["nan", "inf", "-inf", "1e999", "", "x", "-1", "999999", "\u2603", "0x1F", " "])
        return ",".join(fields)
    if kind == 2:
        return "".join(chr(rng.randrange(0, 0x2FFF)) for _ in range(rng.randrange(1, 80)))
    if kind == 3:
        return good * rng.randrange(5, 40)
    if kind == 4:
        return ",".join(str(rng.uniform(-1e6, 1e6)) for _ in range(rng.randrange(1, 30)))
    if kind == 5:
        return good.replace(",", rng.choice([";", ",,", "\t", ""]))
    if kind == 6:
        return bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 60))).decode("latin-1")
    if kind == 7:
        fields = good.split(",")
        rng.shuffle(fields)
        return ",".join(fields)
    return "\u202e" + good + "\ufeff"


def fuzz(good: str, handle) -> Counter:
    rng = random.Random(42)
    reasons: Counter = Counter()
    for _ in range(FUZZ_LINES):
        line = junk_line(rng, good)
        try:
            handle(line)
            reasons["accepted"] += 1
        except RecordError as err:
            reasons[err.reason] += 1
    return reasons


def test_fuzz_atom_grid() -> None:
    good = format_record(1714564801.0, "4CA2D6", "ADB", 47.1, 8.4, 36000, 275, 420, "RYR12AB")
    reasons = fuzz(good, lambda line: parse_record(line, "st", 1714564802.0))
    assert sum(reasons.values()) == FUZZ_LINES and len(reasons) > 8
    assert reasons["accepted"] < FUZZ_LINES * 0.2


def test_fuzz_sbs() -> None:
    dec = SbsDecoder("st")
    good = "MSG,3,1,1,4CA2D6,1,2024/05/01,12:00:01.000,2024/05/01,12:00:01.000,RYR12AB,36000,,,47.123,8.456,,,0,0,0,0"
    reasons = fuzz(good, lambda line: dec.feed(line, 1714564802.0))
    assert sum(reasons.values()) == FUZZ_LINES and len(reasons) > 5
    assert len(dec.aircraft) <= 100_000


def test_fuzz_aircraft_json() -> None:
    good = json.dumps({"now": 1714564801.5, "aircraft": [
        {"hex": "4ca2d6", "lat": 47.1, "lon": 8.4, "alt_baro": 36000, "gs": 420.0, "track": 275.0,
         "seen_pos": 0.5, "nac_p": 9, "type": "adsb_icao"}]})
    skipped_reasons: Counter = Counter()

    def handle(line: str) -> None:
        obs, skipped = parse_document(line.encode("utf-8", "surrogatepass"), "st", 1714564802.0)
        skipped_reasons.update(skipped)
        if not obs:
            raise RecordError(skipped[0] if skipped else "empty")

    reasons = fuzz(good, handle)
    assert sum(reasons.values()) == FUZZ_LINES and "json" in reasons
