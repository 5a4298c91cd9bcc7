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
