"""Fair airspace and an api that holds under abuse, over a real api process (the UTM issue):
priorities by policy, volume and operator limits that name themselves, every volume ends, rate
limits per operator, streams that end when their key is rotated, a bounded /v1/traffic, times
answered in Z without nulls, bad times 422, signing keys sealed in the store; and the strategic
check still exact when a flight is stored while another is checked outside the write lock."""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime, timedelta, timezone

import httpx
import pytest

from api.store import Plan, Store
from services.common.config import AirspaceConfig
from services.common.extents import Extent
from services.common.geodesy import destination
from tests.conftest import Api, client
from tests.stack import Stack

DRONE = {"mission": "air", "control": "FA", "max_speed_ms": 15, "climb_ms": 3, "descent_ms": 2,
         "diversion_deg": 60}
pytestmark = pytest.mark.parametrize("db", ["sqlite"], indirect=True)


def z(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).isoformat().replace("+00:00", "Z")


def circle(lat: float, lon: float, r: float, t0: float | None, t1: float | None, lo=500.0, hi=650.0) -> dict:
    vol: dict = {"volume": {"outline_circle": {"center": {"lat": lat, "lng": lon}, "radius": {"value": r, "units": "M"}}}}
    if lo is not None:
        vol["volume"]["altitude_lower"] = {"value": lo, "reference": "W84", "units": "M"}
    if hi is not None:
        vol["volume"]["altitude_upper"] = {"value": hi, "reference": "W84", "units": "M"}
    if t0 is not None:
        vol["time_start"] = {"value": z(t0), "format": "RFC3339"}
    if t1 is not None:
        vol["time_end"] = {"value": z(t1), "format": "RFC3339"}
    return vol


def polygon(lat: float, lon: float, r: float, n: int, t0: float, t1: float) -> dict:
    pts = [destination(lat, lon, 360.0 * k / n, r) for k in range(n)]
    return {"volume": {"outline_polygon": {"vertices": [{"lat": float(a), "lng": float(b)} for a, b in pts]},
                       "altitude_lower": {"value": 500, "reference": "W84", "units": "M"},
                       "altitude_upper": {"value": 650, "reference": "W84", "units": "M"}},
            "time_start": {"value": z(t0), "format": "RFC3339"}, "time_end": {"value": z(t1), "format": "RFC3339"}}


def api_with(stack: Stack, db: str, env: dict[str, str], *operators: str) -> list[httpx.Client]:
    """A router and an api process with these settings, and a client for each new operator."""
    stack.use_db(db)
    stack.start("router", "router")
    stack.start("api", "api", env=env)
    stack.wait_api()
    store = Store(db)
    return [client(stack, store.create_operator(name)[1]) for name in operators]


def drone(http: httpx.Client, ident: str) -> None:
    r = http.post("/v1/drones", json={"id": ident, "transponder": ident.upper().replace("-", "")[:20], **DRONE})
    assert r.status_code == 201, r.text


def refused(r: httpx.Response, loc_tail: list, words: str) -> None:
    assert r.status_code == 422, (r.status_code, r.text)
    detail = r.json()["detail"][0]
    assert detail["loc"][-len(loc_tail):] == loc_tail and words in detail["msg"], detail


def test_priorities_are_the_policys_and_an_admin_grants_more(api: Api) -> None:
    drone(api.alice, "prio-1")
    now = time.time()
    body = {"drone_id": "prio-1", "volumes": [circle(46.0, 7.0, 200, now, now + 600)]}
    refused(api.alice.post("/v1/flights", json={**body, "priority": 100}), ["body", "priority"],
            "airspace.normal_priority")
    r = api.admin.patch(f"/v1/operators/{api.ids['alice']}", json={"max_priority": 80})
    assert r.status_code == 200 and r.json()["max_priority"] == 80
    refused(api.alice.post("/v1/flights", json={**body, "priority": 81}), ["body", "priority"], "(80")
    assert api.alice.post("/v1/flights", json={**body, "priority": 80}).status_code == 201
    assert api.bob.patch(f"/v1/operators/{api.ids['bob']}", json={"max_priority": 100}).status_code == 403
    # The grant is the admin's to take back.
    assert api.admin.patch(f"/v1/operators/{api.ids['alice']}", json={"max_priority": None}).status_code == 200
    refused(api.alice.post("/v1/flights", json={**body, "priority": 1}), ["body", "priority"], "(0")


