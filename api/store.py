"""The sqlite store behind the api: WAL, foreign keys, versioned migrations.

Every write commits before the api answers, with ``synchronous=FULL``, so a
write that was acknowledged survives a crash of the process or the machine.
One connection per thread.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import secrets
import sqlite3
import threading
import time
import uuid
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

KEY_PREFIX = "dacm_"


class NotFound(LookupError):
    pass


class Conflict(ValueError):
    pass


@dataclass(frozen=True)
class Operator:
    id: str
    name: str
    role: str


def hash_key(key: str) -> str:
    # API keys are 256-bit random tokens, so one round of SHA-256 is enough.
    return hashlib.sha256(key.encode()).hexdigest()


def migrations() -> list[tuple[int, str]]:
    folder = resources.files("api") / "migrations"
    out = []
    for entry in folder.iterdir():
        if entry.name.endswith(".sql"):
            out.append((int(entry.name.split("_", 1)[0]), entry.read_text()))
    return sorted(out)


class Store:
    def __init__(self, path: str | Path) -> None:
        self.path = str(path)
        if self.path != ":memory:":
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
        self._local = threading.local()
        self.migrate()

    def conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = sqlite3.connect(self.path, timeout=10.0, isolation_level=None,
                                   check_same_thread=False)
            conn.row_factory = sqlite3.Row
            conn.execute("PRAGMA journal_mode=WAL")
            conn.execute("PRAGMA synchronous=FULL")
            conn.execute("PRAGMA foreign_keys=ON")
            conn.execute("PRAGMA busy_timeout=10000")
            self._local.conn = conn
        return conn

    def migrate(self) -> int:
        conn = self.conn()
        conn.execute("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER PRIMARY KEY, applied REAL)")
        done = {r[0] for r in conn.execute("SELECT version FROM schema_version")}
        for version, sql in migrations():
            if version in done:
                continue
            conn.execute("BEGIN IMMEDIATE")
            try:
                for statement in _statements(sql):
                    conn.execute(statement)
                conn.execute("INSERT INTO schema_version VALUES (?, ?)", (version, time.time()))
                conn.execute("COMMIT")
            except BaseException:
                conn.execute("ROLLBACK")
                raise
        return max([v for v, _ in migrations()], default=0)

    # -- operators -------------------------------------------------------------------
    def create_operator(self, name: str, role: str = "operator") -> tuple[Operator, str]:
        """A new operator and its API key (shown once, stored hashed)."""
        op_id = uuid.uuid4().hex[:12]
        key_id = secrets.token_hex(6)
        key = f"{KEY_PREFIX}{key_id}_{secrets.token_urlsafe(32)}"
        self.conn().execute("INSERT INTO operators VALUES (?, ?, ?, ?, ?, ?)",
                            (op_id, name, role, key_id, hash_key(key), time.time()))
        return Operator(op_id, name, role), key

    def authenticate(self, key: str) -> Operator | None:
        if not key.startswith(KEY_PREFIX) or key.count("_") < 2:
            return None
        key_id = key[len(KEY_PREFIX):].split("_", 1)[0]
        row = self.conn().execute("SELECT * FROM operators WHERE key_id = ?", (key_id,)).fetchone()
        if row is None or not hmac.compare_digest(row["key_hash"], hash_key(key)):
            return None
        return Operator(row["id"], row["name"], row["role"])

    # -- drones ----------------------------------------------------------------------
    def create_drone(self, operator: Operator, fields: dict[str, Any]) -> dict[str, Any]:
        now = time.time()
        drone_id = fields.get("id") or uuid.uuid4().hex[:12]
        row = {"id": drone_id, "operator_id": operator.id, **{k: v for k, v in fields.items() if k != "id"},
               "created": now, "updated": now}
        cols = ", ".join(row)
        marks = ", ".join("?" for _ in row)
        try:
            self.conn().execute(f"INSERT INTO drones ({cols}) VALUES ({marks})", tuple(row.values()))
        except sqlite3.IntegrityError as exc:
            raise Conflict(f"drone id or transponder already registered ({exc})") from exc
        return self.get_drone(drone_id)

    def get_drone(self, drone_id: str, operator: Operator | None = None) -> dict[str, Any]:
        row = self.conn().execute("SELECT * FROM drones WHERE id = ?", (drone_id,)).fetchone()
        if row is None or (operator is not None and not _may_read(operator, row["operator_id"])):
            raise NotFound(drone_id)
        return dict(row)

    def list_drones(self, operator: Operator | None = None) -> list[dict[str, Any]]:
        if operator is None or operator.role in ("traffic", "admin"):
            rows = self.conn().execute("SELECT * FROM drones ORDER BY created").fetchall()
        else:
            rows = self.conn().execute("SELECT * FROM drones WHERE operator_id = ? ORDER BY created",
                                       (operator.id,)).fetchall()
        return [dict(r) for r in rows]

    def delete_drone(self, drone_id: str, operator: Operator) -> None:
        drone = self.get_drone(drone_id, operator)
        if not _may_write(operator, drone["operator_id"]):
            raise NotFound(drone_id)
        self.conn().execute("DELETE FROM drones WHERE id = ?", (drone_id,))

    # -- flights ---------------------------------------------------------------------
    def create_flight(self, operator: Operator, drone_id: str, route: list[dict[str, float]],
                      speed_ms: float, state: str) -> dict[str, Any]:
        drone = self.get_drone(drone_id, operator)
        if not _may_write(operator, drone["operator_id"]):
            raise NotFound(drone_id)
        now = time.time()
        flight_id = uuid.uuid4().hex[:12]
        self.conn().execute("INSERT INTO flights VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                            (flight_id, drone_id, drone["operator_id"], state, json.dumps(route),
                             speed_ms, now, now))
        return self.get_flight(flight_id)

    def get_flight(self, flight_id: str, operator: Operator | None = None) -> dict[str, Any]:
        row = self.conn().execute("SELECT * FROM flights WHERE id = ?", (flight_id,)).fetchone()
        if row is None or (operator is not None and not _may_read(operator, row["operator_id"])):
            raise NotFound(flight_id)
        out = dict(row)
        out["route"] = json.loads(out["route"])
        return out

    def list_flights(self, operator: Operator | None = None) -> list[dict[str, Any]]:
        if operator is None or operator.role in ("traffic", "admin"):
            rows = self.conn().execute("SELECT id FROM flights ORDER BY created").fetchall()
        else:
            rows = self.conn().execute("SELECT id FROM flights WHERE operator_id = ? ORDER BY created",
                                       (operator.id,)).fetchall()
        return [self.get_flight(r["id"]) for r in rows]

    def set_flight_state(self, flight_id: str, operator: Operator, state: str,
                         allowed: dict[str, set[str]]) -> dict[str, Any]:
        conn = self.conn()
        conn.execute("BEGIN IMMEDIATE")
        try:
            flight = self.get_flight(flight_id, operator)
            if not _may_write(operator, flight["operator_id"]):
                raise NotFound(flight_id)
            if state != flight["state"] and state not in allowed.get(flight["state"], set()):
                raise Conflict(f"flight {flight_id} cannot go from {flight['state']} to {state}")
            conn.execute("UPDATE flights SET state = ?, updated = ? WHERE id = ?",
                         (state, time.time(), flight_id))
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        return self.get_flight(flight_id)

    # -- audit -----------------------------------------------------------------------
    def append_audit(self, entries: list[tuple[float, str, str, str]]) -> None:
        conn = self.conn()
        conn.execute("BEGIN IMMEDIATE")
        conn.executemany("INSERT INTO audit (t, kind, drone, body) VALUES (?, ?, ?, ?)", entries)
        conn.execute("COMMIT")

    def audit(self, kind: str, drones: list[str] | None, limit: int = 100) -> list[dict[str, Any]]:
        sql = "SELECT * FROM audit WHERE kind = ?"
        args: list[Any] = [kind]
        if drones is not None:
            if not drones:
                return []
            sql += f" AND drone IN ({', '.join('?' for _ in drones)})"
            args += drones
        sql += " ORDER BY seq DESC LIMIT ?"
        args.append(limit)
        return [{**dict(r), "body": json.loads(r["body"])} for r in self.conn().execute(sql, args)]


def _may_read(operator: Operator, owner: str) -> bool:
    return operator.role in ("traffic", "admin") or operator.id == owner


def _may_write(operator: Operator, owner: str) -> bool:
    return operator.role == "admin" or operator.id == owner


def _statements(sql: str) -> list[str]:
    """Split a migration into statements, keeping trigger bodies whole."""
    out, buf = [], []
    for line in sql.splitlines():
        if line.strip().startswith("--") or not line.strip():
            continue
        buf.append(line)
        text = "\n".join(buf).strip()
        if sqlite3.complete_statement(text):
            out.append(text)
            buf = []
    return out
