"""Is every flying registered drone protected? The chain of its protection, link by link (pure).

A drone is ``protected`` only while every link of the chain that protects it
is whole for the airspace around it, as seen by deconflict in this cycle:

1. **surveillance**: an ingest instance has said within ``surveillance_max_age_s``
   that it runs (its main loop publishes :class:`Surveillance` four times a second,
   so a frozen or dead ingest goes silent), and the healthy stations it lists
   hear the drone's position and the airspace within ``coverage_margin_m`` of
   it (each station's position and range; a station configured without them
   hears nothing, unless configured to hear everywhere): a dead station beside
   the drone's leaves traffic from that side unheard until it is close;
2. **tracker**: the tracker shard of the drone's region published its twins
   within ``tracker_max_age_s``, and every other region within ``halo_m`` of the
   drone (whose traffic can reach it within the lookahead) is tracked: a
   shard owning it said so (:class:`Tracking`) within ``tracker_max_age_s``. A
   region's batches cannot tell this, since a shard publishes none for an empty
   region; no shard of the drone's own region or a neighbour's may say it is
   dropping observations (its twins miss reports however fresh they are); and
   each of those shards is fed: a status it sent ``tracker_max_age_s`` after a
   live ingest said it had sent observations there holds them
   (:class:`FeedWatch`: a shard that runs but hears nothing shows an empty sky);
3. **the drone's own position**: its twin was measured within
   ``protect_max_age_s``, and its link agent does not report the autopilot's
   position unusable (no fix, out of range, implausible: see the link agent);
4. **the command path**: the link agent's liveliness token is up, its link
   state is fresh and says the autopilot's heartbeat is heard, it echoes
   deconflict's signed heartbeats (so they reach it and pass its gate: a
   wrong key or a poisoned replay guard shows here), and the last command
   sent to it was answered (no result within ``ack_deadline_s``, or a result
   of ``timeout``, ``link_down``, ``replayed``, ``future``, ``bad_tag`` or
   ``expired`` after the last good one, breaks it; a command still without
   an answer when heartbeats sent after its deadline come back was lost on
   the way, and is counted and let go);
5. **clocks**: the clocks of the link agent, of the tracker of the drone's region
   and of every live ingest agree with deconflict's to ``clock_max_offset_s``
   (:class:`ClockWatch`, judged by the service beside the chain, which knows the
   senders): a drone's telemetry is stamped by its link agent, and a clock ahead
   makes a stale position look fresh and misplaces the drone;
6. **deconflict's own cycle**: its last cycle took no longer than
   ``cycle_budget_s`` (the service judges this beside the chain: its
   processing is part of ``response_time_s``); this runs in the cycle, so it
   cannot see its own death; the api watches deconflict's protection status
   instead (:func:`silent_deconflict`), and the link agent's dead-man's switch
   watches deconflict's heartbeats.

A broken link for longer than ``unprotected_after_s`` raises one
``unprotected`` alert naming every cause; a whole chain again, ``protected``
with how long the lapse lasted. A drone not yet seen protected (on the ground
before take-off) is listed unprotected in the status but not alerted on.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from services.common.geodesy import destination, haversine_m, haversine_scalar_m
from services.common.schemas import LinkState, StationStatus, Surveillance, Tracking, Twin
from services.common.shards import Ownership

BAD_RESULTS = frozenset({"timeout", "link_down", "replayed", "future", "bad_tag", "expired"})
"""Command results that say the command path does not work (the others are the autopilot's
own answers: it is there and talking)."""


@dataclass(frozen=True)
class ChainLimits:
    """Each link's tolerance (``deconflict.*`` in the configuration: their one home)."""

    surveillance_max_age_s: float
    tracker_max_age_s: float
    protect_max_age_s: float
    link_state_max_age_s: float
    ack_deadline_s: float
    coverage_margin_m: float

    @classmethod
    def of(cls, cfg) -> ChainLimits:
        """From a :class:`services.common.config.DeconflictConfig`."""
        return cls(cfg.surveillance_max_age_s, cfg.tracker_max_age_s, cfg.protect_max_age_s,
                   cfg.link_state_max_age_s, cfg.ack_deadline_s, cfg.coverage_margin_m)


