"""readsb / dump1090 ``aircraft.json`` into observations.

``{"now": epoch, "aircraft": [{"hex", "flight", "lat", "lon", "alt_baro" (ft or
"ground"), "alt_geom", "gs" (kt), "track", "baro_rate" (ft/min), "seen_pos" (s),
"nac_p", "type"}]}``. A position's time is ``now - seen_pos``; ``type`` says
ADS-B, MLAT or other; NACp gives the 95% position bound (EPU).
"""

from __future__ import annotations

import math
from typing import Any

import msgspec

from services.common.geodesy import FPM, FT, KT
from services.common.schemas import Observation, SourceKind
from services.ingest.parse import RecordError

# NACp to the estimated position uncertainty (95%), metres (DO-260B).
NACP_EPU_M = {11: 3.0, 10: 10.0, 9: 30.0, 8: 92.6, 7: 185.2, 6: 555.6, 5: 926.0, 4: 1852.0,
              3: 3704.0, 2: 7408.0, 1: 18520.0}
MAX_DOCUMENT = 16 << 20


def _kind(value: Any) -> SourceKind:
    text = str(value or "")
    if text.startswith("adsb") or text.startswith("adsr"):
        return "adsb"
    if text == "mlat":
        return "mlat"
    return "other"


def _num(entry: dict, key: str, reason: str, default: float | None = None) -> float:
    value = entry.get(key, default)
    if value is None:
        raise RecordError(reason, f"no {key}")
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise RecordError(reason, f"bad {key}")
    return float(value)


def parse_document(data: bytes, station: str, rx_t: float) -> tuple[list[Observation], list[str]]:
    """Every usable aircraft of one document, and the reason for each one skipped.

    Raises :class:`RecordError` for a document that is not an aircraft.json at all.
    """
    if len(data) > MAX_DOCUMENT:
        raise RecordError("too_long")
    try:
        doc = msgspec.json.decode(data)
    except (msgspec.DecodeError, UnicodeDecodeError):
        raise RecordError("json") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("aircraft"), list):
        raise RecordError("json", "no aircraft list")
    now = doc.get("now", rx_t)
    if isinstance(now, bool) or not isinstance(now, int | float) or not math.isfinite(now) or now <= 0:
        raise RecordError("time", "bad now")
    out, skipped = [], []
    for entry in doc["aircraft"]:
        try:
            out.append(_aircraft(entry, station, float(now), rx_t))
        except RecordError as err:
            skipped.append(err.reason)
    return out, skipped


def _aircraft(entry: Any, station: str, now: float, rx_t: float) -> Observation:
    if not isinstance(entry, dict):
        raise RecordError("json", "aircraft entry is not an object")
    ident = entry.get("hex")
    if not isinstance(ident, str) or not 1 <= len(ident.lstrip("~")) <= 8:
        raise RecordError("transponder")
    ident = ident.upper()
    if "lat" not in entry or "lon" not in entry:
        raise RecordError("latitude", "no position")
    lat = _num(entry, "lat", "latitude")
    lon = _num(entry, "lon", "longitude")
    if not -90 <= lat <= 90:
        raise RecordError("latitude", "out of range")
    if not -180 <= lon <= 180:
        raise RecordError("longitude", "out of range")
    alt = entry.get("alt_baro", entry.get("alt_geom", 0))
    alt_ft = 0.0 if alt == "ground" else _num({"a": alt}, "a", "altitude")
    if not -2000 <= alt_ft <= 100_000:
        raise RecordError("altitude", "out of range")
    gs = _num(entry, "gs", "speed", 0.0)
    if not 0 <= gs <= 2000:
        raise RecordError("speed", "out of range")
    track = _num(entry, "track", "heading", 0.0)
    if not 0 <= track <= 360:
        raise RecordError("heading", "out of range")
    seen = _num(entry, "seen_pos", "time", 0.0)
    if not 0 <= seen <= 3600:
        raise RecordError("time", "bad seen_pos")
    rate = _num(entry, "baro_rate", "vertical_rate", 0.0)
    nacp = entry.get("nac_p")
    accuracy = NACP_EPU_M.get(nacp, 0.0) if isinstance(nacp, int) and not isinstance(nacp, bool) else 0.0
    flight = entry.get("flight", "")
    callsign = flight.strip()[:16] if isinstance(flight, str) else ""
    return Observation(t=now - seen, id=ident, source=_kind(entry.get("type")), lat=lat, lon=lon,
                       alt_m=alt_ft * FT, gs_ms=gs * KT, track_deg=track % 360.0, vs_ms=rate * FPM,
                       callsign=callsign, stations=[station], rx_t=rx_t, accuracy_m=accuracy)
