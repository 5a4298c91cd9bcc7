-- The whole schema for PostgreSQL: the same tables as sqlite's 0001 and 0002.
CREATE TABLE operators (
    id          TEXT PRIMARY KEY,
    name        TEXT NOT NULL,
    role        TEXT NOT NULL CHECK (role IN ('operator', 'traffic', 'admin')),
    key_id      TEXT NOT NULL UNIQUE,
    key_hash    TEXT NOT NULL,
    created     DOUBLE PRECISION NOT NULL
);

CREATE TABLE drones (
    id              TEXT PRIMARY KEY,
    operator_id     TEXT NOT NULL REFERENCES operators(id) ON DELETE RESTRICT,
    transponder     TEXT NOT NULL UNIQUE,
    model           TEXT NOT NULL,
    max_speed_ms    DOUBLE PRECISION NOT NULL,
    climb_ms        DOUBLE PRECISION NOT NULL,
    descent_ms      DOUBLE PRECISION NOT NULL,
    diversion_deg   DOUBLE PRECISION NOT NULL,
    turn_rate_dps   DOUBLE PRECISION NOT NULL,
    control         TEXT NOT NULL,
    mission         TEXT NOT NULL,
    mavlink         TEXT NOT NULL DEFAULT '',
    created         DOUBLE PRECISION NOT NULL,
    updated         DOUBLE PRECISION NOT NULL,
    signing_key     TEXT NOT NULL DEFAULT ''
);

CREATE TABLE flights (
    id          TEXT PRIMARY KEY,
    drone_id    TEXT NOT NULL REFERENCES drones(id) ON DELETE CASCADE,
    operator_id TEXT NOT NULL REFERENCES operators(id) ON DELETE RESTRICT,
    state       TEXT NOT NULL,
    route       TEXT NOT NULL,
    speed_ms    DOUBLE PRECISION NOT NULL,
    created     DOUBLE PRECISION NOT NULL,
    updated     DOUBLE PRECISION NOT NULL,
    priority    INTEGER NOT NULL DEFAULT 0,
    volumes     TEXT NOT NULL DEFAULT '[]',
    time_start  DOUBLE PRECISION NOT NULL DEFAULT 0,
    time_end    DOUBLE PRECISION NOT NULL DEFAULT 0,
    origin      TEXT NOT NULL DEFAULT 'v1'
);
CREATE INDEX flights_drone ON flights(drone_id);
CREATE INDEX flights_operator ON flights(operator_id, created);

CREATE TABLE audit (
    seq     BIGSERIAL PRIMARY KEY,
    t       DOUBLE PRECISION NOT NULL,
    kind    TEXT NOT NULL,
    drone   TEXT NOT NULL DEFAULT '',
    body    TEXT NOT NULL,
    digest  TEXT UNIQUE
);
CREATE INDEX audit_drone ON audit(drone, seq);
CREATE INDEX audit_kind ON audit(kind, seq);

CREATE FUNCTION audit_append_only() RETURNS trigger LANGUAGE plpgsql AS $$
BEGIN
    RAISE EXCEPTION 'audit is append-only';
END;
$$;
CREATE TRIGGER audit_no_change BEFORE UPDATE OR DELETE ON audit
    FOR EACH ROW EXECUTE FUNCTION audit_append_only();

CREATE TABLE geofences (
    id          TEXT PRIMARY KEY,
    name        TEXT NOT NULL,
    reason      TEXT NOT NULL DEFAULT '',
    volumes     TEXT NOT NULL,
    created_by  TEXT NOT NULL REFERENCES operators(id) ON DELETE RESTRICT,
    created     DOUBLE PRECISION NOT NULL,
    updated     DOUBLE PRECISION NOT NULL
);

CREATE TABLE volumes (
    id          BIGSERIAL PRIMARY KEY,
    owner_kind  TEXT NOT NULL CHECK (owner_kind IN ('flight', 'geofence')),
    owner_id    TEXT NOT NULL,
    priority    INTEGER NOT NULL,
    t0          DOUBLE PRECISION NOT NULL,
    t1          DOUBLE PRECISION NOT NULL,
    alt_lo      DOUBLE PRECISION NOT NULL,
    alt_hi      DOUBLE PRECISION NOT NULL,
    shape       TEXT NOT NULL,
    bbox        box
);
CREATE INDEX volumes_owner ON volumes(owner_kind, owner_id);
CREATE INDEX volumes_bbox ON volumes USING gist (bbox);

CREATE TABLE alert_acks (
    alert_id    TEXT PRIMARY KEY,
    operator_id TEXT NOT NULL REFERENCES operators(id) ON DELETE RESTRICT,
    t           DOUBLE PRECISION NOT NULL,
    note        TEXT NOT NULL DEFAULT ''
);

CREATE TABLE fp_requests (
    request_id      TEXT PRIMARY KEY,
    flight_plan_id  TEXT NOT NULL,
    response        TEXT NOT NULL,
    t               DOUBLE PRECISION NOT NULL
);

CREATE TABLE notifications (
    id          BIGSERIAL PRIMARY KEY,
    flight_id   TEXT NOT NULL,
    operator_id TEXT NOT NULL,
    t           DOUBLE PRECISION NOT NULL,
    body        TEXT NOT NULL
);
CREATE INDEX notifications_t ON notifications(operator_id, t);
