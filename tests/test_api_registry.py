"""The api as a real process: REST over HTTP, sqlite on disk, the registry on zenoh."""

from __future__ import annotations

import json
import time

import httpx
import pytest

from services.common.keys import Keys
from services.common.schemas import DroneInfo, FlightInfo, decode
from services.common.session import get_all
from tests.stack import Stack

DRONE = {"id": "d-1", "transponder": "EC0101", "max_speed_ms": 12}


def client(stack: Stack, key: str | None) -> httpx.Client:
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    return httpx.Client(base_url=f"http://127.0.0.1:{stack.api_port}", headers=headers, timeout=10)


@pytest.fixture
def api(stack: Stack):
    stack.start("router", "router")
    stack.start("api", "api")
    stack.wait_api()
    alice = json.loads(stack.run("admin", "create-operator", "alice"))["api_key"]
    bob = json.loads(stack.run("admin", "create-operator", "bob"))["api_key"]
    traffic = json.loads(stack.run("admin", "create-operator", "tower", "--role", "traffic"))["api_key"]
    return stack, client(stack, alice), client(stack, bob), client(stack, traffic)


def test_register_publish_and_snapshot(api) -> None:
    stack, alice, _bob, _traffic = api
    keys = Keys()
    session = stack.session()
    q, sub = stack.subscribe(session, keys.registry_all())
    time.sleep(0.5)
    r = alice.post("/v1/drones", json=DRONE)
    assert r.status_code == 201, r.text
    assert len(r.json()["command_key"]) == 64
    r = alice.post("/v1/flights", json={"drone_id": "d-1", "state": "Activated",
                                        "route": [{"lat": 47.4, "lon": 8.5, "alt_m": 600}]})
    assert r.status_code == 201, r.text
    flight_id = r.json()["id"]
    key, payload, _ = q.get(timeout=5)
    assert key == keys.registry("drone", "d-1")
    info = decode(payload, DroneInfo)
    assert info.transponder == "EC0101" and info.max_speed_ms == 12
    key, payload, _ = q.get(timeout=5)
    assert decode(payload, FlightInfo).id == flight_id
    # A service that starts late asks the snapshot queryable.
    snap = dict(get_all(session, keys.registry_all(), 5.0))
    assert set(snap) == {keys.registry("drone", "d-1"), keys.registry("flight", flight_id)}
    only_drones = get_all(session, keys.registry("drone", "*"), 5.0)
    assert [k for k, _ in only_drones] == [keys.registry("drone", "d-1")]
    # Deleting is published as a zenoh delete.
    assert alice.delete("/v1/drones/d-1").status_code == 204
    key, _payload, kind = q.get(timeout=5)
    assert key == keys.registry("drone", "d-1") and "DELETE" in str(kind)
    sub.undeclare()


def test_authentication_and_tenancy(api) -> None:
    stack, alice, bob, traffic = api
    assert client(stack, None).get("/v1/drones").status_code == 401
    assert client(stack, "dacm_nope_nope").get("/v1/drones").status_code == 401
    assert alice.post("/v1/drones", json=DRONE).status_code == 201
    # Bob sees nothing of Alice's and can change nothing of hers.
    assert bob.get("/v1/drones").json() == []
    assert bob.get("/v1/drones/d-1").status_code == 404
    assert bob.delete("/v1/drones/d-1").status_code == 404
    r = bob.post("/v1/flights", json={"drone_id": "d-1", "route": [{"lat": 1, "lon": 2, "alt_m": 3}]})
    assert r.status_code == 404
    flight = alice.post("/v1/flights", json={"drone_id": "d-1",
                                             "route": [{"lat": 1, "lon": 2, "alt_m": 3}]}).json()
    assert bob.get(f"/v1/flights/{flight['id']}").status_code == 404
    assert bob.put(f"/v1/flights/{flight['id']}/state", json={"state": "Ended"}).status_code == 404
    assert bob.get("/v1/flights").json() == []
    # The traffic operator reads the region but owns no drones.
    assert [d["id"] for d in traffic.get("/v1/drones").json()] == ["d-1"]
    assert traffic.post("/v1/drones", json={**DRONE, "id": "t-1", "transponder": "T1"}).status_code == 403
    assert traffic.delete("/v1/drones/d-1").status_code == 404