@dataclass
class CommandPath:
    """What deconflict knows of one drone's command path: its heartbeats echoed back by the link
    agent (the round trip, gate included), its commands and their results."""

    unanswered: dict[str, float] = field(default_factory=dict)
    """Commands sent and not answered yet: id -> when sent."""
    last_good: float = 0.0
    last_bad: float = 0.0
    last_bad_result: str = ""
    first_beat: float = 0.0
    """When the first heartbeat went to the drone (the echo is awaited from then on)."""
    echo: float = 0.0
    """``t`` of the newest heartbeat the link agent says it accepted."""
    lost: int = 0
    """Commands never answered although later heartbeats came back: lost on the way."""
    mine: dict[str, float] = field(default_factory=dict)
    """Ids of the commands sent (the newest 256), to tell deconflict's results from others'."""

    def sent(self, ident: str, now: float) -> None:
        self.unanswered[ident] = now
        self.mine[ident] = now
        if len(self.mine) > 256:  # bounded: the oldest ids go
            for old in sorted(self.mine, key=self.mine.get)[:128]:
                del self.mine[old]

    def beat(self, now: float) -> None:
        if not self.first_beat:
            self.first_beat = now

    def echoed(self, t: float) -> None:
        self.echo = max(self.echo, t)

    def answered(self, ident: str, result: str, now: float) -> None:
        """A result for a command; only deconflict's own count (anyone's refused forgery, say a
        far-future seq, is the gate working, not the path failing)."""
        if ident not in self.mine:
            return
        self.unanswered.pop(ident, None)
        if result in BAD_RESULTS:
            self.last_bad, self.last_bad_result = now, result
        else:
            self.last_good = now

    def prune(self, deadline_s: float) -> int:
        """Let go of the commands lost on the way: unanswered although heartbeats came back
        over ``deadline_s`` after they were sent (counted in ``lost``). Returns how many."""
        gone = [ident for ident, sent in self.unanswered.items() if self.echo > sent + deadline_s]
        for ident in gone:
            del self.unanswered[ident]
        self.lost += len(gone)
        return len(gone)

    def problem(self, now: float, deadline_s: float) -> str:
        """'' when the path works, else why not (a pure query: :meth:`prune` lets the lost
        commands go first, or they count as unanswered)."""
        if self.first_beat and now - self.first_beat > deadline_s and now - self.echo > deadline_s:
            return ("the link agent echoes no heartbeat" if not self.echo else
                    f"the link agent echoed no heartbeat for {now - self.echo:.1f} s")
        oldest = min((sent for sent in self.unanswered.values() if self.echo <= sent + deadline_s),
                     default=None)
        if oldest is not None and now - oldest > deadline_s:
            return f"a command unanswered for {now - oldest:.1f} s"
        if self.last_bad > self.last_good:
            return f"last command {self.last_bad_result}"
        return ""


def covers(station: StationStatus, lat: float, lon: float) -> bool:
    """Whether the station hears the airspace at (lat, lon): within its range of its position,
    or anywhere when configured so. One without position or range covers nothing (it was taken
    to cover everything, and a drone far from every station was listed protected)."""
    if station.everywhere:
        return True
    if station.lat is None or station.lon is None or station.range_m <= 0:
        return False
    return haversine_scalar_m(station.lat, station.lon, lat, lon) <= station.range_m


COVERAGE_BEARINGS = 32
"""Bearings at which the airspace around a drone that no one station wholly covers is checked,
on the circle at the margin and at half of it (plus the drone's position): the stations'
discs together must cover each point. A gap between discs narrower than the spacing (about
1 km at a 5 km margin) can pass unseen."""
_COMPASS = ("north", "north-east", "east", "south-east", "south", "south-west", "west", "north-west")


