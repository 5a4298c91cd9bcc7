"""Strategic deconfliction's geometry on hand-computed shapes."""

from __future__ import annotations

import math

import pytest

from services.common.extents import FOREVER, corridor, overlaps_4d
from services.common.geodesy import EARTH_RADIUS_M
from services.common.schemas import Extent

M_PER_DEG = math.radians(1.0) * EARTH_RADIUS_M  # metres per degree of latitude


def square(lat: float, lon: float, side_m: float, t0=0.0, t1=100.0, lo=0.0, hi=100.0) -> Extent:
    d = side_m / M_PER_DEG
    dl = d / math.cos(math.radians(lat))
    return Extent(t0=t0, t1=t1, alt_lo=lo, alt_hi=hi,
                  polygon=((lat, lon), (lat + d, lon), (lat + d, lon + dl), (lat, lon + dl)))


def circle(lat: float, lon: float, r: float, t0=0.0, t1=100.0, lo=0.0, hi=100.0) -> Extent:
    return Extent(t0=t0, t1=t1, alt_lo=lo, alt_hi=hi, center=(lat, lon), radius_m=r)


def north(lat: float, metres: float) -> float:
    return lat + metres / M_PER_DEG


def test_circles_meet_when_centres_are_closer_than_the_radii() -> None:
    a = circle(47.0, 8.0, 100)
    assert overlaps_4d(a, circle(north(47.0, 199), 8.0, 100))
    assert not overlaps_4d(a, circle(north(47.0, 201), 8.0, 100))


def test_polygons_crossing_touching_nested_and_apart() -> None:
    a = square(47.0, 8.0, 1000)
    assert overlaps_4d(a, square(north(47.0, 500), 8.0, 1000))  # edges cross
    assert overlaps_4d(a, square(north(47.0, 250), 8.001, 100))  # nested, no edge crosses
    assert overlaps_4d(square(north(47.0, 250), 8.001, 100), a)  # and the other way round
    assert not overlaps_4d(a, square(north(47.0, 1010), 8.0, 1000))  # 10 m apart
    # Sharing an edge counts as meeting.
    assert overlaps_4d(a, square(north(47.0, 1000), 8.0, 1000))


def test_circle_against_polygon() -> None:
    a = square(47.0, 8.0, 1000)
    # Centre 50 m north of the north edge: meets with r = 60 m, not with r = 40 m.
    assert overlaps_4d(a, circle(north(47.0, 1050), 8.003, 60))
    assert not overlaps_4d(a, circle(north(47.0, 1050), 8.003, 40))
    assert overlaps_4d(circle(north(47.0, 500), 8.003, 5), a)  # inside


def test_time_and_altitude_separate_what_the_plan_does_not() -> None:
    a = circle(47.0, 8.0, 100, t0=0, t1=100, lo=0, hi=100)
    assert not overlaps_4d(a, circle(47.0, 8.0, 100, t0=101, t1=200))
    assert overlaps_4d(a, circle(47.0, 8.0, 100, t0=100, t1=200))
    assert not overlaps_4d(a, circle(47.0, 8.0, 100, lo=101, hi=200))
    assert overlaps_4d(a, circle(47.0, 8.0, 100, t0=50, t1=FOREVER, lo=99, hi=200))


def test_corridor_times_and_widths() -> None:
    # 1000 m north at 10 m/s from t=1000: 100 s on the leg, 60 s margin either side.
    route = [(47.0, 8.0, 100.0), (north(47.0, 1000), 8.0, 150.0)]
    [leg] = corridor(route, 10.0, 1000.0, half_width_m=50)
    assert (leg.t0, leg.t1) == pytest.approx((940.0, 1160.0))
    assert (leg.alt_lo, leg.alt_hi) == (80.0, 170.0)
    lat_lo, lon_lo, lat_hi, lon_hi = leg.bbox()
    assert (lat_hi - lat_lo) * M_PER_DEG == pytest.approx(1100, abs=1)
    assert (lon_hi - lon_lo) * M_PER_DEG * math.cos(math.radians(47.0)) == pytest.approx(100, abs=1)
    # A drone flying beside the corridor 120 m east never meets it; 90 m east does.
    beside = [(47.0, 8.0 + 120 / (M_PER_DEG * math.cos(math.radians(47))), 100.0),
              (north(47.0, 1000), 8.0 + 120 / (M_PER_DEG * math.cos(math.radians(47))), 100.0)]
    assert not overlaps_4d(leg, corridor(beside, 10.0, 1000.0, half_width_m=50)[0])
    near = [(p[0], 8.0 + 90 / (M_PER_DEG * math.cos(math.radians(47))), p[2]) for p in route]
    assert overlaps_4d(leg, corridor(near, 10.0, 1000.0, half_width_m=50)[0])
    # The same path an hour later is clear.
    assert not overlaps_4d(leg, corridor(route, 10.0, 4600.0)[0])


def test_one_point_route_is_a_held_circle() -> None:
    [c] = corridor([(47.0, 8.0, 100.0)], 10.0, 0.0, half_width_m=30, time_margin_s=60)
    assert c.center == (47.0, 8.0) and c.radius_m == 30 and (c.t0, c.t1) == (-60, 60)
