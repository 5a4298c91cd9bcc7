"""Scripted intruders: straight flights defined by where they are at a given time."""

from __future__ import annotations

from dataclasses import dataclass

from services.common.geodesy import destination


@dataclass(frozen=True)
class Intruder:
    """A flight at constant velocity that passes ``(lat, lon, alt_m)`` at time ``t_ref``."""

    id: str
    lat: float
    lon: float
    alt_m: float
    track_deg: float
    speed_ms: float
    t_ref: float
    callsign: str = ""
    receiver: str = "ADB"
    vs_ms: float = 0.0

    def position(self, t: float) -> tuple[float, float, float]:
        lat, lon = destination(self.lat, self.lon, self.track_deg, self.speed_ms * (t - self.t_ref))
        return float(lat), float(lon), self.alt_m + self.vs_ms * (t - self.t_ref)

    @classmethod
    def parse(cls, spec: str) -> Intruder:
        """``ID,lat,lon,alt_m,track_deg,speed_ms,t_ref[,callsign[,receiver]]``."""
        parts = [p.strip() for p in spec.split(",")]
        if len(parts) < 7:
            raise ValueError(f"intruder spec needs 7 fields, got {len(parts)}: {spec!r}")
        return cls(parts[0], *map(float, parts[1:7]),
                   callsign=parts[7] if len(parts) > 7 else parts[0][:8],
                   receiver=parts[8] if len(parts) > 8 else "ADB")

    def spec(self) -> str:
        return (f"{self.id},{self.lat:.7f},{self.lon:.7f},{self.alt_m:.2f},{self.track_deg:.2f},"
                f"{self.speed_ms:.3f},{self.t_ref:.3f},{self.callsign},{self.receiver}")


@dataclass(frozen=True)
class RouteIntruder:
    """A scripted flight along WGS84 waypoints at constant speed from ``t_start``, on past
    its last point along the last leg; one point, or speed 0: hovering there.

    The one model of scripted intruders for fast time (``t_start`` in scenario
    seconds) and for ``dacm sim feed`` (epoch seconds).
    """

    id: str
    route: tuple[tuple[float, float, float], ...]
    speed_ms: float
    t_start: float
    callsign: str = ""
    receiver: str = "ADB"

    def _legs(self):
        import numpy as np

        from services.common.geodesy import to_enu

        pts = np.array(self.route, dtype=float)
        enu = to_enu(pts[:, 0], pts[:, 1], pts[:, 2], pts[0, 0], pts[0, 1], pts[0, 2])
        lengths = np.linalg.norm(np.diff(enu, axis=0), axis=1)
        return enu, lengths, np.concatenate([[0.0], np.cumsum(lengths)])

    def state(self, t: float) -> tuple[float, float, float, float, float, float] | None:
        """(lat, lon, alt, ve, vn, vu) at ``t``; None before the start."""
        import numpy as np

        from services.common.geodesy import from_enu

        if t < self.t_start:
            return None
        lat0, lon0, alt0 = self.route[0]
        if self.speed_ms <= 0 or len(self.route) < 2:
            return lat0, lon0, alt0, 0.0, 0.0, 0.0
        enu, lengths, cum = self._legs()
        s = (t - self.t_start) * self.speed_ms
        k = min(int(np.searchsorted(cum, s, side="right")) - 1, len(lengths) - 1)
        direction = (enu[k + 1] - enu[k]) / max(float(lengths[k]), 1e-9)
        pos = enu[k] + direction * (s - cum[k])
        lat, lon, alt = from_enu(pos, lat0, lon0, alt0)
        v = direction * self.speed_ms
        return float(lat), float(lon), float(alt), float(v[0]), float(v[1]), float(v[2])

    @classmethod
    def parse(cls, spec: str) -> RouteIntruder:
        """``ID,SPEED,T_START[,CALLSIGN];lat,lon,alt;lat,lon,alt;...``."""
        head, *points = [p.strip() for p in spec.split(";")]
        parts = [p.strip() for p in head.split(",")]
        if len(parts) < 3 or not points:
            raise ValueError(f"route intruder spec: ID,SPEED,T_START[,CALLSIGN];lat,lon,alt;... got {spec!r}")
        route = tuple(tuple(float(x) for x in p.split(",")) for p in points)
        if any(len(p) != 3 for p in route):
            raise ValueError(f"route intruder points are lat,lon,alt: {spec!r}")
        return cls(parts[0], route, float(parts[1]), float(parts[2]),
                   callsign=parts[3] if len(parts) > 3 else parts[0][:8])

    def spec(self) -> str:
        pts = ";".join(f"{a:.7f},{b:.7f},{c:.2f}" for a, b, c in self.route)
        return f"{self.id},{self.speed_ms:.3f},{self.t_start:.3f},{self.callsign};{pts}"
