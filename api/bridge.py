"""The api's zenoh side: registry changes out, registry snapshot queryable, audit in."""

from __future__ import annotations

import json
import logging
import queue
import threading

import zenoh

from api.store import Store
from services.common.config import Settings
from services.common.keys import Keys
from services.common.logs import log
from services.common.runtime import instance_id
from services.common.schemas import DroneInfo, FlightInfo, Waypoint, encode
from services.common.session import open_session, to_queue

logger = logging.getLogger("dacm.api.bridge")


def drone_info(row: dict) -> DroneInfo:
    return DroneInfo(id=row["id"], operator=row["operator_id"], transponder=row["transponder"],
                     model=row["model"], max_speed_ms=row["max_speed_ms"], climb_ms=row["climb_ms"],
                     descent_ms=row["descent_ms"], diversion_deg=row["diversion_deg"],
                     turn_rate_dps=row["turn_rate_dps"], control=row["control"],
                     mission=row["mission"], t=row["updated"])


def flight_info(row: dict) -> FlightInfo:
    return FlightInfo(id=row["id"], drone=row["drone_id"], operator=row["operator_id"],
                      state=row["state"], route=[Waypoint(**w) for w in row["route"]],
                      speed_ms=row["speed_ms"], t=row["updated"])


class Bridge:
    def __init__(self, settings: Settings, store: Store) -> None:
        self.settings = settings
        self.store = store
        self.keys = Keys(settings.zenoh.prefix)
        self.session: zenoh.Session | None = None
        self.stop = threading.Event()
        self.events: queue.Queue = queue.Queue()
        self.queries: queue.Queue = queue.Queue()
        self.threads: list[threading.Thread] = []
        self.declared: list = []

    def start(self) -> None:
        self.session = open_session(self.settings.zenoh)
        s = self.session
        self.declared = [
            s.declare_queryable(self.keys.registry_all(), self.queries.put_nowait),
            s.declare_subscriber(self.keys.alert(), to_queue(self.events)),
            s.declare_subscriber(self.keys.cmd(), to_queue(self.events)),
            s.declare_subscriber(self.keys.cmd_ack(), to_queue(self.events)),
        ]
        self.declared.append(s.liveliness().declare_token(self.keys.alive("api", instance_id())))
        for target in (self._serve_queries, self._write_audit):
            t = threading.Thread(target=target, daemon=True)
            t.start()
            self.threads.append(t)

    def close(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(timeout=2)
        for d in self.declared:
            d.undeclare()
        if self.session is not None:
            self.session.close()
            self.session = None

    def publish_drone(self, row: dict) -> None:
        if self.session:
            self.session.put(self.keys.registry("drone", row["id"]), encode(drone_info(row)))

    def delete_drone(self, drone_id: str) -> None:
        if self.session:
            self.session.delete(self.keys.registry("drone", drone_id))

    def publish_flight(self, row: dict) -> None:
        if self.session:
            self.session.put(self.keys.registry("flight", row["id"]), encode(flight_info(row)))

    def _serve_queries(self) -> None:
        while not self.stop.is_set():
            try:
                query = self.queries.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                for row in self.store.list_drones():
                    key = self.keys.registry("drone", row["id"])
                    if zenoh.KeyExpr(key).intersects(query.key_expr):
                        query.reply(key, encode(drone_info(row)))
                for row in self.store.list_flights():
                    key = self.keys.registry("flight", row["id"])
                    if zenoh.KeyExpr(key).intersects(query.key_expr):
                        query.reply(key, encode(flight_info(row)))
            except Exception as exc:  # a bad query must not stop the bridge
                log(logger, logging.ERROR, "registry query failed", error=str(exc))
            finally:
                del query

    def _write_audit(self) -> None:
        while not self.stop.is_set():
            try:
                first = self.events.get(timeout=0.2)
            except queue.Empty:
                continue
            batch = [first]
            while len(batch) < 500:
                try:
                    batch.append(self.events.get_nowait())
                except queue.Empty:
                    break
            entries = []
            for key, payload, _ in batch:
                kind = self.keys.chunk(key, 0)
                try:
                    body = json.loads(payload)
                except ValueError:
                    continue
                entries.append((float(body.get("t", 0.0)), kind, str(body.get("drone", "")),
                                json.dumps(body)))
            if entries:
                self.store.append_audit(entries)
