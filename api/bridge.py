"""The api's zenoh side: registry changes out, registry snapshot queryable,
alerts, commands and acknowledgements into the audit log and the live stream,
traffic snapshots from the tracker's queryables, once-a-second traffic frames
(twins and zones) to the stream, and the stations' health from ingest."""

from __future__ import annotations

import json
import logging
import math
import queue
import threading
import time
import uuid

import msgspec
import numpy as np
import zenoh
from prometheus_client import Counter

from api.events import Broadcaster, Event
from api.store import Conflict, NotFound, Operator, Store
from services.common.config import Settings
from services.common.geodesy import region_of
from services.common.keys import Keys
from services.common.logs import log
from services.common.runtime import instance_id
from services.common.schemas import (
    FLYING_STATES,
    Alert,
    Conformance,
    DroneInfo,
    DroneStateRecord,
    Extent,
    FlightInfo,
    GeofenceInfo,
    Protection,
    Twin,
    TwinBatch,
    UnknownDrone,
    Waypoint,
    decode,
    encode,
    keyed,
)
from services.common.session import get_all, is_delete, open_session, to_queue
from services.deconflict.protection import silent_deconflict
from services.deconflict.zones import travel_distances, zone_settings

logger = logging.getLogger("dacm.api.bridge")
MISFILED = Counter("dacm_api_misfiled_events_total",
                   "Alerts, commands or acks whose body named another drone than their key (refused)")
AUDITED = ("alert", "cmd", "cmd_ack")
DECONFLICT_SILENT_S = 1.25
"""A flying drone that no deconflict instance has judged (listed in its twice-a-second
protection status) for this long is alerted ``unprotected`` by the api."""
FABRIC_SILENT_S = 0.6
"""The api itself heard nothing (twins come five times a second per region) for this long: it is
the one cut off, and judges nobody."""
RESUBSCRIBE_S = 1.0
"""Back on the fabric after being cut off, the api waits this much longer than
``DECONFLICT_SILENT_S`` before it judges deconflict silent. On a reconnect zenoh declares each
subscriber to the router again one by one, and a far publisher sends on a key only once that
key's declaration has reached its own router: one key's samples can come back a second after
another's (the twins 0.6 s before the protection statuses after the api's router was killed and
restarted, tests/test_distributed.py). Without this the api blamed a live deconflict."""
WATCH_PERIOD_S = 0.25
MONITOR_ACCOUNT = "internal:conformance"
"""The account conformance verdicts change flights as (the audit's ``by``); ``internal:`` names
cannot be given to operators (api.models.OperatorIn)."""
WATCH_GRACE_S = 5.0
"""After the api starts, deconflict's statuses are waited for this long before judging."""


def drone_info(row: dict) -> DroneInfo:
    return DroneInfo(id=row["id"], operator=row["operator_id"], transponder=row["transponder"],
                     model=row["model"], max_speed_ms=row["max_speed_ms"], climb_ms=row["climb_ms"],
                     descent_ms=row["descent_ms"], diversion_deg=row["diversion_deg"],
                     turn_rate_dps=row["turn_rate_dps"], control=row["control"],
                     mission=row["mission"], registration=row.get("registration", ""),
                     safe_state=row.get("safe_state", "hold"), safe_after_s=row.get("safe_after_s", 5.0),
                     t=row["updated"])


def flight_info(row: dict, extents: list[Extent] = ()) -> FlightInfo:
    return FlightInfo(id=row["id"], drone=row["drone_id"], operator=row["operator_id"],
                      state=row["state"], route=[Waypoint(**w) for w in row["route"]],
                      speed_ms=row["speed_ms"], t=row["updated"], extents=list(extents))


def geofence_info(row: dict, extents: list[Extent]) -> GeofenceInfo:
    return GeofenceInfo(id=row["id"], name=row["name"], reason=row["reason"], extents=extents,
                        t=row["updated"])


TRACK_FIELDS = ("id", "lat", "lon", "alt_m", "ve", "vn", "vu", "kind", "drone", "callsign", "ictd_m",
                "pctd_m", "coasting", "sigma_h_m")