class Coverage:
    """What the live ingests' stations hear, built once per judgement (a grid has hundreds of
    stations, a shard hundreds of drones): the healthy ones with a position and range as
    arrays, so a drone costs one vectorised distance to them all."""

    def __init__(self, now: float, reports: list[tuple[float, Surveillance]], max_age_s: float) -> None:
        live = [s for received, s in reports if now - received <= max_age_s]
        self.silent = ""
        """Why no ingest counts ('' while one is live)."""
        if not live:
            newest = max((received for received, _s in reports), default=None)
            self.silent = ("no ingest has ever reported" if newest is None
                           else f"ingest silent for {now - newest:.1f} s")
        self.stations = [st for s in live for st in s.stations]
        placed = [st for st in self.stations if st.healthy and st.lat is not None and st.lon is not None
                  and st.range_m > 0]
        self.everywhere = any(st.healthy and st.everywhere for st in self.stations)
        self.lat = np.array([st.lat for st in placed], dtype=float)
        self.lon = np.array([st.lon for st in placed], dtype=float)
        self.range_m = np.array([st.range_m for st in placed], dtype=float)

    def cause(self, lat: float, lon: float, margin_m: float) -> str:
        """'' when healthy stations hear (lat, lon) and the airspace within ``margin_m`` of it,
        else why not (no ingest, no station there, none healthy, or the first gap around it)."""
        if self.silent:
            return self.silent
        if self.everywhere:
            return ""
        beyond = haversine_m(lat, lon, self.lat, self.lon) - self.range_m  # < 0: inside a station's range
        if not (beyond <= 0).any():
            near = [st for st in self.stations if covers(st, lat, lon)]
            if not near:
                return "no station covers the drone's position"
            return "no healthy station covers the drone: " + ", ".join(f"{st.id} {st.reason}" for st in near[:4])
        if margin_m <= 0 or (beyond + margin_m <= 0).any():
            return ""  # the common case: one station hears all of it
        bearings = np.arange(COVERAGE_BEARINGS) * (360.0 / COVERAGE_BEARINGS)
        for fraction in (1.0, 0.5):
            plat, plon = destination(lat, lon, bearings, margin_m * fraction)
            out = (haversine_m(plat[:, None], plon[:, None], self.lat[None, :], self.lon[None, :])
                   - self.range_m[None, :]).min(axis=1)  # how far beyond the nearest healthy edge
            if (out <= 0).all():
                continue
            k = int(np.argmax(out))  # the point farthest beyond what is heard: the gap's middle
            where = f"{margin_m * fraction / 1000:.1f} km {_COMPASS[int((bearings[k] + 22.5) // 45) % 8]} of the drone"
            down = [st for st in self.stations if not st.healthy and covers(st, float(plat[k]), float(plon[k]))]
            return (f"no healthy station hears the airspace {where}" + (
                ": " + ", ".join(f"{st.id} {st.reason}" for st in down[:4]) if down else " (no station covers it)"))
        return ""


def name_regions(names: Sequence[str], most: int = 3) -> str:
    """'region a', or 'regions a, b, c and N more' (at most ``most`` named: a dead hash shard
    of small tiles leaves hundreds within a drone's reach)."""
    if len(names) == 1:
        return f"region {names[0]}"
    more = f" and {len(names) - most} more" if len(names) > most else ""
    return f"regions {', '.join(names[:most])}{more}"


class RegionWatch:
    """Which regions are tracked now, from every tracker shard's last status (one per judgement:
    each region is judged once however many drones reach it).

    A region is tracked while a shard owning it said so within ``max_age_s`` and no shard
    owning it that said so within ``max_age_s`` is dropping observations. When every region
    is tracked (a live ``*`` shard, or live hash shards ``0/n`` .. ``n-1/n``, and none
    shedding) :attr:`everywhere` says so, and nothing need be listed per drone."""

    def __init__(self, now: float, tracking: Sequence[tuple[float, Tracking, Ownership]], max_age_s: float):
        self.now = now
        self.tracking = tracking
        self.max_age_s = max_age_s
        fresh = [(st, owner) for received, st, owner in tracking if now - received <= max_age_s]
        self.live = bool(fresh)
        """Whether any shard said within ``max_age_s`` that it tracks."""
        whole = {owner.shard for _st, owner in fresh if owner.shard}
        self.everywhere = not any(st.shedding for st, _o in fresh) and (
            any(owner.everything for _st, owner in fresh)
            or any(all((k, n) in whole for k in range(n)) for _k, n in whole))
        self.gaps: dict[str, str] = {}

    def gap(self, region: str) -> str:
        """'' when tracked, else the cause with ``{}`` where the region is named."""
        if self.everywhere:
            return ""
        cause = self.gaps.get(region)
        if cause is None:
            covering = [(received, st) for received, st, owner in self.tracking if owner.owns(region)]
            fresh = [st for received, st in covering if self.now - received <= self.max_age_s]
            if not covering:
                cause = "no tracker for {}"
            elif not fresh:
                cause = f"tracker of {{}} silent for {self.now - max(r for r, _st in covering):.1f} s"
            elif any(st.shedding for st in fresh):
                cause = "tracker of {} behind (dropping observations)"
            else:
                cause = ""
            self.gaps[region] = cause
        return cause

    def causes(self, regions: Iterable[str], most: int = 3) -> list[str]:
        """The causes of the regions not tracked, each once, naming its regions (at most
        ``most`` of them: a dead hash shard of small tiles leaves hundreds within reach)."""
        if self.everywhere:
            return []
        by_cause: dict[str, list[str]] = {}
        for region in regions:
            cause = self.gap(region)
            if cause:
                by_cause.setdefault(cause, []).append(region)
        return [cause.format(name_regions(names, most)) for cause, names in by_cause.items()]

    def untracked(self, regions: Iterable[str]) -> set[str]:
        return set() if self.everywhere else {r for r in regions if self.gap(r)}


