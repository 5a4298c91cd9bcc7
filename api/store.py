"""The api's store: operators, drones, flights with 4D volumes, geofences, audit.

One interface over two backends (:mod:`api.backends`): sqlite, the embedded
default, and PostgreSQL for several api instances. Every write commits before
the api answers (sqlite with ``synchronous=FULL``), so an acknowledged write
survives a crash of the process or the machine. Strategic deconfliction runs
inside the write transaction that stores the flight, so two submissions that
conflict with each other can never both be accepted.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import secrets
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

from api.airspace import check_held, check_priority, check_volumes, held_km2
from api.backends import Backend, open_backend
from api.exact import INLINE_PAIRS, ExactPool
from api.sealing import Sealer, is_sealed
from services.common.config import AirspaceConfig
from services.common.extents import Extent, overlaps_4d
from services.common.geodesy import regions_in_bbox
from services.common.schemas import decode, encode

KEY_PREFIX = "dacm_"
LIVE_STATES = ("Accepted", "Activated", "Nonconforming", "Contingent")
# ASTM F3548 operational intent states.
FLIGHT_TRANSITIONS: dict[str, set[str]] = {
    "Accepted": {"Activated", "Nonconforming", "Ended"},
    "Activated": {"Nonconforming", "Contingent", "Ended"},
    "Nonconforming": {"Activated", "Contingent", "Ended"},
    "Contingent": {"Ended"},
    "Ended": set(),
}


class NotFound(LookupError):
    pass


class Conflict(ValueError):
    pass


class StrategicConflict(Conflict):
    """A flight's volumes meet accepted flights of equal or higher priority, or geofences."""

    def __init__(self, flights: list[str], geofences: list[str]) -> None:
        self.flights, self.geofences = flights, geofences
        parts = []
        if flights:
            parts.append(f"flights {', '.join(flights)}")
        if geofences:
            parts.append(f"geofences {', '.join(geofences)}")
        super().__init__("the flight's volumes intersect " + " and ".join(parts))


@dataclass(frozen=True)
class Operator:
    id: str
    name: str
    role: str
    regions: tuple[str, ...] = ()
    """Traffic operators: the region tiles they oversee (empty: every region)."""
    max_priority: int | None = None
    """The highest priority an admin lets this operator file at (None: the policy's normal one)."""

    def oversees(self, regions) -> bool:
        """Whether a thing touching these regions is in this operator's view."""
        return self.role == "admin" or not self.regions or bool(set(self.regions) & set(regions))


def _operator(row: dict) -> Operator:
    return Operator(row["id"], row["name"], row["role"], _split(row.get("regions", "")), row.get("max_priority"))


def _split(text: str) -> tuple[str, ...]:
    return tuple(r for r in (text or "").split(",") if r)


def _joined(regions) -> str:
    """Stored as ``,a,b,`` so that one region matches with LIKE '%,a,%'."""
    return f",{','.join(sorted(set(regions)))}," if regions else ""


@dataclass
class Plan:
    """A flight as submitted: route, 4D extents and priority (plain data)."""

    route: list[dict[str, float]]
    extents: list[Extent]
    speed_ms: float
    priority: int
    state: str = "Accepted"
    origin: str = "v1"
    volumes: list[dict] = field(default_factory=list)
    """The extents as F3548 Volume4D JSON, as they are answered back."""
    field: str = "volumes"
    """Where the extents came from in the request (``route``: a corridor; ``area``: flight_planning),
    for the refusals that name it."""
    priority_field: str = "priority"
    checked: bool = False
    """Its volumes were already held to the airspace limits (api/plans.py)."""


def hash_key(key: str) -> str:
    # API keys are 256-bit random tokens, so one round of SHA-256 is enough.
    return hashlib.sha256(key.encode()).hexdigest()


def may_read(operator: Operator, owner: str, regions=None) -> bool:
    """Owners and admins; traffic operators too, within their regions when the thing has
    regions (``None``: not regional, like the drone registry)."""
    if operator.role == "admin" or operator.id == owner:
        return True
    return operator.role == "traffic" and (regions is None or operator.oversees(regions))