def traffic_frame(batch: TwinBatch, zones: list[dict], settings: Settings) -> dict:
    """A region's twins as rows of ``TRACK_FIELDS`` (compact: thousands a second), with the
    ICTD/PCTD of every track (section 3's formulas, one home) and the zones deconflict saw."""
    twins = batch.twins
    speed = np.array([math.hypot(t.ve, t.vn) for t in twins])
    cfg = settings.deconflict
    ictd, pctd = travel_distances(speed, zone_settings(cfg))
    rows = [[t.id, round(t.lat, 6), round(t.lon, 6), round(t.alt_m, 1), round(t.ve, 2), round(t.vn, 2),
             round(t.vu, 2), "registered" if t.drone else ("manned" if t.source in ("adsb", "mlat") else "drone"),
             t.drone or "", t.callsign, round(float(ictd[i]), 1), round(float(pctd[i]), 1), t.coasting,
             round(t.sigma_h_m, 1)] for i, t in enumerate(twins)]
    return {"t": batch.t, "region": batch.region, "fields": list(TRACK_FIELDS), "tracks": rows,
            "zones": [{k: z.get(k) for k in ("drone", "track", "risk", "p_c", "ictd_m", "pctd_m", "distance_m")}
                      for z in zones]}


BANDS_FRESH_S = 2.0
"""Guidance bands older than this are no longer shown: deconflict renews them at every step of
a drone in an alert state, and stops when the alert is over."""
STATUS_FRESH_S = 2.0
"""A deconflict status older than this says nothing of now (they come at most 0.5 s apart)."""


def protection_by_region(now: float, statuses: list[tuple[float, Protection]],
                         regions: dict[str, str]) -> dict[str, dict]:
    """Every drone the live deconflict instances judge, grouped by its region (``unknown`` when
    no twin or alert has told it yet), for the traffic operators' stream: a drone any instance
    calls unprotected is unprotected, with its cause."""
    out: dict[str, dict] = {}

    def entry(drone: str) -> dict:
        region = regions.get(drone, "unknown")
        return out.setdefault(region, {"t": now, "region": region, "protected": [], "unprotected": {},
                                       "on_ground": []})

    fresh = [s for heard, s in statuses if now - heard <= STATUS_FRESH_S]
    bad = {d: s.causes.get(d, "") for s in fresh for d in s.unprotected}
    for drone, cause in bad.items():
        entry(drone)["unprotected"][drone] = cause
    for s in fresh:
        for drone in s.protected:
            if drone not in bad and drone not in entry(drone)["protected"]:
                entry(drone)["protected"].append(drone)
        for drone in s.on_ground:
            if drone not in bad and drone not in entry(drone)["on_ground"]:
                entry(drone)["on_ground"].append(drone)
    return out


def digest(kind: str, body: dict) -> str:
    """The identity of an audited event, so several api instances write it once."""
    if kind == "cmd_ack":
        return f"cmd_ack:{body.get('id')}:{body.get('result')}:{body.get('attempts')}:{body.get('t')}"
    return f"{kind}:{body.get('id')}"


