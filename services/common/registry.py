"""A service's read-only view of the api's registry: drones and flights.

Subscribe first, then ask the api's queryable for the snapshot, so that no
change between the two is missed; the newer of two versions (``t``) wins.
"""

from __future__ import annotations

import logging
import queue
from dataclasses import dataclass, field

import zenoh

from services.common.keys import Keys
from services.common.logs import log
from services.common.schemas import (
    FLYING_STATES,
    DecodeError,
    DroneInfo,
    FlightInfo,
    GeofenceInfo,
    decode,
)
from services.common.session import get_all, is_delete, to_queue

logger = logging.getLogger("dacm.registry")


@dataclass
class RegistryView:
    keys: Keys
    drones: dict[str, DroneInfo] = field(default_factory=dict)
    flights: dict[str, FlightInfo] = field(default_factory=dict)
    geofences: dict[str, GeofenceInfo] = field(default_factory=dict)
    _queue: queue.Queue = field(default_factory=queue.Queue)
    _subscriber: zenoh.Subscriber | None = None
    changed: bool = False

    def start(self, session: zenoh.Session, timeout_s: float = 2.0) -> None:
        self._subscriber = session.declare_subscriber(self.keys.registry_all(), to_queue(self._queue))
        for key, payload in get_all(session, self.keys.registry_all(), timeout_s):
            self.apply(key, payload, deleted=False)

    def close(self) -> None:
        if self._subscriber is not None:
            self._subscriber.undeclare()
            self._subscriber = None

    def poll(self) -> bool:
        """Apply every queued change; True when something changed."""
        changed = False
        while True:
            try:
                key, payload, kind = self._queue.get_nowait()
            except queue.Empty:
                return changed
            changed |= self.apply(key, payload, deleted=is_delete(kind))

    def apply(self, key: str, payload: bytes, deleted: bool) -> bool:
        try:
            kind, ident = self.keys.chunk(key, 1), self.keys.chunk(key, 2)
        except IndexError:
            return False
        tables: dict[str, dict] = {"drone": self.drones, "flight": self.flights, "geofence": self.geofences}
        if kind not in tables:
            return False
        table = tables[kind]
        if deleted:
            return table.pop(ident, None) is not None
        try:
            item = decode(payload, {"drone": DroneInfo, "flight": FlightInfo, "geofence": GeofenceInfo}[kind])
        except DecodeError as err:
            log(logger, logging.WARNING, "bad registry message", key=key, error=str(err))
            return False
        old = table.get(ident)
        if old is not None and old.t > item.t:
            return False
        table[ident] = item
        return True

    def active_flight(self, drone: str) -> FlightInfo | None:
        """The drone's flight that is flying now (Activated, Nonconforming or Contingent)."""
        best = None
        for flight in self.flights.values():
            if flight.drone == drone and flight.state in FLYING_STATES and (best is None or flight.t > best.t):
                best = flight
        return best