class FeedWatch:
    """Which regions' trackers are not fed: a live ingest said it had sent observations there
    (:attr:`Surveillance.published`) that the shard owning the region, in a status it sent
    well after, says it has not taken (:attr:`Tracking.heard`). One per judgement, over the
    regions ingest sent to (the airspace with traffic): in the common case nothing is starved
    and no drone pays anything.

    A tracker that runs but is not fed (an access rule or a route that drops observations
    only, a schema it cannot read) publishes fresh batches whose twins age out, and shows an
    empty sky: without this the drone under it is called protected.

    The rule. Ingest puts a batch before the status that lists it, so it has reached the
    fabric by the time deconflict receives that status (at ``r_s``). A tracker status
    received here ``slack_s`` or more after ``r_s`` must include it; one that does not is a
    shard that did not take it (the slack is the tracker's age limit: a shard that far behind
    is judged so elsewhere). So each shard's newest status is set against the newest ingest
    status received ``slack_s`` before it, and the times compared are both the ingest's own
    clock, so hosts' clocks never enter. A region traffic reaches now and then is not a false
    alarm: its last batch is what must have been taken, not a steady rate. Two shards owning a
    region (their batches are merged) feed it while either does; a region no live shard owns
    is :class:`RegionWatch`'s to name."""

    def __init__(self, now: float, sent: Mapping[str, Sequence[tuple[float, Surveillance]]],
                 tracking: Sequence[tuple[float, Tracking, Ownership]], live_s: float, slack_s: float):
        """``sent``: each ingest instance's statuses of the last seconds, oldest first, with when
        each arrived; ``live_s``: an ingest whose newest is older is dead (:class:`Coverage`
        says so) and asks nothing; ``slack_s``: as above, also the age of a live shard status."""
        self.starved: dict[str, tuple[str, float | None]] = {}
        """Region -> (the ingest instance whose observations its tracker lacks, the seconds of
        them it lacks: None when it has taken none)."""
        fed: set[str] = set()
        shards = [(received, st, owner) for received, st, owner in tracking if now - received <= slack_s]
        for instance, reports in sent.items():
            if not reports or now - reports[-1][0] > live_s:
                continue
            for received, st, owner in shards:
                base = next((r for rx, r in reversed(reports) if rx <= received - slack_s), None)
                if base is None:
                    continue  # not yet judged: no ingest status old enough to hold it to
                took = st.heard.get(instance, {})
                for region, put in base.published.items():
                    if not owner.owns(region):
                        continue
                    newest = took.get(region)
                    if newest is not None and newest >= put:
                        fed.add(region)
                    elif region not in self.starved:
                        self.starved[region] = (instance, None if newest is None else put - newest)
        for region in fed:
            self.starved.pop(region, None)

    def causes(self, regions: Iterable[str], most: int = 3) -> list[str]:
        """The causes of the starved ones among ``regions``, one per ingest instance."""
        if not self.starved:
            return []
        by_instance: dict[str, list[tuple[str, float | None]]] = {}
        for region in regions:
            if region in self.starved:
                instance, lag = self.starved[region]
                by_instance.setdefault(instance, []).append((region, lag))
        out = []
        for instance, named in by_instance.items():
            which = name_regions([r for r, _lag in named], most)
            lags = [lag for _r, lag in named if lag is not None]
            how = (f"it lacks the last {max(lags):.1f} s of ingest {instance}'s observations" if lags
                   else f"it has taken none of ingest {instance}'s observations")
            out.append(f"tracker of {which} not fed: {how}")
        return out


CLOCK_WINDOW_S = 10.0
"""The window over which each sender's least lag (arrival here minus its stamp) is kept."""


