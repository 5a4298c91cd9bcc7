"""A simulated receiver station between a live simulated aircraft and ingest: each
record is sent ``latency_s`` after its sample time with Gaussian position noise,
as the scenario's station layout says (the fast-time engine models the same)."""

from __future__ import annotations

import heapq
import random
import socket

from services.common.geodesy import from_enu


class Station:
    def __init__(self, target: tuple[str, int], latency_s: float = 0.0, noise_m: float = 0.0,
                 seed: int | None = None) -> None:
        self.target = target
        self.latency_s = latency_s
        self.noise_m = noise_m
        self.rng = random.Random(seed)
        self.queue: list[tuple[float, int, bytes]] = []
        self.seq = 0
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def position(self, lat: float, lon: float) -> tuple[float, float]:
        """The position as this station reports it (noise added)."""
        if not self.noise_m:
            return lat, lon
        la, lo, _ = from_enu([self.rng.gauss(0, self.noise_m), self.rng.gauss(0, self.noise_m), 0.0], lat, lon)
        return float(la), float(lo)

    def send(self, datagram: bytes, sampled_at: float, now: float) -> None:
        heapq.heappush(self.queue, (sampled_at + self.latency_s, self.seq, datagram))
        self.seq += 1
        self.flush(now)

    def flush(self, now: float) -> None:
        while self.queue and self.queue[0][0] <= now:
            _due, _s, datagram = heapq.heappop(self.queue)
            self.sock.sendto(datagram, self.target)

    def close(self) -> None:
        self.sock.close()
