"""The batched intake against the one-record-at-a-time reference it replaces on the hot path.

``parse_records`` must give what ``parse_record`` gives line by line, ``Merger.offer_many``
what ``Merger.offer`` gives report by report (every verdict, and the merge's whole state
after), and ``Stations.judged_many`` what ``judged`` gives: on streams built to hit every
branch (copies, glitches, rogue and future stamps, MLAT, unknown velocity, reordering,
a station's range). The one-by-one forms are the oracle, as filterpy is for the tracker.
"""

from __future__ import annotations

import random
from collections import Counter

import pytest

from services.common.config import StationConfig
from services.common.geodesy import destination
from services.common.schemas import Observation
from services.ingest.merge import Merger, MergeSettings
from services.ingest.parse import RecordError, format_record, parse_record, parse_records
from services.ingest.stations import Stations

GOOD = "1625226964.5, 40717A, ADB, 38.962361, 1.590027, 3150, 242, 202, EXS19TW"
BAD = [
    "1, 2, 3", "x, 40717A, ADB, 38.9, 1.5, 3150, 242, 202, EXS",
    "nan, 40717A, ADB, 38.9, 1.5, 3150, 242, 202, EXS", "-5, 40717A, ADB, 38.9, 1.5, 3150, 242, 202, EXS",
    "0x10, 40717A, ADB, 38.9, 1.5, 3150, 242, 202, EXS", "1_000, 40717A, ADB, 38.9, 1.5, 3150, 242, 202, EXS",
    "1, 40/17A, ADB, 38.9, 1.5, 3150, 242, 202, EXS", "1, , ADB, 38.9, 1.5, 3150, 242, 202, EXS",
    "1, 4071\u00e97A, ADB, 38.9, 1.5, 3150, 242, 202, EXS", "1, 40717A, , 38.9, 1.5, 3150, 242, 202, EXS",
    "1, 40717A, A-B, 38.9, 1.5, 3150, 242, 202, EXS", "1, 40717A, ADB, 91, 1.5, 3150, 242, 202, EXS",
    "1, 40717A, ADB, 38.9, -180.5, 3150, 242, 202, EXS", "1, 40717A, ADB, 38.9, 1.5, inf, 242, 202, EXS",
    "1, 40717A, ADB, 38.9, 1.5, 3150, 361, 202, EXS", "1, 40717A, ADB, 38.9, 1.5, 3150, 242, -1, EXS",
    "1, 40717A, ADB, 38.9, 1.5, 3150, 242, 202, E\u00ffS", "1, 40717A, ADB, 38.9, 1.5, 3150, 242, 202, EXS, fast",
    "1, 40717A, ADB, 38.9, 1.5, 3150, 242, 202, EXS, 60000", "1" * 600,
    "1, 40717A, ADB, 38.9, 1.5, , 242, 202, EXS", "1, 40717A, ADB, 38.9, 1.5, 3150, 242, 202, ABCDEFGHIJKLMNOPQ",
    "1, " + "A" * 25 + ", ADB, 38.9, 1.5, 3150, 242, 202, EXS",
]
ODD_BUT_GOOD = [
    "1, 40717a, adb, 38.9, 1.5, 3150, 242, 202, EXS, ", "1, AB:CD-1_2.3, MLT, 38.9, 1.5, -2000, 360, 0, ",
    "1, 40717A, FLR, -90, 180, 100000, 0, 2000, my call-1, -50000", "1e9, 40717A, XYZ, 38.9, 1.5, 3150, 242, 202, E",
    " 7 , 40717A , ADB , +38.9 , 1.5 , 3150 , 242 , 202 , EXS ",
]


def _reference(lines: list[str], station: str, rx_t: float) -> tuple[list[Observation], list[str]]:
    out, reasons = [], []
    for line in lines:
        try:
            out.append(parse_record(line, station, rx_t))
        except RecordError as err:
            reasons.append(err.reason)
    return out, reasons


