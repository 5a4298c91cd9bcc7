"""Simulated receiver stations between live simulated aircraft and ingest.

Each station hears an aircraft within its range, loses a report with its drop
rate, adds Gaussian position noise and forwards the record ``latency_s``
after it was sampled, as the scenario's station layout says (the fast-time
engine models the same). Several stations may hear one aircraft: ingest then
merges their reports, as it does the grid's.
"""

from __future__ import annotations

import heapq
import random
import socket
from collections.abc import Callable
from dataclasses import dataclass

from services.common.geodesy import from_enu, haversine_scalar_m
from services.ingest.datagram_auth import seal

STATUS_EVERY_S = 0.5
"""A sealed station sends its ``!STATUS`` keep-alive this often, heard aircraft or not."""


@dataclass(frozen=True)
class StationModel:
    id: str = "st-0"
    lat: float = 0.0
    lon: float = 0.0
    range_m: float = 0.0
    """0: hears everything."""
    drop_rate: float = 0.0
    latency_s: float = 0.0
    noise_m: float = 0.0

    @classmethod
    def parse(cls, spec: str) -> StationModel:
        """``ID,lat,lon,range_m,drop_rate,latency_s,noise_m``."""
        parts = [p.strip() for p in spec.split(",")]
        if len(parts) != 7:
            raise ValueError(f"station spec needs ID,lat,lon,range_m,drop_rate,latency_s,noise_m: {spec!r}")
        return cls(parts[0], *map(float, parts[1:]))

    def spec(self) -> str:
        return (f"{self.id},{self.lat:.7f},{self.lon:.7f},{self.range_m:.1f},{self.drop_rate:.4f},"
                f"{self.latency_s:.3f},{self.noise_m:.2f}")


class SimulatedStations:
    """A set of stations sending to ingest: one address, or several (a station dual-homed to two
    ingest instances sends every datagram to each, so losing one instance loses nothing)."""

    def __init__(self, target: tuple[str, int] | list[tuple[str, int]], models: list[StationModel],
                 seed: int | None = None, sealed_as: tuple[str, bytes] | None = None) -> None:
        """``sealed_as``: (ingest station id, key): every datagram is authenticated as that
        station (services/ingest/datagram_auth.py), with its keep-alive once a second."""
        self.targets = [target] if isinstance(target, tuple) else list(target)
        self.models = models or [StationModel()]
        self.rng = random.Random(seed)
        self.queue: list[tuple[float, int, bytes]] = []
        self.seq = 0
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sealed_as = sealed_as
        self.next_status = 0.0
        self.stamp = 0.0
        """The last sealed datagram's stamp (its counter)."""

    def send(self, body: bytes, now: float) -> None:
        """One datagram of records to ingest, sealed when this station has a key.

        Each sealed datagram's counter is its stamp in microseconds and must rise
        (services/ingest/datagram_auth.py refuses a repeat as a replay): datagrams sent within
        one microsecond, several aircraft of one tick, are stamped two microseconds apart (they were
        all dropped but the first)."""
        if self.sealed_as is not None:
            self.stamp = max(now, self.stamp + 2e-6)
            body = seal(self.sealed_as[0], self.sealed_as[1], body, self.stamp)
        for target in self.targets:
            self.sock.sendto(body, target)

    def hear(self, lat: float, lon: float) -> list[tuple[StationModel, float, float]]:
        """The stations that hear a report from here, each with the position it reports."""
        out = []
        for m in self.models:
            if m.range_m and haversine_scalar_m(m.lat, m.lon, lat, lon) > m.range_m:
                continue
            if m.drop_rate and self.rng.random() < m.drop_rate:
                continue
            la, lo = lat, lon
            if m.noise_m:
                dla, dlo, _ = from_enu([self.rng.gauss(0, m.noise_m), self.rng.gauss(0, m.noise_m), 0.0], lat, lon)
                la, lo = float(dla), float(dlo)
            out.append((m, la, lo))
        return out

    def report(self, lat: float, lon: float, record: Callable[[float, float], bytes], now: float) -> int:
        """Queue the record of an aircraft at (lat, lon) through every station hearing it."""
        heard = self.hear(lat, lon)
        for m, la, lo in heard:
            heapq.heappush(self.queue, (now + m.latency_s, self.seq, record(la, lo)))
            self.seq += 1
        self.flush(now)
        return len(heard)

    def flush(self, now: float) -> None:
        while self.queue and self.queue[0][0] <= now:
            _due, _s, datagram = heapq.heappop(self.queue)
            self.send(datagram, now)
        if self.sealed_as is not None and now >= self.next_status:
            self.next_status = now + STATUS_EVERY_S
            self.send(f"!STATUS {now:.3f}".encode(), now)

    def next_due(self) -> float | None:
        return self.queue[0][0] if self.queue else None

    def close(self) -> None:
        self.sock.close()
