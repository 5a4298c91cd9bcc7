"""The two stores under :class:`api.store.Store`: sqlite (embedded default) and PostgreSQL.

A backend owns connections (one per thread), the exclusive write
transaction, migrations and the spatial index of flight and geofence
volumes; everything else is the same SQL for both (written with ``?``
placeholders, which the PostgreSQL backend turns into ``%s``).
"""

from __future__ import annotations

import contextlib
import os
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from importlib import resources
from pathlib import Path
from typing import Any

WRITE_LOCK = 0x0DAC_0001
"""PostgreSQL advisory lock that serialises writes which must see each other (strategic checks)."""


def migrations(dialect: str) -> list[tuple[int, str]]:
    folder = resources.files("api") / "migrations" / dialect
    out = []
    for entry in folder.iterdir():
        if entry.name.endswith(".sql"):
            out.append((int(entry.name.split("_", 1)[0]), entry.read_text()))
    return sorted(out)


class Backend:
    dialect = ""
    integrity_errors: tuple[type[Exception], ...] = ()

    def __init__(self) -> None:
        self._local = threading.local()

    # -- to implement ------------------------------------------------------------------
    def connect(self) -> Any:
        raise NotImplementedError

    @contextmanager
    def write(self) -> Iterator[None]:
        raise NotImplementedError
        yield

    def execute(self, sql: str, args: tuple | list = ()) -> Any:
        raise NotImplementedError

    def index_volume(self, vol_id: int, bbox: tuple[float, float, float, float],
                     t0: float, t1: float, alt_lo: float, alt_hi: float) -> None:
        raise NotImplementedError

    def unindex_volumes(self, vol_ids: list[int]) -> None:
        raise NotImplementedError

    def candidate_sql(self) -> str:
        """SQL selecting volumes whose 4D box meets ``(lat_lo, lon_lo, lat_hi, lon_hi, t0, t1, alt_lo, alt_hi)``."""
        raise NotImplementedError

    def candidate_args(self, bbox, t0, t1, alt_lo, alt_hi) -> tuple:
        raise NotImplementedError

    def apply_migration(self, version: int, sql: str) -> None:
        raise NotImplementedError

    # -- shared ------------------------------------------------------------------------
    def conn(self) -> Any:
        conn = getattr(self._local, "conn", None)
        if conn is None:
            conn = self.connect()
            self._local.conn = conn
        return conn

    def rows(self, sql: str, args: tuple | list = ()) -> list[dict[str, Any]]:
        return [dict(r) for r in self.execute(sql, args).fetchall()]

    def one(self, sql: str, args: tuple | list = ()) -> dict[str, Any] | None:
        row = self.execute(sql, args).fetchone()
        return dict(row) if row is not None else None

    def migrate(self) -> int:
        self.execute("CREATE TABLE IF NOT EXISTS schema_version (version INTEGER PRIMARY KEY, applied REAL)")
        done = {r["version"] for r in self.rows("SELECT version FROM schema_version")}
        for version, sql in migrations(self.dialect):
            if version not in done:
                self.apply_migration(version, sql)
        return max([v for v, _ in migrations(self.dialect)], default=0)


