-- Each registration of a drone has its own random id (its command key is derived from it) and
-- its own safe state: what the drone does once unprotected for safe_after_s.
ALTER TABLE drones ADD COLUMN registration TEXT NOT NULL DEFAULT '';
ALTER TABLE drones ADD COLUMN safe_state TEXT NOT NULL DEFAULT 'hold';
ALTER TABLE drones ADD COLUMN safe_after_s DOUBLE PRECISION NOT NULL DEFAULT 5.0;
