"""Geodesy on a sphere of radius 6378.137 km (the paper's), vectorised with numpy.

Every function accepts floats or numpy arrays (broadcasting), degrees for
angles and metres for lengths.
"""

from __future__ import annotations

import functools
import math

import numpy as np
from numpy.typing import ArrayLike

EARTH_RADIUS_M = 6_378_137.0
DAIDALUS_EARTH_RADIUS_M = 1852.0 * 60.0 * 180.0 / math.pi
"""The sphere NASA DAIDALUS reads latitude and longitude on (larcfm ``GreatCircle``'s
``spherical_earth_radius``: one nautical mile per minute of arc, 6,366,707.02 m). A file for it
written on :data:`EARTH_RADIUS_M` has every distance 0.18% short."""
FT = 0.3048
KT = 1852.0 / 3600.0
FPM = FT / 60.0


def haversine_m(lat1: ArrayLike, lon1: ArrayLike, lat2: ArrayLike, lon2: ArrayLike) -> np.ndarray:
    """Great-circle ground distance (the paper's formula with its square root mended)."""
    p1, p2 = np.radians(lat1), np.radians(lat2)
    dlat = p2 - p1
    dlon = np.radians(np.asarray(lon2) - np.asarray(lon1))
    a = np.sin(dlat / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dlon / 2) ** 2
    return 2 * EARTH_RADIUS_M * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0)))


def haversine_scalar_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """:func:`haversine_m` for plain floats, with ``math`` (10x faster per call than numpy)."""
    p1, p2 = math.radians(lat1), math.radians(lat2)
    a = (math.sin((p2 - p1) / 2) ** 2
         + math.cos(p1) * math.cos(p2) * math.sin(math.radians(lon2 - lon1) / 2) ** 2)
    return 2 * EARTH_RADIUS_M * math.asin(math.sqrt(min(max(a, 0.0), 1.0)))


def direct_distance_m(ground_m: ArrayLike, alt1_m: ArrayLike, alt2_m: ArrayLike) -> np.ndarray:
    """Slant distance from ground distance and the two altitudes."""
    return np.hypot(ground_m, np.asarray(alt1_m) - np.asarray(alt2_m))


def destination(lat: ArrayLike, lon: ArrayLike, bearing_deg: ArrayLike, distance_m: ArrayLike
                ) -> tuple[np.ndarray, np.ndarray]:
    """Great-circle forward formula: the point ``distance_m`` from (lat, lon) on ``bearing``."""
    p1, l1 = np.radians(lat), np.radians(lon)
    theta = np.radians(bearing_deg)
    delta = np.asarray(distance_m, dtype=float) / EARTH_RADIUS_M
    p2 = np.arcsin(np.sin(p1) * np.cos(delta) + np.cos(p1) * np.sin(delta) * np.cos(theta))
    l2 = l1 + np.arctan2(np.sin(theta) * np.sin(delta) * np.cos(p1),
                         np.cos(delta) - np.sin(p1) * np.sin(p2))
    lon2 = (np.degrees(l2) + 540.0) % 360.0 - 180.0
    return np.degrees(p2), lon2


def initial_bearing_deg(lat1: ArrayLike, lon1: ArrayLike, lat2: ArrayLike, lon2: ArrayLike
                        ) -> np.ndarray:
    """Bearing from point 1 towards point 2, 0..360 degrees clockwise from north."""
    p1, p2 = np.radians(lat1), np.radians(lat2)
    dlon = np.radians(np.asarray(lon2) - np.asarray(lon1))
    y = np.sin(dlon) * np.cos(p2)
    x = np.cos(p1) * np.sin(p2) - np.sin(p1) * np.cos(p2) * np.cos(dlon)
    return np.degrees(np.arctan2(y, x)) % 360.0


def wrap_deg(angle: ArrayLike) -> np.ndarray:
    """An angle in 0..360."""
    return np.mod(angle, 360.0)


def heading_offset_deg(heading: ArrayLike, reference: ArrayLike) -> np.ndarray:
    """``heading`` minus ``reference`` in -180..180 degrees (positive: to the right of it)."""
    return (np.asarray(heading, dtype=float) - reference + 180.0) % 360.0 - 180.0


def to_enu(lat: ArrayLike, lon: ArrayLike, alt: ArrayLike,
           lat0: ArrayLike, lon0: ArrayLike, alt0: ArrayLike = 0.0) -> np.ndarray:
    """Local east-north-up metres around (lat0, lon0, alt0), ``[..., 3]``.

    A tangent-plane approximation: exact enough inside a map of interest
    (tens of km), and invertible by :func:`from_enu`. The origin may be an
    array too (one origin per point).
    """
    e = np.radians(np.asarray(lon) - lon0) * EARTH_RADIUS_M * np.cos(np.radians(lat0))
    n = np.radians(np.asarray(lat) - lat0) * EARTH_RADIUS_M
    u = np.asarray(alt, dtype=float) - alt0
    return np.stack(np.broadcast_arrays(e, n, u), axis=-1)


