"""SBS-1 BaseStation CSV (the port-30003 format) into observations.

``MSG,type,session,aircraft,HEX,flight,date_gen,time_gen,date_log,time_log,
callsign,altitude_ft,ground_speed_kt,track,lat,lon,vertical_rate_fpm,squawk,
alert,emergency,spi,on_ground``. Position (type 3) and velocity (type 4)
arrive in separate messages, so a small decoder keeps, per transponder, the
last callsign and velocity and emits an observation for each position.
"""

from __future__ import annotations

import calendar
from dataclasses import dataclass, field

from services.common.geodesy import FPM, FT, KT
from services.common.schemas import Observation
from services.ingest.parse import MAX_LINE, RecordError, number

_HEX = set("0123456789ABCDEF")


def _epoch(date: str, clock: str) -> float:
    """``2024/05/01`` and ``12:00:00.123`` (UTC) to epoch seconds."""
    try:
        y, mo, d = (int(x) for x in date.split("/"))
        hh, mm, ss = clock.split(":")
        sec = float(ss)
        if not (1970 <= y <= 2100 and 1 <= mo <= 12 and 1 <= d <= 31 and 0 <= int(hh) < 24
                and 0 <= int(mm) < 60 and 0 <= sec < 61):
            raise ValueError
        return calendar.timegm((y, mo, d, int(hh), int(mm), 0, 0, 0, 0)) + sec
    except (ValueError, TypeError):
        raise RecordError("time", f"bad date/time {date!r} {clock!r}") from None


@dataclass
class _Aircraft:
    callsign: str = ""
    gs_ms: float = 0.0
    track_deg: float = 0.0
    vs_ms: float = 0.0
    has_velocity: bool = False
    alt_ft: float | None = None
    """The last altitude heard (MSG,3 often comes without one): unknown until then, never 0."""


@dataclass
class SbsDecoder:
    """Per-transponder state across SBS messages of one station."""

    station: str
    aircraft: dict[str, _Aircraft] = field(default_factory=dict)

    def feed(self, line: str, rx_t: float) -> Observation | None:
        """One line: an observation for a position message, None for the others.

        Raises :class:`RecordError` (with its reason) for a line that cannot be used.
        """
        if len(line) > MAX_LINE:
            raise RecordError("too_long")
        f = [x.strip() for x in line.split(",")]
        if len(f) < 11 or f[0] != "MSG":
            raise RecordError("field_count" if f and f[0] == "MSG" else "sbs_kind")
        ident = f[4].upper()
        if not (1 <= len(ident) <= 8) or not set(ident) <= _HEX:
            raise RecordError("transponder")
        kind = f[1]
        ac = self.aircraft.setdefault(ident, _Aircraft())
        if len(self.aircraft) > 100_000:
            self.aircraft.clear()  # bounded memory against junk
        if len(f) > 10 and f[10]:
            ac.callsign = f[10][:16]
        if kind == "4" and len(f) >= 17:
            ac.gs_ms = number(f[12], "speed") * KT
            ac.track_deg = number(f[13], "heading") % 360.0
            ac.vs_ms = number(f[16], "vertical_rate") * FPM if f[16] else 0.0
            if not 0 <= ac.gs_ms <= 2000 * KT:
                raise RecordError("speed", "out of range")
            ac.has_velocity = True
            return None
        if kind not in ("2", "3") or len(f) < 16:
            return None
        if not f[14] or not f[15]:
            raise RecordError("latitude", "no position")
        lat = number(f[14], "latitude")
        lon = number(f[15], "longitude")
        if not -90 <= lat <= 90:
            raise RecordError("latitude", "out of range")
        if not -180 <= lon <= 180:
            raise RecordError("longitude", "out of range")
        if f[11]:
            alt_ft = number(f[11], "altitude")
            if not -2000 <= alt_ft <= 100_000:
                raise RecordError("altitude", "out of range")
            ac.alt_ft = alt_ft
        elif ac.alt_ft is None:
            raise RecordError("altitude", "no altitude heard yet")  # unknown, not 0 ft
        else:
            alt_ft = ac.alt_ft
        t = _epoch(f[6], f[7]) if f[6] and f[7] else rx_t
        if kind == "2" and len(f) > 13 and f[12] and f[13]:  # surface position with movement
            ac.gs_ms = number(f[12], "speed") * KT
            ac.track_deg = number(f[13], "heading") % 360.0
            ac.has_velocity = True
        # No velocity message yet: the velocity is unknown (the tracker measures position only),
        # not a ground speed of 0.
        return Observation(t=t, id=ident, source="adsb", lat=lat, lon=lon, alt_m=alt_ft * FT,
                           gs_ms=ac.gs_ms, track_deg=ac.track_deg, vs_ms=ac.vs_ms,
                           callsign=ac.callsign, stations=[self.station], rx_t=rx_t,
                           velocity_known=ac.has_velocity)
