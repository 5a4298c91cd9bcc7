"""The first merge: one observation per transponder and time step across stations.

A pure state machine: the caller passes the arrival time, nothing reads a clock.
"""

from __future__ import annotations

import math
from collections import Counter, OrderedDict
from dataclasses import dataclass, field

import numpy as np

from services.common.geodesy import (
    haversine_m,
    haversine_scalar_m,
    plane_destination,
    plane_offset_m,
    region_of,
    regions_of,
)
from services.common.schemas import Observation

SOURCE_RANK = {"adsb": 0, "telemetry": 0, "mlat": 1, "ec": 2, "rid": 2, "other": 3}
"""ADS-B over MLAT over the others, when two kinds of source are fresh."""


@dataclass
class MergeSettings:
    duplicate_window_s: float = 0.5
    max_age_s: float = 30.0
    max_future_s: float = 0.5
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
    confirmed: bool = False
    """A second report agreed with it (or it came after a refused run): not tentative."""
    refused: list[Observation] = field(default_factory=list)
    """Reports refused against this one, one per time step: RESET_AFTER of them that agree with
    each other are the truth (the aircraft is really there, this one was the bad one)."""
    heard: dict[str, Observation] = field(default_factory=dict)
    """Each station's last taken report of this aircraft: the consensus."""
    contested: list[Observation] = field(default_factory=list)
    """Copies of this time step that disagree with the accepted one."""
    raw: str = ""
    """The accepted record's text after its time field (id, receiver and all it says): a record
    of the same time step with this very text is a copy (``Merger.copies``)."""
    row: list[float] | None = None
    """``obs`` as the merge's columns (:func:`_row`), kept when the columns accepted it."""

    @property
    def t(self) -> float:
        return self.obs.t


RESET_AFTER = 3
UNKNOWN_SPEED_MS = 340.0
"""Implied-speed bound when neither report gives a velocity (an SBS position before its velocity)."""
MAX_ACCEL_MS2 = 30.0
"""3 g: more than airliners, light aircraft and drones manoeuvre."""
VELOCITY_ERROR_MS = 10.0
POSITION_ERROR_M = 150.0
"""What two reports' velocity and positions may be off by (ADS-B NACv/NACp classes, MLAT)."""
CONSENSUS_WINDOW_S = 2.5
"""Other stations' reports this recent take part in the vote on a report."""
CONSENSUS_TOLERANCE_M = 300.0
CONSENSUS_TOLERANCE_V_M = 150.0
"""Two stations' reports of one aircraft, brought to one time, agree within these (ADS-B
position and altitude errors, the dead reckoning over the window, MLAT's larger error)."""
BATCH_MIN = 8
"""Fewer reports than this are merged one by one (the columns would cost more than they save)."""


def _row(o: Observation) -> tuple:
    """A report's numbers as :meth:`Merger.offer_many` reads them, in this order."""
    return (o.t, o.lat, o.lon, o.alt_m, o.gs_ms, o.track_deg, o.vs_ms, o.velocity_known,
            SOURCE_RANK.get(o.source, 3), o.source == "mlat")


def _dead_reckon(o: Observation, t: float) -> tuple[float, float, float]:
    """Where report ``o`` puts the aircraft at ``t`` (its own velocity, when it gave one)."""
    dt = t - o.t
    if not o.velocity_known or dt == 0:
        return o.lat, o.lon, o.alt_m
    trk = math.radians(o.track_deg)
    lat, lon = plane_destination(o.lat, o.lon, o.gs_ms * dt * math.sin(trk), o.gs_ms * dt * math.cos(trk))
    return lat, lon, o.alt_m + o.vs_ms * dt


def agree(a: Observation, b: Observation) -> bool:
    """Whether two reports of one aircraft, ``b`` brought to ``a``'s time, are within the
    tolerances (flat-earth distance: they are a few hundred metres apart at most when they do)."""
    if a.lat == b.lat and a.lon == b.lon and a.alt_m == b.alt_m:
        return True  # copies of one broadcast: most of a grid's reports
    lat, lon, alt = _dead_reckon(b, a.t)
    if abs(a.alt_m - alt) > CONSENSUS_TOLERANCE_V_M:
        return False
    de, dn = plane_offset_m(lat, lon, a.lat, a.lon)
    return de * de + dn * dn <= CONSENSUS_TOLERANCE_M * CONSENSUS_TOLERANCE_M