@pytest.mark.parametrize("seed", range(6))
def test_parse_records_gives_what_parse_record_gives_line_by_line(seed: int) -> None:
    rng = random.Random(seed)
    lines = []
    for k in range(rng.choice([3, 20, 80, 200])):
        roll = rng.random()
        if roll < 0.15:
            lines.append(rng.choice(BAD))
        elif roll < 0.25:
            lines.append(rng.choice(ODD_BUT_GOOD))
        else:
            lines.append(format_record(1000.0 + k, f"{rng.randrange(1 << 24):06X}", rng.choice(["ADB", "MLT", "PAW"]),
                                       rng.uniform(-89, 89), rng.uniform(-179, 179), rng.uniform(-1000, 45000),
                                       rng.uniform(0, 359.9), rng.uniform(0, 600), rng.choice(["", "CS1", "A B"]),
                                       rng.choice([None, rng.uniform(-6000, 6000)])))
    got, index, reasons = parse_records(lines, "st", 2000.0)
    want, want_reasons = _reference(lines, "st", 2000.0)
    assert got == want
    assert index == sorted(index) and len(index) == len(got)
    assert [parse_record(lines[i], "st", 2000.0) for i in index] == got
    assert Counter(reasons) == Counter(want_reasons)


def test_a_batch_numpy_cannot_read_still_gives_each_line_its_verdict() -> None:
    lines = [GOOD] * 10 + ["1, 40717A, ADB, 38.9, 1.5, 3150, 242, 202x, EXS"] + [GOOD.replace("40717A", "ABC")] * 5
    got, index, reasons = parse_records(lines, "st", 1.0)
    assert reasons == ["speed"] and index == [*range(10), *range(11, 16)]
    assert got == _reference(lines, "st", 1.0)[0]


# -- the merge -----------------------------------------------------------------------------
STATIONS = ["s1", "s2", "s3", "rogue"]


