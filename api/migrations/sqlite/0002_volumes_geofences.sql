-- Flight volumes (F3548 Volume4D) with an r*tree index, geofences, alert acknowledgements,
-- the flight_planning interface's idempotent requests and user notifications, audit digests.
ALTER TABLE drones ADD COLUMN signing_key TEXT NOT NULL DEFAULT '';
ALTER TABLE flights ADD COLUMN priority INTEGER NOT NULL DEFAULT 0;
ALTER TABLE flights ADD COLUMN volumes TEXT NOT NULL DEFAULT '[]';
ALTER TABLE flights ADD COLUMN time_start REAL NOT NULL DEFAULT 0;
ALTER TABLE flights ADD COLUMN time_end REAL NOT NULL DEFAULT 0;
ALTER TABLE flights ADD COLUMN origin TEXT NOT NULL DEFAULT 'v1';
CREATE INDEX flights_operator ON flights(operator_id, created);

ALTER TABLE audit ADD COLUMN digest TEXT;
CREATE UNIQUE INDEX audit_digest ON audit(digest);
CREATE INDEX audit_kind ON audit(kind, seq);

CREATE TABLE geofences (
    id          TEXT PRIMARY KEY,
    name        TEXT NOT NULL,
    reason      TEXT NOT NULL DEFAULT '',
    volumes     TEXT NOT NULL,
    created_by  TEXT NOT NULL REFERENCES operators(id) ON DELETE RESTRICT,
    created     REAL NOT NULL,
    updated     REAL NOT NULL
);

CREATE TABLE volumes (
    id          INTEGER PRIMARY KEY,
    owner_kind  TEXT NOT NULL CHECK (owner_kind IN ('flight', 'geofence')),
    owner_id    TEXT NOT NULL,
    priority    INTEGER NOT NULL,
    t0          REAL NOT NULL,
    t1          REAL NOT NULL,
    alt_lo      REAL NOT NULL,
    alt_hi      REAL NOT NULL,
    shape       TEXT NOT NULL
);
CREATE INDEX volumes_owner ON volumes(owner_kind, owner_id);
CREATE VIRTUAL TABLE volume_index USING rtree(id, t0, t1, alt_lo, alt_hi, lat_lo, lat_hi, lon_lo, lon_hi);

CREATE TABLE alert_acks (
    alert_id    TEXT PRIMARY KEY,
    operator_id TEXT NOT NULL REFERENCES operators(id) ON DELETE RESTRICT,
    t           REAL NOT NULL,
    note        TEXT NOT NULL DEFAULT ''
);

CREATE TABLE fp_requests (
    request_id      TEXT PRIMARY KEY,
    flight_plan_id  TEXT NOT NULL,
    response        TEXT NOT NULL,
    t               REAL NOT NULL
);

CREATE TABLE notifications (
    id          INTEGER PRIMARY KEY AUTOINCREMENT,
    flight_id   TEXT NOT NULL,
    operator_id TEXT NOT NULL,
    t           REAL NOT NULL,
    body        TEXT NOT NULL
);
CREATE INDEX notifications_t ON notifications(operator_id, t);
