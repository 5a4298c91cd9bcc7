"""``dacm tracker``: observations and telemetry in, twins out per region, snapshot queryable.

Shards own regions (``--regions`` or ``--shard k/n``). Shards of one group own
the same regions: all of them keep their twins warm from the same feed, and
the one whose liveliness token is oldest publishes. When it goes, the next
takes over at its next publish cycle, with every twin already in hand. A twin
that flies out of the shard's regions is handed to the owner of the region
it entered, filter state and all.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time

import zenoh
from prometheus_client import Counter, Gauge

from services.common.config import Settings
from services.common.geodesy import region_of
from services.common.keys import Keys
from services.common.logs import log
from services.common.registry import RegistryView
from services.common.runtime import handle_until, next_slot, settle_gc
from services.common.schemas import (
    HEARD_KEPT_S,
    DecodeError,
    ObsBatch,
    Observation,
    Telemetry,
    Tracking,
    TwinHandoff,
    decode,
    encode,
)
from services.common.session import is_delete, open_session, to_queue, to_stamped_queue
from services.tracker.shards import Election, Ownership
from services.tracker.twins import TwinTable, nearest_first

logger = logging.getLogger("dacm.tracker")

UPDATES = Counter("dacm_tracker_updates_total", "Measurements fused")
REJECTED = Counter("dacm_tracker_rejected_total", "Messages not fused", ["reason"])
TWINS = Gauge("dacm_tracker_twins", "Twins held by this shard")
SHED = Counter("dacm_tracker_shed_batches_total",
               "Observation batches dropped undecoded for having waited past tracker.queue_wait_s")
SHEDDING_HOLD_S = 2.0
"""After dropping observation batches the shard says ``shedding`` in its twin batches this long:
its twins miss reports, and the drones of its regions are not called protected meanwhile."""
URGENT = Counter("dacm_tracker_urgent_twins_total", "Twins published at once through the fast lane")
ACTIVE = Gauge("dacm_tracker_active", "1 when this shard is its group's active publisher")
HANDOFFS = Counter("dacm_tracker_handoffs_total", "Twins handed over at region borders",
                   ["direction"])


ELECTION_GRACE_S = 1.0
"""A shard that has just started stands by this long: the liveliness history of the
group's other members reaches it first, so it does not publish beside the active one."""
PENDING_MAX_OBS = 4_000
"""Observations decoded and held before they are fused even though more messages wait."""
HANDOFF_WAIT_S = 1.0
"""A twin born near a tile edge waits this long for the handoff of its filter state
before it is published (publish period plus delivery, with margin)."""


