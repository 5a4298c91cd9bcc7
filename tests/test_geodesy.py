"""Geodesy against known distances and destination points."""

from __future__ import annotations

import math

import numpy as np
import pytest

from services.common.geodesy import (
    EARTH_RADIUS_M,
    destination,
    direct_distance_m,
    from_enu,
    haversine_m,
    initial_bearing_deg,
    region_of,
    regions_of,
    regions_within,
    speed_track,
    to_enu,
    velocity_enu,
)


def test_one_degree_of_latitude_is_r_times_pi_over_180() -> None:
    assert haversine_m(0, 0, 1, 0) == pytest.approx(EARTH_RADIUS_M * math.pi / 180, rel=1e-12)


def test_quarter_of_the_equator() -> None:
    assert haversine_m(0, 0, 0, 90) == pytest.approx(EARTH_RADIUS_M * math.pi / 2, rel=1e-12)


def test_antipodes_do_not_produce_nan() -> None:
    # Haversine is ill-conditioned at antipodes: 0.2 m of 20,000 km here.
    assert haversine_m(10, 20, -10, -160) == pytest.approx(EARTH_RADIUS_M * math.pi, rel=1e-7)


def test_zurich_to_geneva() -> None:
    # Zurich HB (47.3779, 8.5403) to Geneva Cornavin (46.2102, 6.1424): ~224 km on a
    # 6378.137 km sphere (224.1 km on a 6371 km one).
    d = haversine_m(47.3779, 8.5403, 46.2102, 6.1424)
    assert d == pytest.approx(224.1e3 * 6378.137 / 6371.0, rel=2e-3)


def test_direct_distance_is_the_hypotenuse() -> None:
    assert direct_distance_m(300.0, 1000.0, 1400.0) == pytest.approx(500.0)


@pytest.mark.parametrize("bearing", [0.0, 45.0, 90.0, 135.0, 180.0, 270.0, 359.0])
def test_destination_then_distance_and_bearing_round_trip(bearing: float) -> None:
    lat, lon = destination(47.4, 8.5, bearing, 1234.5)
    assert haversine_m(47.4, 8.5, lat, lon) == pytest.approx(1234.5, rel=1e-9)
    assert initial_bearing_deg(47.4, 8.5, lat, lon) == pytest.approx(bearing % 360, abs=1e-6)


def test_destination_known_points() -> None:
    lat, lon = destination(0.0, 0.0, 90.0, EARTH_RADIUS_M * math.pi / 2)
    assert (lat, lon) == (pytest.approx(0.0, abs=1e-9), pytest.approx(90.0, abs=1e-9))
    lat, lon = destination(0.0, 179.5, 90.0, EARTH_RADIUS_M * math.radians(1.0))
    assert lon == pytest.approx(-179.5, abs=1e-9)  # wraps across the antimeridian
    lat, _ = destination(10.0, 0.0, 0.0, EARTH_RADIUS_M * math.radians(5.0))
    assert lat == pytest.approx(15.0, abs=1e-9)


def test_enu_round_trip_and_scale() -> None:
    enu = to_enu(47.41, 8.51, 650.0, 47.4, 8.5, 600.0)
    lat, lon, alt = from_enu(enu, 47.4, 8.5, 600.0)
    assert (lat, lon, alt) == (pytest.approx(47.41), pytest.approx(8.51), pytest.approx(650.0))
    assert enu[1] == pytest.approx(haversine_m(47.4, 8.5, 47.41, 8.5), rel=1e-9)
    assert np.hypot(enu[0], enu[1]) == pytest.approx(haversine_m(47.4, 8.5, 47.41, 8.51), rel=1e-4)


def test_velocity_and_track_are_inverse() -> None:
    v = velocity_enu(10.0, 90.0, 1.0)
    assert v == pytest.approx([10.0, 0.0, 1.0], abs=1e-12)
    gs, trk = speed_track(v[0], v[1])
    assert (gs, trk) == (pytest.approx(10.0), pytest.approx(90.0))
    assert speed_track(-1.0, -1.0)[1] == pytest.approx(225.0)


def test_region_names() -> None:
    assert region_of(46.5, 8.2) == "n46e008"
    assert region_of(53.4, -2.9) == "n53w003"
    assert region_of(-33.9, 151.2) == "s34e151"
    assert region_of(46.5, 8.2, 0.5) == "n46p5e008"
    assert region_of(0.0, 0.0) == "n00e000"


def test_regions_within_covers_the_circle() -> None:
    tiles = regions_within(46.99, 7.99, 5_000)
    assert {"n46e007", "n46e008", "n47e007", "n47e008"} <= tiles
    assert regions_within(46.5, 8.5, 1_000) == {"n46e008"}


def test_scalar_haversine_equals_the_vectorised_one() -> None:
    from services.common.geodesy import haversine_scalar_m

    for args in [(47.0, 8.0, 47.1, 8.2), (0, 0, 0, 90), (-33.9, 151.2, 51.5, -0.1), (10, 20, 10, 20)]:
        assert haversine_scalar_m(*args) == pytest.approx(float(haversine_m(*args)), rel=1e-12, abs=1e-9)


def test_fast_plane_helpers_agree_with_to_enu() -> None:
    from services.common.geodesy import plane_offset_m, points_to_enu, to_enu

    pts = np.array([[47.41, 8.52, 120.0], [47.39, 8.47, 80.0], [47.40, 8.50, 100.0]])
    want = to_enu(pts[:, 0], pts[:, 1], pts[:, 2], 47.40, 8.50, 100.0)
    assert np.allclose(points_to_enu(pts, (47.40, 8.50, 100.0)), want, atol=1e-6)
    assert np.allclose(plane_offset_m(47.41, 8.52, 47.40, 8.50), want[0, :2], atol=1e-6)


def test_near_any_matches_haversine_within_a_radius() -> None:
    from services.common.geodesy import near_any

    rng = np.random.default_rng(5)
    lat, lon = 47.0 + rng.uniform(0, 0.2, 300), 8.0 + rng.uniform(0, 0.3, 300)
    plat, plon = 47.0 + rng.uniform(0, 0.2, 700), 8.0 + rng.uniform(0, 0.3, 700)
    d = haversine_m(lat[:, None], lon[:, None], plat[None, :], plon[None, :])
    got = near_any(lat, lon, plat, plon, 800.0, chunk=64)
    sure = (d < 799.0).any(axis=1)
    never = (d > 801.0).all(axis=1)
    assert got[sure].all() and not got[never].any() and 0 < got.sum() < len(got)
    assert not near_any(lat, lon, [], [], 800.0).any()


@pytest.mark.parametrize("tile_deg", [1.0, 0.5, 0.1, 2.0])
def test_regions_of_names_every_point_as_region_of_does(tile_deg: float) -> None:
    rng = np.random.default_rng(7)
    lat = np.concatenate([[0.0, -0.0, 45.0, -45.0, 89.5, -89.5], rng.uniform(-89.9, 89.9, 5000)])
    lon = np.concatenate([[180.0, -180.0, 0.0, 359.9, -0.0, -200.0], rng.uniform(-200.0, 200.0, 5000)])
    one_by_one = [region_of(a, b, tile_deg) for a, b in zip(lat.tolist(), lon.tolist(), strict=True)]
    assert regions_of(lat, lon, tile_deg) == one_by_one
    assert regions_of(np.empty(0), np.empty(0), tile_deg) == []