@pytest.mark.parametrize(("volume", "loc_tail", "words"), [
    (lambda now: circle(46.1, 7.0, 1_000_000, now, now + 600), ["radius"], "airspace.max_radius_m"),
    (lambda now: circle(46.1, 7.0, 200, now, None), ["time_end"], "every volume must end"),
    (lambda now: circle(46.1, 7.0, 200, now, now + 600, lo=None), ["altitude_lower"], "required"),
    (lambda now: circle(46.1, 7.0, 200, now, now + 600, lo=-1000, hi=-600), ["altitude_lower"],
     "airspace.min_altitude_m"),
    (lambda now: circle(46.1, 7.0, 200, now, now + 600, lo=0, hi=5000), ["altitude_upper"],
     "airspace.max_altitude_span_m"),
    (lambda now: circle(46.1, 7.0, 200, now, now + 86400 * 2), ["time_end"], "airspace.max_duration_s"),
    (lambda now: circle(46.1, 7.0, 200, now + 86400 * 365, now + 86400 * 365 + 60), ["time_start"],
     "airspace.max_ahead_s"),
    (lambda now: polygon(46.1, 7.0, 300, 101, now, now + 600), ["vertices"], "airspace.max_vertices"),
    (lambda now: polygon(46.1, 7.0, 20_000, 8, now, now + 600), ["outline_polygon"], "airspace.max_side_m"),
])
def test_a_volume_over_a_limit_is_refused_naming_the_limit(api: Api, volume, loc_tail, words) -> None:
    drone(api.alice, "lim-v")
    r = api.alice.post("/v1/flights", json={"drone_id": "lim-v", "volumes": [volume(time.time())]})
    refused(r, loc_tail, words)
    assert api.alice.get("/v1/flights").json() == []


def test_too_many_volumes_and_a_route_too_long_are_refused(api: Api) -> None:
    drone(api.alice, "lim-n")
    now = time.time()
    many = [circle(46.2 + k * 1e-4, 7.0, 10, now, now + 600) for k in range(101)]
    refused(api.alice.post("/v1/flights", json={"drone_id": "lim-n", "volumes": many}), ["volumes"],
            "airspace.max_volumes")
    route = [{"lat": 46.2, "lon": 7.0, "alt_m": 600}, {"lat": 47.2, "lon": 7.0, "alt_m": 600}]  # 111 km leg
    refused(api.alice.post("/v1/flights", json={"drone_id": "lim-n", "route": route}), ["outline_polygon"],
            "airspace.max_side_m")


def test_an_operators_airspace_at_once_is_bounded(stack: Stack, db: str) -> None:
    carol, dave = api_with(stack, db, {"DACM_AIRSPACE__MAX_LIVE_FLIGHTS": "2", "DACM_AIRSPACE__MAX_HELD_KM2": "1"},
                           "carol", "dave")
    drone(carol, "held-1")
    drone(dave, "held-2")
    now = time.time()

    def fly(http, ident, k, r=100.0):
        return http.post("/v1/flights", json={"drone_id": ident, "volumes": [circle(45.0 + k * 0.01, 8.0, r, now, now + 600)]})

    assert fly(carol, "held-1", 0).status_code == 201
    r = fly(carol, "held-1", 1, r=560.0)  # 0.03 + 0.99 km^2 > 1
    refused(r, ["volumes"], "airspace.max_held_km2")
    second = fly(carol, "held-1", 2)
    assert second.status_code == 201
    refused(fly(carol, "held-1", 3), ["body"], "airspace.max_live_flights")
    assert fly(dave, "held-2", 4).status_code == 201  # another operator is not held to carol's
    # An ended flight no longer counts.
    assert carol.put(f"/v1/flights/{second.json()['id']}/state", json={"state": "Ended"}).status_code == 200
    assert fly(carol, "held-1", 5).status_code == 201


def test_an_operator_over_its_rate_gets_429_and_others_are_served(stack: Stack, db: str) -> None:
    eve, frank = api_with(stack, db, {"DACM_API__RATE_PER_S": "5", "DACM_API__RATE_BURST": "10"}, "eve", "frank")
    codes = [eve.get("/v1/me") for _ in range(30)]
    limited = [r for r in codes if r.status_code == 429]
    assert len(limited) >= 15, [r.status_code for r in codes]
    assert int(limited[0].headers["Retry-After"]) >= 1 and "api.rate_per_s" in limited[0].text
    assert frank.get("/v1/me").status_code == 200
    time.sleep(1.2)
    assert eve.get("/v1/me").status_code == 200  # the bucket refills


def test_a_stream_ends_when_its_key_is_rotated(api: Api) -> None:
    got: list[str] = []
    ended = threading.Event()

    def listen() -> None:
        with api.traffic.stream("GET", "/v1/events", timeout=30) as r:
            for line in r.iter_lines():
                got.append(line)
        ended.set()

    t = threading.Thread(target=listen, daemon=True)
    t.start()
    deadline = time.time() + 5
    while not got and time.time() < deadline:
        time.sleep(0.05)
    assert got, "the stream did not start"
    rotated = time.time()
    assert api.admin.post(f"/v1/operators/{api.ids['tower']}/key").status_code == 200
    assert ended.wait(5.0), "the stream went on after its key was rotated"
    assert time.time() - rotated < 3.0
    assert "event: revoked" in got


