"""4D extents (ASTM F3548 Volume4D reduced to :class:`Extent`) and their intersection.

The functional core of strategic deconfliction: pure functions over plain
data, no store and no HTTP. Shapes are projected onto a tangent plane around
the pair's midpoint (:func:`services.common.geodesy.to_enu`), exact enough for
volumes of a few tens of kilometres.
"""

from __future__ import annotations

import math

import numpy as np

from services.common.geodesy import destination, initial_bearing_deg, to_enu
from services.common.schemas import Extent

__all__ = ["FOREVER", "Extent", "contains", "area_m2", "corridor", "outside_by", "span_m", "overlaps_2d", "overlaps_4d"]

FOREVER = 4_102_444_800.0
"""2100-01-01: the end of a volume that gives no end time."""


def overlaps_4d(a: Extent, b: Extent) -> bool:
    """True when two extents share a point in time, altitude and plan."""
    if a.t0 > b.t1 or b.t0 > a.t1 or a.alt_lo > b.alt_hi or b.alt_lo > a.alt_hi:
        return False
    return overlaps_2d(a, b)


def overlaps_2d(a: Extent, b: Extent) -> bool:
    lat0, lon0 = _midpoint(a, b)
    if a.center is not None and b.center is not None:
        pa, pb = _plane([a.center], lat0, lon0)[0], _plane([b.center], lat0, lon0)[0]
        return float(np.hypot(*(pa - pb))) <= a.radius_m + b.radius_m
    if a.center is not None:
        a, b = b, a
    poly = _plane(a.polygon, lat0, lon0)
    if b.center is not None:
        c = _plane([b.center], lat0, lon0)[0]
        return _inside(c, poly) or _distance_to_edges(c, poly) <= b.radius_m
    other = _plane(b.polygon, lat0, lon0)
    return (_inside(other[0], poly) or _inside(poly[0], other)
            or _edges_cross(poly, other))


def corridor(route: list[tuple[float, float, float]], speed_ms: float, t_start: float,
             half_width_m: float = 50.0, alt_margin_m: float = 20.0,
             time_margin_s: float = 60.0) -> list[Extent]:
    """The 4D volumes of a flight along a route: one buffered box per leg.

    Each leg is a rectangle ``half_width_m`` either side of the leg and beyond
    its ends, between the lower and higher waypoint altitude +- the margin, for
    the time the drone is expected on it at ``speed_ms`` +- ``time_margin_s``.
    A one-point route is a circle held for ``time_margin_s`` either side.
    """
    if len(route) == 1:
        lat, lon, alt = route[0]
        return [Extent(t0=t_start - time_margin_s, t1=t_start + time_margin_s, alt_lo=alt - alt_margin_m,
                       alt_hi=alt + alt_margin_m, center=(lat, lon), radius_m=half_width_m)]
    out, t = [], t_start
    for (lat1, lon1, alt1), (lat2, lon2, alt2) in zip(route, route[1:], strict=False):
        plane = _plane([(lat2, lon2)], lat1, lon1)[0]
        length = float(np.hypot(*plane))
        duration = length / speed_ms
        bearing = float(initial_bearing_deg(lat1, lon1, lat2, lon2)) if length > 0 else 0.0
        corners = []
        for end, (la, lo), back in ((0, (lat1, lon1), 180.0), (1, (lat2, lon2), 0.0)):
            la2, lo2 = destination(la, lo, bearing + back, half_width_m)
            for side in ((-90.0, 90.0) if end == 0 else (90.0, -90.0)):
                pla, plo = destination(la2, lo2, bearing + side, half_width_m)
                corners.append((float(pla), float(plo)))
        out.append(Extent(t0=t - time_margin_s, t1=t + duration + time_margin_s,
                          alt_lo=min(alt1, alt2) - alt_margin_m, alt_hi=max(alt1, alt2) + alt_margin_m,
                          polygon=tuple(corners)))
        t += duration
    return out


def _midpoint(a: Extent, b: Extent) -> tuple[float, float]:
    la = a.bbox()
    lb = b.bbox()
    return (la[0] + la[2] + lb[0] + lb[2]) / 4.0, (la[1] + la[3] + lb[1] + lb[3]) / 4.0


def _plane(points, lat0: float, lon0: float) -> np.ndarray:
    pts = np.asarray(points, dtype=float)
    return to_enu(pts[:, 0], pts[:, 1], 0.0, lat0, lon0)[:, :2]


def _own_plane(extent: Extent) -> tuple[float, float, np.ndarray]:
    """A polygon extent's vertices on the tangent plane at their mean: (lat0, lon0, vertices)."""
    lat0 = float(np.mean([p[0] for p in extent.polygon]))
    lon0 = float(np.mean([p[1] for p in extent.polygon]))
    return lat0, lon0, _plane(extent.polygon, lat0, lon0)