class Bridge:
    def __init__(self, settings: Settings, store: Store, broadcaster: Broadcaster) -> None:
        self.settings = settings
        self.store = store
        self.broadcaster = broadcaster
        self.keys = Keys(settings.zenoh.prefix)
        self.session: zenoh.Session | None = None
        self.stop = threading.Event()
        self.events: queue.Queue = queue.Queue()
        self.queries: queue.Queue = queue.Queue()
        self.threads: list[threading.Thread] = []
        self.declared: list = []
        self.owners: dict[str, str] = {}
        self.latest_rx: dict[str, float] = {}
        self.latest_twins: dict[str, bytes] = {}
        """The last twin batch of each region (raw: decoded only by the 1 Hz frame loop)."""
        self.zones: dict[tuple[str, str], dict] = {}
        self._zones_lock = threading.Lock()
        self.judged: dict[str, float] = {}
        """Drone -> when a deconflict protection status last listed it (local clock)."""
        self.verdicts: dict[str, str] = {}
        """Drone -> what the last status listing it said (protected, unprotected, on_ground)."""
        self.silent: dict[str, float] = {}
        """Drones alerted unprotected by the watchdog, with when they were last judged."""
        self.regions: dict[str, str] = {}
        self.statuses: dict[str, tuple[float, Protection]] = {}
        """Each deconflict instance's newest protection status (when heard, the status)."""
        self.last_fabric = 0.0
        """When the api last heard the fabric (twins, protection): cut off itself, it judges nobody."""
        self._monitor: Operator | None = None
        self.bands: dict[str, dict] = {}
        """Each drone's newest guidance bands as deconflict published them (while in an alert)."""
        self.drone_states: dict[str, tuple[int, float, bytes]] = {}
        """Each drone's last deconfliction state (epoch, t, the record as published): a restarted
        deconflict group asks for them (``keys.drone_state``), and goes on from there."""

    def start(self) -> None:
        """Opens the session (blocking until a router answers), then serves."""
        s = open_session(self.settings.zenoh)
        if self.stop.is_set():
            s.close()
            return
        self.declared = [
            s.declare_queryable(self.keys.registry_all(), self.queries.put_nowait),
            s.declare_subscriber(self.keys.alert(), to_queue(self.events)),
            s.declare_subscriber(self.keys.cmd(), to_queue(self.events)),
            s.declare_subscriber(self.keys.cmd_ack(), to_queue(self.events)),
            s.declare_subscriber(self.keys.registry_all(), to_queue(self.events)),
            s.declare_subscriber(self.keys.twin(), self._on_twins),
            s.declare_subscriber(self.keys.zones(), self._on_zone),
            s.declare_subscriber(self.keys.bands(), to_queue(self.events)),
            s.declare_subscriber(self.keys.protection(), self._on_protection),
            s.declare_subscriber(self.keys.conformance(), to_queue(self.events)),
            s.declare_subscriber(self.keys.unknown(), to_queue(self.events)),
            s.declare_subscriber(self.keys.drone_state(), self._on_drone_state),
            s.declare_queryable(self.keys.drone_state(), self.queries.put_nowait),
        ]
        self.declared.append(s.liveliness().declare_token(self.keys.alive("api", instance_id())))
        self.session = s
        for target in (self._serve_queries, self._handle_events, self._frames, self._watch_deconflict):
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

    # -- registry out ----------------------------------------------------------------
    def publish_drone(self, row: dict) -> None:
        if self.session:
            self.session.put(self.keys.registry("drone", row["id"]), encode(drone_info(row)))

    def delete_drone(self, drone_id: str, flights: list[str] = ()) -> None:
        if self.session:
            for flight_id in flights:
                self.session.delete(self.keys.registry("flight", flight_id))
            self.session.delete(self.keys.registry("drone", drone_id))

    def publish_flight(self, row: dict) -> None:
        if self.session:
            self.session.put(self.keys.registry("flight", row["id"]),
                             encode(flight_info(row, self.store.flight_extents(row["id"]).get(row["id"], []))))

    def publish_geofence(self, row: dict, extents: list[Extent]) -> None:
        if self.session:
            self.session.put(self.keys.registry("geofence", row["id"]), encode(geofence_info(row, extents)))

    def delete_geofence(self, fence_id: str) -> None:
        if self.session:
            self.session.delete(self.keys.registry("geofence", fence_id))

    # -- traffic ---------------------------------------------------------------------
    def held_traffic(self, regions: list[str], max_age_s: float = 2.0) -> tuple[list[dict], list[str]]:
        """(the twins of the regions whose last batch the api holds, fresh; the other regions)."""
        out, missing = [], []
        now = time.time()
        for region in regions:
            payload = self.latest_twins.get(region)
            if payload is None or now - self.latest_rx.get(region, 0.0) > max_age_s:
                missing.append(region)
                continue
            try:
                batch = decode(payload, TwinBatch)
            except Exception:  # a bad batch: ask the tracker instead
                missing.append(region)
                continue
            out.extend(keyed(batch.twins))
        return out, missing

    def traffic(self, regions: list[str], timeout_s: float = 2.0) -> list[dict]:
        """The tracker's current twins in these regions (its snapshot queryables), all asked at
        once: the answer waits ``timeout_s`` at most, not that for each region."""
        if self.session is None:
            return []
        out = []
        pending = [self.session.get(self.keys.twin_snapshot(r), timeout=timeout_s) for r in regions]
        for replies in pending:
            for reply in replies:
                if reply.ok is None:
                    continue
                try:
                    batch = decode(reply.ok.payload.to_bytes(), TwinBatch)
                except Exception:  # a bad reply is skipped, not fatal
                    continue
                out.extend(keyed(batch.twins))
        return out

    def stations(self, timeout_s: float = 2.0) -> list[dict]:
        """Every ingest instance's station health (its status queryable)."""
        if self.session is None:
            return []
        out = []
        for _key, payload in get_all(self.session, self.keys.ingest_status(), timeout_s):
            try:
                out.extend(json.loads(payload).get("stations", []))
            except (ValueError, AttributeError):
                continue
        return out

    def heard_as(self, transponder: str) -> Twin | None:
        """The live twin of ``transponder`` when the grid hears it now and it is no registered
        drone's (a registration check: rare, so the batches are decoded here)."""
        for payload in list(self.latest_twins.values()):
            try:
                batch = decode(payload, TwinBatch)
            except Exception:  # a bad batch is skipped, not fatal
                continue
            for tw in batch.twins:
                if tw.id == transponder and tw.drone is None:
                    return tw
        return None

    def flag(self, what: str, body: dict, digest_of: str | None = None) -> None:
        """Tell the traffic operators (the event stream; those of its region when it has one)
        of a registration refused or suspect, or of an unknown drone. ``digest_of``: filed once
        whichever api instance files it."""
        log(logger, logging.WARNING, "flagged", what=what, **{k: str(v) for k, v in body.items()})
        event = {"what": what, "t": time.time(), **body}
        region = str(body.get("region", ""))
        self.broadcaster.publish(Event("flag", event, operator="?", region=region))  # traffic operators, admins
        try:  # and in the audit log, for the traffic operators and admins
            self.store.append_audit([(event["t"], "flag", "", json.dumps(event), digest_of)])
        except Exception as exc:  # the store is down: the log and the stream have it
            log(logger, logging.ERROR, "audit write failed", error=str(exc))

    # -- live traffic frames ---------------------------------------------------------
    def _on_twins(self, sample: zenoh.Sample) -> None:
        """zenoh callback: keep the newest batch of the region, nothing more (no decoding here)."""
        self.last_fabric = time.time()
        region = self.keys.last_chunk(str(sample.key_expr))
        self.latest_twins[region] = sample.payload.to_bytes()
        self.latest_rx[region] = self.last_fabric

    def _on_protection(self, sample: zenoh.Sample) -> None:
        """zenoh callback: note who deconflict judged (dict writes only)."""
        try:
            status = decode(sample.payload.to_bytes(), Protection)
        except Exception:  # a bad status is no status
            return
        self.note_status(status, time.time())

    def note_status(self, status: Protection, now: float) -> None:
        """Who deconflict judged, and how. A drone said not protected loses its guidance bands
        at once: bands say which ways are free, and once its chain is broken nobody vouches for
        that (deconflict stops sending them; the last ones would otherwise be served 2 s more)."""
        self.last_fabric = now
        for verdict, drones in (("protected", status.protected), ("on_ground", status.on_ground),
                                ("unprotected", status.unprotected)):
            for drone in drones:
                self.judged[drone] = now
                self.verdicts[drone] = verdict
                if verdict != "protected":
                    self.bands.pop(drone, None)
        self.statuses[status.instance] = (now, status)

    def _watch_deconflict(self) -> None:
        """Deconflict cannot report its own death: a flying drone it stops judging is alerted
        ``unprotected`` here (and ``protected`` when it is judged again). Cut off itself, the api
        cannot tell who is judged: it says that instead, to its own audit and stream (a put is
        delivered to the session's own subscribers without a router), so the operators it
        serves are not left with a ``protected`` nobody can vouch for."""
        started = time.time()
        seeing_since = started + WATCH_GRACE_S - DECONFLICT_SILENT_S
        while not self.stop.wait(WATCH_PERIOD_S):
            now = time.time()
            blind = now - self.last_fabric > FABRIC_SILENT_S
            if blind:
                # Back on the fabric, it waits as long as it would for deconflict's statuses,
                # and for its subscriptions to be routed again, before judging (the twins can
                # come back first; the statuses would look late: RESUBSCRIBE_S).
                seeing_since = now + RESUBSCRIBE_S
                if not self.last_fabric or now - started < WATCH_GRACE_S:
                    continue  # never heard it yet: starting, not cut off
            elif now - seeing_since < DECONFLICT_SILENT_S:
                continue
            try:
                flying = {f["drone_id"]: f for f in self.store.list_flights(limit=100_000)
                          if f["state"] in FLYING_STATES}
            except Exception as exc:  # the store is down: say so, try again
                log(logger, logging.ERROR, "watchdog cannot read flights", error=str(exc))
                continue
            if blind:
                if now - self.last_fabric <= DECONFLICT_SILENT_S:
                    continue  # held back, not yet said: the tolerance a silent deconflict gets
                heard = f"for {now - self.last_fabric:.1f} s"
                for drone in sorted(set(flying) - set(self.silent)):
                    self.silent[drone] = self.judged.get(drone) or now
                    self._watchdog_alert(drone, flying[drone], "unprotected", "protected",
                                         f"the api has heard nothing on the fabric {heard}: it cannot "
                                         "see whether deconflict judges it (the link agent's own "
                                         "dead-man's switch still acts): not known to be protected")
                continue
            # A flight just activated is given as long as anyone to be judged first.
            seen = {d: max(self.judged.get(d, 0.0), float(f.get("updated") or 0.0)) for d, f in flying.items()}
            silent = silent_deconflict(now, set(flying), seen, DECONFLICT_SILENT_S)
            for drone in sorted(silent - set(self.silent)):
                last = self.judged.get(drone)
                self.silent[drone] = last or seen[drone]
                said = (f"no deconflict has judged it for {now - last:.1f} s" if last
                        else "no deconflict has judged it since its flight began")
                self._watchdog_alert(drone, flying[drone], "unprotected", "protected",
                                     f"{said} (deconflict dead, frozen or cut off): not protected")
            for drone in sorted(set(self.silent) - silent):
                if drone in flying and self.verdicts.get(drone) != "protected":
                    continue  # judged again, but not protected: it is said "protected" once it is
                since = self.silent.pop(drone)
                if drone in flying:
                    self._watchdog_alert(drone, flying[drone], "protected", "unprotected",
                                         f"deconflict judges it again after {now - since:.1f} s")

    def _watchdog_alert(self, drone: str, flight: dict, level: str, previous: str, reason: str) -> None:
        route = flight.get("route") or []
        region = self.regions.get(drone) or (
            region_of(route[0]["lat"], route[0]["lon"], self.settings.grid.tile_deg) if route else "unknown")
        alert = Alert(t=time.time(), id=uuid.uuid4().hex, drone=drone, region=region, level=level,
                      previous=previous, reason=reason)
        if level == "unprotected":  # no deconflict vouches for its bands now (note_status)
            self.bands.pop(drone, None)
        log(logger, logging.WARNING if level == "unprotected" else logging.INFO, "alert",
            drone=drone, level=level, reason=reason, by="api watchdog")
        self._put_alert(alert)

    def _on_zone(self, sample: zenoh.Sample) -> None:
        try:
            z = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        with self._zones_lock:
            self.zones[(str(z.get("drone", "")), str(z.get("track", "")))] = z

    def _frames(self) -> None:
        """Once a second, each region's compact traffic frame to the stream (section: dashboard)."""
        while not self.stop.wait(1.0):
            if not self.broadcaster.clients:
                continue
            with self._zones_lock:
                zones, self.zones = list(self.zones.values()), {}
            for region, payload in list(self.latest_twins.items()):
                try:
                    batch = decode(payload, TwinBatch)
                except Exception:  # a bad batch is skipped, not fatal
                    continue
                frame = traffic_frame(batch, [z for z in zones if z.get("t", 0) >= batch.t - 2.0],
                                      self.settings)
                frame["bands"] = [b for b in list(self.bands.values())
                                  if b.get("region") == region and b.get("t", 0) >= batch.t - BANDS_FRESH_S]
                self.broadcaster.publish(Event("traffic", frame, region=region))
                for tw in batch.twins:
                    if tw.drone:
                        self.regions[tw.drone] = region
            for region, body in protection_by_region(time.time(), list(self.statuses.values()), self.regions).items():
                self.broadcaster.publish(Event("protection", body, region=region))

    # -- registry queries and events in ----------------------------------------------
    def _on_drone_state(self, sample) -> None:
        """zenoh callback: keep the newest state of each drone (a dict write, no decoding past
        its epoch and time)."""
        try:
            rec = decode(sample.payload.to_bytes(), DroneStateRecord)
        except Exception:  # a bad record is no record
            return
        have = self.drone_states.get(rec.drone)
        if have is None or (rec.epoch, rec.t) > have[:2]:
            self.drone_states[rec.drone] = (rec.epoch, rec.t, sample.payload.to_bytes())

    def _drone_state_entries(self) -> list[tuple[str, bytes]]:
        return [(self.keys.drone_state(d), data) for d, (_e, _t, data) in list(self.drone_states.items())]

    def _serve_queries(self) -> None:
        while not self.stop.is_set():
            try:
                query = self.queries.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                for key, payload in [*self._registry_entries(), *self._drone_state_entries()]:
                    if zenoh.KeyExpr(key).intersects(query.key_expr):
                        query.reply(key, payload)
            except Exception as exc:  # a bad query must not stop the bridge
                log(logger, logging.ERROR, "registry query failed", error=str(exc))
            finally:
                del query

    def _registry_entries(self):
        for row in self.store.list_drones():
            yield self.keys.registry("drone", row["id"]), encode(drone_info(row))
        volumes = self.store.flight_extents()
        for row in self.store.list_flights(limit=1_000_000):
            if row["state"] != "Ended":
                yield self.keys.registry("flight", row["id"]), encode(flight_info(row, volumes.get(row["id"], [])))
        for row in self.store.list_geofences():
            extents = self.store.geofence_extents(row["id"])
            yield self.keys.registry("geofence", row["id"]), encode(geofence_info(row, extents))

    def owner(self, drone: str) -> str:
        if drone and drone not in self.owners:
            self.owners[drone] = self.store.drone_owner(drone) or ""
        return self.owners.get(drone, "")

    def _handle_events(self) -> None:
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
            entries, announce = [], []
            for key, payload, kind in batch:
                topic = self.keys.chunk(key, 0)
                if topic == "registry":
                    self._registry_event(key, payload, kind)
                    continue
                if topic in ("conformance", "unknown"):
                    try:
                        (self._apply_conformance if topic == "conformance" else self._unknown_drone)(payload)
                    except Exception as exc:  # a bad verdict must not stop the bridge
                        log(logger, logging.ERROR, f"{topic} not applied", error=str(exc)[:200])
                    continue
                try:
                    body = json.loads(payload)
                except ValueError:
                    continue
                if not isinstance(body, dict):
                    continue
                # Filed under the drone the key expression names (the access control proves
                # the sender may publish there), never under a name in the body.
                drone = self.keys.last_chunk(key)
                if str(body.get("drone", "")) != drone:
                    MISFILED.inc()
                    log(logger, logging.WARNING, "event naming another drone refused", key=key,
                        drone=str(body.get("drone", ""))[:64])
                    continue
                if topic == "bands":  # live guidance, not an event of record: kept and streamed, not audited
                    self.bands[drone] = body
                    announce.append(Event("bands", body, drone, self.owner(drone) or "?",
                                          region=str(body.get("region", ""))))
                    continue
                if topic == "alert":
                    self.regions[drone] = str(body.get("region", ""))
                entries.append((float(body.get("t", 0.0)), topic, drone, json.dumps(body), digest(topic, body)))
                announce.append(Event(topic, body, drone, self.owner(drone)))
            if entries:
                try:
                    self.store.append_audit(entries)
                except Exception as exc:  # the store is down: say so, keep the stream going
                    log(logger, logging.ERROR, "audit write failed", error=str(exc), entries=len(entries))
            # Announced once stored: a client that acts on an event from the stream (acknowledges an
            # alert) finds it in the store; announced first, the acknowledgement could meet a 404.
            for event in announce:
                self.broadcaster.publish(event)

    def _apply_conformance(self, payload: bytes) -> None:
        """Conformance monitoring's verdict becomes the flight's state (once: a verdict said
        again, or by two deconflict instances, changes nothing more), alerted to its operator and
        the region's traffic operator (its alert is on the fabric, so audited as any alert), and
        notified to its operator and to the operators of the flights it now threatens."""
        verdict = decode(payload, Conformance)
        try:
            flight = self.store.get_flight(verdict.flight)
        except NotFound:
            return
        if flight["state"] == verdict.state or flight["drone_id"] != verdict.drone:
            return
        try:
            row = self.store.set_flight_state(verdict.flight, self.monitor_account(), verdict.state,
                                              from_state=flight["state"])
        except (Conflict, NotFound) as exc:  # moved on meanwhile (another api applied it), or no such move
            log(logger, logging.INFO, "conformance verdict not applied", flight=verdict.flight,
                state=verdict.state, why=str(exc))
            return
        self.publish_flight(row)
        level = {"Activated": "conforming", "Nonconforming": "nonconforming", "Contingent": "contingent"}[verdict.state]
        reason = f"flight {verdict.flight} {flight['state']} -> {verdict.state}: {verdict.reason}"
        notice = {"kind": "conformance", "flight": verdict.flight, "state": verdict.state,
                  "reason": verdict.reason, "drone": verdict.drone}
        threatened: list[str] = []
        if verdict.state == "Nonconforming":  # where it is known (a Contingent drone is not heard)
            reach = max(100.0, verdict.speed_ms * self.settings.conformance.threat_horizon_s)
            area = Extent(t0=verdict.t, t1=verdict.t + self.settings.conformance.threat_horizon_s,
                          alt_lo=verdict.alt_m - 50.0, alt_hi=verdict.alt_m + 50.0,
                          center=(verdict.lat, verdict.lon), radius_m=reach)
            threatened = [f for f in self.store.flights_meeting(area) if f != verdict.flight]
        self.store.notify([verdict.flight], notice)
        if threatened:
            warning = (f"{verdict.state.lower()} flight {verdict.flight} (drone {verdict.drone}) can reach "
                       f"this flight within {self.settings.conformance.threat_horizon_s:.0f} s")
            self.store.notify(threatened, {**notice, "kind": "threat", "by_flight": verdict.flight,
                                           "conflicts": "Single", "reason": warning})
            reason += f"; flights it threatens notified: {', '.join(threatened)}"
            for other in threatened:  # and alerted to their operators, as any alert of their drone
                row = self.store.get_flight(other)
                self._put_alert(Alert(t=time.time(), id=uuid.uuid4().hex, drone=row["drone_id"],
                                      region=verdict.region, level="threatened", previous="clear",
                                      other=verdict.drone, reason=f"flight {other}: {warning}"))
        alert = Alert(t=time.time(), id=uuid.uuid4().hex, drone=verdict.drone, region=verdict.region,
                      level=level, previous="clear", reason=reason, distance_m=verdict.outside_h_m)
        log(logger, logging.WARNING if level != "conforming" else logging.INFO, "conformance",
            flight=verdict.flight, state=verdict.state, reason=verdict.reason, threatened=len(threatened))
        self._put_alert(alert)

    def _put_alert(self, alert: Alert) -> None:
        """On the fabric, so that it is audited and streamed as any alert (by every api instance
        once: the audit keeps one per alert id)."""
        if self.session is not None:
            self.session.put(self.keys.alert(alert.region, alert.drone), encode(alert))

    def monitor_account(self) -> Operator:
        if self._monitor is None:
            self._monitor = self.store.service_operator(MONITOR_ACCOUNT, role="admin")
        return self._monitor

    def _unknown_drone(self, payload: bytes) -> None:
        """A drone-class track with no flight: a flag for the region's traffic operator."""
        seen = decode(payload, UnknownDrone)
        self.flag("unknown_drone", msgspec.to_builtins(seen), f"unknown:{seen.track}:{seen.t:.3f}")

    def _registry_event(self, key: str, payload: bytes, kind) -> None:
        entity, ident = self.keys.chunk(key, 1), self.keys.chunk(key, 2)
        if is_delete(kind):
            body = {"id": ident, "deleted": True}
            operator = self.owners.get(ident, "") if entity == "drone" else ""
            self.broadcaster.publish(Event(entity, body, ident if entity == "drone" else "",
                                           operator or ("" if entity == "geofence" else "?")))
            return
        try:
            body = json.loads(payload)
        except ValueError:
            return
        operator = str(body.get("operator", ""))
        if entity == "drone":
            self.owners[ident] = operator
        drone = ident if entity == "drone" else str(body.get("drone", ""))
        self.broadcaster.publish(Event(entity, body, drone, operator))