class SqliteBackend(Backend):
    """WAL, ``synchronous=FULL`` (an acknowledged write survives a crash), foreign keys, busy timeout."""

    dialect = "sqlite"
    integrity_errors = (sqlite3.IntegrityError,)

    def __init__(self, path: str | Path) -> None:
        super().__init__()
        self.path = str(path)
        # Writers of this process queue here, in order, rather than in sqlite's busy
        # handler, whose sleeps (up to 100 ms each) would make the tail latency.
        self._writer = threading.Lock()
        if self.path != ":memory:":
            Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            # The store holds API key hashes and drones' signing keys: readable by its owner
            # only (it was created world-readable), with its WAL and shared-memory files, which
            # sqlite creates with the same mode.
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
            os.close(fd)
            for suffix in ("", "-wal", "-shm"):
                with contextlib.suppress(FileNotFoundError, PermissionError):
                    os.chmod(self.path + suffix, 0o600)

    def connect(self) -> sqlite3.Connection:
        conn = sqlite3.connect(self.path, timeout=10.0, isolation_level=None, check_same_thread=False)
        conn.row_factory = sqlite3.Row
        conn.execute("PRAGMA journal_mode=WAL")
        conn.execute("PRAGMA synchronous=FULL")
        conn.execute("PRAGMA foreign_keys=ON")
        conn.execute("PRAGMA busy_timeout=10000")
        return conn

    def execute(self, sql: str, args: tuple | list = ()) -> sqlite3.Cursor:
        return self.conn().execute(sql, tuple(args))

    @contextmanager
    def write(self) -> Iterator[None]:
        conn = self.conn()
        if conn.in_transaction:  # nested: the outer transaction decides
            yield
            return
        with self._writer:
            conn.execute("BEGIN IMMEDIATE")
            try:
                yield
            except BaseException:
                conn.execute("ROLLBACK")
                raise
            conn.execute("COMMIT")

    def apply_migration(self, version: int, sql: str) -> None:
        with self.write():
            for statement in _statements(sql):
                self.execute(statement)
            self.execute("INSERT INTO schema_version VALUES (?, ?)", (version, time.time()))

    def index_volume(self, vol_id, bbox, t0, t1, alt_lo, alt_hi) -> None:
        lat_lo, lon_lo, lat_hi, lon_hi = bbox
        self.execute("INSERT INTO volume_index VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                     (vol_id, t0, t1, alt_lo, alt_hi, lat_lo, lat_hi, lon_lo, lon_hi))

    def unindex_volumes(self, vol_ids: list[int]) -> None:
        for chunk in _chunks(vol_ids, 500):
            self.execute(f"DELETE FROM volume_index WHERE id IN ({', '.join('?' for _ in chunk)})", chunk)

    def candidate_sql(self) -> str:
        # The r*tree keeps 32-bit floats rounded outward, so its boxes are supersets.
        return ("SELECT v.* FROM volume_index i JOIN volumes v ON v.id = i.id "
                "WHERE i.lat_hi >= ? AND i.lat_lo <= ? AND i.lon_hi >= ? AND i.lon_lo <= ? "
                "AND i.t1 >= ? AND i.t0 <= ? AND i.alt_hi >= ? AND i.alt_lo <= ?")

    def candidate_args(self, bbox, t0, t1, alt_lo, alt_hi) -> tuple:
        lat_lo, lon_lo, lat_hi, lon_hi = bbox
        return (lat_lo, lat_hi, lon_lo, lon_hi, t0, t1, alt_lo, alt_hi)


class PostgresBackend(Backend):
    """PostgreSQL through psycopg 3, for several api instances over one store.

    Writes that must see each other (a strategic check and the insert it
    allows) take one transaction-scoped advisory lock, the same guarantee
    sqlite's ``BEGIN IMMEDIATE`` gives. The spatial index is a GiST index on a
    built-in ``box`` column, so no extension is needed.
    """

    dialect = "postgres"

    def __init__(self, url: str) -> None:
        import psycopg

        super().__init__()
        self.url = url
        self.integrity_errors = (psycopg.errors.IntegrityError,)

    def connect(self) -> Any:
        import psycopg
        from psycopg.rows import dict_row

        return psycopg.connect(self.url, autocommit=True, row_factory=dict_row)

    def execute(self, sql: str, args: tuple | list = ()) -> Any:
        return self.conn().execute(sql.replace("?", "%s"), tuple(args))

    @contextmanager
    def write(self) -> Iterator[None]:
        conn = self.conn()
        if getattr(self._local, "depth", 0):
            yield
            return
        self._local.depth = 1
        try:
            with conn.transaction():
                conn.execute("SELECT pg_advisory_xact_lock(%s)", (WRITE_LOCK,))
                yield
        finally:
            self._local.depth = 0

    def apply_migration(self, version: int, sql: str) -> None:
        with self.write():
            self.conn().execute(sql)
            self.execute("INSERT INTO schema_version VALUES (?, ?)", (version, time.time()))

    def index_volume(self, vol_id, bbox, t0, t1, alt_lo, alt_hi) -> None:
        lat_lo, lon_lo, lat_hi, lon_hi = bbox
        self.execute("UPDATE volumes SET bbox = box(point(?, ?), point(?, ?)) WHERE id = ?",
                     (lon_lo, lat_lo, lon_hi, lat_hi, vol_id))

    def unindex_volumes(self, vol_ids: list[int]) -> None:
        pass  # the index is on the volumes rows themselves

    def candidate_sql(self) -> str:
        return ("SELECT * FROM volumes WHERE bbox && box(point(?, ?), point(?, ?)) "
                "AND t1 >= ? AND t0 <= ? AND alt_hi >= ? AND alt_lo <= ?")

    def candidate_args(self, bbox, t0, t1, alt_lo, alt_hi) -> tuple:
        lat_lo, lon_lo, lat_hi, lon_hi = bbox
        return (lon_lo, lat_lo, lon_hi, lat_hi, t0, t1, alt_lo, alt_hi)


def open_backend(db: str) -> Backend:
    """``postgresql://...`` opens PostgreSQL; anything else is a sqlite file path."""
    if db.startswith(("postgresql://", "postgres://")):
        return PostgresBackend(db)
    return SqliteBackend(db.removeprefix("sqlite://"))


def _chunks(items: list, n: int) -> Iterator[list]:
    for i in range(0, len(items), n):
        yield items[i:i + n]


def _statements(sql: str) -> list[str]:
    """Split a sqlite migration into statements, keeping trigger bodies whole."""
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