def _stream(seed: int, aircraft: int = 30, seconds: int = 25) -> list[tuple[float, str, list]]:
    """Datagrams ``(arrival, station, [(Observation, raw)])`` of a messy grid: each station
    hears most aircraft each second; copies of one broadcast say the same; the rogue station
    lies now and then (kilometres off, seconds ahead); glitches in altitude and position;
    MLAT and EC sources; unknown velocity; late and reordered datagrams; new aircraft."""
    rng = random.Random(seed)
    fleet = [(rng.uniform(46.5, 47.5), rng.uniform(7.5, 8.5), rng.uniform(0, 359), rng.uniform(20, 250),
              rng.uniform(300, 11000)) for _ in range(aircraft)]
    grams = []
    for sec in range(seconds):
        for st in STATIONS:
            records = []
            for i, (lat, lon, trk, gs, alt) in enumerate(fleet):
                if rng.random() < 0.2 or (i >= aircraft // 2 and sec < 5):
                    continue  # not heard, or not yet born
                t = 1000.0 + sec + rng.choice([0.0, 0.0, 0.0, 0.1, 0.6])
                plat, plon = destination(lat, lon, trk, gs * (t - 1000.0))
                plat, plon, palt = float(plat), float(plon), alt
                source = ("mlat" if i % 13 == 0 or (i % 7 == 0 and st == "s2") else "ec" if i % 11 == 0
                          else "adsb")
                known = i % 5 != 0
                roll = rng.random()
                if st == "rogue" and roll < 0.3:
                    plat, plon = plat + rng.choice([0.02, 0.05]), plon
                    t += rng.choice([0.0, 2.0, 3.0])
                elif roll < 0.03:
                    palt += rng.choice([5000.0, -3000.0])
                elif roll < 0.05:
                    plat += 0.03
                o = Observation(t=t, id=f"AC{i:03d}", source=source, lat=plat, lon=plon, alt_m=palt,
                                gs_ms=gs if known else 0.0, track_deg=trk, velocity_known=known,
                                stations=[st], rx_t=1000.0 + sec + 0.3)
                raw = f"{plat:.7f},{plon:.7f},{palt:.1f},{trk:.1f},{gs:.1f},{source}"
                records.append((o, raw))
            rng.shuffle(records)
            for start in range(0, len(records), rng.choice([5, 12, 40])):
                arrival = 1000.0 + sec + 0.3 + rng.choice([0.0, 0.0, 0.0, 0.7, 4.0])
                grams.append((arrival, st, records[start:start + rng.choice([5, 12, 40])]))
    grams.sort(key=lambda g: g[0] + rng.random() * 0.5)
    return grams


def _copy(o: Observation) -> Observation:
    return Observation(**{f: getattr(o, f) for f in o.__struct_fields__} | {"stations": list(o.stations)})


def _state(m: Merger) -> dict:
    def entry(e) -> tuple:
        return (e.obs, e.confirmed, e.refused, sorted(e.heard.items()), e.contested, e.raw)
    # The copy check's index names exactly each current entry's accepted text.
    assert {raw: e.obs.id for raw, e in m.copies.items()} == {e.raw: k for k, e in m.last.items() if e.raw}
    assert all(m.last[e.obs.id] is e for e in m.copies.values())
    return {"last": {k: entry(e) for k, e in m.last.items()},
            "pending": {r: sorted(v, key=lambda o: (o.id, o.t)) for r, v in m.pending.items()},
            "dropped": dict(m.dropped), "accepted": m.accepted, "overturned": Counter(m.overturned)}


@pytest.mark.parametrize("seed", range(8))
@pytest.mark.parametrize("ranged", [False, True])
def test_offer_many_gives_every_verdict_and_state_offer_gives(seed: int, ranged: bool) -> None:
    settings = MergeSettings(max_future_s=2.5, max_age_s=3.5)
    one, many = Merger(settings), Merger(settings)
    at, reach = ((47.0, 8.0), 60_000.0) if ranged else (None, 0.0)
    verdicts = Counter()
    for arrival, st, records in _stream(seed):
        a = [one.offer(_copy(o), arrival, at, reach, st != "s3" or arrival > 1010, raw) for o, raw in records]
        b = many.offer_many([_copy(o) for o, _ in records], arrival, at, reach, st != "s3" or arrival > 1010,
                            [raw for _, raw in records])
        assert a == b, (arrival, st)
        verdicts.update(a)
        assert _state(one) == _state(many)
    # The streams reach the branches the columns must agree on (else this proves little).
    for reason in ("accepted", "duplicate", "out_of_order", "implausible_speed", "outvoted", "stale",
                   "future", "lower_priority", "probation"):
        assert verdicts[reason] > 0, (reason, verdicts)
    if ranged:
        assert verdicts["out_of_range"] > 0


def test_the_columns_take_the_common_case_and_leave_the_rest() -> None:
    """Not a matter of verdicts, but of cost: a steady stream of known aircraft is accepted by
    the columns, not one by one (else the batch path would be the slow path in disguise)."""
    m = Merger(MergeSettings())
    calls = Counter()
    scalar = m.offer

    def counted(*args, **kwargs):
        calls["offer"] += 1
        return scalar(*args, **kwargs)

    m.offer = counted
    for sec in range(5):
        batch = [Observation(t=100.0 + sec, id=f"A{i}", source="adsb", lat=47.0 + i * 0.01,
                             lon=8.0 + sec * 0.001, alt_m=3000.0, gs_ms=75.0, track_deg=90.0, stations=["s1"],
                             rx_t=100.0 + sec) for i in range(50)]
        assert m.offer_many(batch, 100.2 + sec) == ["accepted"] * 50
    assert calls["offer"] == 50  # the first report of each aircraft only (it starts the aircraft)


# -- station health ------------------------------------------------------------------------
def _health(st: Stations, station: str) -> dict:
    h = st.health[station]
    return {f: getattr(h, f) for f in ("accepted", "implausible", "delay_s", "delay_floor", "floor_t",
                                       "quarantined_until", "probation_until", "quarantines", "streak",
                                       "recent_bad")} | {"recent": list(h.recent)}


@pytest.mark.parametrize("seed", range(5))
def test_judged_many_keeps_the_health_judged_keeps(seed: int) -> None:
    rng = random.Random(seed)
    configs = [StationConfig(id="a", source="10.0.0.1", insecure=True)]
    one, many = Stations(configs, quarantine_s=5.0), Stations(configs, quarantine_s=5.0)
    for step in range(300):
        now = float(step)
        outcomes = [rng.choice(["accepted"] * 6 + ["duplicate", "out_of_order", "implausible_speed", "future",
                                                   "outvoted", "lower_priority"]) for _ in range(rng.randrange(0, 40))]
        delays = [rng.uniform(0.1, 1.5) for _ in outcomes]
        copies = rng.randrange(0, 30)
        for _ in range(copies):
            one.judged("a", "duplicate", 0.0, now)
        for outcome, delay in zip(outcomes, delays, strict=True):
            one.judged("a", outcome, delay, now)
        many.judged_many("a", outcomes, delays, now, copies)
        assert _health(one, "a") == _health(many, "a")
    assert one.health["a"].quarantines > 0


def test_a_busy_station_keeps_its_least_delay_as_its_floor() -> None:
    """60,000 reports a second, their delays spread over 0-0.9 s (a station sending its second's
    picture as it goes): the floor stays near the least delay, so the least delayed reports are
    not refused as stamped ahead. Counting the floor's rise per report, it reached the mean
    delay within a second and the station's own reports were refused and it was quarantined."""
    st = Stations([StationConfig(id="a", source="10.0.0.1", insecure=True)])
    rng = random.Random(1)
    for sec in range(10):
        delays = [rng.uniform(0.0, 0.9) for _ in range(60_000)]
        st.judged_many("a", ["accepted"] * len(delays), delays, 100.0 + sec)
    assert st.health["a"].delay_floor < 0.05
    assert not st.stamped_ahead("a", 0.0)
    assert st.stamped_ahead("a", -0.6)  # yet a stamp ahead of the habit is still caught


def test_take_copies_knows_only_the_current_accepted_text_of_each_aircraft() -> None:
    m = Merger(MergeSettings(max_age_s=30.0))

    def line(t: float, lon: float, ident: str = "4B1805") -> str:
        return format_record(t, ident, "ADB", 47.0, lon, 30000, 90, 400, "SWR1")

    def merge(lines: list[str], station: str, now: float) -> tuple[list[str], int]:
        fresh, raws, copies = m.take_copies(lines, station)
        obs, index, _ = parse_records(fresh, station, now)
        m.offer_many(obs, now, raws=[raws[i] for i in index])
        return fresh, copies

    first = line(100.0, 8.0)
    assert merge([first], "s1", 100.1) == ([first], 0)
    assert merge([first], "s2", 100.2) == ([], 1)  # a copy: a look-up, and s2 has its say
    assert sorted(m.last["4B1805"].heard) == ["s1", "s2"] and m.last["4B1805"].obs.stations == ["s1", "s2"]
    other = line(100.0, 8.0001)  # the same step, saying something else: judged in full
    assert merge([other], "s3", 100.3) == ([other], 0)
    later = line(101.0, 8.0026)
    assert merge([later], "s1", 101.1) == ([later], 0)
    assert merge([first], "s4", 101.2)[1] == 0  # the older text is no longer the accepted one
    assert merge([later.replace("4B1805", "4b1805")], "s2", 101.2)[1] == 0  # written otherwise
    assert merge([later], "s3", 101.3) == ([], 1)
    assert m.expire(200.0) == 1 and not m.copies
    assert merge([later], "s3", 200.0)[1] == 0


def test_one_late_report_after_a_silence_does_not_lift_the_floor() -> None:
    """A station silent for an hour comes back with a backlog report 3 s late: counting the whole
    hour as rise, the floor went to 3 s, every live report after it was "stamped ahead", refused,
    and none could lower the floor again. A report moves the floor by at most a second's rise."""
    st = Stations([StationConfig(id="a", source="10.0.0.1", insecure=True)])
    for k in range(30):
        st.judged("a", "accepted", 0.2, 100.0 + k)
    st.judged("a", "accepted", 3.0, 3700.0)  # back after an hour, the first report a backlog
    assert st.health["a"].delay_floor < 0.21
    assert not st.stamped_ahead("a", 0.2)
