"""Who may send, how each station is doing, and fair intake (pure, time passed in).

A station is known by its source address (UDP, TCP) or by its feed key (zenoh),
or proves itself with a credential on a TCP stream. Its health: message rate,
last seen, estimated delay D_t, implausible reports. A station sending too
many implausible positions is quarantined for a while (as readsb does with
bad receivers): its reports are dropped, counted, and it shows in the status.
Intake is one bounded queue per station, drained round robin, so a flooding
station fills and overflows only its own queue.
"""

from __future__ import annotations

import hmac
import math
from collections import deque
from dataclasses import dataclass, field
from itertools import islice, repeat

import numpy as np

from services.common.config import StationConfig
from services.common.geodesy import haversine_m

RATE_SMOOTHING_S = 10.0
QUIET_CHECKED_S = 1.0
"""A station that has relayed no aircraft for this long has the aircraft heard around it noted
(:meth:`Stations.check_hearing`); one relaying is not looked at."""
AHEAD_TOLERANCE_S = 0.5
"""A report whose delay is this far below its station's measured floor is stamped ahead."""
FLOOR_RISE_S = 600.0
"""The floor follows a delay that grows for good (a slower path) with this time constant: per
second, not per report, so a busy station's floor stays its least delay. (Per report, as it
was, a station sending 60k reports a second had its floor at its mean delay within a second,
and its own least-delayed reports were then refused as stamped ahead: bench/ingest found it.)"""
COUNTED = frozenset({"out_of_range", "future", "late", "outvoted"})
"""Merge verdicts, besides ``implausible_*``, that count against the station that sent the report."""


def counts_against(outcome: str) -> bool:
    """Whether a verdict on a report is held against the station that sent it."""
    return outcome.startswith("implausible") or outcome in COUNTED


def relays(outcome: str) -> bool:
    """Whether a verdict says the station heard a live aircraft: any not held against it but a
    stale report (an old one proves nothing of its receiver now)."""
    return outcome != "stale" and not counts_against(outcome)


@dataclass
class Health:
    id: str
    records: int = 0
    accepted: int = 0
    implausible: int = 0
    dropped_flow: int = 0
    shed: int = 0
    """Records dropped unmerged for having waited past ``queue_wait_s`` (ingest was behind)."""
    shed_t: float = 0.0
    """When that last happened: the station counts as not healthy for ``station_silent_s`` after
    (its reports did not reach the tracker, however well it sends)."""
    rate_hz: float = 0.0
    last_seen: float = 0.0
    last_record_t: float = 0.0
    """When it last relayed an aircraft: a report the merge took (accepted, a copy of the one
    accepted, or one it had no use for but did not hold against it). Records merely received do
    not count: a dead receiver whose station sends junk, or stale or refused reports, is deaf
    too (``last_seen`` counts all it sends, keep-alives included)."""
    nearby: dict[str, float] = field(default_factory=dict)
    """While it relays nothing: the aircraft other stations heard well inside its range, with
    when (:meth:`Stations.check_hearing`); the evidence that it is deaf, not the sky empty."""
    delay_s: float = 0.0
    delay_floor: float | None = None
    """The lower envelope of (arrival - stamp): the station's clock offset plus its least delay,
    measured from its accepted reports. A report far below it was stamped ahead of the station's
    own habit (a clock jump, or a lie to win the merge)."""
    floor_t: float = 0.0
    """When the floor last moved."""
    quarantined_until: float = 0.0
    probation_until: float = 0.0
    """After a quarantine the station comes back on probation: its word alone starts no aircraft,
    a few bad reports quarantine it again (for twice as long), and it covers no drone."""
    quarantines: int = 0
    streak: int = 0
    """Quarantines in a row, each begun while on probation after the one before."""
    recent: deque = field(default_factory=lambda: deque(maxlen=100))
    """1 for each recent implausible report, 0 for each plausible one."""
    recent_bad: int = 0

    def plain(self, n: int) -> None:
        """``n`` reports in a row that say nothing against the station, at the price of one."""
        r = self.recent
        over = len(r) + n - r.maxlen
        if over > 0:
            self.recent_bad = 0 if over >= len(r) else self.recent_bad - sum(islice(r, over))
        r.extend(repeat(0, min(n, r.maxlen)))

    def took(self, delay_s: float, now: float) -> None:
        """One of the station's reports accepted: its delay and the delay floor follow."""
        self.accepted += 1
        self.delay_s += 0.05 * (delay_s - self.delay_s) if self.accepted > 1 else delay_s - self.delay_s
        if self.delay_floor is None or delay_s < self.delay_floor:
            self.delay_floor = delay_s
        else:
            # At most a second of rise per report: after a silence, one delayed report (a backlog
            # after a reconnection) must not lift the floor to its delay, or every report after it
            # would be "stamped ahead", refused, and never lower the floor again.
            self.delay_floor += min(1.0, now - self.floor_t) / FLOOR_RISE_S * (delay_s - self.delay_floor)
        self.floor_t = now

    def relayed(self, now: float) -> None:
        """The merge took one of its reports of an aircraft: it hears (not deaf)."""
        self.last_record_t = now
        self.nearby.clear()

    def seen(self, n: int, now: float) -> None:
        if self.last_seen:
            dt = max(now - self.last_seen, 1e-3)
            a = min(1.0, dt / RATE_SMOOTHING_S)
            self.rate_hz += a * (n / dt - self.rate_hz)
        self.last_seen = now
        self.records += n

    def status(self, now: float) -> dict:
        return {"id": self.id, "records": self.records, "accepted": self.accepted,
                "implausible": self.implausible, "dropped_flow": self.dropped_flow, "shed": self.shed,
                "rate_hz": round(self.rate_hz, 2), "last_seen": self.last_seen,
                "age_s": round(now - self.last_seen, 2) if self.last_seen else None,
                "delay_s": round(self.delay_s, 3),
                "delay_floor_s": round(self.delay_floor, 3) if self.delay_floor is not None else None,
                "quarantined": now < self.quarantined_until,
                "quarantined_until": self.quarantined_until, "quarantines": self.quarantines,
                "probation": self.quarantined_until <= now < self.probation_until}


