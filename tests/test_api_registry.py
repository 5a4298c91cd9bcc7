"""The api as a real process over both stores: REST over HTTP, the registry on zenoh."""

from __future__ import annotations

import time

import httpx
import pytest

from services.common.keys import Keys
from services.common.schemas import Alert, DroneInfo, FlightInfo, GeofenceInfo, decode, encode
from services.common.session import get_all

DRONE = {"id": "d-1", "transponder": "EC0101", "max_speed_ms": 12}
ROUTE = [{"lat": 47.40, "lon": 8.50, "alt_m": 600}, {"lat": 47.41, "lon": 8.50, "alt_m": 600}]
FENCE = {"name": "fire", "volumes": [{"volume": {"outline_circle": {
    "center": {"lat": 46.0, "lng": 7.0}, "radius": {"value": 500, "units": "M"}}}}]}


def test_register_publish_and_snapshot(api) -> None:
    keys = Keys()
    session = api.stack.session()
    q, sub = api.stack.subscribe(session, keys.registry_all())
    time.sleep(0.5)
    r = api.alice.post("/v1/drones", json=DRONE)
    assert r.status_code == 201, r.text
    assert len(r.json()["command_key"]) == 64 and len(r.json()["signing_key"]) == 64
    r = api.alice.post("/v1/flights", json={"drone_id": "d-1", "state": "Activated", "route": ROUTE})
    assert r.status_code == 201, r.text
    flight_id = r.json()["id"]
    fence = api.traffic.post("/v1/geofences", json=FENCE).json()["geofence"]
    key, payload, _ = q.get(timeout=5)
    assert key == keys.registry("drone", "d-1")
    info = decode(payload, DroneInfo)
    assert info.transponder == "EC0101" and info.max_speed_ms == 12
    key, payload, _ = q.get(timeout=5)
    assert decode(payload, FlightInfo).id == flight_id
    key, payload, _ = q.get(timeout=5)
    got = decode(payload, GeofenceInfo)
    assert got.id == fence["id"] and got.extents[0].radius_m == 500
    # A service that starts late asks the snapshot queryable.
    snap = dict(get_all(session, keys.registry_all(), 5.0))
    assert set(snap) == {keys.registry("drone", "d-1"), keys.registry("flight", flight_id),
                         keys.registry("geofence", fence["id"])}
    only_drones = get_all(session, keys.registry("drone", "*"), 5.0)
    assert [k for k, _ in only_drones] == [keys.registry("drone", "d-1")]
    # Deleting a drone deletes its flights too, both published as zenoh deletes.
    assert api.alice.delete("/v1/drones/d-1").status_code == 204
    key, _payload, kind = q.get(timeout=5)
    assert key == keys.registry("flight", flight_id) and "DELETE" in str(kind)
    key, _payload, kind = q.get(timeout=5)
    assert key == keys.registry("drone", "d-1") and "DELETE" in str(kind)
    assert api.alice.get(f"/v1/flights/{flight_id}").status_code == 404
    sub.undeclare()


def test_bad_bodies_get_422_naming_the_field(api) -> None:
    alice = api.alice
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
    bad_volume = {"volume": {"outline_circle": {"center": {"lat": 1, "lng": 2}, "radius": {"value": 5}},
                             "altitude_lower": {"value": 10, "reference": "SFC", "units": "M"}}}
    r = alice.post("/v1/flights", json={"drone_id": "d-1", "volumes": [bad_volume]})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "volumes", 0, "volume", "altitude_lower", "reference"]
    r = alice.patch("/v1/drones/d-1", json={"climb_ms": 0})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "climb_ms"]
    metrics = httpx.get(f"http://127.0.0.1:{api.stack.api_port}/metrics/").text
    assert 'dacm_api_requests_total{method="POST",route="/v1/drones",status="422"} 4.0' in metrics
    # Duplicates are conflicts, not crashes.
    r = alice.post("/v1/drones", json=DRONE)
    assert r.status_code == 409 and "already registered" in r.json()["detail"]["message"]