class Tracker:
    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        cfg = settings.tracker
        self.keys = Keys(settings.zenoh.prefix)
        self.table = TwinTable(cfg, settings.grid.tile_deg)
        self.own = Ownership.from_config(cfg)
        self.group = self.own.group(cfg)
        self.instance = f"{time.time_ns():020d}-{os.getpid()}"
        self.election = Election(self.instance)
        self.inbox: queue.Queue = queue.Queue()
        self.queries: queue.Queue = queue.Queue()
        self.members: queue.Queue = queue.Queue()
        self.was_active = False
        self.started = time.time()
        self.session: zenoh.Session | None = None
        self.pending: list[tuple[float, ObsBatch]] = []
        """Observation batches decoded, not yet fused (with when each was received)."""
        self.pending_obs = 0
        self.shed_t = -float("inf")
        """When observation batches were last dropped unfused (this host's clock)."""
        self.heard: dict[str, tuple[float, dict[str, float]]] = {}
        """Ingest instance -> (when last heard, this host's clock; region -> newest batch ``t``)."""
        self.refusing: dict[str, str] = {}
        """Drone -> why its telemetry is being refused now (said once as it starts and as it ends:
        a link agent sends five a second)."""

    def handle(self, key: str, payload: bytes, arrived: float | None = None) -> None:
        kind = self.keys.chunk(key, 0)
        try:
            if kind == "obs":
                received = time.time()
                if arrived is not None and received - arrived > self.settings.tracker.queue_wait_s:
                    SHED.inc()  # behind: the backlog is skipped undecoded, the next reports bring it to now
                    self.shed_t = received
                    return
                obs_batch = decode(payload, ObsBatch)
                if self.own.owns(obs_batch.region):
                    self.pending.append((received, obs_batch))
                    self.pending_obs += len(obs_batch.obs)
                    self.took(obs_batch, received)
                return
            self.fuse_pending()  # what came before this message is fused before it
            if kind == "telemetry":
                tel = decode(payload, Telemetry)
                sender = self.keys.last_chunk(key)
                ahead = tel.t - time.time()
                if tel.drone != sender:  # the key is what the fabric's rules prove of the sender
                    self.refuse(sender, "wrong_key", f"telemetry of drone {tel.drone} under this drone's key")
                    return
                if ahead > self.settings.tracker.telemetry_max_future_s:
                    self.refuse(sender, "future", f"telemetry stamped {ahead:.1f} s ahead of this clock")
                    return
                if self.refusing.pop(sender, None) is not None:
                    log(logger, logging.INFO, "telemetry taken again", drone=sender)
                ident = self.table.transponder_of_drone.get(tel.drone, f"drone:{tel.drone}")
                if ident not in self.table.index and not self.own.owns(
                        region_of(tel.lat, tel.lon, self.settings.grid.tile_deg)):
                    return
                if self.table.observe_telemetry(tel):
                    UPDATES.inc()
                else:
                    REJECTED.labels("older_than_twin").inc()
            elif kind == "handoff":
                h = decode(payload, TwinHandoff)
                if self.own.owns(h.region) and h.sender != self.group and self.table.adopt(h):
                    HANDOFFS.labels("in").inc()
        except (DecodeError, ValueError) as err:
            REJECTED.labels("malformed").inc()
            log(logger, logging.WARNING, "malformed message", key=key, error=str(err)[:200])

    def refuse(self, drone: str, counted: str, why: str) -> None:
        """Count a refused telemetry message; log it once while the same refusal goes on."""
        REJECTED.labels(counted).inc()
        if self.refusing.get(drone) != counted:
            self.refusing[drone] = counted
            log(logger, logging.WARNING, "telemetry refused", drone=drone, why=why)

    def pending_due(self) -> bool:
        """Fuse what is held once the inbox is empty, or once enough is held."""
        return bool(self.pending) and (self.inbox.empty() or self.pending_obs >= PENDING_MAX_OBS)

    def fuse_pending(self) -> None:
        """Fuse the held observation batches, those near a registered drone first.

        The batches that queued while the shard was busy (a snapshot, a burst of
        reports) are fused together, and the reports within ``urgent_radius_m`` of a
        drone (every report of those aircraft, so each one's stay in time order)
        go first and out through the fast lane before the rest is fused: a new
        threat does not wait behind a region's worth of far traffic.
        """
        if not self.pending:
            return
        batches, self.pending, self.pending_obs = self.pending, [], 0
        received, sent = batches[0][0], min(b.t for _r, b in batches)
        obs = [o for _r, b in batches for o in b.obs]
        radius = self.settings.tracker.urgent_radius_m
        near: list[Observation] = []
        if radius:
            near, obs = nearest_first(obs, *self.table.drone_positions(time.time()), radius)
        for group in (near, obs):
            if not group:
                continue
            self._fuse(group)
            if group is near:
                self.fast_lane({o.id for o in near}, sent, received, len(batches))

    def _fuse(self, group: list[Observation]) -> None:
        before, gated = self.table.rejected, self.table.gated
        try:
            UPDATES.inc(self.table.observe_batch(group))
        except ValueError:  # one bad report must not cost the others: one at a time, once
            for o in group:
                try:
                    UPDATES.inc(self.table.observe_batch([o]))
                except ValueError as err:
                    REJECTED.labels("malformed").inc()
                    log(logger, logging.WARNING, "malformed observation", id=o.id, error=str(err)[:200])
        REJECTED.labels("older_than_twin").inc(self.table.rejected - before)
        REJECTED.labels("gated").inc(self.table.gated - gated)

    def fast_lane(self, idents: set[str], sent: float, received: float, batches: int) -> None:
        """Twins just updated near a registered drone go out now, not with the next
        batch (up to 1 / publish_hz later): a new threat reaches deconflict at once."""
        radius = self.settings.tracker.urgent_radius_m
        if not radius or not self.was_active or self.session is None:
            return
        now = time.time()
        urgent = self.table.near_drones(idents, radius, now)
        for region, cols in urgent.items():
            self.session.put(self.keys.twin_urgent(region), cols.encode(self.shedding(now)))
        count = sum(len(cols) for cols in urgent.values())
        URGENT.inc(count)
        if urgent and logger.isEnabledFor(logging.DEBUG):  # where the fast lane's time goes
            logger.debug("fast lane", extra={"fields": {
                "twins": count, "batches": batches,
                "delivered_ms": round((received - sent) * 1e3, 1),
                "fused_ms": round((now - received) * 1e3, 1),
                "published_ms": round((time.time() - now) * 1e3, 1)}})

    def shedding(self, now: float) -> bool:
        """Whether the shard dropped observation batches within ``SHEDDING_HOLD_S``."""
        return now - self.shed_t < SHEDDING_HOLD_S

    def on_member(self, key: str, deleted: bool) -> None:
        member = self.keys.last_chunk(key)
        if deleted:
            self.election.leave(member)
        elif member != self.instance:
            self.election.join(member)

    def cycle(self, now: float) -> list[tuple[str, bytes]]:
        """Twins of owned regions to publish; twins that left, handed off. (key, payload) puts."""
        active = self.election.active and now - self.started >= ELECTION_GRACE_S
        if active != self.was_active:
            log(logger, logging.INFO, "became active" if active else "standing by",
                group=self.group, instance=self.instance, twins=len(self.table))
            self.was_active = active
        ACTIVE.set(1 if active else 0)
        puts = []
        self.table.expire(now)
        wait = 0.0 if self.own.everything else HANDOFF_WAIT_S
        held = self.table.provisional(now, wait) if wait else set()
        for region, cols in self.table.columns(now).items():
            if self.own.owns(region):
                if active:
                    puts.append((self.keys.twin(region), cols.without(held).encode(self.shedding(now))))
                continue
            for ident in cols.ids:
                if active:
                    h = self.table.export(ident, region, sender=self.group)
                    puts.append((self.keys.handoff(region), encode(h)))
                    HANDOFFS.labels("out").inc()
                self.table.remove(ident)
        if active:
            for drone, offset in self.table.offsets.items():
                puts.append((self.keys.sync(drone), encode(offset)))
            puts.append((self.keys.tracking(self.group), encode(self.status(now))))
        self.table.offsets.clear()
        TWINS.set(len(self.table))
        return puts

    def took(self, batch: ObsBatch, received: float) -> None:
        """Note the newest batch taken from its ingest instance in its region, for the status."""
        _last, regions = self.heard.setdefault(batch.instance, (received, {}))
        regions[batch.region] = max(batch.t, regions.get(batch.region, batch.t))
        self.heard[batch.instance] = (received, regions)

    def heard_lately(self, now: float) -> dict[str, dict[str, float]]:
        """What :meth:`took` noted within ``HEARD_KEPT_S`` (ingest instances gone that long, and
        regions whose newest batch is that much older than the instance's newest, are let go)."""
        for instance, (last, regions) in list(self.heard.items()):
            if now - last > HEARD_KEPT_S:
                del self.heard[instance]
                continue
            newest = max(regions.values())
            for region in [r for r, t in regions.items() if newest - t > HEARD_KEPT_S]:
                del regions[region]
        return {instance: dict(regions) for instance, (_last, regions) in self.heard.items()}

    def status(self, now: float) -> Tracking:
        """What this shard tracks, said after its batches each cycle: a frozen or dead shard
        goes silent, and an empty region it owns is still seen to be tracked."""
        shard = f"{self.own.shard[0]}/{self.own.shard[1]}" if self.own.shard else ""
        return Tracking(t=now, instance=self.instance, group=self.group, regions=sorted(self.own.regions),
                        shard=shard, shedding=self.shedding(now), twins=len(self.table),
                        heard=self.heard_lately(now))

    def sync_registry(self, registry: RegistryView) -> None:
        for drone_id, drone in registry.drones.items():
            self.table.register_drone(drone_id, drone.transponder)
        for drone_id in list(self.table.transponder_of_drone):
            if drone_id not in registry.drones:
                self.table.forget_drone(drone_id)

    def answer(self, query: zenoh.Query, now: float) -> None:
        if not self.was_active:
            return
        for region, cols in self.table.columns(now).items():
            key = self.keys.twin_snapshot(region)
            if self.own.owns(region) and zenoh.KeyExpr(key).intersects(query.key_expr):
                query.reply(key, cols.encode(self.shedding(now)))

    def run(self, stop: threading.Event) -> None:
        period = 1.0 / self.settings.tracker.publish_hz
        chunks = self.own.subscriptions()
        with open_session(self.settings.zenoh) as session:
            self.session = session
            subs = [session.declare_subscriber(self.keys.obs(r), to_stamped_queue(self.inbox)) for r in chunks]
            subs += [session.declare_subscriber(self.keys.handoff(r), to_queue(self.inbox)) for r in chunks]
            subs.append(session.declare_subscriber(self.keys.telemetry(), to_queue(self.inbox)))
            queryables = [session.declare_queryable(self.keys.twin_snapshot(r), self.queries.put_nowait)
                          for r in chunks]
            registry = RegistryView(self.keys)
            registry.start(session)
            self.sync_registry(registry)
            members = session.liveliness().declare_subscriber(
                self.keys.shard(self.group, "*"), to_queue(self.members), history=True)
            self.started = time.time()  # the election grace runs from here
            token = session.liveliness().declare_token(self.keys.shard(self.group, self.instance))
            alive = session.liveliness().declare_token(self.keys.alive("tracker", self.instance))
            log(logger, logging.INFO, "tracker running", group=self.group, instance=self.instance,
                regions=",".join(sorted(self.own.regions)) or self.settings.tracker.shard)
            settle_gc()
            next_publish = time.time()
            try:
                while not stop.is_set():
                    if registry.poll():
                        self.sync_registry(registry)
                    handle_until(self.inbox, next_publish, self.handle, stop, wake=self.pending_due)
                    self.fuse_pending()
                    if time.time() < next_publish:
                        continue
                    while not self.members.empty():
                        key, _payload, kind = self.members.get_nowait()
                        self.on_member(key, is_delete(kind))
                    now = time.time()
                    while not self.queries.empty():
                        self.answer(self.queries.get_nowait(), now)
                    for key, payload in self.cycle(now):
                        session.put(key, payload)
                    next_publish = next_slot(next_publish, period, time.time())
            finally:
                for held in (alive, token, members):
                    held.undeclare()
                registry.close()
                for q in queryables:
                    q.undeclare()
                for s in subs:
                    s.undeclare()


def run(settings: Settings, stop: threading.Event) -> None:
    Tracker(settings).run(stop)
