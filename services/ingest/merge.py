"""The first merge: one observation per transponder and time step across stations.

A pure state machine: the caller passes the arrival time, nothing reads a clock.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from services.common.geodesy import haversine_scalar_m, region_of
from services.common.schemas import Observation

SOURCE_RANK = {"adsb": 0, "telemetry": 0, "mlat": 1, "ec": 2, "other": 3}
"""ADS-B over MLAT over the others, when two kinds of source are fresh."""


@dataclass
class MergeSettings:
    duplicate_window_s: float = 0.5
    max_age_s: float = 30.0
    max_future_s: float = 5.0
    tile_deg: float = 1.0
    priority_window_s: float = 3.0
    """A lower-priority source is dropped while a higher one reported within this."""
    speed_factor: float = 1.5
    speed_margin_ms: float = 60.0
    """Implied speed between two reports may exceed the reported one by factor and margin."""
    max_vertical_ms: float = 120.0
    """Implied vertical speed past this is an altitude jump."""
    min_check_s: float = 0.5
    """Reports closer in time than this are not checked for implied speed (position noise)."""


@dataclass
class _Last:
    obs: Observation
    implausible: int = 0
    """Reports refused in a row against this one; past RESET_AFTER the last one was the bad one."""

    @property
    def t(self) -> float:
        return self.obs.t


RESET_AFTER = 3


@dataclass
class Merger:
    """Accepts reports, drops duplicates, out-of-order and stale ones, batches by region."""

    settings: MergeSettings = field(default_factory=MergeSettings)
    last: dict[str, _Last] = field(default_factory=dict)
    pending: dict[str, list[Observation]] = field(default_factory=dict)
    dropped: Counter = field(default_factory=Counter)
    accepted: int = 0

    def offer(self, obs: Observation, now: float, station_at: tuple[float, float] | None = None,
              station_range_m: float = 0.0) -> str:
        """Merge one report; returns ``accepted`` or the reason it was dropped.

        Reasons starting ``implausible`` or ``out_of_range`` count against the
        station that sent the report (its health, and quarantine).
        """
        s = self.settings
        if now - obs.t > s.max_age_s:
            return self._drop("stale")
        if obs.t - now > s.max_future_s:
            return self._drop("future")
        if station_at is not None and station_range_m > 0:
            reach = haversine_scalar_m(station_at[0], station_at[1], obs.lat, obs.lon)
            if reach > station_range_m:
                return self._drop("out_of_range")
        prev = self.last.get(obs.id)
        if prev is not None:
            if abs(obs.t - prev.t) < s.duplicate_window_s:
                for station in obs.stations:
                    if station not in prev.obs.stations:
                        prev.obs.stations.append(station)
                return self._drop("duplicate")
            if obs.t < prev.t:
                return self._drop("out_of_order")
            dt = obs.t - prev.t
            rank, prev_rank = SOURCE_RANK.get(obs.source, 3), SOURCE_RANK.get(prev.obs.source, 3)
            if rank > prev_rank and dt < s.priority_window_s:
                return self._drop("lower_priority")
            if dt >= s.min_check_s and prev.implausible < RESET_AFTER:
                ground = haversine_scalar_m(prev.obs.lat, prev.obs.lon, obs.lat, obs.lon)
                allowed = max(obs.gs_ms, prev.obs.gs_ms) * s.speed_factor + s.speed_margin_ms
                if ground / dt > allowed:
                    prev.implausible += 1
                    return self._drop("implausible_speed")
                if abs(obs.alt_m - prev.obs.alt_m) / dt > s.max_vertical_ms:
                    prev.implausible += 1
                    return self._drop("implausible_altitude")
        self.last[obs.id] = _Last(obs)
        self.pending.setdefault(region_of(obs.lat, obs.lon, s.tile_deg), []).append(obs)
        self.accepted += 1
        return "accepted"

    def duplicate(self, ident: str, t: float, station: str) -> bool:
        """The cheap check before a full parse: a report of a time step already merged.

        Most of a grid's input is the same report from several stations; this
        lets them go for the price of two fields.
        """
        prev = self.last.get(ident)
        if prev is None or abs(t - prev.t) >= self.settings.duplicate_window_s:
            return False
        if station not in prev.obs.stations:
            prev.obs.stations.append(station)
        self.dropped["duplicate"] += 1
        return True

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