def test_flight_state_transitions_and_replanning(api) -> None:
    alice = api.alice
    alice.post("/v1/drones", json=DRONE)
    f = alice.post("/v1/flights", json={"drone_id": "d-1", "route": ROUTE}).json()
    assert f["state"] == "Accepted" and len(f["volumes"]) == 1
    url = f"/v1/flights/{f['id']}/state"
    assert alice.put(url, json={"state": "Contingent"}).status_code == 409
    assert alice.put(url, json={"state": "Activated"}).json()["state"] == "Activated"
    moved = [{"lat": 47.50, "lon": 8.50, "alt_m": 600}, {"lat": 47.51, "lon": 8.50, "alt_m": 600}]
    r = alice.put(f"/v1/flights/{f['id']}", json={"route": moved})
    assert r.status_code == 200 and r.json()["route"][0]["lat"] == 47.50 and r.json()["state"] == "Activated"
    assert alice.put(url, json={"state": "Ended"}).json()["state"] == "Ended"
    assert alice.put(url, json={"state": "Activated"}).status_code == 409
    assert alice.put(f"/v1/flights/{f['id']}", json={"route": ROUTE}).status_code == 409
    # An ended flight no longer blocks its airspace.
    assert alice.post("/v1/flights", json={"drone_id": "d-1", "route": moved}).status_code == 201
    assert [x["state"] for x in alice.get("/v1/flights", params={"state": "Ended"}).json()] == ["Ended"]


def test_alerts_and_commands_land_in_the_audit_log_and_are_acknowledged(api) -> None:
    alice, bob, traffic = api.alice, api.bob, api.traffic
    alice.post("/v1/drones", json=DRONE)
    session = api.stack.session()
    time.sleep(0.5)
    alert = Alert(t=time.time(), id="a1", drone="d-1", region="n47e008", level="imminent",
                  previous="probable", other="X", p_c=0.7, distance_m=50, reason="IcRz with X")
    for _ in range(2):  # a repeated publication is stored once
        session.put(Keys().alert("n47e008", "d-1"), encode(alert))
    deadline = time.time() + 5
    got: list = []
    while time.time() < deadline and not got:
        got = alice.get("/v1/alerts").json()
        time.sleep(0.1)
    time.sleep(0.5)
    got = alice.get("/v1/alerts").json()
    assert len(got) == 1 and got[0]["level"] == "imminent" and got[0]["acknowledged"] is None
    assert bob.get("/v1/alerts").json() == []
    assert alice.post("/v1/alerts/a1/ack", json={}).status_code == 403
    assert traffic.post("/v1/alerts/nope/ack", json={}).status_code == 404
    ack = traffic.post("/v1/alerts/a1/ack", json={"note": "seen"}).json()
    assert ack["operator_id"] == api.ids["tower"] and ack["note"] == "seen"
    assert alice.get("/v1/alerts").json()[0]["acknowledged"]["note"] == "seen"
    assert traffic.get("/v1/alerts", params={"unacknowledged": True}).json() == []
    assert traffic.get("/v1/alerts", params={"level": "probable"}).json() == []
    kinds = [e["kind"] for e in api.admin.get("/v1/audit").json()]
    assert "alert" in kinds and "alert_ack" in kinds and "change" in kinds
    _assert_append_only(api.stack.db_url)


def _assert_append_only(db: str) -> None:
    """The audit log is append-only, even to someone holding the database itself."""
    if db.startswith("postgres"):
        import psycopg

        with psycopg.connect(db, autocommit=True) as conn:
            for sql in ("UPDATE audit SET body = '{}'", "DELETE FROM audit"):
                with pytest.raises(psycopg.errors.RaiseException, match="append-only"):
                    conn.execute(sql)
        return
    import sqlite3

    conn = sqlite3.connect(db)
    for sql in ("UPDATE audit SET body = '{}'", "DELETE FROM audit"):
        with pytest.raises(sqlite3.DatabaseError, match="append-only"):
            conn.execute(sql)
    conn.close()