class ClockWatch:
    """How far each sender's clock is from this host's, from what it sends: the least of
    (arrival here - its own stamp) over the last ``CLOCK_WINDOW_S`` is its clock's offset
    behind ours plus the quickest delivery (milliseconds on a fabric; the least of many
    messages, so one held up says nothing).

    Why it matters. The chain's freshness is judged by arrival times here, but some stamps
    are used as they are: a drone's telemetry carries its link agent's clock (its twin's
    ``t_meas``, and the time the tracker fuses it at). A link agent whose clock has jumped 2 s
    ahead makes a 2 s old position look fresh and puts the drone 2 s behind where it is on its
    track (60 m at 30 m/s). Any message stamped ahead of our clock beyond a delivery is a clock
    ahead (nothing arrives before it was sent); stamps behind by more than the limit are a
    clock behind, or a path that slow every time, and either way the stamps cannot be trusted.
    A sender silent for the window asks nothing (its silence is judged elsewhere). Each
    sender's window is a monotonic queue of minima, so a message costs O(1)."""

    def __init__(self, max_offset_s: float, window_s: float = CLOCK_WINDOW_S) -> None:
        self.max_offset_s = max_offset_s
        self.window_s = window_s
        self.lags: dict[str, deque[tuple[float, float]]] = {}
        """Sender -> (arrival, lag) with rising lags and arrivals: the front is the window's least."""

    def heard(self, sender: str, stamp: float, received: float) -> None:
        lag = received - stamp
        q = self.lags.setdefault(sender, deque())
        while q and q[-1][1] >= lag:
            q.pop()
        q.append((received, lag))
        while received - q[0][0] > self.window_s:
            q.popleft()

    def lag(self, sender: str, now: float) -> float | None:
        """The least lag of the sender's messages within the window (None: none)."""
        q = self.lags.get(sender)
        while q and now - q[0][0] > self.window_s:
            q.popleft()
        return q[0][1] if q else None

    def cause(self, sender: str, now: float) -> str:
        """'' while the sender's clock agrees with ours to ``max_offset_s``, else why not."""
        lag = self.lag(sender, now)
        if lag is None or abs(lag) <= self.max_offset_s:
            return ""
        if lag < 0:
            return f"{sender}: its clock {-lag:.1f} s ahead of deconflict's"
        return f"{sender}: its stamps {lag:.1f} s behind deconflict's clock (its clock behind, or every message that late)"


@dataclass(frozen=True)
class TrackedRegions:
    """The regions tracked now, for conformance's "not heard" (a drone is said not heard only
    where a tracker would have heard it): those with a fresh batch, and those a live shard says
    it tracks (:class:`RegionWatch`), empty ones included; true while any tracker is live."""

    batches: frozenset[str]
    """Regions whose batch arrived within the tracker age limit."""
    regions: RegionWatch

    def __contains__(self, region: object) -> bool:
        return region in self.batches or (isinstance(region, str) and not self.regions.gap(region))

    def __bool__(self) -> bool:
        return bool(self.batches) or self.regions.live


def unheard_transponder(now: float, transponder: str, heard: float | None, silent_s: float,
                        flying_since: float | None = None) -> str:
    """Whether the grid does not hear a flying drone's own EC transponder ('' if it does):
    ``heard`` is when the last synchronisation report of it arrived (by this host's clock), None
    if none has; ``flying_since`` when this instance first saw the drone flying.

    The drone's transponder is the one aircraft whose presence over its stations is certain
    (``deconflict.transponder_silent_s``). One heard before and not for ``silent_s`` is flying
    where its stations hear nothing of it; one registered with a transponder and never heard in
    ``silent_s`` of flight is too (stations deaf since before it took off, out of their range,
    or its transponder off). A drone registered without a transponder is not judged."""
    if not transponder or silent_s <= 0:
        return ""
    if heard is None:
        if flying_since is None or now - flying_since <= silent_s:
            return ""
        return (f"the grid has never heard the drone's own transponder {transponder} in {now - flying_since:.1f} s "
                "of flight (no station over it hears it, or its transponder is off)")
    if now - heard <= silent_s:
        return ""
    return (f"the grid has not heard the drone's own transponder {transponder} for {now - heard:.1f} s "
            "(the stations over it deaf, or its transponder off)")