def test_bad_bodies_get_422_naming_the_field(api) -> None:
    _stack, alice, _bob, _traffic = api
    r = alice.post("/v1/drones", json={**DRONE, "max_speed_ms": -3})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "max_speed_ms"]
    r = alice.post("/v1/drones", json={"id": "x"})
    assert r.status_code == 422 and ["body", "transponder"] in [e["loc"] for e in r.json()["detail"]]
    r = alice.post("/v1/drones", json={**DRONE, "colour": "red"})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "colour"]
    assert alice.post("/v1/drones", json=DRONE).status_code == 201
    r = alice.post("/v1/flights", json={"drone_id": "d-1", "route": [{"lat": 95, "lon": 2, "alt_m": 3}]})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "route", 0, "lat"]
    r = alice.post("/v1/drones", content=b"{not json", headers={"Content-Type": "application/json"})
    assert r.status_code == 422
    metrics = httpx.get(f"http://127.0.0.1:{_stack.api_port}/metrics/").text
    assert 'dacm_api_requests_total{method="POST",status="422"} 5.0' in metrics
    # Duplicates are conflicts, not crashes.
    assert alice.post("/v1/drones", json=DRONE).status_code == 409


def test_flight_state_transitions(api) -> None:
    _stack, alice, _bob, _traffic = api
    alice.post("/v1/drones", json=DRONE)
    f = alice.post("/v1/flights", json={"drone_id": "d-1", "route": [{"lat": 1, "lon": 2, "alt_m": 3}]}).json()
    assert f["state"] == "Accepted"
    url = f"/v1/flights/{f['id']}/state"
    assert alice.put(url, json={"state": "Contingent"}).status_code == 409
    assert alice.put(url, json={"state": "Activated"}).json()["state"] == "Activated"
    assert alice.put(url, json={"state": "Ended"}).json()["state"] == "Ended"
    assert alice.put(url, json={"state": "Activated"}).status_code == 409


def test_acknowledged_writes_survive_sigkill(api) -> None:
    import signal

    stack, alice, _bob, _traffic = api
    ids = []
    for i in range(30):
        r = alice.post("/v1/drones", json={"id": f"k-{i}", "transponder": f"K{i:04d}"})
        assert r.status_code == 201
        ids.append(f"k-{i}")
    stack.stop("api", signal.SIGKILL)
    stack.start("api", "api")
    stack.wait_api()
    assert [d["id"] for d in alice.get("/v1/drones").json()] == ids


def test_alerts_and_commands_land_in_the_audit_log(api) -> None:
    from services.common.schemas import Alert, encode

    stack, alice, bob, _traffic = api
    alice.post("/v1/drones", json=DRONE)
    session = stack.session()
    time.sleep(0.5)
    alert = Alert(t=time.time(), id="a1", drone="d-1", region="n47e008", level="imminent",
                  previous="probable", other="X", p_c=0.7, distance_m=50, reason="IcRz with X")
    session.put(Keys().alert("n47e008", "d-1"), encode(alert))
    deadline = time.time() + 5
    got: list = []
    while time.time() < deadline and not got:
        got = alice.get("/v1/alerts").json()
        time.sleep(0.1)
    assert got and got[0]["level"] == "imminent" and got[0]["drone"] == "d-1"
    assert bob.get("/v1/alerts").json() == []
    # The audit log is append-only, even to someone holding the sqlite file.
    import sqlite3

    db = sqlite3.connect(stack.db)
    with pytest.raises(sqlite3.DatabaseError, match="append-only"):
        db.execute("UPDATE audit SET body = '{}'")
    with pytest.raises(sqlite3.DatabaseError, match="append-only"):
        db.execute("DELETE FROM audit")
    db.close()
