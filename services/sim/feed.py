"""``dacm sim feed``: a simulated station sending ATOM-GRID records over UDP.

Two sources, mixable: scripted intruders (straight flights) and a replay of a
recorded trajectory file (the format of the shared data: epoch, icao24,
callsign, lat, lon, alt_ft, gs_kt, track_deg, vrate_fpm), shifted so that its
first record happens at the replay's start.
"""

from __future__ import annotations

import csv
import gzip
import io
import logging
import math
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from services.common.geodesy import FT, KT
from services.common.logs import log
from services.ingest.parse import format_record
from services.sim.intruders import Intruder, RouteIntruder
from services.sim.station import SimulatedStations, StationModel

logger = logging.getLogger("dacm.sim.feed")

MAX_DATAGRAM = 8000
BUNDLED_TRAFFIC = "switzerland-2018-08-01-0900-20min.csv.gz"


@dataclass(frozen=True)
class RecordedPoint:
    t: float
    icao24: str
    callsign: str
    lat: float
    lon: float
    alt_ft: float
    gs_kt: float
    track_deg: float
    vrate_fpm: float


def open_recording(path: str | None) -> io.TextIOBase:
    """A recording file, or the extract bundled with the package when ``path`` is None."""
    if path is None:
        data = (resources.files("services.sim") / "data" / BUNDLED_TRAFFIC).read_bytes()
        return io.TextIOWrapper(gzip.GzipFile(fileobj=io.BytesIO(data)), encoding="utf-8")
    p = Path(path)
    return gzip.open(p, "rt", encoding="utf-8") if p.suffix == ".gz" else p.open(encoding="utf-8")


def read_recording(path: str | None) -> list[RecordedPoint]:
    """Rows with every field present, sorted by time (rows with gaps are skipped)."""
    out = []
    with open_recording(path) as f:
        for row in csv.DictReader(f):
            try:
                out.append(RecordedPoint(float(row["epoch"]), row["icao24"].upper(),
                                         (row["callsign"] or "").strip(), float(row["lat"]),
                                         float(row["lon"]), float(row["alt_ft"]), float(row["gs_kt"]),
                                         float(row["track_deg"]), float(row["vrate_fpm"] or 0)))
            except (KeyError, ValueError):
                continue
    out.sort(key=lambda p: p.t)
    return out


def select_recording(points: list[RecordedPoint], offset_s: float = 0.0,
                     area: tuple[float, float, float, float] | None = None
                     ) -> tuple[list[RecordedPoint], float]:
    """The points inside ``area`` (lat_lo, lon_lo, lat_hi, lon_hi) from ``offset_s`` into the
    recording (and 30 s before, to start the tracks), and the recording time that is t = 0."""
    if not points:
        return [], 0.0
    t0 = min(p.t for p in points) + offset_s
    keep = [p for p in points if p.t >= t0 - 30
            and (area is None or (area[0] <= p.lat <= area[2] and area[1] <= p.lon <= area[3]))]
    return keep, t0


def replay_lines(points: list[RecordedPoint], t_start: float, speedup: float = 1.0,
                 t_origin: float | None = None) -> Iterator[tuple[float, str]]:
    """(send time, record) of each recorded point, shifted so that ``t_origin`` (default:
    the first point) plays at ``t_start``."""
    if not points:
        return
    t0 = points[0].t if t_origin is None else t_origin
    for p in points:
        t = t_start + (p.t - t0) / speedup
        yield t, format_record(t, p.icao24, "ADB", p.lat, p.lon, p.alt_ft, p.track_deg,
                               p.gs_kt, p.callsign, p.vrate_fpm)


def intruder_state(intruder: Intruder | RouteIntruder, t: float
                   ) -> tuple[float, float, float, float, float, float] | None:
    """(lat, lon, alt, ground speed, track, vertical speed) at ``t``; None before a route intruder starts."""
    if isinstance(intruder, RouteIntruder):
        st = intruder.state(t)
        if st is None:
            return None
        lat, lon, alt, ve, vn, vu = st
        gs, track = float(math.hypot(ve, vn)), float(math.degrees(math.atan2(ve, vn)) % 360.0)
    else:
        lat, lon, alt = intruder.position(t)
        gs, track, vu = intruder.speed_ms, intruder.track_deg, intruder.vs_ms
    return lat, lon, alt, gs, track, vu


def intruder_line(intruder: Intruder | RouteIntruder, t: float, at: tuple[float, float] | None = None) -> str | None:
    """The intruder's record at ``t`` (at a station-reported position ``at`` if given)."""
    st = intruder_state(intruder, t)
    if st is None:
        return None
    lat, lon, alt, gs, track, vu = st
    if at is not None:
        lat, lon = at
    return format_record(t, intruder.id, intruder.receiver, lat, lon, alt / FT, track,
                         gs / KT, intruder.callsign, vu / FT * 60.0)


def pack(lines: list[str]) -> Iterator[bytes]:
    """Records into datagrams of at most MAX_DATAGRAM bytes, newline separated."""
    buf: list[str] = []
    size = 0
    for line in lines:
        if buf and size + len(line) + 1 > MAX_DATAGRAM:
            yield "\n".join(buf).encode()
            buf, size = [], 0
        buf.append(line)
        size += len(line) + 1
    if buf:
        yield "\n".join(buf).encode()


def run_feed(target: tuple[str, int] | list[tuple[str, int]], intruders: list[Intruder], recording: list[RecordedPoint],
             stop: threading.Event, rate_hz: float = 2.0, duration_s: float | None = None,
             speedup: float = 1.0, t_window: tuple[float, float] | None = None,
             stations: list[StationModel] | None = None, replay_origin: float | None = None,
             replay_at: float | None = None, sealed_as: tuple[str, bytes] | None = None) -> int:
    """Send until stopped (or ``duration_s``); returns the number of records sent.

    Intruders report only inside ``t_window`` (epoch seconds) when it is given,
    through the simulated ``stations`` (range, drop rate, latency, noise).
    """
    station = SimulatedStations(target, stations or [], sealed_as=sealed_as)
    start = time.time()
    replay = (item for item in replay_lines(recording, replay_at or start, speedup, replay_origin)
              if item[0] >= start - 1.0)  # what would already be stale is not sent in a burst
    pending = next(replay, None)
    sent = 0
    period = 1.0 / rate_hz
    next_tick = start
    log(logger, logging.INFO, "feed running", target=",".join(f"{h}:{p}" for h, p in station.targets),
        intruders=len(intruders), recorded=len(recording))
    try:
        while not stop.is_set():
            now = time.time()
            if duration_s is not None and now - start >= duration_s:
                break
            lines = []
            if now >= next_tick:
                if t_window is None or t_window[0] <= now <= t_window[1]:
                    for i in intruders:
                        st = intruder_state(i, now)
                        if st is not None:
                            station.report(st[0], st[1],
                                           lambda la, lo, i=i, t=now: intruder_line(i, t, (la, lo)).encode(), now)
                next_tick += period
            station.flush(now)
            while pending is not None and pending[0] <= now:
                lines.append(pending[1])
                pending = next(replay, None)
            for datagram in pack(lines):
                station.send(datagram, now)
            sent += len(lines)
            due = [next_tick] + ([pending[0]] if pending else []) + ([station.next_due()] if station.queue else [])
            stop.wait(max(0.0, min(due) - time.time()))
    finally:
        station.close()
    return sent
