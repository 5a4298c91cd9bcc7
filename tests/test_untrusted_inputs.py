"""Inputs as untrusted: telemetry sanity, authenticated station datagrams, the tracker's gate."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.common.config import TrackerConfig
from services.common.schemas import Observation, Telemetry, decode, encode
from services.drone_link.position import INT32_MAX, PositionCheck
from services.ingest.datagram_auth import AuthError, Verifier, seal
from services.tracker.twins import TwinTable

LAT, LON = 474000000, 85000000


# -- telemetry -------------------------------------------------------------------------
def test_sentinels_zero_zero_and_out_of_range_positions_are_refused() -> None:
    pc = PositionCheck()
    assert not pc.check(1.0, INT32_MAX, LON, 600_000, 0, 0, 0) and "INT32_MAX" in pc.problem
    assert not pc.check(1.0, 0, 0, 0, 0, 0, 0) and "no position fix" in pc.problem
    assert not pc.check(1.0, 2_000_000_000, LON, 600_000, 0, 0, 0) and "out of range" in pc.problem
    assert not pc.check(1.0, LAT, LON, 600_000, 50_000, 0, 0) and "velocity" in pc.problem
    assert pc.check(1.0, LAT, LON, 600_000, 1000, 0, 0) and pc.problem == ""


def test_no_3d_fix_or_an_ekf_without_absolute_position_is_refused() -> None:
    pc = PositionCheck()
    pc.fix_type = 2
    assert not pc.check(1.0, LAT, LON, 600_000, 0, 0, 0) and "fix type 2" in pc.problem
    pc.fix_type, pc.ekf_flags = 3, 0
    assert not pc.check(1.0, LAT, LON, 600_000, 0, 0, 0) and "EKF" in pc.problem
    pc.ekf_flags = 16 | 8
    assert pc.check(1.0, LAT, LON, 600_000, 0, 0, 0)


def test_one_jump_is_refused_but_a_real_move_is_taken_after_a_few_agreeing_positions() -> None:
    pc = PositionCheck(max_speed_ms=120.0)
    assert pc.check(1.0, LAT, LON, 600_000, 0, 0, 0)
    far = LAT + 1_000_000  # 11 km north, 0.2 s later
    assert not pc.check(1.2, far, LON, 600_000, 0, 0, 0) and "implausible" in pc.problem
    assert pc.check(1.4, LAT + 100, LON, 600_000, 0, 0, 0)       # the glitch is over
    assert not pc.check(1.6, far, LON, 600_000, 0, 0, 0)
    assert not pc.check(1.8, far + 10, LON, 600_000, 0, 0, 0)
    assert pc.check(2.0, far + 20, LON, 600_000, 0, 0, 0)        # third agreeing: it moved


def test_telemetry_out_of_range_is_refused_on_decoding() -> None:
    good = Telemetry(t=1.0, drone="d1", lat=47.4, lon=8.5, alt_m=600, ve=1, vn=1, vu=0)
    assert decode(encode(good), Telemetry) == good
    bad = encode(good).replace(b'"lat":47.4', b'"lat":214.7')
    with pytest.raises(Exception, match="lat"):
        decode(bad, Telemetry)


# -- station datagrams -----------------------------------------------------------------
KEYS = {"s1": b"k" * 32}


def test_a_sealed_datagram_opens_once_and_forgeries_fail() -> None:
    v = Verifier()
    d = seal("s1", KEYS["s1"], b"rec1\nrec2\n", 100.0)
    assert v.open(d, KEYS.get, 100.1).body == b"rec1\nrec2\n"
    for data, reason, now in [
        (d, "replayed", 100.2),
        (d.replace(b"rec1", b"recX"), "bad_tag", 100.2),
        (seal("s1", b"x" * 32, b"r", 100.0), "bad_tag", 100.2),
        (seal("s9", b"x" * 32, b"r", 100.0), "unknown_station", 100.2),
        (seal("s1", KEYS["s1"], b"r", 50.0), "stale_datagram", 100.2),
        (seal("s1", KEYS["s1"], b"r", 110.0), "stale_datagram", 100.2),
        (b"rec1\n", "unauthenticated", 100.2),
        (b"#DACM1 s1 xx\nrec", "bad_header", 100.2),
    ]:
        with pytest.raises(AuthError) as err:
            v.open(data, KEYS.get, now)
        assert err.value.reason == reason


# -- the tracker's gate ------------------------------------------------------------------
def obs(t: float, lat: float, lon: float = 8.5, alt: float = 3000.0, ident: str = "AB1") -> Observation:
    return Observation(t=t, id=ident, source="adsb", lat=lat, lon=lon, alt_m=alt, gs_ms=100.0,
                       track_deg=0.0, stations=["s"], rx_t=t)


def step_lat(t: float) -> float:
    return 47.0 + 100.0 * t / 111_195.0  # 100 m/s north


def test_one_outlier_cannot_move_a_twin_and_is_counted() -> None:
    table = TwinTable(TrackerConfig())
    for k in range(10):
        table.observe(obs(float(k), step_lat(k)))
    before = table.twin("AB1", 9.0)
    assert not table.observe(obs(10.0, step_lat(10) + 0.04))       # 4.4 km off
    assert not table.observe(obs(11.0, step_lat(11), alt=3000 + 11_000))  # a 38,000 ft glitch
    assert table.gated == 2
    assert table.observe(obs(12.0, step_lat(12)))
    tw = table.twin("AB1", 12.0)
    assert abs(tw.lat - step_lat(12)) * 111_195 < 30 and abs(tw.alt_m - 3000) < 30
    assert math.isfinite(before.lat)


def test_a_twin_that_really_moved_starts_again_after_refused_time_steps() -> None:
    table = TwinTable(TrackerConfig())
    for k in range(5):
        table.observe(obs(float(k), step_lat(k)))
    moved = [obs(5.0 + k * 0.6, step_lat(5 + k * 0.6) + 0.05) for k in range(3)]
    assert [table.observe(o) for o in moved] == [False, False, True]
    assert table.restarted == 1
    assert abs(table.twin("AB1", 6.2).lat - moved[-1].lat) * 111_195 < 50


def test_the_first_report_of_a_new_aircraft_does_not_own_its_twin() -> None:
    table = TwinTable(TrackerConfig())
    table.observe(obs(0.0, step_lat(0) + 0.03))                   # a faulty station heard it first
    for k in range(1, 5):
        table.observe(obs(float(k), step_lat(k)))
    assert abs(table.twin("AB1", 4.0).lat - step_lat(4)) * 111_195 < 30


def test_gating_keeps_batches_vectorised() -> None:
    table = TwinTable(TrackerConfig())
    lats = np.linspace(46.0, 47.0, 50)
    table.observe_batch([obs(0.0, float(la), ident=f"A{i}") for i, la in enumerate(lats)])
    fused = table.observe_batch([obs(1.0, float(la) + (0.05 if i % 10 == 0 else 100 / 111_195),
                                     ident=f"A{i}") for i, la in enumerate(lats)])
    # The five far ones were tentative (one report each): they start again from the new report.
    assert fused == 50 and table.gated == 0 and table.restarted == 5
