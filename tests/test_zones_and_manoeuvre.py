"""Zones, P_c and every branch of the Alg. 5 manoeuvre."""

from __future__ import annotations

import numpy as np
import pytest

from services.common.geodesy import KT, haversine_m, initial_bearing_deg
from services.deconflict.manoeuvre import (
    Capability,
    Kinematics,
    diverted_heading,
    manoeuvre,
    vertical_change,
)
from services.deconflict.zones import ICRZ, NONE, PCRZ, ZoneSettings, classify, travel_distances

S = ZoneSettings(t_imminent_s=2.5, t_probable_s=5.0, emergency_distance_m=15.0)


def test_travel_distances_follow_the_formulas() -> None:
    ictd, pctd = travel_distances(138 * KT, S)
    assert ictd == pytest.approx(177.47, abs=0.05)  # the paper: 178.77 m at 138 kt, 2.5 s
    assert pctd == pytest.approx(2 * ictd)


def test_emergency_floor_and_hovering_rule() -> None:
    ictd, pctd = travel_distances([0.0, 0.3, 4.0, 10.0], S)
    # Hovering (0 and 0.3 m/s): times halved, floor holds the zone open.
    assert ictd[:2] == pytest.approx([15.0, 15.0])
    assert pctd[:2] == pytest.approx([30.0, 30.0])
    assert ictd[2] == pytest.approx(15.0)  # 4 m/s * 2.5 s = 10 m < floor
    assert ictd[3] == pytest.approx(25.0) and pctd[3] == pytest.approx(50.0)


def test_classify_bands_and_p_c() -> None:
    isum, psum = 100.0, 200.0
    d = np.array([0.0, 50.0, 100.0, 100.01, 150.0, 200.0, 200.01, 1e6])
    risk, p = classify(d, isum, psum)
    assert list(risk) == [ICRZ, ICRZ, ICRZ, PCRZ, PCRZ, PCRZ, NONE, NONE]
    assert p[0] == pytest.approx(1.0)
    assert p[1] == pytest.approx(0.75)
    assert p[2] == pytest.approx(0.5)
    assert 0.0 < p[3] < 0.5
    assert p[4] == pytest.approx(0.25)
    assert p[5] == pytest.approx(0.0)
    assert p[6] == 0.0 and p[7] == 0.0
    # The closer, the higher.
    assert np.all(np.diff(p[:6]) <= 0)


CAP = Capability(diversion_deg=30.0, climb_ms=3.0, descent_ms=2.0, max_speed_ms=15.0)


def test_heading_diverts_left_when_other_heading_is_smaller() -> None:
    assert diverted_heading(90.0, 45.0, 30.0) == pytest.approx(60.0)


def test_heading_diverts_right_when_other_heading_is_not_smaller() -> None:
    assert diverted_heading(90.0, 270.0, 30.0) == pytest.approx(120.0)
    assert diverted_heading(90.0, 90.0, 30.0) == pytest.approx(120.0)  # diff == 0


def test_heading_wraps() -> None:
    assert diverted_heading(10.0, 5.0, 30.0) == pytest.approx(340.0)
    assert diverted_heading(350.0, 355.0, 30.0) == pytest.approx(20.0)


def test_vertical_change_bounded_by_rates_and_move() -> None:
    up, down = vertical_change(10.0, CAP, window_s=2.5)
    assert (up, down) == (pytest.approx(7.5), pytest.approx(5.0))
    up, down = vertical_change(3.0, CAP, window_s=2.5)
    assert (up, down) == (pytest.approx(3.0), pytest.approx(3.0))


def _pair(me_alt: float, other_alt: float, other_heading: float = 270.0):
    me = Kinematics(47.4, 8.5, me_alt, 90.0, 10.0)
    other = Kinematics(47.4, 8.5006, other_alt, other_heading, 20.0)
    return me, other


def test_climbs_when_at_or_above_the_other() -> None:
    me, other = _pair(600.0, 600.0)
    t = manoeuvre(me, other, 25.0, 50.0, 45.0, CAP, 2.5)
    assert t.move_m == pytest.approx(30.0)
    assert t.alt_m == pytest.approx(600.0 + t.up_m) and t.up_m > 0
    assert t.heading_deg == pytest.approx(120.0)
    assert haversine_m(me.lat, me.lon, t.lat, t.lon) == pytest.approx(30.0, rel=1e-6)
    assert initial_bearing_deg(me.lat, me.lon, t.lat, t.lon) == pytest.approx(120.0, abs=1e-3)
    assert t.speed_ms == CAP.max_speed_ms


def test_descends_when_below_the_other() -> None:
    me, other = _pair(590.0, 600.0, other_heading=45.0)
    t = manoeuvre(me, other, 25.0, 50.0, 45.0, CAP, 2.5)
    assert t.alt_m == pytest.approx(590.0 - t.down_m) and t.down_m > 0
    assert t.heading_deg == pytest.approx(60.0)


def test_move_has_a_floor_and_is_never_negative() -> None:
    me, other = _pair(600.0, 600.0)
    assert manoeuvre(me, other, 25.0, 50.0, 74.0, CAP, 2.5, min_move_m=15.0).move_m == pytest.approx(15.0)
    assert manoeuvre(me, other, 25.0, 50.0, 200.0, CAP, 2.5).move_m == 0.0