@dataclass
class Merger:
    """Accepts reports, drops duplicates, out-of-order and stale ones, batches by region."""

    settings: MergeSettings = field(default_factory=MergeSettings)
    last: OrderedDict[str, _Last] = field(default_factory=OrderedDict)
    """Each transponder's last accepted report, oldest first (a new one moves it to the end):
    expiry pops from the front and stops at the first fresh one, so its cost is what expires,
    not every transponder remembered (the issue measured 80 ms a flush at 200k)."""
    pending: dict[str, list[Observation]] = field(default_factory=dict)
    dropped: Counter = field(default_factory=Counter)
    accepted: int = 0
    copies: dict[str, _Last] = field(default_factory=dict)
    """Each accepted record's text after its time field -> its entry: the copy check's index."""
    overturned: list[str] = field(default_factory=list)
    """Stations whose accepted report the later copies of its time step outvoted: the caller
    holds each against its station (``outvoted``) and clears the list."""

    def offer(self, obs: Observation, now: float, station_at: tuple[float, float] | None = None,
              station_range_m: float = 0.0, may_start: bool = True, raw: str = "") -> str:
        """Merge one report; returns ``accepted`` or the reason it was dropped.

        Reasons starting ``implausible``, and ``out_of_range``, ``future``, ``outvoted``,
        count against the station that sent the report (its health, and quarantine).
        ``may_start``: False for a station on probation, whose word alone starts no aircraft;
        ``raw``: the record's text after its time field, for the cheap duplicate check.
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
        if prev is None:
            if not may_start:
                return self._drop("probation")
            return self._accept(_Last(obs, heard={st: obs for st in obs.stations}, raw=raw))
        station = obs.stations[0] if obs.stations else ""
        on_track = agree(obs, prev.obs)
        if not on_track and self._outvoted(prev, obs, station):  # a vote only where it disagrees
            return self._drop("outvoted")
        outcome = self._judge(prev, obs, on_track)
        if outcome in ("accepted", "duplicate"):  # only what was taken has a say in the vote
            entry = self.last[obs.id]
            entry.heard[station] = obs
            if outcome == "accepted":
                self._set_raw(entry, raw)
        return outcome

    def offer_many(self, batch: list[Observation], now: float,
                   station_at: tuple[float, float] | None = None, station_range_m: float = 0.0,
                   may_start: bool = True, raws: list[str] | None = None) -> list[str]:
        """:meth:`offer` of many reports (one station's datagram), with the very same verdicts
        and the same state after (the tests hold the two to it on streams with glitches,
        copies, rogue stations and reordering).

        The common case is checked as numpy columns: a report of a known aircraft, a new time
        step, on the track its last report gives (so no vote is needed), plausible, from a
        source at least as good. Those are accepted at once (and confirm a tentative aircraft,
        as :meth:`offer` does: whether the last report was confirmed matters only when the new
        one is implausible). Every other report, and any
        report of an aircraft already in the batch, goes through :meth:`offer` afterwards, in
        the batch's order: each aircraft's reports are still judged in their order.
        """
        n = len(batch)
        raws = raws if raws is not None else [""] * n
        if n < BATCH_MIN:
            return [self.offer(o, now, station_at, station_range_m, may_start, r)
                    for o, r in zip(batch, raws, strict=True)]
        get = self.last.get
        ids = [o.id for o in batch]
        prevs = [get(i) for i in ids]
        if len(set(ids)) == n:  # the common case: each aircraft once in the datagram
            cand = [k for k, p in enumerate(prevs) if p is not None]
        else:
            named: set[str] = set()
            cand = []
            for k, (i, p) in enumerate(zip(ids, prevs, strict=True)):
                if p is not None and i not in named:
                    cand.append(k)
                named.add(i)
        outcomes = [""] * n
        if cand:
            cols = np.array([_row(batch[k]) for k in cand], dtype=float)
            fast = self._fast_accepts(cols, np.array([prevs[k].row or _row(prevs[k].obs) for k in cand],
                                                     dtype=float), now, station_at, station_range_m)
            picked = np.flatnonzero(fast)
            taken = [cand[i] for i in picked.tolist()]
            self._accept_many([batch[k] for k in taken], [prevs[k] for k in taken],
                              [raws[k] for k in taken], cols[picked])
            for k in taken:
                outcomes[k] = "accepted"
        for k in range(n):
            if not outcomes[k]:
                outcomes[k] = self.offer(batch[k], now, station_at, station_range_m, may_start, raws[k])
        return outcomes

    def _fast_accepts(self, cols: np.ndarray, prev: np.ndarray, now: float,
                      station_at: tuple[float, float] | None, station_range_m: float) -> np.ndarray:
        """Which reports :meth:`offer` would accept straight away against their aircraft's
        last report, as one numpy pass (the same tests, in columns): ``cols`` and
        ``prev`` are the reports' and the last reports' rows (:func:`_row`)."""
        s = self.settings
        t, lat, lon, alt, gs, _trk, _vs, vk, rank, _mlat = cols.T
        pt, plat, plon, palt, pgs, ptrk, pvs, pvk, prank, pmlat = prev.T
        vk, pvk, pmlat = vk > 0, pvk > 0, pmlat > 0
        dt = t - pt
        ok = ((now - t <= s.max_age_s) & (t - now <= s.max_future_s)
              & (np.abs(dt) >= s.duplicate_window_s) & (dt >= 0)
              & ((rank <= prank) | (dt >= s.priority_window_s)))
        if station_at is not None and station_range_m > 0:
            ok &= haversine_m(station_at[0], station_at[1], lat, lon) <= station_range_m
        # agree(obs, prev): the last report dead reckoned to this one's time.
        moved = np.where(pvk, pgs * dt, 0.0)
        trk = np.radians(ptrk)
        dr_lat, dr_lon = plane_destination(plat, plon, moved * np.sin(trk), moved * np.cos(trk))
        dr_alt = np.where(pvk, palt + pvs * dt, palt)
        de, dn = plane_offset_m(dr_lat, dr_lon, lat, lon)
        ok &= (((lat == plat) & (lon == plon) & (alt == palt))
               | ((np.abs(alt - dr_alt) <= CONSENSUS_TOLERANCE_V_M)
                  & (de * de + dn * dn <= CONSENSUS_TOLERANCE_M * CONSENSUS_TOLERANCE_M)))
        # _implausible(prev, obs, dt), where the gap is long enough to check.
        with np.errstate(divide="ignore", invalid="ignore"):
            fastest = np.maximum(np.where(pvk, pgs, -np.inf), np.where(vk, gs, -np.inf))
            allowed = np.where(pvk | vk, fastest, UNKNOWN_SPEED_MS) * s.speed_factor + s.speed_margin_ms
            bad = haversine_m(plat, plon, lat, lon) / dt > allowed
            reach = 0.5 * MAX_ACCEL_MS2 * dt * dt + VELOCITY_ERROR_MS * dt + POSITION_ERROR_M
            bad |= pvk & ~pmlat & (haversine_m(dr_lat, dr_lon, lat, lon) > reach)
            bad |= np.abs(alt - palt) / dt > s.max_vertical_ms
        ok &= (dt < s.min_check_s) | ~bad
        return ok

    def _accept_many(self, obs: list[Observation], prevs: list[_Last], raws: list[str],
                     cols: np.ndarray) -> None:
        """What :meth:`offer` does with a report it accepts on track, for many."""
        regions = regions_of(cols[:, 1], cols[:, 2], self.settings.tile_deg)
        last, pending = self.last, self.pending
        for o, entry, raw, region, row in zip(obs, prevs, raws, regions, cols.tolist(), strict=True):
            # The entry goes on with the new report: what a new _Last(o, confirmed=True,
            # heard=entry.heard) is, without making one.
            entry.obs, entry.confirmed, entry.row = o, True, row
            self._set_raw(entry, raw)
            if entry.refused:
                entry.refused = []
            if entry.contested:
                entry.contested = []
            entry.heard[o.stations[0] if o.stations else ""] = o
            last.move_to_end(o.id)
            pending.setdefault(region, []).append(o)
        self.accepted += len(obs)

    def _judge(self, prev: _Last, obs: Observation, on_track: bool) -> str:
        s = self.settings
        if abs(obs.t - prev.t) < s.duplicate_window_s:
            if not on_track:
                self._contest(prev, obs)
            for st in obs.stations:
                if st not in prev.obs.stations:
                    prev.obs.stations.append(st)
            return self._drop("duplicate")
        if obs.t < prev.t:
            return self._drop("out_of_order")
        dt = obs.t - prev.t
        rank, prev_rank = SOURCE_RANK.get(obs.source, 3), SOURCE_RANK.get(prev.obs.source, 3)
        if rank > prev_rank and dt < s.priority_window_s:
            return self._drop("lower_priority")
        if dt >= s.min_check_s:
            why = self._implausible(prev.obs, obs, dt)
            if why:
                if not prev.confirmed:  # a tentative first report: it may be the bad one
                    return self._accept(_Last(obs, heard=prev.heard), reason="accepted")
                return self._refuse(prev, obs, why)
        prev.refused = []
        return self._accept(_Last(obs, confirmed=True, heard=prev.heard))

    def _implausible(self, a: Observation, b: Observation, dt: float) -> str:
        s = self.settings
        speeds = [o.gs_ms for o in (a, b) if o.velocity_known]
        allowed = (max(speeds) if speeds else UNKNOWN_SPEED_MS) * s.speed_factor + s.speed_margin_ms
        if haversine_scalar_m(a.lat, a.lon, b.lat, b.lon) / dt > allowed:
            return "implausible_speed"
        if a.velocity_known and a.source != "mlat":
            # Where the earlier report's own velocity puts the aircraft now: no aircraft strays
            # further from that than MAX_ACCEL allows, beyond the reports' errors (over a 10 s gap
            # the implied-speed rule alone let a 2-4 km glitch through).
            lat, lon, _alt = _dead_reckon(a, b.t)
            reach = 0.5 * MAX_ACCEL_MS2 * dt * dt + VELOCITY_ERROR_MS * dt + POSITION_ERROR_M
            if haversine_scalar_m(lat, lon, b.lat, b.lon) > reach:
                return "implausible_track"
        if abs(b.alt_m - a.alt_m) / dt > s.max_vertical_ms:
            return "implausible_altitude"
        return ""

    def _refuse(self, prev: _Last, obs: Observation, why: str) -> str:
        """Refused against the last accepted report; RESET_AFTER refused time steps that agree with
        each other (not copies of one: each must be a step later) replace it."""
        run = prev.refused
        if run and obs.t - run[-1].t < self.settings.duplicate_window_s:
            return self._drop(why)  # another copy of a time step already refused
        if run and (self._implausible(run[-1], obs, obs.t - run[-1].t) or not agree(obs, run[-1])):
            run.clear()
        run.append(obs)
        if len(run) < RESET_AFTER:
            return self._drop(why)
        return self._accept(_Last(obs, confirmed=True, heard=prev.heard))

    def _contest(self, prev: _Last, obs: Observation) -> None:
        """A copy of the accepted report's time step that disagrees with it. Two from other
        stations that agree with each other overturn it: the track goes on from theirs (so the
        reports after a glitch are not blamed for it) and its station is held to account. The
        accepted one is already published; the tracker's gate is what keeps it out of a twin."""
        prev.contested.append(obs)
        accepted_by = prev.obs.stations[0] if prev.obs.stations else ""
        for i, a in enumerate(prev.contested):
            for b in prev.contested[i + 1:]:
                if a.stations[:1] != b.stations[:1] and agree(a, b):
                    self.overturned.append(accepted_by)
                    self.dropped["overturned"] += 1
                    heard = {k: v for k, v in prev.heard.items() if k != accepted_by}
                    self._store(_Last(obs, confirmed=prev.confirmed, heard=heard))
                    return

    def _outvoted(self, prev: _Last, obs: Observation, station: str) -> bool:
        """Two or more other stations heard this aircraft lately, and agree with each other but
        not with this report: the report is wrong, whatever its time stamp says."""
        others = [o for st, o in prev.heard.items()
                  if st != station and abs(obs.t - o.t) <= CONSENSUS_WINDOW_S]
        if len(others) < 2:
            return False
        against = [o for o in others if not agree(obs, o)]
        if len(against) * 2 <= len(others):
            return False
        return any(agree(a, b) for i, a in enumerate(against) for b in against[i + 1:])

    def _accept(self, entry: _Last, reason: str = "accepted") -> str:
        obs = entry.obs
        self._store(entry)
        self.pending.setdefault(region_of(obs.lat, obs.lon, self.settings.tile_deg), []).append(obs)
        self.accepted += 1
        return reason

    def take_copies(self, lines: list[str], station: str) -> tuple[list[str], list[str], int]:
        """The cheap check before a full parse, over a datagram's lines: a record of a time step
        already merged whose text after the time field (id, receiver, all it says of the
        aircraft) is the accepted record's is a copy. Returns the lines still to parse, the text
        after the time field of each (``raw`` for :meth:`offer`), and how many were copies.

        Most of a grid's input is the same report from several stations (they decode the same
        broadcast); this lets them go for the price of a partition and one look-up, and counts
        each station's word in the vote. A copy that says anything else (or writes the id in
        another case) is parsed and judged in full.
        """
        window, get = self.settings.duplicate_window_s, self.copies.get
        fresh: list[str] = []
        raws: list[str] = []
        copies = 0
        for line in lines:
            stamp, _, raw = line.partition(",")
            prev = get(raw)
            if prev is not None:
                try:
                    same_step = abs(float(stamp) - prev.obs.t) < window
                except ValueError:
                    same_step = False
                if same_step:
                    prev.heard[station] = prev.obs
                    if station not in prev.obs.stations:
                        prev.obs.stations.append(station)
                    copies += 1
                    continue
            fresh.append(line)
            raws.append(raw)
        self.dropped["duplicate"] += copies
        return fresh, raws, copies

    def _set_raw(self, entry: _Last, raw: str) -> None:
        """The entry's accepted text is ``raw`` now: copies of it find it, not of the one before."""
        if entry.raw and self.copies.get(entry.raw) is entry:
            del self.copies[entry.raw]
        entry.raw = raw
        if raw:
            self.copies[raw] = entry

    def _drop(self, reason: str) -> str:
        self.dropped[reason] += 1
        return reason

    def take_batches(self) -> dict[str, list[Observation]]:
        """The observations accepted since the last call, per region."""
        out, self.pending = self.pending, {}
        return out

    def _store(self, entry: _Last) -> None:
        old = self.last.get(entry.obs.id)
        if old is not None and old is not entry and old.raw and self.copies.get(old.raw) is old:
            del self.copies[old.raw]
        self.last[entry.obs.id] = entry
        self.last.move_to_end(entry.obs.id)
        if entry.raw:
            self.copies[entry.raw] = entry

    def live(self, now: float, within_s: float) -> tuple[list[str], np.ndarray, np.ndarray, list[list[str]]]:
        """The transponders whose last accepted report is within ``within_s`` of ``now``: ids,
        where, and the stations that reported that time step (newest first, from the end of
        :attr:`last`, which is in the order of acceptance: the cost is theirs only, and a late
        report accepted lately ends the scan early, which leaves some out, never adds one)."""
        ids, lat, lon, by = [], [], [], []
        for ident in reversed(self.last):
            o = self.last[ident].obs
            if now - o.t > within_s:
                break
            ids.append(ident)
            lat.append(o.lat)
            lon.append(o.lon)
            by.append(o.stations)
        return ids, np.array(lat, dtype=float), np.array(lon, dtype=float), by

    def expire(self, now: float) -> int:
        """Forget transponders silent for longer than the stale age (bounded memory), oldest
        first. Entries are in the order they were accepted, and a report is accepted at most
        ``max_age_s`` late, so an entry may outlive its cutoff by up to that (bounded), while
        each call costs only what it expires plus one look at the next entry."""
        cutoff = now - self.settings.max_age_s
        gone = 0
        while self.last:
            ident, entry = next(iter(self.last.items()))
            if entry.t >= cutoff:
                break
            del self.last[ident]
            if entry.raw and self.copies.get(entry.raw) is entry:
                del self.copies[entry.raw]
            gone += 1
        return gone
