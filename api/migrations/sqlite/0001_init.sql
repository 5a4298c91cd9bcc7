-- Operators and their hashed API keys, drones, flights and the append-only audit log.
CREATE TABLE operators (
    id          TEXT PRIMARY KEY,
    name        TEXT NOT NULL,
    role        TEXT NOT NULL CHECK (role IN ('operator', 'traffic', 'admin')),
    key_id      TEXT NOT NULL UNIQUE,
    key_hash    TEXT NOT NULL,
    created     REAL NOT NULL
);

CREATE TABLE drones (
    id              TEXT PRIMARY KEY,
    operator_id     TEXT NOT NULL REFERENCES operators(id) ON DELETE RESTRICT,
    transponder     TEXT NOT NULL UNIQUE,
    model           TEXT NOT NULL,
    max_speed_ms    REAL NOT NULL,
    climb_ms        REAL NOT NULL,
    descent_ms      REAL NOT NULL,
    diversion_deg   REAL NOT NULL,
    turn_rate_dps   REAL NOT NULL,
    control         TEXT NOT NULL,
    mission         TEXT NOT NULL,
    mavlink         TEXT NOT NULL DEFAULT '',
    created         REAL NOT NULL,
    updated         REAL NOT NULL
);

CREATE TABLE flights (
    id          TEXT PRIMARY KEY,
    drone_id    TEXT NOT NULL REFERENCES drones(id) ON DELETE CASCADE,
    operator_id TEXT NOT NULL REFERENCES operators(id) ON DELETE RESTRICT,
    state       TEXT NOT NULL,
    route       TEXT NOT NULL,
    speed_ms    REAL NOT NULL,
    created     REAL NOT NULL,
    updated     REAL NOT NULL
);
CREATE INDEX flights_drone ON flights(drone_id);

CREATE TABLE audit (
    seq     INTEGER PRIMARY KEY AUTOINCREMENT,
    t       REAL NOT NULL,
    kind    TEXT NOT NULL,
    drone   TEXT NOT NULL DEFAULT '',
    body    TEXT NOT NULL
);
CREATE INDEX audit_drone ON audit(drone, seq);

-- The audit log is append-only: no row may change or go.
CREATE TRIGGER audit_no_update BEFORE UPDATE ON audit BEGIN SELECT RAISE(ABORT, 'audit is append-only'); END;
CREATE TRIGGER audit_no_delete BEFORE DELETE ON audit BEGIN SELECT RAISE(ABORT, 'audit is append-only'); END;
