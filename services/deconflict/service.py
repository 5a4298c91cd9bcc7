"""``dacm deconflict``: twins and registry in; alerts, zones and signed commands out."""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
import uuid
from collections import deque
from dataclasses import replace

import msgspec
from prometheus_client import Counter, Gauge, Histogram

from services.common.auth import command_seq, drone_key, sign
from services.common.config import Settings
from services.common.geodesy import near_any, region_of
from services.common.keys import Keys
from services.common.logs import log
from services.common.registry import RegistryView
from services.common.runtime import handle_until, instance_id, next_slot, settle_gc
from services.common.schemas import (
    FEED_KEPT_S,
    FLYING_STATES,
    Alert,
    Claim,
    Command,
    CommandAck,
    DecodeError,
    DroneInfo,
    DroneStateRecord,
    FlightInfo,
    LinkState,
    Protection,
    Surveillance,
    SyncOffset,
    Tracking,
    Twin,
    TwinBatch,
    Zone,
    decode,
    encode,
)
from services.common.session import is_delete, open_session, to_queue
from services.common.shards import Ownership, halo_regions, regions_near
from services.deconflict.conformance import ConformanceMonitor
from services.deconflict.cycle import CycleStats, cycle, fresh_twins, within_reach
from services.deconflict.failover import (
    CLAIM_PERIOD_S,
    FULL_STATE_S,
    Failover,
    Rehear,
    decode_state,
    encode_state,
    paused,
)
from services.deconflict.policy import (
    RISK_NAMES,
    DroneState,
    Response,
    Transition,
    nearest_route_index,
)
from services.deconflict.protection import (
    ChainLimits,
    ClockWatch,
    CommandPath,
    Coverage,
    FeedWatch,
    ProtectionEvent,
    ProtectionWatch,
    RegionWatch,
    TrackedRegions,
    chain_breaks,
    unheard_transponder,
)
from services.deconflict.resend import LastCommand, Resender
from services.deconflict.route_follow import Following, mission_missing, next_point
from services.deconflict.shards import DroneOwnership, Wait, halo_keep, take_epoch

logger = logging.getLogger("dacm.deconflict")

CYCLE = Histogram("dacm_deconflict_cycle_seconds", "Time of one deconfliction cycle",
                  buckets=(0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0))
ALERTS = Counter("dacm_deconflict_alerts_total", "Alerts published", ["level"])
COMMANDS = Counter("dacm_deconflict_commands_total", "Commands published", ["type"])
ERRORS = Counter("dacm_deconflict_errors_total", "Drone cycles that raised")
PAIRS = Gauge("dacm_deconflict_pairs", "Pairs the last cycle's neighbour search found (protected drone, track): "
              "the drones due within their reach, the rest within their urgent reach")
ASSESSED = Gauge("dacm_deconflict_assessed_pairs",
                 "Of those, the pairs assessed: those of the drones the cycle looked at (due, or possibly urgent)")
ACTIVE = Gauge("dacm_deconflict_active_drones", "Drones that needed the per-drone state machine last cycle")
PROTECTED = Gauge("dacm_deconflict_protected_drones", "Registered drones with a twin in the last cycle")
ACKS = Counter("dacm_deconflict_acks_total", "Command results received", ["result"])
PAUSES = Counter("dacm_deconflict_pauses_total",
                 "Times the active found its loop paused past 0.7 of the lease (frozen, starved) and held")
FAST = Counter("dacm_deconflict_fast_cycles_total", "Cycles started at once by fast-lane twins")
FAST_CYCLE = Histogram("dacm_deconflict_fast_cycle_seconds", "Time of one fast-lane cycle",
                       buckets=(0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25))
UNPROTECTED = Gauge("dacm_deconflict_unprotected_drones", "Flying registered drones not protected now")
DEPARTED_HOLD_S = 0.5
"""How long a twin a region's batch dropped stays in the picture: past the next region's batch
of the same tracker cycle (published together, delivered within milliseconds), well within a
tracker period (0.2 s) and a half."""
DEPARTED_KEPT = 10_000
"""Held twins past which they are pruned as they come, not only by the cycle."""
UNTRACKED = Gauge("dacm_deconflict_untracked_regions",
                  "Regions within reach of a drone this instance judges that no live tracker shard tracks now")
UNFED = Gauge("dacm_deconflict_unfed_regions",
              "Regions a live ingest sends observations to that the tracker shard owning them has not taken")
RESENT = Counter("dacm_deconflict_resent_commands_total",
                 "Commands sent again because their result said they were not carried out", ["result"])
SUPPRESSED = Counter("dacm_deconflict_suppressed_commands_total",
                     "Commands not sent: no link agent to hear them, or the drone is unprotected "
                     "(it goes to its safe state)", ["reason"])
TAKEOVERS = Counter("dacm_deconflict_takeovers_total", "Times this instance became its group's active")
ROLE = Gauge("dacm_deconflict_active", "1 while this instance is its group's active")
CONFORMANCE = Counter("dacm_deconflict_conformance_verdicts_total",
                      "Flight states published by conformance monitoring", ["state"])
UNKNOWN = Counter("dacm_deconflict_unknown_drones_total",
                  "Drone-class tracks with no flight said to the traffic operator")
OWNED = Gauge("dacm_deconflict_owned_drones", "Registered drones this shard commands now")
HANDOFFS = Counter("dacm_deconflict_handoffs_total", "Drones taken from or given to another shard",
                   ["way"])
WAITS = Counter("dacm_deconflict_coordination_waits_total",
                "Drone cycles that waited for another shard's drone to plan first")
LINK_UP, LINK_GONE = b"up", b"gone"
HALO_TOP_SPEED_MS = 40.0
"""The registered drones' top speed assumed for the halo's cut until the registry is read."""
EPOCH_SKEW_S = 2.0
"""A published state's epoch may be at most this far ahead of this clock: the link agent's own
bound (``max_skew_s``), so a drone taken over from it can still be commanded."""
MAX_REGION_SUBSCRIPTIONS = 64
"""A shard whose regions and halo are more tiles than this subscribes to all twins and drops
the rest (small tiles: a 12 km halo of 0.01 degree tiles is some 750 of them)."""
STATE_MAX_AGE_S = 60.0
"""A published drone state older than this is not taken over (the drone starts from a clear state):
a manoeuvre of a minute ago says nothing of now."""
FOREIGN_MAX_AGE_S = 3 * FULL_STATE_S
"""Another shard's drone state is used for its plan while this fresh (its owner publishes it every
FULL_STATE_S, and at each change)."""
STATUS_PERIOD_S = 0.5
"""The protection status (and each drone's heartbeat) is published at most this far apart: at the
cycle before which this would be exceeded (at 5 Hz cycles, every 0.4 s). Waiting for the first
cycle at or past it spaced them 0.6 s, and the api's watchdog (api.bridge.DECONFLICT_SILENT_S,
1.25 s) then had 0.65 s left for a standby's takeover and first cycle after a SIGKILL: a loaded
machine used it up (tests/test_deconflict_shards_failover.py)."""
GROUND_SPEED_MS = 3.0
"""A drone whose twin moves faster than this is not on the ground, whatever its agent says."""


