"""``dacm tracker``: observations and telemetry in, twins out per region, snapshot queryable."""

from __future__ import annotations

import logging
import queue
import threading
import time

import zenoh
from prometheus_client import Counter, Gauge

from services.common.config import Settings
from services.common.keys import Keys
from services.common.logs import log
from services.common.registry import RegistryView
from services.common.runtime import handle_until, instance_id
from services.common.schemas import DecodeError, ObsBatch, Telemetry, TwinBatch, decode, encode
from services.common.session import open_session, to_queue
from services.tracker.twins import TwinTable

logger = logging.getLogger("dacm.tracker")

UPDATES = Counter("dacm_tracker_updates_total", "Measurements fused", ["source"])
REJECTED = Counter("dacm_tracker_rejected_total", "Messages not fused", ["reason"])
TWINS = Gauge("dacm_tracker_twins", "Twins held by this shard")


class Tracker:
    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.keys = Keys(settings.zenoh.prefix)
        self.table = TwinTable(settings.tracker, settings.grid.tile_deg)
        self.regions = settings.tracker.regions
        self.inbox: queue.Queue = queue.Queue()
        self.queries: queue.Queue = queue.Queue()

    def owns(self, region: str) -> bool:
        return "*" in self.regions or region in self.regions

    def handle(self, key: str, payload: bytes) -> None:
        kind = self.keys.chunk(key, 0)
        try:
            if kind == "obs":
                batch = decode(payload, ObsBatch)
                for obs in batch.obs:
                    if self.table.observe(obs):
                        UPDATES.labels(obs.source).inc()
                    else:
                        REJECTED.labels("older_than_twin").inc()
            elif kind == "telemetry":
                tel = decode(payload, Telemetry)
                if self.table.observe_telemetry(tel):
                    UPDATES.labels("telemetry").inc()
                else:
                    REJECTED.labels("older_than_twin").inc()
        except (DecodeError, ValueError) as err:
            REJECTED.labels("malformed").inc()
            log(logger, logging.WARNING, "malformed message", key=key, error=str(err)[:200])

    def batches(self, now: float) -> dict[str, TwinBatch]:
        return {region: TwinBatch(t=now, region=region, twins=twins)
                for region, twins in self.table.snapshot(now).items() if self.owns(region)}

    def sync_registry(self, registry: RegistryView) -> None:
        for drone_id, drone in registry.drones.items():
            self.table.register_drone(drone_id, drone.transponder)
        for drone_id in list(self.table.transponder_of_drone):
            if drone_id not in registry.drones:
                self.table.forget_drone(drone_id)

    def answer(self, query: zenoh.Query, now: float) -> None:
        for region, batch in self.batches(now).items():
            key = self.keys.twin_snapshot(region)
            if zenoh.KeyExpr(key).intersects(query.key_expr):
                query.reply(key, encode(batch))

    def run(self, stop: threading.Event) -> None:
        cfg = self.settings.tracker
        period = 1.0 / cfg.publish_hz
        with open_session(self.settings.zenoh) as session:
            subs = [session.declare_subscriber(self.keys.obs(r), to_queue(self.inbox))
                    for r in (["*"] if "*" in self.regions else self.regions)]
            subs.append(session.declare_subscriber(self.keys.telemetry(), to_queue(self.inbox)))
            queryables = [session.declare_queryable(self.keys.twin_snapshot(r), self.queries.put_nowait)
                          for r in (["*"] if "*" in self.regions else self.regions)]
            registry = RegistryView(self.keys)
            registry.start(session)
            self.sync_registry(registry)
            token = session.liveliness().declare_token(
                self.keys.alive("tracker", instance_id()))
            log(logger, logging.INFO, "tracker running", regions=",".join(self.regions))
            next_publish = time.time()
            try:
                while not stop.is_set():
                    if registry.poll():
                        self.sync_registry(registry)
                    handle_until(self.inbox, next_publish, self.handle, stop)
                    now = time.time()
                    while not self.queries.empty():
                        self.answer(self.queries.get_nowait(), now)
                    self.table.expire(now)
                    for region, batch in self.batches(now).items():
                        session.put(self.keys.twin(region), encode(batch))
                    TWINS.set(len(self.table.twins))
                    next_publish = max(next_publish + period, now)
            finally:
                token.undeclare()
                registry.close()
                for q in queryables:
                    q.undeclare()
                for s in subs:
                    s.undeclare()


def run(settings: Settings, stop: threading.Event) -> None:
    Tracker(settings).run(stop)