def _inside(p: np.ndarray, poly: np.ndarray) -> bool:
    """Even-odd rule."""
    x, y = p
    xs, ys = poly[:, 0], poly[:, 1]
    xn, yn = np.roll(xs, -1), np.roll(ys, -1)
    crosses = (ys > y) != (yn > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = xs + (y - ys) * (xn - xs) / (yn - ys)
    return bool(np.count_nonzero(crosses & (x < x_at)) % 2)


def _distance_to_edges(p: np.ndarray, poly: np.ndarray) -> float:
    a = poly
    b = np.roll(poly, -1, axis=0)
    ab = b - a
    denom = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / denom, 0.0, 1.0)
    nearest = a + ab * t[:, None]
    return float(np.min(np.hypot(*(p - nearest).T)))


def _edges_cross(p: np.ndarray, q: np.ndarray) -> bool:
    """Whether any edge of ``p`` meets any edge of ``q`` (all pairs at once)."""
    a1, a2 = p[:, None, :], np.roll(p, -1, axis=0)[:, None, :]
    b1, b2 = q[None, :, :], np.roll(q, -1, axis=0)[None, :, :]

    def orient(u, v, w):
        return np.sign((v[..., 0] - u[..., 0]) * (w[..., 1] - u[..., 1])
                       - (v[..., 1] - u[..., 1]) * (w[..., 0] - u[..., 0]))

    d1, d2 = orient(b1, b2, a1), orient(b1, b2, a2)
    d3, d4 = orient(a1, a2, b1), orient(a1, a2, b2)
    proper = (d1 * d2 < 0) & (d3 * d4 < 0)
    if proper.any():
        return True
    # Touching edges (collinear or an end on the other edge) count as overlap.
    touch = ((d1 == 0) & _on(b1, b2, a1)) | ((d2 == 0) & _on(b1, b2, a2)) \
        | ((d3 == 0) & _on(a1, a2, b1)) | ((d4 == 0) & _on(a1, a2, b2))
    return bool(touch.any())


def _on(u, v, w) -> np.ndarray:
    return ((np.minimum(u[..., 0], v[..., 0]) <= w[..., 0]) & (w[..., 0] <= np.maximum(u[..., 0], v[..., 0]))
            & (np.minimum(u[..., 1], v[..., 1]) <= w[..., 1]) & (w[..., 1] <= np.maximum(u[..., 1], v[..., 1])))


def contains(extent: Extent, lat: np.ndarray, lon: np.ndarray, alt: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Which points (any shape, broadcast together) lie inside an extent, at their times."""
    lat, lon, alt, t = np.broadcast_arrays(*(np.asarray(x, dtype=float) for x in (lat, lon, alt, t)))
    inside = (t >= extent.t0) & (t <= extent.t1) & (alt >= extent.alt_lo) & (alt <= extent.alt_hi)
    if not inside.any():
        return inside
    if extent.center is not None:
        plane = to_enu(lat, lon, 0.0, extent.center[0], extent.center[1])
        return inside & (np.hypot(plane[..., 0], plane[..., 1]) <= extent.radius_m)
    lat0, lon0, poly = _own_plane(extent)
    pts = to_enu(lat, lon, 0.0, lat0, lon0)[..., :2]
    x, y = pts[..., 0][..., None], pts[..., 1][..., None]
    xs, ys = poly[:, 0], poly[:, 1]
    xn, yn = np.roll(xs, -1), np.roll(ys, -1)
    crosses = (ys > y) != (yn > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = xs + (y - ys) * (xn - xs) / (yn - ys)
    odd = np.count_nonzero(crosses & (x < x_at), axis=-1) % 2 == 1
    return inside & odd


def outside_by(extent: Extent, lat: float, lon: float, alt_m: float) -> tuple[float, float]:
    """How far a point is outside an extent's shape, (horizontal m, vertical m); (0, 0) inside.
    Time is the caller's: conformance asks about the volumes active now."""
    vertical = max(0.0, extent.alt_lo - alt_m, alt_m - extent.alt_hi)
    if extent.center is not None:
        plane = to_enu(lat, lon, 0.0, extent.center[0], extent.center[1])
        return max(0.0, float(np.hypot(plane[0], plane[1])) - extent.radius_m), vertical
    lat0, lon0, poly = _own_plane(extent)
    point = np.asarray(to_enu(lat, lon, 0.0, lat0, lon0), dtype=float)[:2]
    return (0.0 if _inside(point, poly) else _distance_to_edges(point, poly)), vertical


def area_m2(extent: Extent) -> float:
    """The footprint's area (shoelace on the tangent plane at its centre; exact for a circle)."""
    if extent.center is not None:
        return math.pi * extent.radius_m ** 2
    xy = _own_plane(extent)[2]
    x, y = xy[:, 0], xy[:, 1]
    return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2.0)


def span_m(extent: Extent) -> float:
    """The larger side of the box around the footprint, metres."""
    if extent.center is not None:
        return 2.0 * extent.radius_m
    xy = _own_plane(extent)[2]
    return float(max(np.ptp(xy[:, 0]), np.ptp(xy[:, 1])))