def planned_start(flight: FlightInfo | None) -> tuple[float, float] | None:
    """Where a flight not heard yet is expected: its first route point, or its first volume's."""
    if flight is None:
        return None
    if flight.route:
        return flight.route[0].lat, flight.route[0].lon
    for ext in flight.extents:
        if ext.center is not None:
            return ext.center
        if ext.polygon:
            return ext.polygon[0]
    return None


def newest_by_drone(twins: list[Twin]) -> dict[str, Twin]:
    """Each registered drone's most recently measured twin."""
    out: dict[str, Twin] = {}
    for tw in twins:
        if tw.drone and (tw.drone not in out or tw.t_meas > out[tw.drone].t_meas):
            out[tw.drone] = tw
    return out


class Deconflict:
    def __init__(self, settings: Settings) -> None:
        if not settings.security.command_secret:
            raise SystemExit("deconflict: security.command_secret is not set "
                             "(DACM_SECURITY__COMMAND_SECRET); commands must be authenticated")
        self.settings = settings
        self.keys = Keys(settings.zenoh.prefix)
        self.batches: dict[str, TwinBatch] = {}
        self.states: dict[str, DroneState] = {}
        self.inbox: queue.Queue = queue.Queue()
        self.instance = instance_id()
        cfg = settings.deconflict
        self.watch = ProtectionWatch(cfg.unprotected_after_s)
        self.limits = ChainLimits.of(cfg)
        self.links: set[str] = set()
        """Drones whose link agent's liveliness token is up (their command path)."""
        self.link_states: dict[str, tuple[float, LinkState]] = {}
        self.transponder_heard: dict[str, dict[str, float]] = {}
        """Per drone and transponder: when the tracker's last synchronisation report of it arrived
        here (what the grid hears of the drone itself; only its registered one counts)."""
        self.flying_since: dict[str, float] = {}
        """When this instance first saw each drone flying (its never-heard transponder is timed from it)."""
        self.paths: dict[str, CommandPath] = {}
        self.resender = Resender()
        self.surveillance: dict[str, tuple[float, Surveillance]] = {}
        """Each ingest instance's last status, with when it arrived (local clock)."""
        self.sent: dict[str, deque[tuple[float, Surveillance]]] = {}
        """Each ingest instance's statuses of the last ``FEED_KEPT_S``, with when each arrived
        (:class:`FeedWatch` holds a tracker's status to one received well before it)."""
        self.clocks = ClockWatch(settings.deconflict.clock_max_offset_s)
        """Each sender's clock against this host's (link agents, trackers by region, ingests)."""
        self.unfed: set[str] = set()
        """Regions whose tracker was not fed at the last judgement (logged as it changes)."""
        self.cycle_took_s = 0.0
        """How long the last regular cycle took, publications included (its own processing is part
        of the response time: over ``cycle_budget_s`` no drone is called protected)."""
        self.failed: dict[str, str] = {}
        """Drones whose deconfliction raised in the last cycle: not protected, whatever else holds."""
        self.batch_rx: dict[str, float] = {}
        """When each region's last twin batch arrived (local clock)."""
        self.departed: dict[str, tuple[float, Twin]] = {}
        """Twins a region's last batch dropped, with when (:meth:`keep_departed`)."""
        self.tracking: dict[str, tuple[float, Tracking, Ownership]] = {}
        """Each tracker group's last status, with when it arrived and the regions it owns."""
        self.regions: dict[str, str] = {}
        self.urgent: dict[str, Twin] = {}
        """Fast-lane twins newer than the batches' (by id)."""
        self.urgent_pending: list[Twin] = []
        """Fast-lane twins not yet looked at by a fast cycle."""
        self.next_status = 0.0
        self.last_seq = 0
        self.urgent_since = (0.0, 0.0)
        """When the oldest pending fast-lane batch was published and received (for DEBUG logs)."""
        self.following: dict[str, Following] = {}
        """Drones returned along their route by repositions (their autopilot has no mission)."""
        self.own = Ownership.from_config(cfg)
        self.group = self.own.group(cfg, everything="main")
        heard = None if self.own.subscriptions() == ["*"] else (
            self.own.regions | halo_regions(self.own.regions, cfg.halo_m, settings.grid.tile_deg))
        self.hears = ["*"] if heard is None or len(heard) > MAX_REGION_SUBSCRIPTIONS else sorted(heard)
        """Region chunks it subscribes to: its own and the halo when it can name them and they are
        few; else all of them, each batch judged as it comes (:meth:`owns_or_neighbours`)."""
        self.near_cache: dict[str, frozenset[str]] = {}
        self.owner = DroneOwnership(self.own, cfg.handoff_hold_s)
        self.drone_epoch: dict[str, int] = {}
        """The epoch each owned drone is commanded with (:func:`services.deconflict.shards.take_epoch`)."""
        self.waiting: dict[str, Wait] = {}
        self.foreign_cache: dict[str, tuple[float, DroneState]] = {}
        self.fresh_term = False
        self.top_speed_ms = HALO_TOP_SPEED_MS
        """The registered drones' top speed (updated each cycle), for the halo's cut."""
        self.failover = Failover(self.instance, time.time())
        self.mirror: dict[str, DroneStateRecord] = {}
        """The active's last published state of each drone (a standby's copy; the active's own)."""
        self.published: dict[str, bytes] = {}
        self.stepped: set[str] = set()
        """Drones whose state a cycle stepped since the last replication (only these can change)."""
        self.next_claim = self.next_full = 0.0
        self.rehear: Rehear | None = None
        """Set while an active woken from a pause holds (see :class:`Rehear`)."""
        self.conform = ConformanceMonitor(settings.conformance)
        self.next_conformance = 0.0

    def keep_state(self, rec: DroneStateRecord) -> None:
        """The newest published state of a drone (a higher epoch, or the same epoch later)."""
        if rec.epoch > command_seq(time.time() + EPOCH_SKEW_S):
            # A record from the future (a wrong clock, a bug, a stolen certificate) is not kept:
            # taken over, its epoch + 1 would be refused `future` by the link agent for good.
            log(logger, logging.WARNING, "drone state with an epoch ahead of the clock refused",
                drone=rec.drone, instance=rec.instance, epoch=rec.epoch)
            return
        for transponder in rec.heard:  # heard before: its silence is timed from now at the latest
            self.transponder_heard.setdefault(rec.drone, {}).setdefault(transponder, time.time())
        have = self.mirror.get(rec.drone)
        if have is None or (rec.epoch, rec.t) > (have.epoch, have.t):
            self.mirror[rec.drone] = rec
            if rec.drone in self.owner.mine and rec.instance != self.instance and \
                    rec.epoch > self.drone_epoch.get(rec.drone, 0):
                self.release(rec.drone, f"taken by {rec.instance} (epoch {rec.epoch})")
                self.owner.let_go(rec.drone)

    def take_over(self, now: float) -> None:
        """Become the group's active. The drones it owns are taken at its first cycle, each from
        its mirrored state (:meth:`shard_step`), so a manoeuvre in progress goes on and the drone
        still comes back to its route."""
        self.states, self.drone_epoch, self.published = {}, {}, {}
        self.owner.reset()
        self.fresh_term = True
        TAKEOVERS.inc()

    def release(self, drone: str, why: str) -> None:
        """Stop commanding a drone (another shard owns it now, or it is gone)."""
        self.states.pop(drone, None)
        self.following.pop(drone, None)
        self.waiting.pop(drone, None)
        self.drone_epoch.pop(drone, None)
        self.published.pop(drone, None)
        self.resender.superseded(drone)
        HANDOFFS.labels("given").inc()
        log(logger, logging.INFO, "drone handed over", drone=drone, group=self.group, why=why)

    def restored(self, drone: str, now: float) -> DroneState | None:
        """The drone's newest published state, when there is one recent enough to go on from."""
        rec = self.mirror.get(drone)
        if rec is None or now - rec.t > STATE_MAX_AGE_S:
            return None
        try:
            return decode_state(rec.state)
        except (msgspec.DecodeError, TypeError, ValueError, KeyError) as err:
            log(logger, logging.WARNING, "drone state not restored", drone=drone, error=str(err)[:120])
            return None

    def shard_step(self, registry: RegistryView, twins: list[Twin], now: float) -> None:
        """Which drones this shard commands now (:mod:`services.deconflict.shards`): those whose
        twin is in its regions (a drone never heard: its flight's first point), each taken from
        its published state under an epoch above its last owner's."""
        newest = newest_by_drone(twins)
        located: dict[str, str] = {}
        for drone in registry.drones:
            tw = newest.get(drone)
            if tw is not None:
                located[drone] = tw.region
            elif drone not in self.owner.where:
                point = planned_start(registry.active_flight(drone))
                if point is not None or self.own.everything:  # a shard of all regions owns every drone
                    located[drone] = region_of(*point, self.settings.grid.tile_deg) if point else "*"
        self.top_speed_ms = max((d.max_speed_ms for d in registry.drones.values()), default=HALO_TOP_SPEED_MS)
        taken, released = self.owner.update(now, located, set(registry.drones))
        for drone in sorted(released):
            self.release(drone, "no longer registered" if drone not in registry.drones else
                         f"its region {self.owner.where[drone][0]} is another shard's")
        restored = 0
        for drone in sorted(taken):
            state = self.restored(drone, now)
            rec = self.mirror.get(drone)
            if state is not None:
                self.states[drone] = state
                restored += 1
            self.drone_epoch[drone] = take_epoch(self.failover.epoch, rec.epoch if rec else None)
            self.stepped.add(drone)  # published at once: its new owner and epoch
            if self.fresh_term:
                continue
            if rec is not None and rec.instance != self.instance:  # from another shard: a handoff
                HANDOFFS.labels("taken").inc()
                log(logger, logging.INFO, "drone taken", drone=drone, group=self.group,
                    region=self.owner.where[drone][0], level=state.level if state else "clear",
                    previous=rec.instance, epoch=self.drone_epoch[drone])
            else:
                log(logger, logging.INFO, "drone owned", drone=drone, group=self.group,
                    region=self.owner.where[drone][0], epoch=self.drone_epoch[drone])
        OWNED.set(len(self.owner.mine))
        if self.fresh_term:
            self.fresh_term = False
            log(logger, logging.INFO, "became active", group=self.group, instance=self.instance,
                epoch=self.failover.epoch, drones=len(self.owner.mine), drones_restored=restored,
                levels=",".join(f"{d}:{st.level}" for d, st in sorted(self.states.items())))

    def foreign_states(self, twins: list[Twin], now: float) -> tuple[dict[str, DroneState], dict[str, float]]:
        """The published states of the registered drones in this picture that another shard
        commands (their plans are what this shard checks its own against), and each record's
        stamp (its owner's clock). A wait ends on a newer stamp than it held, which no clock
        skew fools, that is also at or after the wait's start on this host's clock
        (:func:`services.deconflict.shards.must_wait`); the freshness cut compares it with this
        host's clock too, at 6 s. Skew can lengthen a wait, never to more than its bound."""
        out: dict[str, DroneState] = {}
        when: dict[str, float] = {}
        for tw in twins:
            drone = tw.drone
            if not drone or drone in self.owner.mine or drone in out:
                continue
            rec = self.mirror.get(drone)
            if rec is None or rec.instance == self.instance or now - rec.t > FOREIGN_MAX_AGE_S:
                continue
            cached = self.foreign_cache.get(drone)
            if cached is None or cached[0] != rec.t:
                try:
                    cached = self.foreign_cache[drone] = (rec.t, decode_state(rec.state))
                except (msgspec.DecodeError, TypeError, ValueError, KeyError):
                    continue
            out[drone] = cached[1]
            when[drone] = rec.t
        return out, when

    def role(self, now: float) -> tuple[str, list[tuple[str, bytes]]]:
        """The group election's outcome now, and the claim to publish when this one holds it."""
        decision, claim = self.failover.decide(now, self.group)
        puts: list[tuple[str, bytes]] = []
        if decision == "claim":
            self.take_over(now)
        elif decision == "deposed":
            log(logger, logging.WARNING, "standing by: a newer epoch holds the group", group=self.group,
                holder=self.failover.claim.instance if self.failover.claim else "",
                epoch=self.failover.claim.epoch if self.failover.claim else 0)
            self.states, self.drone_epoch = {}, {}
            self.owner.reset()
        active = self.failover.active
        ROLE.set(1 if active else 0)
        if active and (decision == "claim" or now >= self.next_claim):
            self.next_claim = now + CLAIM_PERIOD_S
            puts.append((self.keys.deconflict_claim(self.group), encode(msgspec.structs.replace(
                self.failover.claim, t=now))))
        return ("active" if active else "standby"), puts

    def replicate(self, now: float) -> list[tuple[str, bytes]]:
        """Each drone's state for the standby (and the api): of the drones a cycle stepped, those
        whose state changed, and all of them every FULL_STATE_S (a new standby, the api after a
        restart). Only stepped drones are encoded between full rounds: a quiet drone's state
        does not change."""
        full = now >= self.next_full
        if full:
            self.next_full = now + FULL_STATE_S
        which = list(self.states) if full else [d for d in self.stepped if d in self.states]
        self.stepped = set()
        puts = []
        for drone in which:
            state = self.states[drone]
            data = encode_state(state)
            if full or self.published.get(drone) != data:
                self.published[drone] = data
                rec = DroneStateRecord(t=now, drone=drone, instance=self.instance,
                                       epoch=self.drone_epoch.get(drone, self.failover.epoch), state=data,
                                       heard=sorted(self.transponder_heard.get(drone, ())))
                self.mirror[drone] = rec
                puts.append((self.keys.drone_state(drone), encode(rec)))
        return puts

    def grounded(self, registry: RegistryView, twins: list[Twin], now: float) -> set[str]:
        """Drones whose link agent says, fresh, that they are on the ground: not avoided with,
        not counted protected. With no link state a drone is taken to fly (the safe side), and
        so is one whose twin moves faster than a drone taxis: the grid's picture outweighs an
        agent's word that would take the drone out of the protection judgement."""
        moving = {tw.drone for tw in twins if tw.drone and math.hypot(tw.ve, tw.vn) > GROUND_SPEED_MS}
        out = set()
        for drone in registry.drones:
            got = self.link_states.get(drone)
            if got is not None and now - got[0] <= self.limits.link_state_max_age_s and \
                    got[1].connected and not got[1].airborne and drone not in moving:
                out.add(drone)
        return out

    def held(self, mono: float) -> bool:
        """Whether a woken active still holds: it hears, says nothing (see :class:`Rehear`)."""
        if self.rehear is not None and (not self.failover.active or not self.rehear.holding(mono)):
            if self.failover.active:
                log(logger, logging.INFO, "heard its group again after a pause: acts again", group=self.group,
                    held_s=round(mono - self.rehear.woke_mono, 2))
            self.rehear = None
        return self.rehear is not None

    def heard(self, stamp: float) -> None:
        """A message another process stamped ``stamp`` arrived (a woken active's proof that the
        fabric delivers again)."""
        if self.rehear is not None:
            self.rehear.heard(stamp, time.monotonic())

    def handle(self, key: str, payload: bytes) -> None:
        kind = self.keys.chunk(key, 0)
        if kind == "alive":  # a link agent's token: payload LINK_UP or LINK_GONE (see run)
            drone = self.keys.last_chunk(key)
            (self.links.add if payload == LINK_UP else self.links.discard)(drone)
            return
        if kind == "deconflict" and key.startswith(self.keys.deconflict_member(self.group, "")):
            self.failover.on_member(self.keys.last_chunk(key), payload == LINK_UP)  # a member's token (see run)
            return
        try:
            if kind == "deconflict" and key.endswith("/claim"):
                claim = decode(payload, Claim)
                if claim.group == self.group and key == self.keys.deconflict_claim(self.group):
                    self.failover.on_claim(claim)  # another group's (another shard's) is not ours
                if claim.instance != self.instance:
                    self.heard(claim.t)
                return
            if kind == "dstate":
                self.keep_state(decode(payload, DroneStateRecord))
                return
            if kind == "twin" and key.endswith("/urgent"):
                urgent = decode(payload, TwinBatch)
                if not self.owns_or_neighbours(urgent.region):
                    return
                if not self.urgent_pending:
                    self.urgent_since = (urgent.t, time.time())
                self.heard(urgent.t)
                for tw in urgent.twins:
                    self.urgent[tw.id] = tw
                    self.urgent_pending.append(tw)
            elif kind == "twin":
                batch = decode(payload, TwinBatch)
                self.heard(batch.t)
                if not self.owns_or_neighbours(batch.region):
                    return  # beyond its halo
                if not self.own.owns(batch.region) and batch.twins:
                    batch = self.halo_part(batch)
                self.keep_departed(self.batches.get(batch.region), batch)
                self.batches[batch.region] = batch
                self.batch_rx[batch.region] = time.time()
                self.clocks.heard(f"tracker of region {batch.region}", batch.t, self.batch_rx[batch.region])
            elif kind == "tracking":
                self.hear_tracking(key, decode(payload, Tracking))
            elif kind == "surveillance":
                status = decode(payload, Surveillance)
                self.heard(status.t)
                self.hear_surveillance(status)
            elif kind == "link":
                state = decode(payload, LinkState)
                self.heard(state.t)
                if state.drone == self.keys.last_chunk(key):  # the sender the key proves
                    self.link_states[state.drone] = (time.time(), state)
                    self.clocks.heard(f"link agent of {state.drone}", state.t, self.link_states[state.drone][0])
                    self.paths.setdefault(state.drone, CommandPath()).echoed(state.heartbeat_t)
            elif kind == "sync":
                offset = decode(payload, SyncOffset)
                if offset.drone == self.keys.last_chunk(key):
                    self.transponder_heard.setdefault(offset.drone, {})[offset.transponder] = time.time()
            elif kind == "cmd_ack":
                ack = decode(payload, CommandAck)
                if ack.drone != self.keys.last_chunk(key):
                    log(logger, logging.WARNING, "ack for another drone refused", key=key, drone=ack.drone)
                    return
                self.paths.setdefault(ack.drone, CommandPath()).answered(ack.id, ack.result, time.time())
                self.resender.answered(ack.drone, ack.id, ack.result, time.time())
                ACKS.labels(ack.result).inc()
                log(logger, logging.INFO, "command result", drone=ack.drone, id=ack.id,
                    result=ack.result, detail=ack.detail)
        except DecodeError as err:
            log(logger, logging.WARNING, "malformed message", key=key, error=str(err)[:200])

    def hear_surveillance(self, status: Surveillance) -> None:
        """Keep an ingest's newest status (its stations) and those of the last ``FEED_KEPT_S``
        (what it had sent; an instance silent that long asks nothing of the trackers)."""
        now = time.time()
        self.surveillance[status.instance] = (now, status)
        self.clocks.heard(f"ingest {status.instance}", status.t, now)
        history = self.sent.setdefault(status.instance, deque())
        history.append((now, status))
        for instance, reports in list(self.sent.items()):
            while reports and now - reports[0][0] > FEED_KEPT_S:
                reports.popleft()
            if not reports:
                del self.sent[instance]

    def hear_tracking(self, key: str, status: Tracking) -> None:
        """Keep a tracker shard's status under the group its key names (the one its sender
        may publish); one naming another group, or an unreadable shard, is refused."""
        if status.group != self.keys.last_chunk(key):
            log(logger, logging.WARNING, "tracker status for another group refused", key=key, group=status.group)
            return
        try:
            owner = Ownership.of(status.regions, status.shard)
        except ValueError as err:
            log(logger, logging.WARNING, "malformed tracker status", key=key, error=str(err)[:200])
            return
        self.heard(status.t)
        self.tracking[status.group] = (time.time(), status, owner)

    def keep_departed(self, previous: TwinBatch | None, batch: TwinBatch) -> None:
        """Hold the twins a region's new batch no longer has, ``DEPARTED_HOLD_S``: a twin that
        crossed into the next region is in that region's batch of the same tracker cycle, which
        may arrive after a cycle of ours has run; without them that cycle has no twin of a drone
        on the border (and says it unprotected) nor of traffic crossing it."""
        if previous is None or not previous.twins:
            return
        now = time.time()
        if len(self.departed) > DEPARTED_KEPT:  # an instance that runs no cycle (a standby) prunes here
            self.departed = {k: v for k, v in self.departed.items() if now - v[0] <= DEPARTED_HOLD_S}
        ids = {tw.id for tw in batch.twins}
        for tw in previous.twins:
            if tw.id not in ids:
                self.departed[tw.id] = (now, tw)

    def owned_near(self, region: str) -> frozenset[str]:
        """This shard's regions within ``halo_m`` of a region it does not own (kept per region):
        by name for named regions, by the hash for a hash shard's."""
        near = self.near_cache.get(region)
        if near is None:
            try:
                ring = halo_regions({region}, self.settings.deconflict.halo_m, self.settings.grid.tile_deg)
            except ValueError:  # not a tile's name: nothing of ours is near it
                ring = set()
            near = self.near_cache[region] = frozenset(r for r in ring if self.own.owns(r))
        return near

    def owns_or_neighbours(self, region: str) -> bool:
        return self.own.owns(region) or bool(self.owned_near(region))

    def halo_part(self, batch: TwinBatch) -> TwinBatch:
        """Of a neighbouring region's batch, the twins that can reach this shard's drones
        (:func:`services.deconflict.shards.halo_keep`)."""
        keep = halo_keep(batch.twins, self.owned_near(batch.region), self.top_speed_ms, self.settings.deconflict,
                         self.settings.grid.tile_deg)
        return msgspec.structs.replace(batch, twins=[tw for tw, k in zip(batch.twins, keep.tolist(), strict=True)
                                                     if k])

    def twins(self, now: float) -> list[Twin]:
        """The regions' latest batches (a twin in two, the newer), each twin replaced by a newer
        one from the fast lane; fast-lane twins the batches have caught up with are dropped."""
        merged: dict[str, Twin] = {}
        for b in self.batches.values():  # a twin that changed region can be in two batches for a period
            for tw in b.twins:
                have = merged.get(tw.id)
                if have is None or tw.t_meas > have.t_meas:
                    merged[tw.id] = tw
        hold = time.time() - DEPARTED_HOLD_S
        for ident, (left, tw) in list(self.departed.items()):
            have = merged.get(ident)
            if left < hold or (have is not None and have.t_meas >= tw.t_meas):
                del self.departed[ident]  # held long enough, or a batch has it again
            else:
                merged[ident] = tw
        for ident, tw in list(self.urgent.items()):
            have = merged.get(ident)
            if have is not None and have.t_meas >= tw.t_meas:
                del self.urgent[ident]
            else:
                merged[ident] = tw
        return fresh_twins(list(merged.values()), self.settings.deconflict, now)

    def near_urgent(self, registry: RegistryView, twins: list[Twin], radius_m: float) -> set[str]:
        """The registered drones within ``radius_m`` of a twin that came through the fast lane."""
        pending, self.urgent_pending = self.urgent_pending, []
        mine = [tw for tw in twins if tw.drone in self.owner.mine and tw.drone in registry.drones]
        if not pending or not mine:
            return set()
        hit = near_any([tw.lat for tw in mine], [tw.lon for tw in mine],
                       [tw.lat for tw in pending], [tw.lon for tw in pending], radius_m)
        return {tw.drone for tw, h in zip(mine, hit, strict=True) if h and tw.drone}

    def cycle(self, registry: RegistryView, now: float, only: set[str] | None = None,
              twins: list[Twin] | None = None) -> list[tuple[str, bytes]]:
        """One pass over every registered drone (or ``only`` these: a fast-lane cycle); returns
        the (key, payload) puts to make. ``twins``: :meth:`twins` when the caller has them."""

        def failed(drone: str, exc: Exception) -> None:
            ERRORS.inc()
            self.failed[drone] = f"{type(exc).__name__}: {str(exc)[:80]}"
            logger.exception("deconfliction failed for one drone", extra={"fields": {"drone": drone}})

        puts: list[tuple[str, bytes]] = []
        stats = CycleStats()
        twins = self.twins(now) if twins is None else twins
        if only is None:
            self.shard_step(registry, twins, now)
        mine = self.owner.mine if only is None else self.owner.mine & only
        grounded = self.grounded(registry, twins, now)
        drones = {d: registry.drones[d] for d in mine if d in registry.drones and d not in grounded}
        if only is None:
            # The chain is judged before anything is commanded: after a freeze, this cycle's
            # picture is stale, and an unprotected drone is sent nothing from it.
            puts += self.protection(registry, now, twins, grounded)
            puts += self.follow_routes(registry, twins, now)
            puts += self.monitor_conformance(registry, twins, now)
            self.failed = {}
        sharded = not self.own.everything  # a shard of every region has no other shard to heed
        foreign, published = self.foreign_states(twins, now) if sharded else ({}, {})
        waited_before = dict(self.waiting)
        outcomes = cycle(self.states, twins, registry.drones if sharded else drones, registry.active_flight,
                         self.settings.deconflict, now, on_error=failed,
                         fences=list(registry.geofences.values()), stats=stats, stagger=only is None,
                         step=set(drones) if sharded else None, foreign=foreign, foreign_t=published,
                         waiting=self.waiting if sharded else None, wait_s=self.settings.deconflict.coord_wait_s,
                         others=set(registry.drones) - self.owner.mine if sharded else None, bands=True)
        WAITS.inc(stats.waiting)
        for drone in self.waiting.keys() - waited_before.keys():
            log(logger, logging.INFO, "waits for another shard's drone to decide first", drone=drone)
        for drone in waited_before.keys() - self.waiting.keys():
            log(logger, logging.INFO, "wait for another shard's drone over", drone=drone,
                waited_s=round(now - waited_before[drone].since, 2))
        self.stepped.update(o.drone for o in outcomes)
        for o in outcomes:
            for pair in o.state.pairs:
                if pair.risk:
                    zone = Zone(t=now, drone=o.drone, track=pair.other, ictd_m=pair.other_ictd,
                                pctd_m=pair.other_pctd, risk=RISK_NAMES[pair.risk], p_c=pair.p_c,
                                distance_m=pair.distance_m)
                    puts.append((self.keys.zones(o.me.region, pair.other), encode(zone)))
            if o.bands is not None and o.drone in self.watch.now_protected:
                # Bands say which ways are free: only for a drone whose chain was whole at the
                # last judgement; for one whose chain is broken this picture is not to be trusted,
                # so none are said (the api's last ones age out in 2 s).
                puts.append((self.keys.bands(o.me.region, o.drone), encode(o.bands)))
            for tr in o.transitions:
                puts.append(self._alert(o.drone, o.me.region, tr, now))
            if o.responses and o.drone not in self.links:
                SUPPRESSED.labels("no_link").inc(len(o.responses))  # nobody would hear it
                self.resender.superseded(o.drone)
                continue
            if o.responses and o.drone in self.watch.lapsed and drones[o.drone].safe_state != "continue":
                # Unprotected: this picture is not to be trusted, the drone goes to its safe
                # state (its link agent, when no heartbeat says protected); nothing else is sent.
                SUPPRESSED.labels("unprotected").inc(len(o.responses))
                self.resender.superseded(o.drone)
                continue
            for resp in o.responses:
                puts.append(self._command(drones[o.drone], self._by_reposition(
                    drones[o.drone], registry.active_flight(o.drone), resp), now))
        if only is None:
            puts += self.resend_due(drones, now)
        if only is not None:
            if logger.isEnabledFor(logging.DEBUG):
                for o in outcomes:
                    logger.debug("fast outcome", extra={"fields": {
                        "drone": o.drone, "level": o.state.level,
                        "transitions": ",".join(t.level for t in o.transitions),
                        "responses": ",".join(r.type for r in o.responses),
                        "pairs": ";".join(f"{p.other}:r{p.risk}:tc{p.t_conflict_s:.1f}:cpa{p.cpa_h_m:.0f}@{p.t_cpa_s:.1f}"
                                          f":d{p.distance_m:.0f}" for p in o.state.pairs)}})
            return puts
        PAIRS.set(stats.pairs)
        ASSESSED.set(stats.assessed)
        ACTIVE.set(stats.active)
        PROTECTED.set(stats.protected)
        return puts

    def fast_cycle(self, registry: RegistryView, now: float) -> list[tuple[str, bytes]]:
        """The drones near fast-lane twins, at once (their regular cycle comes too)."""
        radius = self.settings.tracker.urgent_radius_m
        published, received = self.urgent_since
        started = time.time()
        twins = self.twins(now)
        merged = time.time()
        near = self.near_urgent(registry, twins, radius)
        if not near:
            return []
        FAST.inc()
        local = within_reach(twins, near, registry.drones, self.settings.deconflict, now)
        puts = self.cycle(registry, now, only=near, twins=local)
        if logger.isEnabledFor(logging.DEBUG):  # where the fast lane's time goes
            logger.debug("fast cycle", extra={"fields": {
                "drones": ",".join(sorted(near)), "puts": len(puts),
                "commands": sum(1 for k, _p in puts if "/cmd/" in k), "twins": len(local),
                "delivered_ms": round((received - published) * 1e3, 1),
                "waited_ms": round((started - received) * 1e3, 1),
                "merged_ms": round((merged - started) * 1e3, 1),
                "cycle_ms": round((time.time() - merged) * 1e3, 1)}})
        return puts

    def protection(self, registry: RegistryView, now: float, twins: list[Twin],
                   grounded: set[str] = frozenset()) -> list[tuple[str, bytes]]:
        """Alerts for drones that lost (or regained) protection; at most STATUS_PERIOD_S apart the status, and a
        signed heartbeat to each drone with an active flight saying whether it is protected (its
        link agent's dead-man's switch, and the command path's echo). A drone on the ground is
        listed ``on_ground``: its chain is judged (its heartbeat says whether it would be
        protected once it flies) but it is neither protected nor alerted."""
        active = {d for d in registry.drones if d in self.owner.mine and registry.active_flight(d) is not None}
        on_ground = active & grounded
        flying = active - on_ground
        for drone in set(self.flying_since) - flying:
            del self.flying_since[drone]
        for drone in flying:
            self.flying_since.setdefault(drone, now)
        mine = {d: tw for d, tw in newest_by_drone(twins).items() if d in active}
        surveillance = Coverage(now, list(self.surveillance.values()), self.limits.surveillance_max_age_s)
        regions = RegionWatch(now, list(self.tracking.values()), self.limits.tracker_max_age_s)
        feeds = FeedWatch(now, self.sent, list(self.tracking.values()),
                          self.limits.surveillance_max_age_s, self.limits.tracker_max_age_s)
        self._say_unfed(feeds)
        live = [i for i, (received, _s) in self.surveillance.items()
                if now - received <= self.limits.surveillance_max_age_s]  # a dead one's clock stamps nothing
        skewed = [c for c in (self.clocks.cause(f"ingest {i}", now) for i in live) if c]
        breaks = {}
        reached: set[str] = set()
        for drone in active:
            tw = mine.get(drone)
            near: list[str] = []
            if tw is not None:
                self.regions[drone] = tw.region
                if not regions.everywhere or feeds.starved:  # else nothing to name, and small tiles are many
                    near = regions_near(tw.lat, tw.lon, self.settings.deconflict.halo_m,
                                        self.settings.grid.tile_deg)
                    reached.update(near)
            if drone in self.paths:
                self.paths[drone].prune(self.limits.ack_deadline_s)
            batch = self.batches.get(tw.region) if tw else None
            breaks[drone] = chain_breaks(now, self.limits, tw, self.batch_rx.get(tw.region) if tw else None,
                                         surveillance, drone in self.links, self.link_states.get(drone),
                                         self.paths.get(drone), batch is not None and batch.shedding,
                                         near, regions, feeds)
            clocks = [self.clocks.cause(f"link agent of {drone}", now)]
            if tw is not None:
                clocks.append(self.clocks.cause(f"tracker of region {tw.region}", now))
            breaks[drone] += [c for c in clocks if c] + skewed
            if drone in flying:  # on the ground a station may well not hear it
                transponder = registry.drones[drone].transponder
                unheard = unheard_transponder(now, transponder, self.transponder_heard.get(drone, {}).get(transponder),
                                              self.settings.deconflict.transponder_silent_s,
                                              self.flying_since.get(drone))
                if unheard:
                    breaks[drone].append(unheard)
            if drone in self.failed:
                breaks[drone].append(f"its deconfliction failed ({self.failed[drone]})")
            if self.cycle_took_s > self.settings.deconflict.cycle_budget_s:
                breaks[drone].append(f"deconfliction behind: its last cycle took {self.cycle_took_s:.1f} s "
                                     f"(budget {self.settings.deconflict.cycle_budget_s:.1f} s)")
        events = self.watch.update(now, {d: c for d, c in breaks.items() if d in flying})
        puts = [self._protection_alert(ev, registry, now) for ev in events]
        for ev in events:  # back from the safe state: on along the route
            if ev.level == "protected":
                puts += self._leave_safe_state(registry.drones[ev.drone], registry.active_flight(ev.drone),
                                               mine.get(ev.drone), now)
        protected = sorted(self.watch.now_protected)
        unprotected = sorted(flying - self.watch.now_protected)
        UNPROTECTED.set(len(unprotected))
        UNTRACKED.set(len(regions.untracked(reached)))
        if now + 1.0 / self.settings.deconflict.cycle_hz > self.next_status:  # the next cycle is too late
            self.next_status = now + STATUS_PERIOD_S
            puts.append((self.keys.protection(self.instance),
                         encode(Protection(t=now, instance=self.instance, protected=protected,
                                           unprotected=unprotected, causes=dict(self.watch.causes),
                                           on_ground=sorted(on_ground)))))
            for drone in sorted(active):
                whole = drone in self.watch.now_protected or (drone in on_ground and not breaks[drone])
                puts.append(self._heartbeat(registry.drones[drone], now, whole))
        for drone in set(self.paths) - set(registry.drones):
            del self.paths[drone]
        return puts

    def _say_unfed(self, feeds: FeedWatch) -> None:
        """Log each region as its tracker stops (and starts again) being fed, and count them."""
        UNFED.set(len(feeds.starved))
        for region in sorted(set(feeds.starved) - self.unfed):
            instance, lag = feeds.starved[region]
            log(logger, logging.WARNING, "tracker not fed", region=region, ingest=instance,
                behind_s=None if lag is None else round(lag, 2))
        for region in sorted(self.unfed - set(feeds.starved)):
            log(logger, logging.INFO, "tracker fed again", region=region)
        self.unfed = set(feeds.starved)

    def monitor_conformance(self, registry: RegistryView, twins: list[Twin], now: float
                            ) -> list[tuple[str, bytes]]:
        """Each flying flight against its volumes, and drone-class tracks with no flight
        (:mod:`services.deconflict.conformance`), every ``conformance.period_s``."""
        if now < self.next_conformance:
            return []
        self.next_conformance = now + self.settings.conformance.period_s
        mine = newest_by_drone(twins)
        for drone, tw in mine.items():
            self.regions[drone] = tw.region
        self.conform.hear(mine.values())
        # "Not heard" is said only of a drone whose region's tracker is publishing: a dead or
        # frozen tracker (or this instance cut off) is our blindness, not the drone's silence.
        wall = time.time()
        tracking = TrackedRegions(
            frozenset(r for r, t in self.batch_rx.items() if wall - t <= self.limits.tracker_max_age_s),
            RegionWatch(wall, list(self.tracking.values()), self.limits.tracker_max_age_s))
        everything = list(registry.flights.values())
        flights = [f for f in everything if f.drone in self.owner.mine]
        puts = []
        for verdict in self.conform.update(now, flights, mine, self.regions, tracking):
            CONFORMANCE.labels(verdict.state).inc()
            log(logger, logging.WARNING if verdict.state != "Activated" else logging.INFO, "conformance",
                flight=verdict.flight, drone=verdict.drone, state=verdict.state, previous=verdict.previous,
                reason=verdict.reason)
            puts.append((self.keys.conformance(verdict.region, verdict.flight), encode(verdict)))
        flying = {f.drone for f in everything if f.state in FLYING_STATES}
        ours = twins if self.own.everything else [tw for tw in twins if self.own.owns(tw.region)]
        for seen in self.conform.unknown(now, ours, flying):
            UNKNOWN.inc()
            log(logger, logging.WARNING, "unknown drone", track=seen.track, region=seen.region,
                drone=seen.drone, reason=seen.reason)
            puts.append((self.keys.unknown(seen.region, seen.track), encode(seen)))
        return puts

    def _leave_safe_state(self, info: DroneInfo, flight: FlightInfo | None, twin: Twin | None,
                          now: float) -> list[tuple[str, bytes]]:
        """A drone its link agent put in hold while it was unprotected goes on along its route once
        it is protected again, at the route point ahead of it (an RTL is left alone: the drone is
        on its way home)."""
        link = self.link_states.get(info.id)
        if link is None or link[1].safe_state != "hold" or flight is None or len(flight.route) < 2 or twin is None:
            return []
        ahead = nearest_route_index(flight.route, twin.lat, twin.lon)
        return [self._command(info, self._by_reposition(info, flight, Response(
            type="resume", waypoint=ahead, reason="protected again: on from the safe state")), now)]

    def _by_reposition(self, info: DroneInfo, flight: FlightInfo | None, resp: Response) -> Response:
        """A resume to a drone whose autopilot has no mission yet becomes a reposition to the
        route point (and the next ones follow: :meth:`follow_routes`); any other motion command
        ends such a return."""
        link = self.link_states.get(info.id)
        if resp.type != "resume":
            self.following.pop(info.id, None)
            return resp
        if flight is None or not mission_missing(link[1] if link else None) or \
                not 0 <= resp.waypoint < len(flight.route):
            self.following.pop(info.id, None)
            return resp
        self.following[info.id] = Following(flight.id, resp.waypoint)
        point = flight.route[resp.waypoint]
        return Response("reposition", point.lat, point.lon, point.alt_m, flight.speed_ms,
                        reason=f"{resp.reason} (the autopilot has no mission: by reposition to route "
                               f"point {resp.waypoint})")

    def follow_routes(self, registry: RegistryView, twins: list[Twin], now: float) -> list[tuple[str, bytes]]:
        """Drones returned along their route by repositions: the next point once one is reached,
        or back to their mission (a resume) once the autopilot has it again."""
        puts = []
        mine = {tw.drone: tw for tw in twins if tw.drone in self.following}
        for drone, following in list(self.following.items()):
            info, flight = registry.drones.get(drone), registry.active_flight(drone)
            if info is None or flight is None or flight.id != following.flight:
                del self.following[drone]
                continue
            link = self.link_states.get(drone)
            if not mission_missing(link[1] if link else None):
                del self.following[drone]
                puts.append(self._command(info, Response(
                    "resume", waypoint=following.index, reason="the mission is uploaded again: resumed"), now))
                continue
            tw = mine.get(drone)
            nxt = next_point(flight, following, tw.lat, tw.lon) if tw is not None else None
            if nxt is not None:
                following.index = nxt
                point = flight.route[nxt]
                puts.append(self._command(info, Response(
                    "reposition", point.lat, point.lon, point.alt_m, flight.speed_ms,
                    reason=f"along the route by reposition (no mission): point {nxt}"), now))
        return puts

    def _heartbeat(self, info: DroneInfo, now: float, protected: bool) -> tuple[str, bytes]:
        """'Protected now' (or not): the link agent puts the drone in its safe state when none saying
        so comes for its time, and echoes each one (the command path's round trip)."""
        self.paths.setdefault(info.id, CommandPath()).beat(now)
        cmd = Command(id=uuid.uuid4().hex, drone=info.id, seq=self._seq(now), t=now,
                      expires=now + self.settings.deconflict.command_ttl_s, type="heartbeat",
                      safe_state=info.safe_state, safe_after_s=info.safe_after_s, protected=protected,
                      epoch=self.drone_epoch.get(info.id, self.failover.epoch))
        return self.keys.heartbeat(info.id), encode(sign(cmd, self._key(info)))

    def _seq(self, now: float) -> int:
        """Strictly increasing (two commands to one drone in one cycle), and bound to the time."""
        self.last_seq = max(self.last_seq + 1, command_seq(now))
        return self.last_seq

    def _key(self, info: DroneInfo) -> bytes:
        return drone_key(self.settings.security.command_secret, info.id, info.registration)

    def _protection_alert(self, ev: ProtectionEvent, registry: RegistryView, now: float) -> tuple[str, bytes]:
        region = self.regions.get(ev.drone)
        if region is None:
            flight = registry.active_flight(ev.drone)
            first = flight.route[0] if flight and flight.route else None
            region = region_of(first.lat, first.lon, self.settings.grid.tile_deg) if first else "unknown"
        return self._alert(ev.drone, region, Transition(ev.level, ev.previous, ev.reason), now)

    def _alert(self, drone: str, region: str, tr: Transition, now: float) -> tuple[str, bytes]:
        alert = Alert(t=now, id=uuid.uuid4().hex, drone=drone, region=region, level=tr.level,
                      previous=tr.previous, other=tr.other, p_c=tr.p_c, distance_m=tr.distance_m,
                      reason=tr.reason)
        ALERTS.labels(tr.level).inc()
        log(logger, logging.INFO, "alert", drone=drone, level=tr.level, previous=tr.previous,
            other=tr.other, p_c=round(tr.p_c, 3), distance_m=round(tr.distance_m, 1), reason=tr.reason)
        return self.keys.alert(region, drone), encode(alert)

    def resend_due(self, drones: dict[str, DroneInfo], now: float) -> list[tuple[str, bytes]]:
        """The newest command of each drone whose result said it was not carried out, again
        (:mod:`services.deconflict.resend`), unless nobody would hear it or the drone is
        unprotected (its safe state rules then)."""
        puts = []
        for drone, last in self.resender.due(now):
            info = drones.get(drone)
            if info is None or drone not in self.links or drone in self.watch.lapsed:
                continue
            RESENT.labels(last.result).inc()
            resp = replace(last.response, reason=f"{last.response.reason} (sent again: {last.result})")
            puts.append(self._command(info, resp, now, attempts=last.attempts + 1, original=last))
        return puts

    def _command(self, info: DroneInfo, resp: Response, now: float, attempts: int = 0,
                 original: LastCommand | None = None) -> tuple[str, bytes]:
        drone = info.id
        cmd = Command(id=uuid.uuid4().hex, drone=drone, seq=self._seq(now), t=now,
                      expires=now + self.settings.deconflict.command_ttl_s, type=resp.type,
                      lat=resp.lat, lon=resp.lon, alt_m=resp.alt_m, speed_ms=resp.speed_ms,
                      waypoint=resp.waypoint, reason=resp.reason,
                      epoch=self.drone_epoch.get(drone, self.failover.epoch))
        cmd = sign(cmd, self._key(info))
        self.paths.setdefault(drone, CommandPath()).sent(cmd.id, now)
        self.resender.sent(drone, cmd.id, original.response if original else resp, now, attempts,
                           original.first_t if original else None)
        COMMANDS.labels(resp.type).inc()
        log(logger, logging.INFO, "command", drone=drone, type=resp.type, id=cmd.id,
            lat=round(resp.lat, 6), lon=round(resp.lon, 6), alt_m=round(resp.alt_m, 1),
            waypoint=resp.waypoint, reason=resp.reason)
        return self.keys.cmd(drone), encode(cmd)

    def recover_states(self, session, timeout_s: float = 1.0) -> None:
        """A cold start: the drones' last states as the api kept them (none: from scratch)."""
        try:
            for reply in session.get(self.keys.drone_state(), timeout=timeout_s):
                if reply.ok is not None:
                    try:
                        self.keep_state(decode(reply.ok.payload.to_bytes(), DroneStateRecord))
                    except DecodeError:
                        continue
        except Exception as err:  # noqa: BLE001 - no api: nothing to recover, said
            log(logger, logging.WARNING, "drone states not recovered", error=str(err)[:120])

    def _on_link(self, sample) -> None:
        """Zenoh callback: only queue the token's appearance or disappearance."""
        self.inbox.put_nowait((str(sample.key_expr), LINK_GONE if is_delete(sample.kind) else LINK_UP, sample.kind))

    def run(self, stop: threading.Event) -> None:
        period = 1.0 / self.settings.deconflict.cycle_hz
        with open_session(self.settings.zenoh) as session:
            subs = [*(session.declare_subscriber(self.keys.twin(chunk), to_queue(self.inbox)) for chunk in self.hears),
                    *(session.declare_subscriber(self.keys.twin_urgent(chunk), to_queue(self.inbox))
                      for chunk in self.hears),
                    session.declare_subscriber(self.keys.cmd_ack(), to_queue(self.inbox)),
                    session.declare_subscriber(self.keys.link(), to_queue(self.inbox)),
                    session.declare_subscriber(self.keys.surveillance(), to_queue(self.inbox)),
                    session.declare_subscriber(self.keys.tracking(), to_queue(self.inbox)),
                    session.declare_subscriber(self.keys.sync(), to_queue(self.inbox)),
                    session.liveliness().declare_subscriber(self.keys.alive("link"), self._on_link,
                                                            history=True),
                    session.declare_subscriber(self.keys.deconflict_claim(self.group), to_queue(self.inbox)),
                    session.declare_subscriber(self.keys.drone_state(), to_queue(self.inbox)),
                    session.liveliness().declare_subscriber(self.keys.deconflict_member(self.group),
                                                            self._on_link, history=True)]
            registry = RegistryView(self.keys)
            registry.start(session)
            self.recover_states(session)
            self.failover.started = time.time()
            member = session.liveliness().declare_token(self.keys.deconflict_member(self.group, self.instance))
            token = session.liveliness().declare_token(self.keys.alive("deconflict", self.instance))
            log(logger, logging.INFO, "deconflict running", drones=len(registry.drones), group=self.group,
                instance=self.instance, states_recovered=len(self.mirror),
                regions=",".join(sorted(self.own.regions)) or self.settings.deconflict.shard,
                hears=len(self.hears) if self.hears != ["*"] else "all")
            settle_gc()
            next_cycle = time.time()
            last_fast = 0.0
            fast_gap = self.settings.deconflict.fast_interval_s

            def urgent_due() -> bool:
                return bool(self.urgent_pending) and time.time() - last_fast >= fast_gap

            lease_s = self.settings.zenoh.lease_ms / 1000 if self.settings.zenoh.lease_ms else None
            last_pass = time.monotonic()
            try:
                while not stop.is_set():
                    tick = time.monotonic()
                    if paused(tick - last_pass, lease_s) and self.failover.active:
                        self.cycle_took_s = 0.0  # a freeze, not a slow cycle: held until it hears its group
                        self.rehear = Rehear(woke_t=time.time(), woke_mono=tick)
                        PAUSES.inc()
                        log(logger, logging.WARNING, "paused: acts again once it has heard its group",
                            paused_s=round(tick - last_pass, 2), group=self.group, epoch=self.failover.epoch)
                    last_pass = tick
                    held = self.held(tick)
                    if urgent_due() and (held or not self.failover.active):
                        self.urgent_pending = []  # a standby commands nothing
                    if urgent_due():  # the fast lane first, whatever woke the loop
                        started = time.perf_counter()
                        last_fast = time.time()
                        registry.poll()
                        for key, payload in self.fast_cycle(registry, last_fast):
                            session.put(key, payload)
                        FAST_CYCLE.observe(time.perf_counter() - started)
                    handle_until(self.inbox, min(next_cycle, last_fast + fast_gap) if self.urgent_pending
                                 else next_cycle, self.handle, stop, wake=urgent_due)
                    if time.time() < next_cycle:
                        continue
                    if held:  # the inbox is read (a newer claim deposes it), nothing is said
                        next_cycle = next_slot(next_cycle, period, time.time())
                        continue
                    registry.poll()
                    started = time.perf_counter()
                    now = time.time()
                    role, puts = self.role(now)
                    if role == "active":
                        puts += self.cycle(registry, now)
                        puts += self.replicate(now)
                    for key, payload in puts:
                        session.put(key, payload)
                    took = time.perf_counter() - started
                    CYCLE.observe(took)
                    self.cycle_took_s = took if role == "active" else 0.0
                    if self.cycle_took_s > self.settings.deconflict.cycle_budget_s:
                        log(logger, logging.WARNING, "cycle overran its budget: no drone protected",
                            took_s=round(took, 3), budget_s=self.settings.deconflict.cycle_budget_s)
                    next_cycle = next_slot(next_cycle, period, time.time())
            finally:
                token.undeclare()
                member.undeclare()
                registry.close()
                for s in subs:
                    s.undeclare()


def run(settings: Settings, stop: threading.Event) -> None:
    Deconflict(settings).run(stop)