def test_traffic_calls_are_bounded_and_others_are_not_held(api: Api) -> None:
    """A hung tracker (its snapshot queryable never answers): each /v1/traffic call would wait on
    it; at most api.traffic_queries do, the others are told to retry, and other callers are served."""
    from services.common.keys import Keys

    session = api.stack.session()
    held: list = []
    hung = session.declare_queryable(Keys().twin_snapshot("**"), held.append)  # never replies
    time.sleep(0.5)
    params = {"lat_lo": 46.0, "lon_lo": 7.0, "lat_hi": 47.9, "lon_hi": 8.9}
    with ThreadPoolExecutor(50) as pool:
        calls = [pool.submit(api.traffic.get, "/v1/traffic", params=params, timeout=30) for _ in range(50)]
        time.sleep(0.2)
        started = time.time()
        assert api.bob.get("/v1/me").status_code == 200
        other_waited = time.time() - started
        codes = sorted(c.result().status_code for c in calls)
    hung.undeclare()
    held.clear()
    assert set(codes) <= {200, 503} and codes.count(503) >= 40, codes
    assert other_waited < 1.0, f"another caller waited {other_waited:.2f} s"


def test_times_are_answered_in_z_without_nulls_and_bad_times_are_422(api: Api) -> None:
    drone(api.alice, "time-1")
    now = time.time()
    vol = circle(46.3, 7.0, 100, now, now + 600)
    offset = timezone(timedelta(hours=1))  # given in +01:00, answered in Z, the same instant
    vol["time_start"]["value"] = datetime.fromtimestamp(now, offset).isoformat()
    vol["time_end"]["value"] = datetime.fromtimestamp(now + 600, offset).isoformat()
    r = api.alice.post("/v1/flights", json={"drone_id": "time-1", "volumes": [vol]})
    assert r.status_code == 201, r.text
    answered = r.json()["volumes"][0]
    assert answered["time_start"]["value"].endswith("Z") and answered["time_end"]["value"].endswith("Z")
    assert abs(datetime.fromisoformat(answered["time_start"]["value"]).timestamp() - now) < 1e-3
    assert "null" not in json.dumps(r.json()["volumes"])
    again = api.alice.get(f"/v1/flights/{r.json()['id']}").json()["volumes"][0]
    assert again["time_start"]["value"].endswith("Z") and "null" not in json.dumps(again)
    for bad in ("0001-01-01T00:00:00+01:00", "0001-01-01T00:00:00Z", "1900-01-01T00:00:00Z"):
        old = circle(46.3, 7.0, 100, now, now + 600)
        old["time_start"]["value"] = bad
        r = api.alice.post("/v1/flights", json={"drone_id": "time-1", "volumes": [old]})
        assert r.status_code == 422, (bad, r.status_code, r.text)
        detail = r.json()["detail"][0]
        assert "time_start" in detail["loc"] and ("1970" in detail["msg"] or "out of range" in detail["msg"]), detail


def test_signing_keys_are_sealed_in_the_store(api: Api) -> None:
    drone(api.alice, "seal-1")
    clear = api.alice.get("/v1/drones/seal-1/keys").json()["signing_key"]
    assert len(clear) == 64 and int(clear, 16) >= 0
    with sqlite3.connect(api.stack.db_url) as conn:
        stored = conn.execute("SELECT signing_key FROM drones WHERE id = 'seal-1'").fetchone()[0]
    assert stored.startswith("sealed1:") and clear not in stored
    raw = open(api.stack.db_url, "rb").read()  # noqa: SIM115
    assert clear.encode() not in raw


def test_a_flight_stored_while_another_is_checked_outside_the_lock_is_still_caught(tmp_path, db) -> None:
    """The exact check runs outside the write lock; inside it, volumes stored meanwhile are
    tested too: here one lands between the two (a second store on the same file)."""
    store, other = Store(db, airspace=AirspaceConfig()), Store(db)
    alice, _ = store.create_operator("alice")
    bob, _ = other.create_operator("bob")
    spec = {"model": "multirotor", "max_speed_ms": 15.0, "climb_ms": 3.0, "descent_ms": 2.0,
            "diversion_deg": 60.0, "turn_rate_dps": 90.0, "control": "FA", "mission": "air", "mavlink": ""}
    for s, op, ident in ((store, alice, "ra"), (other, bob, "rb")):
        s.create_drone(op, {"id": ident, "transponder": ident.upper(), **spec})
    now = time.time()
    vol = Extent(t0=now, t1=now + 600, alt_lo=500, alt_hi=600, center=(46.5, 7.5), radius_m=100)
    calls = []
    original = Store.conflicts

    def racing(self, extents, priority, exclude="", known=None):
        calls.append(len(known or {}))
        if len(calls) == 1:  # after the check outside the lock, bob's flight is stored
            other.plan_flight(bob, "rb", Plan(route=[], extents=[vol], speed_ms=5, priority=0))
        return original(self, extents, priority, exclude, known)

    store.conflicts = racing.__get__(store)
    from api.store import StrategicConflict

    with pytest.raises(StrategicConflict):
        store.plan_flight(alice, "ra", Plan(route=[], extents=[vol], speed_ms=5, priority=0))
    assert len(calls) == 2