def may_write(operator: Operator, owner: str) -> bool:
    return operator.role == "admin" or operator.id == owner


class Store:
    def __init__(self, db: str | Backend, tile_deg: float = 1.0, airspace: AirspaceConfig | None = None,
                 secret: str = "") -> None:
        """``airspace``: the fair-airspace policy every flight is held to (None: none, for tests
        of the strategic check alone). ``secret``: the deployment's command secret, which seals
        the drones' signing keys at rest (api/sealing.py); without one they are kept as given."""
        self.db = db if isinstance(db, Backend) else open_backend(str(db))
        self.tile_deg = tile_deg
        self.airspace = airspace
        self.sealer = Sealer(secret) if secret else None
        self.exact: ExactPool | None = None
        """Worker processes for large exact tests (the api sets one; None: inline)."""
        self.db.migrate()
        if self.sealer is not None:
            self._seal_clear_keys()

    def _seal_clear_keys(self) -> None:
        """Signing keys stored before sealing existed are sealed once, at start."""
        clear = [r for r in self.db.rows("SELECT id, signing_key FROM drones")
                 if r["signing_key"] and not is_sealed(r["signing_key"])]
        if clear:
            with self.db.write():
                for r in clear:
                    self.db.execute("UPDATE drones SET signing_key = ? WHERE id = ?",
                                    (self.sealer.seal(r["id"], r["signing_key"]), r["id"]))

    def ping(self) -> None:
        self.db.one("SELECT 1 AS ok")

    # -- operators -------------------------------------------------------------------
    def create_operator(self, name: str, role: str = "operator", regions=(),
                        max_priority: int | None = None) -> tuple[Operator, str]:
        """A new operator and its API key (shown once, stored hashed)."""
        op_id = uuid.uuid4().hex[:12]
        key_id, key = _new_key()
        with self.db.write():
            self.db.execute("INSERT INTO operators (id, name, role, key_id, key_hash, created, regions, max_priority)"
                            " VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                            (op_id, name, role, key_id, hash_key(key), time.time(), _joined(regions), max_priority))
        return Operator(op_id, name, role, tuple(sorted(set(regions))), max_priority), key

    def grant_priority(self, op_id: str, max_priority: int | None) -> Operator:
        """An admin's grant: the highest priority the operator may file at (None: the normal)."""
        with self.db.write():
            if self.db.one("SELECT id FROM operators WHERE id = ?", (op_id,)) is None:
                raise NotFound(op_id)
            self.db.execute("UPDATE operators SET max_priority = ? WHERE id = ?", (max_priority, op_id))
        return _operator(self.db.one("SELECT * FROM operators WHERE id = ?", (op_id,)))

    def service_operator(self, name: str, role: str = "operator") -> Operator:
        """The operator of this name, made (without a usable key) the first time."""
        row = self.db.one("SELECT * FROM operators WHERE name = ? ORDER BY created LIMIT 1", (name,))
        if row is None:
            op, _key = self.create_operator(name, role)
            return op
        return _operator(row)

    def rotate_key(self, op_id: str) -> str:
        """A new API key for an operator; the old one stops working at once."""
        key_id, key = _new_key()
        with self.db.write():
            if self.db.one("SELECT id FROM operators WHERE id = ?", (op_id,)) is None:
                raise NotFound(op_id)
            self.db.execute("UPDATE operators SET key_id = ?, key_hash = ? WHERE id = ?",
                            (key_id, hash_key(key), op_id))
        return key

    def list_operators(self) -> list[Operator]:
        return [_operator(r) for r in self.db.rows("SELECT * FROM operators ORDER BY created")]

    def authenticate(self, key: str) -> Operator | None:
        if not key.startswith(KEY_PREFIX) or key.count("_") < 2:
            return None
        key_id = key[len(KEY_PREFIX):].split("_", 1)[0]
        row = self.db.one("SELECT * FROM operators WHERE key_id = ?", (key_id,))
        if row is None or not hmac.compare_digest(row["key_hash"], hash_key(key)):
            return None
        return _operator(row)

    # -- drones ----------------------------------------------------------------------
    def create_drone(self, operator: Operator, fields: dict[str, Any]) -> dict[str, Any]:
        now = time.time()
        fields = dict(fields)
        drone_id = fields.pop("id", None) or uuid.uuid4().hex[:12]
        owner = fields.pop("operator_id", None) or operator.id
        if owner != operator.id and operator.role != "admin":
            raise NotFound(owner)
        fields["signing_key"] = fields.get("signing_key") or secrets.token_hex(32)
        if self.sealer is not None:
            fields["signing_key"] = self.sealer.seal(drone_id, fields["signing_key"])
        fields["registration"] = secrets.token_hex(16)
        row = {"id": drone_id, "operator_id": owner, **fields, "created": now, "updated": now}
        cols = ", ".join(row)
        marks = ", ".join("?" for _ in row)
        try:
            with self.db.write():
                if owner != operator.id and self.db.one("SELECT id FROM operators WHERE id = ?",
                                                        (owner,)) is None:
                    raise NotFound(owner)
                self.db.execute(f"INSERT INTO drones ({cols}) VALUES ({marks})", tuple(row.values()))
                self._change(operator, "drone", drone_id, "created")
        except self.db.integrity_errors as exc:
            raise Conflict("drone id or transponder already registered") from exc
        return self.get_drone(drone_id, secrets_too=True)

    def get_drone(self, drone_id: str, operator: Operator | None = None,
                  secrets_too: bool = False) -> dict[str, Any]:
        row = self.db.one("SELECT * FROM drones WHERE id = ?", (drone_id,))
        if row is None or (operator is not None and not may_read(operator, row["operator_id"])):
            raise NotFound(drone_id)
        if not secrets_too:
            row.pop("signing_key", None)
        elif self.sealer is not None and row.get("signing_key"):
            row["signing_key"] = self.sealer.open(drone_id, row["signing_key"])
        return row

    def list_drones(self, operator: Operator | None = None) -> list[dict[str, Any]]:
        if operator is None or operator.role in ("traffic", "admin"):
            rows = self.db.rows("SELECT * FROM drones ORDER BY created, id")
        else:
            rows = self.db.rows("SELECT * FROM drones WHERE operator_id = ? ORDER BY created, id",
                                (operator.id,))
        for r in rows:
            r.pop("signing_key", None)
        return rows

    def drone_owner(self, drone_id: str) -> str | None:
        row = self.db.one("SELECT operator_id FROM drones WHERE id = ?", (drone_id,))
        return row["operator_id"] if row else None

    def update_drone(self, drone_id: str, operator: Operator, changes: dict[str, Any]) -> dict[str, Any]:
        changes = {k: v for k, v in changes.items() if v is not None}
        try:
            with self.db.write():
                drone = self.get_drone(drone_id, operator)
                if not may_write(operator, drone["operator_id"]):
                    raise NotFound(drone_id)
                if changes:
                    sets = ", ".join(f"{k} = ?" for k in changes)
                    self.db.execute(f"UPDATE drones SET {sets}, updated = ? WHERE id = ?",
                                    (*changes.values(), time.time(), drone_id))
                    self._change(operator, "drone", drone_id, "updated", fields=sorted(changes))
        except self.db.integrity_errors as exc:
            raise Conflict("transponder already registered") from exc
        return self.get_drone(drone_id)

    def delete_drone(self, drone_id: str, operator: Operator) -> list[str]:
        """Deletes a drone and its flights; returns the flights' ids."""
        with self.db.write():
            drone = self.get_drone(drone_id, operator)
            if not may_write(operator, drone["operator_id"]):
                raise NotFound(drone_id)
            flights = [r["id"] for r in self.db.rows("SELECT id FROM flights WHERE drone_id = ?",
                                                     (drone_id,))]
            for flight_id in flights:
                self._drop_volumes("flight", flight_id)
            self.db.execute("DELETE FROM drones WHERE id = ?", (drone_id,))
            self._change(operator, "drone", drone_id, "deleted")
        return flights

    # -- flights ---------------------------------------------------------------------
    def plan_flight(self, operator: Operator, drone_id: str, plan: Plan, flight_id: str | None = None,
                    hypothetical: bool = False, force: bool = False) -> tuple[dict[str, Any], list[str]]:
        """Strategic check, then store (unless hypothetical): the flight and the
        lower-priority flights it overlaps (whose operators are notified).

        ``flight_id`` of an existing flight replaces its plan; of none, names
        the new flight. Raises :class:`StrategicConflict` with the ids of
        what it may not overlap, unless ``force`` (a flight reported as already
        happening): then those are returned among the overlaps and notified.
        """
        if self.airspace is not None:
            check_priority(plan.priority, operator.role, operator.max_priority, self.airspace,
                           ("body", plan.priority_field))
            if not plan.checked:
                check_volumes(plan.extents, time.time(), self.airspace, plan.field)
        # The exact test (polygons: the costly part) runs here, outside the write lock that other
        # operators' writes wait on; inside it, only volumes stored meanwhile are tested.
        area = held_km2(plan.extents)
        known: dict[tuple[int, int], tuple[str, bool]] = {}
        self.conflicts(plan.extents, plan.priority, exclude=flight_id or "", known=known)
        with self.db.write():
            drone = self.get_drone(drone_id, operator)
            if not may_write(operator, drone["operator_id"]):
                raise NotFound(drone_id)
            existing = self.db.one("SELECT * FROM flights WHERE id = ?", (flight_id,)) if flight_id else None
            if existing is not None:
                if not may_write(operator, existing["operator_id"]):
                    raise NotFound(flight_id)
                if existing["state"] == "Ended":
                    raise Conflict(f"flight {flight_id} has ended")
            flight_id = flight_id or uuid.uuid4().hex[:12]
            if self.airspace is not None:
                # From the covering index alone (flights_operator_held); the flight replaced is
                # taken out by hand.
                held = self.db.one("SELECT COUNT(*) AS n, COALESCE(SUM(area_km2), 0) AS km2 FROM flights"
                                   " WHERE operator_id = ? AND state != 'Ended'", (drone["operator_id"],))
                n, km2 = int(held["n"]), float(held["km2"])  # the new flight's area: computed before the lock
                if existing is not None and existing["state"] != "Ended":
                    n, km2 = n - 1, km2 - float(existing["area_km2"] or 0.0)
                check_held(n, km2, area, self.airspace, replacing=existing is not None)
            blocking, geofences, overlaps = self.conflicts(plan.extents, plan.priority, exclude=flight_id,
                                                           known=known)
            if (blocking or geofences) and not force:
                raise StrategicConflict(blocking, geofences)
            overlaps = sorted(set(overlaps) | set(blocking))
            if hypothetical:
                return self._flight_row(flight_id, drone, plan, existing), overlaps
            now = time.time()
            t0 = min(e.t0 for e in plan.extents)
            t1 = max(e.t1 for e in plan.extents)
            regions = _joined(self.regions_of(plan.extents))
            if existing is None:
                self.db.execute(
                    "INSERT INTO flights (id, drone_id, operator_id, state, route, speed_ms, created, updated,"
                    " priority, volumes, time_start, time_end, origin, regions, area_km2)"
                    " VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (flight_id, drone_id, drone["operator_id"], plan.state, json.dumps(plan.route),
                     plan.speed_ms, now, now, plan.priority, json.dumps(plan.volumes), t0, t1, plan.origin,
                     regions, area))
                self._change(operator, "flight", flight_id, "submitted", state=plan.state)
            else:
                if plan.state != existing["state"] and plan.state not in FLIGHT_TRANSITIONS[existing["state"]]:
                    raise Conflict(f"flight {flight_id} cannot go from {existing['state']} to {plan.state}")
                self.db.execute(
                    "UPDATE flights SET state = ?, route = ?, speed_ms = ?, updated = ?, priority = ?,"
                    " volumes = ?, time_start = ?, time_end = ?, regions = ?, area_km2 = ? WHERE id = ?",
                    (plan.state, json.dumps(plan.route), plan.speed_ms, now, plan.priority,
                     json.dumps(plan.volumes), t0, t1, regions, area, flight_id))
                self._drop_volumes("flight", flight_id)
                self._change(operator, "flight", flight_id, "replanned", state=plan.state)
            if plan.state != "Ended":
                self._add_volumes("flight", flight_id, plan.priority, plan.extents)
            for other in overlaps:
                self._notify(other, {"kind": "conflict", "by_flight": flight_id, "conflicts": "Single",
                                     "reason": "a higher-priority flight overlaps this flight"})
        return self.get_flight(flight_id), overlaps

    def conflicts(self, extents: list[Extent], priority: int, exclude: str = "",
                  known: dict[tuple[int, int], tuple[str, bool]] | None = None
                  ) -> tuple[list[str], list[str], list[str]]:
        """(blocking flights, geofences, lower-priority flights) that the extents meet.
        ``known``: (extent index, volume id) -> (its shape, whether they meet), filled in as
        tested (a stored volume's shape never changes: a replan stores new ones)."""
        blocking: set[str] = set()
        fences: set[str] = set()
        lower: set[str] = set()
        known = {} if known is None else known
        found: list[tuple[int, dict]] = []
        for i, extent in enumerate(extents):
            args = self.db.candidate_args(extent.bbox(), extent.t0, extent.t1, extent.alt_lo, extent.alt_hi)
            for row in self.db.rows(self.db.candidate_sql(), args):
                if not (row["owner_kind"] == "flight" and row["owner_id"] == exclude):
                    found.append((i, row))
        # A verdict is reused only for the same shape: sqlite may give a deleted volume's id
        # to the next one stored.
        pending = [(i, row) for i, row in found if known.get((i, row["id"]), ("",))[0] != row["shape"]]
        if self.exact is not None and len(pending) >= INLINE_PAIRS:
            verdicts = self.exact.meets(extents, [(i, row["shape"]) for i, row in pending])
        else:
            verdicts = [overlaps_4d(extents[i], _extent(row["shape"])) for i, row in pending]
        for (i, row), meets in zip(pending, verdicts, strict=True):
            known[(i, row["id"])] = (row["shape"], meets)
        for i, row in found:
            if not known[(i, row["id"])][1]:
                continue
            if row["owner_kind"] == "geofence":
                fences.add(row["owner_id"])
            elif row["priority"] >= priority:
                blocking.add(row["owner_id"])
            else:
                lower.add(row["owner_id"])
        return sorted(blocking), sorted(fences), sorted(lower - blocking)

    def regions_of(self, extents: list[Extent]) -> set[str]:
        """The region tiles a set of extents touches."""
        out: set[str] = set()
        for e in extents:
            lat_lo, lon_lo, lat_hi, lon_hi = e.bbox()
            out.update(regions_in_bbox(lat_lo, lon_lo, lat_hi, lon_hi, self.tile_deg))
        return out

    def get_flight(self, flight_id: str, operator: Operator | None = None) -> dict[str, Any]:
        row = self.db.one("SELECT * FROM flights WHERE id = ?", (flight_id,))
        if row is None or (operator is not None
                           and not may_read(operator, row["operator_id"], _split(row["regions"]))):
            raise NotFound(flight_id)
        return _flight(row)

    def list_flights(self, operator: Operator | None = None, state: str | None = None,
                     drone: str | None = None, limit: int = 1000, offset: int = 0) -> list[dict[str, Any]]:
        sql, args = "SELECT * FROM flights WHERE 1 = 1", []
        if operator is not None and operator.role not in ("traffic", "admin"):
            sql += " AND operator_id = ?"
            args.append(operator.id)
        elif operator is not None and operator.role == "traffic" and operator.regions:
            sql += " AND (" + " OR ".join("regions LIKE ?" for _ in operator.regions) + ")"
            args += [f"%,{r},%" for r in operator.regions]
        if state:
            sql += " AND state = ?"
            args.append(state)
        if drone:
            sql += " AND drone_id = ?"
            args.append(drone)
        sql += " ORDER BY created, id LIMIT ? OFFSET ?"
        args += [limit, offset]
        return [_flight(r) for r in self.db.rows(sql, args)]

    def set_flight_state(self, flight_id: str, operator: Operator, state: str,
                         from_state: str | None = None) -> dict[str, Any]:
        """``from_state``: only from that state (a verdict several api instances apply is applied
        once: the others find the flight moved on, and get :class:`Conflict`)."""
        with self.db.write():
            flight = self.get_flight(flight_id, operator)
            if not may_write(operator, flight["operator_id"]):
                raise NotFound(flight_id)
            if from_state is not None and flight["state"] != from_state:
                raise Conflict(f"flight {flight_id} is {flight['state']}, not {from_state}")
            if state != flight["state"] and state not in FLIGHT_TRANSITIONS.get(flight["state"], set()):
                raise Conflict(f"flight {flight_id} cannot go from {flight['state']} to {state}")
            self.db.execute("UPDATE flights SET state = ?, updated = ? WHERE id = ?",
                            (state, time.time(), flight_id))
            if state == "Ended":
                self._drop_volumes("flight", flight_id)
            self._change(operator, "flight", flight_id, "state", state=state, previous=flight["state"])
        return self.get_flight(flight_id)

    def flight_extents(self, flight_id: str | None = None) -> dict[str, list[Extent]]:
        """Flights' accepted 4D volumes (none once they have ended), by flight: one flight's, or
        every flight's in one query (the registry snapshot)."""
        sql, args = "SELECT owner_id, shape FROM volumes WHERE owner_kind = 'flight'", ()
        if flight_id is not None:
            sql, args = sql + " AND owner_id = ?", (flight_id,)
        out: dict[str, list[Extent]] = {}
        for r in self.db.rows(sql + " ORDER BY id", args):
            out.setdefault(r["owner_id"], []).append(_extent(r["shape"]))
        return out

    def notify(self, flight_ids: list[str], body: dict[str, Any]) -> None:
        """A notification to each flight's operator (the flight_planning interface's user
        notifications)."""
        with self.db.write():
            for flight_id in flight_ids:
                self._notify(flight_id, body)

    def flights_meeting(self, extent: Extent, origin: str | None = None) -> list[str]:
        """Live flights whose volumes meet an extent."""
        args = self.db.candidate_args(extent.bbox(), extent.t0, extent.t1, extent.alt_lo, extent.alt_hi)
        out = set()
        for row in self.db.rows(self.db.candidate_sql(), args):
            if row["owner_kind"] == "flight" and overlaps_4d(extent, _extent(row["shape"])):
                out.add(row["owner_id"])
        if origin is not None and out:
            marks = ", ".join("?" for _ in out)
            rows = self.db.rows(f"SELECT id FROM flights WHERE origin = ? AND id IN ({marks})",
                                [origin, *sorted(out)])
            out = {r["id"] for r in rows}
        return sorted(out)

    def _flight_row(self, flight_id: str, drone: dict, plan: Plan, existing: dict | None) -> dict[str, Any]:
        now = time.time()
        return {"id": flight_id, "drone_id": drone["id"], "operator_id": drone["operator_id"],
                "state": plan.state, "route": plan.route, "volumes": plan.volumes, "speed_ms": plan.speed_ms,
                "priority": plan.priority, "time_start": min(e.t0 for e in plan.extents),
                "time_end": max(e.t1 for e in plan.extents),
                "created": existing["created"] if existing else now, "updated": now}

    # -- geofences -------------------------------------------------------------------
    def create_geofence(self, operator: Operator, name: str, reason: str, extents: list[Extent],
                        volumes: list[dict]) -> tuple[dict[str, Any], list[str]]:
        """A geofence, and the live flights it now overlaps (their operators are notified)."""
        fence_id = uuid.uuid4().hex[:12]
        now = time.time()
        with self.db.write():
            self.db.execute("INSERT INTO geofences VALUES (?, ?, ?, ?, ?, ?, ?)",
                            (fence_id, name, reason, json.dumps(volumes), operator.id, now, now))
            affected = sorted({f for e in extents for f in self.flights_meeting(e)})
            self._add_volumes("geofence", fence_id, 0, extents)
            for flight_id in affected:
                self._notify(flight_id, {"kind": "geofence", "geofence": fence_id, "conflicts": "Single",
                                         "reason": f"geofence {name!r} overlaps this flight"})
            self._change(operator, "geofence", fence_id, "created")
        return self.get_geofence(fence_id), affected

    def get_geofence(self, fence_id: str) -> dict[str, Any]:
        row = self.db.one("SELECT * FROM geofences WHERE id = ?", (fence_id,))
        if row is None:
            raise NotFound(fence_id)
        row["volumes"] = json.loads(row["volumes"])
        return row

    def list_geofences(self) -> list[dict[str, Any]]:
        rows = self.db.rows("SELECT * FROM geofences ORDER BY created, id")
        for r in rows:
            r["volumes"] = json.loads(r["volumes"])
        return rows

    def geofence_extents(self, fence_id: str) -> list[Extent]:
        return [_extent(r["shape"]) for r in self.db.rows(
            "SELECT shape FROM volumes WHERE owner_kind = 'geofence' AND owner_id = ? ORDER BY id", (fence_id,))]

    def delete_geofence(self, fence_id: str, operator: Operator) -> None:
        with self.db.write():
            self.get_geofence(fence_id)
            self._drop_volumes("geofence", fence_id)
            self.db.execute("DELETE FROM geofences WHERE id = ?", (fence_id,))
            self._change(operator, "geofence", fence_id, "deleted")

    # -- volumes (the spatial index) -------------------------------------------------
    def _add_volumes(self, kind: str, owner: str, priority: int, extents: list[Extent]) -> None:
        for e in extents:
            row = self.db.one("INSERT INTO volumes (owner_kind, owner_id, priority, t0, t1, alt_lo, alt_hi, shape)"
                              " VALUES (?, ?, ?, ?, ?, ?, ?, ?) RETURNING id",
                              (kind, owner, priority, e.t0, e.t1, e.alt_lo, e.alt_hi, encode(e).decode()))
            self.db.index_volume(row["id"], e.bbox(), e.t0, e.t1, e.alt_lo, e.alt_hi)

    def _drop_volumes(self, kind: str, owner: str) -> None:
        ids = [r["id"] for r in self.db.rows("SELECT id FROM volumes WHERE owner_kind = ? AND owner_id = ?",
                                             (kind, owner))]
        if ids:
            self.db.unindex_volumes(ids)
            self.db.execute("DELETE FROM volumes WHERE owner_kind = ? AND owner_id = ?", (kind, owner))

    # -- notifications (the flight_planning interface's user notifications) ----------
    def _notify(self, flight_id: str, body: dict[str, Any]) -> None:
        row = self.db.one("SELECT operator_id FROM flights WHERE id = ?", (flight_id,))
        if row is not None:
            self.db.execute("INSERT INTO notifications (flight_id, operator_id, t, body) VALUES (?, ?, ?, ?)",
                            (flight_id, row["operator_id"], time.time(), json.dumps(body)))

    def notifications(self, operator: Operator | None, after: float, before: float) -> list[dict[str, Any]]:
        sql, args = "SELECT * FROM notifications WHERE t >= ? AND t <= ?", [after, before]
        if operator is not None and operator.role not in ("traffic", "admin"):
            sql += " AND operator_id = ?"
            args.append(operator.id)
        return [{**r, "body": json.loads(r["body"])} for r in self.db.rows(sql + " ORDER BY id", args)]

    # -- idempotent requests ---------------------------------------------------------
    def saved_response(self, request_id: str) -> dict[str, Any] | None:
        row = self.db.one("SELECT * FROM fp_requests WHERE request_id = ?", (request_id,))
        return {**row, "response": json.loads(row["response"])} if row else None

    def save_response(self, request_id: str, flight_plan_id: str, response: dict[str, Any]) -> None:
        with self.db.write():
            self.db.execute("INSERT INTO fp_requests VALUES (?, ?, ?, ?) ON CONFLICT DO NOTHING",
                            (request_id, flight_plan_id, json.dumps(response), time.time()))

    # -- audit -----------------------------------------------------------------------
    def append_audit(self, entries: list[tuple[float, str, str, str, str | None]]) -> None:
        """(t, kind, drone, body JSON, digest): an entry whose digest is already there is skipped,
        so several api instances can write the same event."""
        with self.db.write():
            for entry in entries:
                self.db.execute("INSERT INTO audit (t, kind, drone, body, digest) VALUES (?, ?, ?, ?, ?)"
                                " ON CONFLICT DO NOTHING", entry)

    def _change(self, operator: Operator, entity: str, ident: str, action: str, **extra: Any) -> None:
        body = {"entity": entity, "id": ident, "action": action, "by": operator.id, **extra}
        drone = ident if entity == "drone" else ""
        self.db.execute("INSERT INTO audit (t, kind, drone, body, digest) VALUES (?, ?, ?, ?, NULL)",
                        (time.time(), "change", drone, json.dumps(body)))

    def audit(self, kinds: list[str], drones: list[str] | None, limit: int = 100, since: float = 0.0,
              until: float | None = None, drone: str | None = None) -> list[dict[str, Any]]:
        if drones is not None and not drones:
            return []
        sql = f"SELECT * FROM audit WHERE kind IN ({', '.join('?' for _ in kinds)}) AND t >= ?"
        args: list[Any] = [*kinds, since]
        if until is not None:
            sql += " AND t <= ?"
            args.append(until)
        if drone:
            sql += " AND drone = ?"
            args.append(drone)
        if drones is not None:
            sql += f" AND drone IN ({', '.join('?' for _ in drones)})"
            args += drones
        if not set(kinds) & {"change", "alert_ack"}:
            # A drone's history belongs to its registration: what was filed under the same id
            # before this registration (a deleted drone's, another owner's) is not its own.
            sql += " AND t >= COALESCE((SELECT created FROM drones WHERE drones.id = audit.drone), 0)"
        sql += " ORDER BY seq DESC LIMIT ?"
        args.append(limit)
        return [{**r, "body": json.loads(r["body"])} for r in self.db.rows(sql, args)]

    def alert(self, alert_id: str) -> dict[str, Any] | None:
        row = self.db.one("SELECT * FROM audit WHERE digest = ?", (f"alert:{alert_id}",))
        return {**row, "body": json.loads(row["body"])} if row else None

    def ack_alert(self, alert_id: str, operator: Operator, note: str) -> dict[str, Any]:
        with self.db.write():
            if self.alert(alert_id) is None:
                raise NotFound(alert_id)
            self.db.execute("INSERT INTO alert_acks VALUES (?, ?, ?, ?) ON CONFLICT DO NOTHING",
                            (alert_id, operator.id, time.time(), note))
            ack = self.db.one("SELECT * FROM alert_acks WHERE alert_id = ?", (alert_id,))
            self.db.execute("INSERT INTO audit (t, kind, drone, body, digest) VALUES (?, ?, ?, ?, ?)"
                            " ON CONFLICT DO NOTHING",
                            (ack["t"], "alert_ack", "", json.dumps(ack), f"alert_ack:{alert_id}"))
        return ack

    def alert_acks(self, alert_ids: list[str]) -> dict[str, dict[str, Any]]:
        if not alert_ids:
            return {}
        rows = self.db.rows(f"SELECT * FROM alert_acks WHERE alert_id IN ({', '.join('?' for _ in alert_ids)})",
                            alert_ids)
        return {r["alert_id"]: r for r in rows}


def _new_key() -> tuple[str, str]:
    key_id = secrets.token_hex(6)
    return key_id, f"{KEY_PREFIX}{key_id}_{secrets.token_urlsafe(32)}"


def _extent(shape: str) -> Extent:
    return decode(shape.encode(), Extent)


def _flight(row: dict[str, Any]) -> dict[str, Any]:
    out = dict(row)
    out["regions"] = list(_split(out.get("regions", "")))
    out["route"] = json.loads(out["route"])
    out["volumes"] = json.loads(out["volumes"])
    return out
