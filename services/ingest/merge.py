"""The first merge: one observation per transponder and time step across stations.

A pure state machine: the caller passes the arrival time, nothing reads a clock.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from services.common.geodesy import region_of
from services.common.schemas import Observation


@dataclass
class MergeSettings:
    duplicate_window_s: float = 0.5
    max_age_s: float = 30.0
    max_future_s: float = 5.0
    tile_deg: float = 1.0


@dataclass
class _Last:
    t: float
    obs: Observation


@dataclass
class Merger:
    """Accepts reports, drops duplicates, out-of-order and stale ones, batches by region."""

    settings: MergeSettings = field(default_factory=MergeSettings)
    last: dict[str, _Last] = field(default_factory=dict)
    pending: dict[str, list[Observation]] = field(default_factory=dict)
    dropped: Counter = field(default_factory=Counter)
    accepted: int = 0

    def offer(self, obs: Observation, now: float) -> str:
        """Merge one report; returns ``accepted`` or the reason it was dropped."""
        s = self.settings
        if now - obs.t > s.max_age_s:
            return self._drop("stale")
        if obs.t - now > s.max_future_s:
            return self._drop("future")
        prev = self.last.get(obs.id)
        if prev is not None:
            if abs(obs.t - prev.t) < s.duplicate_window_s:
                for station in obs.stations:
                    if station not in prev.obs.stations:
                        prev.obs.stations.append(station)
                return self._drop("duplicate")
            if obs.t < prev.t:
                return self._drop("out_of_order")
        self.last[obs.id] = _Last(obs.t, obs)
        self.pending.setdefault(region_of(obs.lat, obs.lon, s.tile_deg), []).append(obs)
        self.accepted += 1
        return "accepted"

    def _drop(self, reason: str) -> str:
        self.dropped[reason] += 1
        return reason

    def take_batches(self) -> dict[str, list[Observation]]:
        """The observations accepted since the last call, per region."""
        out, self.pending = self.pending, {}
        return out

    def expire(self, now: float) -> int:
        """Forget transponders silent for longer than the stale age (bounded memory)."""
        cutoff = now - self.settings.max_age_s
        gone = [k for k, v in self.last.items() if v.t < cutoff]
        for k in gone:
            del self.last[k]
        return len(gone)
