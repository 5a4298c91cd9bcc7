"""The store over both backends: strategic checks through the spatial index,
races between submissions, migrations, audit dedupe."""

from __future__ import annotations

import random
import threading

import pytest

from api.store import Plan, Store, StrategicConflict
from services.common.extents import overlaps_4d
from services.common.schemas import Extent


def _circle(lat, lon, r, t0=0.0, t1=1000.0, lo=0.0, hi=100.0) -> Extent:
    return Extent(t0=t0, t1=t1, alt_lo=lo, alt_hi=hi, center=(lat, lon), radius_m=r)


def _plan(*extents: Extent, priority: int = 0) -> Plan:
    return Plan(route=[], extents=list(extents), speed_ms=10.0, priority=priority)


@pytest.fixture
def store(db):
    return Store(db)


def _owner(store: Store, name: str = "alice", drone: str = "d1"):
    op, _ = store.create_operator(name)
    store.create_drone(op, {"id": drone, "transponder": drone.upper(), "model": "multirotor",
                            "max_speed_ms": 10, "climb_ms": 2, "descent_ms": 2, "diversion_deg": 60,
                            "turn_rate_dps": 90, "control": "FA", "mission": "air", "mavlink": ""})
    return op


def test_index_finds_exactly_what_brute_force_finds(store: Store) -> None:
    op = _owner(store)
    rng = random.Random(7)
    stored: list[tuple[str, Extent]] = []
    for _ in range(300):
        e = _circle(47 + rng.uniform(0, 0.05), 8 + rng.uniform(0, 0.05), rng.uniform(20, 300),
                    t0=rng.uniform(0, 5000), t1=0, lo=rng.uniform(0, 200), hi=0)
        e = Extent(t0=e.t0, t1=e.t0 + rng.uniform(60, 600), alt_lo=e.alt_lo, alt_hi=e.alt_lo + 50,
                   center=e.center, radius_m=e.radius_m)
        row, _ = store.plan_flight(op, "d1", _plan(e), force=True)
        stored.append((row["id"], e))
    for _ in range(100):
        probe = _circle(47 + rng.uniform(0, 0.05), 8 + rng.uniform(0, 0.05), rng.uniform(20, 300),
                        t0=rng.uniform(0, 5000), t1=0, lo=rng.uniform(0, 200), hi=0)
        probe = Extent(t0=probe.t0, t1=probe.t0 + 300, alt_lo=probe.alt_lo, alt_hi=probe.alt_lo + 50,
                       center=probe.center, radius_m=probe.radius_m)
        blocking, _fences, _lower = store.conflicts([probe], 0)
        assert blocking == sorted(fid for fid, e in stored if overlaps_4d(probe, e))


def test_priorities_geofences_and_ending(store: Store) -> None:
    alice = _owner(store, "alice", "d1")
    bob = _owner(store, "bob", "d2")
    here = _circle(47.0, 8.0, 100)
    low, _ = store.plan_flight(alice, "d1", _plan(here, priority=0))
    with pytest.raises(StrategicConflict) as exc:
        store.plan_flight(bob, "d2", _plan(here, priority=0))
    assert exc.value.flights == [low["id"]]
    high, overlaps = store.plan_flight(bob, "d2", _plan(here, priority=10))
    assert overlaps == [low["id"]]
    note = store.notifications(alice, 0, 1e12)
    assert [n["flight_id"] for n in note] == [low["id"]] and note[0]["body"]["by_flight"] == high["id"]
    assert store.notifications(bob, 0, 1e12) == []
    # Elsewhere in time or altitude is free.
    store.plan_flight(bob, "d2", _plan(_circle(47.0, 8.0, 100, t0=2000, t1=3000)))
    store.plan_flight(bob, "d2", _plan(_circle(47.0, 8.0, 100, lo=500, hi=600)))
    fence, affected = store.create_geofence(alice, "fire", "", [_circle(47.1, 8.0, 200, t1=1e10)], [])
    assert affected == []
    with pytest.raises(StrategicConflict) as exc:
        store.plan_flight(bob, "d2", _plan(_circle(47.1, 8.001, 50), priority=100))
    assert exc.value.geofences == [fence["id"]] and exc.value.flights == []
    store.delete_geofence(fence["id"], alice)
    store.plan_flight(bob, "d2", _plan(_circle(47.1, 8.001, 50), priority=100))
    # Ending frees the airspace; an ended flight cannot be replanned.
    store.set_flight_state(high["id"], bob, "Ended")
    store.set_flight_state(low["id"], alice, "Ended")
    store.plan_flight(alice, "d1", _plan(here))


def test_conflicting_submissions_racing_never_both_pass(store: Store, db: str) -> None:
    """Two api instances (here: two stores on the same database, in threads) submit
    overlapping flights at once, 20 times: exactly one of each pair is accepted."""
    alice = _owner(store, "alice", "d1")
    bob = _owner(store, "bob", "d2")
    other = Store(db)
    for i in range(20):
        here = _circle(47.0 + i * 0.01, 8.0, 100)
        results: list[str] = []
        barrier = threading.Barrier(2)

        def submit(s: Store, op, drone: str, out: list[str] = results, e: Extent = here,
                   barrier: threading.Barrier = barrier) -> None:
            barrier.wait()
            try:
                s.plan_flight(op, drone, _plan(e))
                out.append("accepted")
            except StrategicConflict:
                out.append("conflict")

        threads = [threading.Thread(target=submit, args=(store, alice, "d1")),
                   threading.Thread(target=submit, args=(other, bob, "d2"))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=30)
        assert sorted(results) == ["accepted", "conflict"], (i, results)


def test_migrations_are_idempotent_and_audit_dedupes(store: Store, db: str) -> None:
    again = Store(db)  # a second start migrates nothing twice
    assert again.db.rows("SELECT version FROM schema_version ORDER BY version")[-1]["version"] >= 1
    entry = (1.0, "alert", "d1", '{"id": "a1", "drone": "d1"}', "alert:a1")
    store.append_audit([entry])
    again.append_audit([entry, entry])
    assert len(store.audit(["alert"], None)) == 1
    assert store.alert("a1")["body"]["id"] == "a1"


def test_keys_are_hashed_rotated_and_checked(store: Store) -> None:
    op, key = store.create_operator("carol")
    assert store.authenticate(key) == op
    row = store.db.one("SELECT key_hash FROM operators WHERE id = ?", (op.id,))
    assert key not in row["key_hash"]
    new = store.rotate_key(op.id)
    assert store.authenticate(key) is None and store.authenticate(new) == op
    assert store.authenticate(new[:-1] + ("A" if new[-1] != "A" else "B")) is None
    assert store.authenticate("dacm_nope") is None and store.authenticate("bearer") is None