def chain_breaks(now: float, limits: ChainLimits, twin: Twin | None, tracker_rx: float | None,
                 surveillance: Coverage, link_token: bool,
                 link: tuple[float, LinkState] | None, path: CommandPath | None,
                 tracker_shedding: bool = False, near: Iterable[str] = (),
                 regions: RegionWatch | None = None, feeds: FeedWatch | None = None) -> list[str]:
    """Every broken link of one flying drone's protection chain, as causes ('' none: protected).

    ``surveillance``: what the live ingests' stations hear (:class:`Coverage`, built once for
    every drone judged now);
    ``tracker_rx``: when the tracker's last batch of the drone's region arrived;
    ``link``: the link agent's last :class:`LinkState` with when it arrived;
    ``tracker_shedding``: that batch says its shard is dropping observations (behind: its
    twins of the traffic around the drone miss reports, however fresh the batch is);
    ``near``: the regions within reach of the drone (its own is judged by its batch), judged
    by ``regions``; ``feeds``: whether the trackers of its own and those are fed."""
    causes: list[str] = []
    if twin is None:
        causes.append("no twin of the drone")
    else:
        age = now - twin.t_meas
        if age > limits.protect_max_age_s:
            causes.append(f"no fresh twin of the drone ({age:.1f} s old)")
        if tracker_rx is None:
            causes.append(f"no tracker for region {twin.region}")
        elif now - tracker_rx > limits.tracker_max_age_s:
            causes.append(f"tracker of region {twin.region} silent for {now - tracker_rx:.1f} s")
        elif tracker_shedding:
            causes.append(f"tracker of region {twin.region} behind (dropping observations)")
        if regions is not None:
            causes += regions.causes(r for r in near if r != twin.region)
        if feeds is not None:
            causes += feeds.causes([twin.region, *(r for r in near if r != twin.region)])
        cause = surveillance.cause(twin.lat, twin.lon, limits.coverage_margin_m)
        if cause:
            causes.append(cause)
    if not link_token:
        causes.append("no command link (link agent gone)")
    if link is None:
        causes.append("no link state from the link agent")
    else:
        received, state = link
        if now - received > limits.link_state_max_age_s:
            causes.append(f"link agent silent for {now - received:.1f} s")
        elif not state.connected:
            causes.append(f"autopilot not heard (heartbeat age {state.heartbeat_age_s:.1f} s)")
        if not state.position_ok:
            causes.append(f"no valid position: {state.position_problem or 'none yet'}")
    problem = path.problem(now, limits.ack_deadline_s) if path is not None else ""
    if problem:
        causes.append(f"command path: {problem}")
    return causes


@dataclass(frozen=True)
class ProtectionEvent:
    drone: str
    level: str
    """'unprotected' or 'protected'."""
    previous: str
    reason: str


@dataclass
class ProtectionWatch:
    """Turns each cycle's chain breaks into alerts, once per lapse and once per recovery."""

    after_s: float = 1.5
    last_protected: dict[str, float] = field(default_factory=dict)
    lapsed: dict[str, float] = field(default_factory=dict)
    """Drones alerted unprotected, with when they were last protected."""
    now_protected: set[str] = field(default_factory=set)
    """Drones protected in the last update."""
    causes: dict[str, str] = field(default_factory=dict)
    """The causes of each flying drone not protected in the last update."""

    def update(self, now: float, breaks: dict[str, list[str]]) -> list[ProtectionEvent]:
        """``breaks``: every flying drone, with the causes its chain is broken ([] when whole)."""
        self.now_protected = set()
        self.causes = {}
        events = []
        for drone in sorted(breaks):
            causes = breaks[drone]
            if not causes:
                if drone in self.lapsed:
                    gap = now - self.lapsed.pop(drone)
                    events.append(ProtectionEvent(drone, "protected", "unprotected",
                                                  f"protection restored after {gap:.1f} s"))
                self.last_protected[drone] = now
                self.now_protected.add(drone)
                continue
            self.causes[drone] = "; ".join(causes)
            since = self.last_protected.get(drone)
            if since is None or drone in self.lapsed or now - since <= self.after_s:
                continue
            self.lapsed[drone] = since
            events.append(ProtectionEvent(drone, "unprotected", "protected",
                                          f"{self.causes[drone]}: not protected"))
        for drone in set(self.last_protected) - set(breaks):
            self.last_protected.pop(drone, None)
            self.lapsed.pop(drone, None)
        return events


def silent_deconflict(now: float, flying: set[str], seen: dict[str, float], max_age_s: float
                      ) -> set[str]:
    """The flying drones that no deconflict instance has listed as protected within
    ``max_age_s`` (``seen``: drone -> when a protection status last listed it protected).
    Run by the api: deconflict cannot report its own death."""
    return {d for d in flying if now - seen.get(d, -1e18) > max_age_s}
