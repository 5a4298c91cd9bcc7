-- Fair airspace: the priority an admin grants an operator (NULL: the policy's normal priority),
-- and each flight's footprint, so an operator's airspace held at once is one sum in the write lock.
ALTER TABLE operators ADD COLUMN max_priority INTEGER;
ALTER TABLE flights ADD COLUMN area_km2 DOUBLE PRECISION NOT NULL DEFAULT 0;
-- The held-airspace sum reads only the operator's own flights (at most airspace.max_live_flights live).
CREATE INDEX flights_operator_held ON flights (operator_id, state, area_km2);
-- The clear-area director had the name a flight_planning token with sub=director maps to: it
-- becomes the internal account of that name's successor, and such a token gets a plain user.
UPDATE operators SET name = 'internal:clear-area' WHERE name = 'flight_planning:director';