def _cos_deg(angle):
    """cos of degrees with ``math`` for a float (10x cheaper per call), numpy for an array."""
    return np.cos(np.radians(angle)) if isinstance(angle, np.ndarray) else math.cos(math.radians(angle))


def plane_offset_m(lat, lon, lat0, lon0):
    """:func:`to_enu`'s east and north without its stacking: plain floats (10x faster per call:
    per-drone hot paths) or arrays of one shape (the merge's columns)."""
    k = math.pi / 180.0 * EARTH_RADIUS_M
    return (lon - lon0) * k * _cos_deg(lat0), (lat - lat0) * k


def plane_destination(lat0, lon0, east_m, north_m):
    """The inverse of :func:`plane_offset_m`: the point ``east_m``, ``north_m`` from (lat0, lon0),
    over short distances (dead reckoning a report a few seconds on); floats or arrays."""
    k = math.pi / 180.0 * EARTH_RADIUS_M
    cos = _cos_deg(lat0)
    cos = np.maximum(cos, 1e-6) if isinstance(cos, np.ndarray) else max(cos, 1e-6)
    return lat0 + north_m / k, lon0 + east_m / (k * cos)


def near_any(lat: ArrayLike, lon: ArrayLike, lat_pts: ArrayLike, lon_pts: ArrayLike, radius_m: float,
             chunk: int = 256) -> np.ndarray:
    """Which of the points (lat, lon) lie within ``radius_m`` (horizontally) of any of the
    points (lat_pts, lon_pts): the tangent plane of each first point, chunked over the
    second set so memory stays ``len(lat) x chunk``."""
    lat, lon = np.atleast_1d(np.asarray(lat, dtype=float)), np.atleast_1d(np.asarray(lon, dtype=float))
    lat_pts, lon_pts = np.atleast_1d(np.asarray(lat_pts, dtype=float)), np.atleast_1d(np.asarray(lon_pts, dtype=float))
    near = np.zeros(len(lat), dtype=bool)
    k = math.pi / 180.0 * EARTH_RADIUS_M
    east_scale = (k * np.cos(np.radians(lat)))[:, None]
    for start in range(0, len(lat_pts), chunk):
        e = (lon[:, None] - lon_pts[None, start:start + chunk]) * east_scale
        n = (lat[:, None] - lat_pts[None, start:start + chunk]) * k
        near |= (e * e + n * n <= radius_m * radius_m).any(axis=1)
    return near


def points_to_enu(points: np.ndarray, origin: tuple[float, float, float]) -> np.ndarray:
    """:func:`to_enu` of (lat, lon, alt) rows ``[..., 3]`` around one origin, without its
    broadcasting overhead."""
    out = np.empty_like(points, dtype=float)
    out[..., 0] = (points[..., 1] - origin[1]) * _east_per_degree(origin[0])
    out[..., 1] = (points[..., 0] - origin[0]) * _NORTH_PER_DEGREE
    out[..., 2] = points[..., 2] - origin[2]
    return out


def point_to_enu(point: tuple[float, float, float], origin: tuple[float, float, float]
                 ) -> tuple[float, float, float]:
    """:func:`points_to_enu` of one (lat, lon, alt) in floats: the same operations (so the same
    bits), a tenth of the cost (a per-plan hot path)."""
    return ((point[1] - origin[1]) * _east_per_degree(origin[0]), (point[0] - origin[0]) * _NORTH_PER_DEGREE,
            point[2] - origin[2])


_NORTH_PER_DEGREE = math.pi / 180.0 * EARTH_RADIUS_M


def _east_per_degree(lat0: float) -> float:
    return _NORTH_PER_DEGREE * math.cos(math.radians(lat0))


def from_enu(enu: ArrayLike, lat0: ArrayLike, lon0: ArrayLike, alt0: ArrayLike = 0.0,
             radius_m: float = EARTH_RADIUS_M) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`to_enu`: (lat, lon, alt); ``radius_m`` for a reader on another sphere."""
    enu = np.asarray(enu, dtype=float)
    lat = lat0 + np.degrees(enu[..., 1] / radius_m)
    lon = lon0 + np.degrees(enu[..., 0] / (radius_m * np.cos(np.radians(lat0))))
    return lat, lon, enu[..., 2] + alt0


def velocity_enu(ground_speed: ArrayLike, track_deg: ArrayLike, vertical_speed: ArrayLike = 0.0
                 ) -> np.ndarray:
    """East, north, up velocity from speed over ground and track."""
    t = np.radians(track_deg)
    gs = np.asarray(ground_speed, dtype=float)
    return np.stack(np.broadcast_arrays(gs * np.sin(t), gs * np.cos(t), vertical_speed), axis=-1)


def speed_track(ve: ArrayLike, vn: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Ground speed and track (0..360) from east and north velocity."""
    return np.hypot(ve, vn), np.degrees(np.arctan2(ve, vn)) % 360.0