@dataclass
class Stations:
    configs: list[StationConfig]
    quarantine_ratio: float = 0.2
    quarantine_min: int = 20
    quarantine_s: float = 300.0
    queue_limit: int = 20_000
    deaf_after_s: float = 0.0
    """As ``ingest.deaf_after_s`` (0 here: the service passes its configuration's)."""
    deaf_aircraft: int = 3
    deaf_radius_fraction: float = 0.5
    started: float | None = None
    """The first hearing check: a station silent since before it counts as quiet from then."""
    health: dict[str, Health] = field(default_factory=dict)
    queues: dict[str, deque] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.by_id = {c.id: c for c in self.configs}
        self.checked = [c for c in self.configs if c.placed and not c.everywhere]
        """The stations the deaf check can judge: those that hear a disc of airspace."""
        self.by_source = {c.source: c for c in self.configs if c.source}
        self.queued: dict[str, int] = {}
        for c in self.configs:
            self.health[c.id] = Health(c.id)
            self.queues[c.id] = deque()
            self.queued[c.id] = 0

    # -- who -----------------------------------------------------------------------------
    def by_address(self, ip: str, kind: str, datagram: bool = False) -> StationConfig | None:
        """The station that a datagram or connection from ``ip`` in format ``kind`` belongs to.
        A datagram's source address can be forged: only ``insecure`` stations are known by it."""
        c = self.by_source.get(ip)
        if c is None or c.format != kind or (datagram and not c.insecure):
            return None
        return c

    def key_of(self, station: str) -> bytes | None:
        """The datagram key of a keyed station (None: unknown or not keyed)."""
        c = self.by_id.get(station)
        return bytes.fromhex(c.key) if c is not None and c.key else None

    def heard(self, station: str, now: float) -> None:
        """A station's own ``!STATUS`` line: alive, even while it hears no aircraft."""
        self.health[station].last_seen = now

    def by_credential(self, token: str, kind: str) -> StationConfig | None:
        for c in self.configs:
            if c.credential and c.format == kind and hmac.compare_digest(c.credential, token):
                return c
        return None

    def by_feed_key(self, station: str) -> StationConfig | None:
        c = self.by_id.get(station)
        return c if c is not None and c.format == "zenoh" else None

    # -- intake --------------------------------------------------------------------------
    def enqueue(self, station: str, items: list, now: float, records: int | None = None) -> int:
        """Queue a station's entries; returns how many records overflowed its queue (dropped).

        ``records``: how many records the entries hold (default: one each); the
        queue limit counts records.
        """
        q = self.queues[station]
        h = self.health[station]
        per = (records or len(items)) / max(len(items), 1)
        h.seen(records or len(items), now)
        fits = int(self.queue_limit // per) if per else len(items)
        take = items[-fits:] if fits > 0 else []  # the newest, where even they do not all fit
        over = int((len(items) - len(take)) * per)
        # The oldest queued entries make room: a real-time feed's newest reports matter most.
        need = int(len(take) * per)
        while q and self.queued[station] + need > self.queue_limit:
            dropped = _records(q.popleft())
            self.queued[station] -= dropped
            over += dropped
        q.extend(take)
        self.queued[station] += need
        h.dropped_flow += over
        return over

    def drain(self, budget: int, now: float | None = None, max_wait_s: float = math.inf
              ) -> tuple[list[tuple[str, object]], int]:
        """Up to ``budget`` queued entries, round robin over the stations; and how many records
        were dropped unmerged for having waited longer than ``max_wait_s`` since they arrived
        (an entry's last element is its arrival time)."""
        out: list[tuple[str, object]] = []
        stale = 0
        oldest = -math.inf if now is None else now - max_wait_s
        active = [s for s, q in self.queues.items() if q]
        while active and len(out) < budget:
            share = max(1, (budget - len(out)) // len(active))
            still = []
            for s in active:
                q = self.queues[s]
                taken = 0
                while q and taken < share:
                    entry = q.popleft()
                    n = _records(entry)
                    self.queued[s] -= n
                    if isinstance(entry, tuple) and entry[-1] < oldest:
                        stale += n
                        h = self.health[s]
                        h.shed += n
                        h.shed_t = now
                        continue
                    out.append((s, entry))
                    taken += 1
                if q:
                    still.append(s)
            active = still
        return out, stale

    # -- health --------------------------------------------------------------------------
    def quarantined(self, station: str, now: float) -> bool:
        return now < self.health[station].quarantined_until

    def stamped_ahead(self, station: str, delay_s: float) -> bool:
        """Stamped further ahead than this station's measured delay allows."""
        floor = self.health[station].delay_floor
        return floor is not None and delay_s < floor - AHEAD_TOLERANCE_S

    def on_probation(self, station: str, now: float) -> bool:
        h = self.health[station]
        return h.quarantined_until <= now < h.probation_until

    def judged(self, station: str, outcome: str, delay_s: float, now: float) -> None:
        """Record the merge's verdict on one of the station's reports."""
        h = self.health[station]
        if not counts_against(outcome):
            h.plain(1)
            if outcome == "accepted":
                h.took(delay_s, now)
            if relays(outcome):
                h.relayed(now)
            return
        if len(h.recent) == h.recent.maxlen:
            h.recent_bad -= h.recent[0]
        h.recent.append(1)
        h.implausible += 1
        h.recent_bad += 1
        probation = self.on_probation(station, now)
        needed = max(3, self.quarantine_min // 4) if probation else self.quarantine_min
        if (len(h.recent) >= needed and h.recent_bad / len(h.recent) > self.quarantine_ratio
                and now >= h.quarantined_until):
            # Each quarantine in a row (on probation) lasts twice the one before, up to an hour.
            h.streak = h.streak + 1 if probation else 1
            span = min(self.quarantine_s * 2 ** (h.streak - 1), 3600.0)
            h.quarantines += 1
            h.quarantined_until = now + span
            h.probation_until = h.quarantined_until + self.quarantine_s
            h.recent.clear()
            h.recent_bad = 0

    def judged_many(self, station: str, outcomes: list[str], delays: list[float], now: float,
                    copies: int = 0) -> None:
        """:meth:`judged` of many verdicts, in their order, after ``copies`` duplicates: the
        plain ones in runs (a datagram's worth costs about one), the bad ones each in full."""
        h = self.health[station]
        if copies or any(relays(o) for o in outcomes):
            h.relayed(now)
        run = copies
        for outcome, delay in zip(outcomes, delays, strict=True):
            if outcome == "accepted":
                h.took(delay, now)
            elif counts_against(outcome):
                if run:
                    h.plain(run)
                    run = 0
                self.judged(station, outcome, delay, now)
                continue
            run += 1
        if run:
            h.plain(run)

    def quiet_s(self, station: str, now: float) -> float:
        """How long the station has relayed no aircraft (since the first hearing check at most:
        ``started``, which this sets)."""
        if self.started is None:
            self.started = now
        return now - max(self.health[station].last_record_t, self.started)

    def quiet(self, now: float) -> bool:
        """Whether any placed station has relayed no aircraft for ``QUIET_CHECKED_S`` (only then
        is :meth:`check_hearing` worth its look at the live aircraft)."""
        return self.deaf_after_s > 0 and any(self.quiet_s(c.id, now) >= QUIET_CHECKED_S for c in self.checked)

    def check_hearing(self, now: float, ids: list[str], lat: np.ndarray, lon: np.ndarray,
                      by: list[list[str]]) -> None:
        """Note, for each placed station that has relayed no aircraft for a second or more, which
        of the aircraft other stations hear now (``ids`` at ``lat``, ``lon``, reported by ``by``:
        the merge's live reports) are within ``deaf_radius_fraction`` of its range: if they pile
        up while it stays quiet, it is deaf (:meth:`deaf`). Stations that relay are not looked
        at, so a healthy grid pays nothing; one station alone over its airspace cannot be checked."""
        if self.deaf_after_s <= 0 or not ids:
            return
        for c in self.checked:
            if self.quiet_s(c.id, now) < QUIET_CHECKED_S:
                continue
            h = self.health[c.id]
            inside = haversine_m(c.lat, c.lon, lat, lon) <= self.deaf_radius_fraction * c.range_m
            for k in np.flatnonzero(inside).tolist():
                if c.id not in by[k]:  # its own last word on it is no evidence against it
                    h.nearby[ids[k]] = now
            if len(h.nearby) > 4 * self.deaf_aircraft:  # bounded: only the recent ones matter
                h.nearby = {i: t for i, t in h.nearby.items() if now - t <= self.deaf_after_s}

    def deaf(self, station: str, now: float) -> str:
        """'' unless the station is deaf: nothing relayed for ``deaf_after_s`` while others heard
        ``deaf_aircraft`` or more well inside its range meanwhile; else why."""
        h, c = self.health[station], self.by_id.get(station)
        if self.deaf_after_s <= 0 or self.started is None or c is None:
            return ""
        quiet = self.quiet_s(station, now)
        if quiet < self.deaf_after_s:
            return ""
        heard = sum(1 for t in h.nearby.values() if now - t <= self.deaf_after_s)
        if heard < self.deaf_aircraft:
            return ""
        return (f"deaf: relayed no aircraft for {quiet:.0f} s while other stations heard {heard} within "
                f"{self.deaf_radius_fraction * c.range_m / 1000:.0f} km of it")

    def judge_health(self, station: str, now: float, silent_s: float) -> tuple[bool, str]:
        """(healthy, why not): heard within ``silent_s``, not quarantined, not deaf (:meth:`deaf`),
        and none of its reports dropped for ingest's overload within ``silent_s``."""
        h = self.health[station]
        if now < h.quarantined_until:
            return False, "quarantined"
        if now < h.probation_until:
            return False, "on probation"
        if not h.last_seen:
            return False, "never heard"
        if now - h.last_seen > silent_s:
            return False, f"silent for {now - h.last_seen:.1f} s"
        if h.shed_t and now - h.shed_t <= silent_s:
            return False, "overload: ingest is behind, its reports waited too long and were dropped"
        deaf = self.deaf(station, now)
        if deaf:
            return False, deaf
        return True, ""

    def status(self, now: float) -> list[dict]:
        """Each station's health, with where it is and its range when configured."""
        out = []
        for h in self.health.values():
            c = self.by_id.get(h.id)
            place = {"lat": c.lat, "lon": c.lon, "range_m": c.range_m} if c is not None else {}
            out.append({**h.status(now), **place})
        return out


def _records(entry: object) -> int:
    """Records in a queue entry: ``(kind, [records], t)`` holds several."""
    if isinstance(entry, tuple) and len(entry) == 3 and isinstance(entry[1], list):
        return len(entry[1])
    return 1
