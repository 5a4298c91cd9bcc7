"""Parse the paper's ATOM-GRID station record into an :class:`Observation`.

``time, transponder, receiver, lat, lon, altitude_ft, heading_deg, speed_kt, callsign``
with an optional tenth field, the vertical rate in ft/min. Feet and knots
become metres and m/s here, at the edge.
"""

from __future__ import annotations

import math
import re

import numpy as np

from services.common.geodesy import FPM, FT, KT
from services.common.schemas import Observation, SourceKind

RECEIVER_KINDS: dict[str, SourceKind] = {
    "ADB": "adsb", "ADS": "adsb", "ADSB": "adsb",
    "MLT": "mlat", "MLAT": "mlat",
    "FLR": "ec", "FLM": "ec", "PAW": "ec", "OGN": "ec", "EC": "ec", "FAN": "ec", "RID": "rid",
}

_TRANSPONDER = re.compile(r"^[A-Za-z0-9_.:-]{1,24}$")
_CALLSIGN = re.compile(r"^[A-Za-z0-9 _.-]{0,16}$")
MAX_LINE = 512
MIN_ALT_FT = -2_000.0
MAX_ALT_FT = 100_000.0
MAX_SPEED_KT = 2_000.0


class RecordError(ValueError):
    """A record that cannot be used; ``reason`` is the metric label it is counted under."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def number(text: str, reason: str) -> float:
    """A finite float, or :class:`RecordError` with ``reason``."""
    try:
        value = float(text)
    except ValueError:
        raise RecordError(reason, f"not a number: {text[:32]!r}") from None
    if not math.isfinite(value):
        raise RecordError(reason, "not finite")
    return value


def parse_record(line: str, station: str, rx_t: float) -> Observation:
    """One record; raises :class:`RecordError` with the reason it is rejected."""
    if len(line) > MAX_LINE:
        raise RecordError("too_long")
    fields = [f.strip() for f in line.split(",")]
    if len(fields) not in (9, 10):
        raise RecordError("field_count", str(len(fields)))
    t = number(fields[0], "time")
    if t <= 0:
        raise RecordError("time", "not positive")
    ident = fields[1].upper()
    if not _TRANSPONDER.match(ident):
        raise RecordError("transponder")
    receiver = fields[2].upper()
    if not receiver or len(receiver) > 8 or not receiver.isalnum():
        raise RecordError("receiver")
    lat = number(fields[3], "latitude")
    if not -90.0 <= lat <= 90.0:
        raise RecordError("latitude", "out of range")
    lon = number(fields[4], "longitude")
    if not -180.0 <= lon <= 180.0:
        raise RecordError("longitude", "out of range")
    alt_ft = number(fields[5], "altitude")
    if not MIN_ALT_FT <= alt_ft <= MAX_ALT_FT:
        raise RecordError("altitude", "out of range")
    heading = number(fields[6], "heading")
    if not 0.0 <= heading <= 360.0:
        raise RecordError("heading", "out of range")
    speed = number(fields[7], "speed")
    if not 0.0 <= speed <= MAX_SPEED_KT:
        raise RecordError("speed", "out of range")
    callsign = fields[8]
    if not _CALLSIGN.match(callsign):
        raise RecordError("callsign")
    vrate = number(fields[9], "vertical_rate") if len(fields) == 10 and fields[9] else 0.0
    if abs(vrate) > 50_000:
        raise RecordError("vertical_rate", "out of range")
    return Observation(
        t=t, id=ident, source=RECEIVER_KINDS.get(receiver, "other"),
        lat=lat, lon=lon, alt_m=alt_ft * FT, gs_ms=speed * KT, track_deg=heading % 360.0,
        vs_ms=vrate * FPM, callsign=callsign, stations=[station], rx_t=rx_t,
    )


def split_datagram(data: bytes) -> list[str]:
    """The records of one datagram: newline separated, blank lines skipped.

    Raises :class:`RecordError` ``encoding`` for bytes that are not UTF-8 text.
    """
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise RecordError("encoding") from None
    return [line for line in text.replace("\r", "\n").split("\n") if line.strip()]


def format_record(t: float, transponder: str, receiver: str, lat: float, lon: float,
                  alt_ft: float, heading_deg: float, speed_kt: float, callsign: str,
                  vrate_fpm: float | None = None) -> str:
    """The inverse of :func:`parse_record`, used by simulated stations."""
    line = (f"{t:.3f}, {transponder}, {receiver}, {lat:.7f}, {lon:.7f}, {alt_ft:.1f}, "
            f"{heading_deg % 360.0:.1f}, {speed_kt:.1f}, {callsign}")
    if vrate_fpm is not None:
        line += f", {vrate_fpm:.0f}"
    return line


BATCH_MIN = 8
"""Below this many records the columns cost more than they save: parsed one by one."""


def parse_records(lines: list[str], station: str, rx_t: float
                  ) -> tuple[list[Observation], list[int], list[str]]:
    """Many records of one station at once: the observations, the index in ``lines`` of each,
    and the reasons of the lines refused.

    The same verdicts as :func:`parse_record` line by line (the tests hold the two to it): the
    numbers of all well-formed lines are converted and range-checked as numpy columns, and every
    line that fails any check there, or a batch whose numbers numpy refuses, goes through
    :func:`parse_record` for its exact reason. About 4x cheaper per record at a station's
    datagram size (80 records), where ingest spends most of its time.
    """
    if len(lines) < BATCH_MIN:
        return _one_by_one(lines, range(len(lines)), station, rx_t)
    rows = [line.split(",") for line in lines]
    shaped = [i for i, r in enumerate(rows) if 9 <= len(r) <= 10 and len(lines[i]) <= MAX_LINE]
    if len(shaped) < len(lines):
        refused = sorted(set(range(len(lines))) - set(shaped))
        out, index, reasons = _one_by_one(lines, refused, station, rx_t)
    else:
        out, index, reasons = [], [], []
    if not shaped:
        return out, index, reasons
    picked = [rows[i] for i in shaped]
    try:
        cols = np.array([[r[0], r[3], r[4], r[5], r[6], r[7],
                          r[9] if len(r) == 10 and r[9].strip() else "0"] for r in picked], dtype=float)
    except ValueError:  # a field numpy cannot read: each line on its own says which
        more = _one_by_one(lines, shaped, station, rx_t)
        return out + more[0], index + more[1], reasons + more[2]
    t, lat, lon, alt_ft, heading, speed, vrate = cols.T
    with np.errstate(invalid="ignore"):
        fine = (np.isfinite(cols).all(axis=1) & (t > 0) & (np.abs(lat) <= 90.0) & (np.abs(lon) <= 180.0)
                & (alt_ft >= MIN_ALT_FT) & (alt_ft <= MAX_ALT_FT) & (heading >= 0.0) & (heading <= 360.0)
                & (speed >= 0.0) & (speed <= MAX_SPEED_KT) & (np.abs(vrate) <= 50_000))
    idents = [r[1].strip().upper() for r in picked]
    receivers = [r[2].strip().upper() for r in picked]
    callsigns = [r[8].strip() for r in picked]
    good = [ok and (_plain(ident, 24) and ident or _TRANSPONDER.match(ident) is not None)
            and 0 < len(rx) <= 8 and rx.isalnum() and (_plain(cs, 16) or _CALLSIGN.match(cs) is not None)
            for ok, ident, rx, cs in zip(fine.tolist(), idents, receivers, callsigns, strict=True)]
    values = np.column_stack([t, lat, lon, alt_ft * FT, speed * KT, heading % 360.0, vrate * FPM]).tolist()
    bad = []
    for k, i in enumerate(shaped):
        if not good[k]:
            bad.append(i)
            continue
        tk, la, lo, alt_m, gs, trk, vs = values[k]
        out.append(Observation(t=tk, id=idents[k], source=RECEIVER_KINDS.get(receivers[k], "other"),
                               lat=la, lon=lo, alt_m=alt_m, gs_ms=gs, track_deg=trk, vs_ms=vs,
                               callsign=callsigns[k], stations=[station], rx_t=rx_t))
        index.append(i)
    if bad:
        more = _one_by_one(lines, bad, station, rx_t)
        reasons += more[2]
        if more[0]:  # numpy refused a line parse_record takes: keep the lines' order
            pairs = sorted(zip(index + more[1], out + more[0], strict=True), key=lambda p: p[0])
            index, out = [p[0] for p in pairs], [p[1] for p in pairs]
    return out, index, reasons


def _plain(text: str, most: int) -> bool:
    """ASCII letters and digits only, at most ``most`` of them: what both patterns take, checked
    without a regex (the regex decides only what this does not)."""
    return len(text) <= most and text.isascii() and (text.isalnum() or not text)


def _one_by_one(lines: list[str], which, station: str, rx_t: float
                ) -> tuple[list[Observation], list[int], list[str]]:
    out, index, reasons = [], [], []
    for i in which:
        try:
            out.append(parse_record(lines[i], station, rx_t))
            index.append(i)
        except RecordError as err:
            reasons.append(err.reason)
    return out, index, reasons