def _tile_label(value: float, positive: str, negative: str, width: int) -> str:
    sign = positive if value >= 0 else negative
    whole = abs(value)
    if float(whole).is_integer():
        return f"{sign}{int(whole):0{width}d}"
    text = f"{whole:.6f}".rstrip("0").rstrip(".")
    head, _, tail = text.partition(".")
    return f"{sign}{int(head):0{width}d}p{tail}"


@functools.lru_cache(maxsize=1 << 16)
def _tile_name(i: int, j: int, tile_deg: float) -> str:
    """Name of tile (i, j): its south-west corner is (i, j) * tile_deg."""
    return _tile_label(round(i * tile_deg, 6), "n", "s", 2) + _tile_label(round(j * tile_deg, 6), "e", "w", 3)


def _tile_of(i: int, j: int, tile_deg: float) -> str:
    """Tile (i, j) by its indices, the longitude index wrapped: not through :func:`region_of` of
    its corner, whose ``floor(lon / tile_deg)`` can land in the tile before (8.51 / 0.01 is
    850.999...)."""
    per_turn = round(360.0 / tile_deg)
    half = round(180.0 / tile_deg)
    return _tile_name(i, (j + half) % per_turn - half if per_turn else j, tile_deg)


def region_of(lat: float, lon: float, tile_deg: float = 1.0) -> str:
    """Name of the grid tile holding a point, from its south-west corner: ``n46e008``."""
    return _tile_name(math.floor(lat / tile_deg), math.floor(((lon + 180.0) % 360.0 - 180.0) / tile_deg),
                      tile_deg)


def region_groups(lat: ArrayLike, lon: ArrayLike, tile_deg: float = 1.0) -> tuple[list[str], np.ndarray]:
    """The tiles of many points as (each tile's name, made once; per point its tile's index
    into those names): points grouped by region with numpy alone."""
    i = np.floor(np.asarray(lat, dtype=float) / tile_deg).astype(np.int64)
    j = np.floor(((np.asarray(lon, dtype=float) + 180.0) % 360.0 - 180.0) / tile_deg).astype(np.int64)
    if not i.size:
        return [], np.empty(0, dtype=np.int64)
    span = int(np.abs(j).max()) * 2 + 1  # one integer per tile
    _cells, first, which = np.unique(i * span + j, return_index=True, return_inverse=True)
    names = [_tile_name(a, b, tile_deg) for a, b in zip(i[first].tolist(), j[first].tolist(), strict=True)]
    return names, which.ravel()


def regions_of(lat: ArrayLike, lon: ArrayLike, tile_deg: float = 1.0) -> list[str]:
    """:func:`region_of` of many points: the tiles as arrays, each tile's name made once."""
    names, which = region_groups(lat, lon, tile_deg)
    return [names[k] for k in which.tolist()]


def regions_within(lat: float, lon: float, radius_m: float, tile_deg: float = 1.0) -> set[str]:
    """Every tile that a circle of ``radius_m`` around a point touches (a superset)."""
    dlat = math.degrees(radius_m / EARTH_RADIUS_M)
    coslat = max(math.cos(math.radians(min(abs(lat) + dlat, 89.9))), 1e-6)
    dlon = min(math.degrees(radius_m / (EARTH_RADIUS_M * coslat)), 180.0)
    lat_lo = math.floor(max(lat - dlat, -90.0) / tile_deg)
    lat_hi = math.floor(min(lat + dlat, 89.999999) / tile_deg)
    lon_lo = math.floor((lon - dlon) / tile_deg)
    lon_hi = math.floor((lon + dlon) / tile_deg)
    return {_tile_of(i, j, tile_deg) for i in range(lat_lo, lat_hi + 1) for j in range(lon_lo, lon_hi + 1)}


def regions_in_bbox(lat_lo: float, lon_lo: float, lat_hi: float, lon_hi: float,
                    tile_deg: float = 1.0) -> list[str]:
    """Every tile a latitude/longitude box touches, south-west first."""
    i_lo, i_hi = math.floor(lat_lo / tile_deg), math.floor(min(lat_hi, 89.999999) / tile_deg)
    j_lo, j_hi = math.floor(lon_lo / tile_deg), math.floor(lon_hi / tile_deg)
    return [_tile_of(i, j, tile_deg) for i in range(i_lo, i_hi + 1) for j in range(j_lo, j_hi + 1)]
