"""Roles against routes, over a real api process and both stores.

Every route of the OpenAPI is in the table below (a new route without a row
fails the test), called by nobody, a wrong key, the owner (alice), another
operator (bob), the traffic operator and an admin. A cross-tenant call is
refused (404, never the other operator's data); a wrong role gets 403.
"""

from __future__ import annotations

import itertools
import uuid

from api.access import route_access
from tests.conftest import Api

ROUTE = [{"lat": 47.40, "lon": 8.50, "alt_m": 600}, {"lat": 47.41, "lon": 8.50, "alt_m": 600}]
FENCE = {"name": "f", "volumes": [{"volume": {"outline_circle": {
    "center": {"lat": 10.0, "lng": 10.0}, "radius": {"value": 50, "units": "M"}}}}]}
CALLERS = ("none", "badkey", "alice", "bob", "tower", "root")
counter = itertools.count()


def _drone(api: Api) -> str:
    n = next(counter)
    r = api.alice.post("/v1/drones", json={"id": f"m-{n}", "transponder": f"M{n:05d}"})
    assert r.status_code == 201, r.text
    return f"m-{n}"


def _flight(api: Api) -> str:
    drone = _drone(api)
    n = next(counter)
    route = [{**w, "lat": w["lat"] + n * 0.01} for w in ROUTE]
    r = api.alice.post("/v1/flights", json={"drone_id": drone, "route": route})
    assert r.status_code == 201, r.text
    return r.json()["id"]


def _fence(api: Api) -> str:
    return api.traffic.post("/v1/geofences", json=FENCE).json()["geofence"]["id"]


def _route_body() -> dict:
    n = next(counter)
    return {"route": [{**w, "lat": w["lat"] - 1 - n * 0.01} for w in ROUTE]}


OPS_ONLY = {"tower": 403}  # operator routes: the traffic operator owns nothing
ADMIN_ONLY = {"alice": 403, "bob": 403, "tower": 403}
TRAFFIC = {"alice": 403, "bob": 403}

# (method, path, make the request (api) -> (url, json body or None), expected statuses by caller;
# unlisted callers: none/badkey 401, the rest 2xx)
TABLE = [
    ("GET", "/v1/me", lambda a: ("/v1/me", None), {}),
    ("POST", "/v1/operators", lambda a: ("/v1/operators", {"name": "x"}), ADMIN_ONLY),
    ("GET", "/v1/operators", lambda a: ("/v1/operators", None), ADMIN_ONLY),
    ("PATCH", "/v1/operators/{operator_id}",
     lambda a: (f"/v1/operators/{_new_op(a)}", {"max_priority": 5}), ADMIN_ONLY),
    ("POST", "/v1/operators/{operator_id}/key",
     lambda a: (f"/v1/operators/{_new_op(a)}/key", None), ADMIN_ONLY),
    ("POST", "/v1/drones", lambda a: ("/v1/drones", {"transponder": f"N{uuid.uuid4().hex[:8]}"}), OPS_ONLY),
    ("GET", "/v1/drones", lambda a: ("/v1/drones", None), {}),
    ("GET", "/v1/drones/{drone_id}", lambda a: (f"/v1/drones/{_drone(a)}", None), {"bob": 404}),
    ("GET", "/v1/drones/{drone_id}/keys", lambda a: (f"/v1/drones/{_drone(a)}/keys", None),
     {"bob": 404, "tower": 403}),
    # No deconflict here, so no drone has current bands: 404 for every caller, never another's
    # data (the owner's 200 and another operator's 404 with live bands: tests/test_e2e_head_on.py).
    ("GET", "/v1/drones/{drone_id}/bands", lambda a: (f"/v1/drones/{_drone(a)}/bands", None),
     {"alice": 404, "bob": 404, "tower": 404, "root": 404}),
    ("PATCH", "/v1/drones/{drone_id}", lambda a: (f"/v1/drones/{_drone(a)}", {"max_speed_ms": 9}),
     {"bob": 404, "tower": 403}),
    ("DELETE", "/v1/drones/{drone_id}", lambda a: (f"/v1/drones/{_drone(a)}", None),
     {"bob": 404, "tower": 403}),
    ("POST", "/v1/flights", lambda a: ("/v1/flights", {"drone_id": _drone(a), **_route_body()}),
     {"bob": 404, "tower": 403}),
    ("GET", "/v1/flights", lambda a: ("/v1/flights", None), {}),
    ("GET", "/v1/flights/{flight_id}", lambda a: (f"/v1/flights/{_flight(a)}", None), {"bob": 404}),
    ("PUT", "/v1/flights/{flight_id}", lambda a: (f"/v1/flights/{_flight(a)}", _route_body()),
     {"bob": 404, "tower": 403}),
    ("PUT", "/v1/flights/{flight_id}/state",
     lambda a: (f"/v1/flights/{_flight(a)}/state", {"state": "Activated"}), {"bob": 404, "tower": 403}),
    ("GET", "/v1/geofences", lambda a: ("/v1/geofences", None), {}),
    ("GET", "/v1/geofences/{fence_id}", lambda a: (f"/v1/geofences/{_fence(a)}", None), {}),
    ("POST", "/v1/geofences", lambda a: ("/v1/geofences", FENCE), TRAFFIC),
    ("DELETE", "/v1/geofences/{fence_id}", lambda a: (f"/v1/geofences/{_fence(a)}", None), TRAFFIC),
    ("GET", "/v1/alerts", lambda a: ("/v1/alerts", None), {}),
    ("POST", "/v1/alerts/{alert_id}/ack", lambda a: ("/v1/alerts/none-such/ack", {}),
     {"alice": 403, "bob": 403, "tower": 404, "root": 404}),
    ("GET", "/v1/commands", lambda a: ("/v1/commands", None), {}),
    ("GET", "/v1/audit", lambda a: ("/v1/audit", None), ADMIN_ONLY),
    ("GET", "/v1/events", lambda a: ("/v1/events", None), {}),
    ("GET", "/v1/traffic",
     lambda a: ("/v1/traffic?lat_lo=47&lon_lo=8&lat_hi=47.5&lon_hi=8.5", None), {}),
    ("GET", "/v1/stations", lambda a: ("/v1/stations", None), TRAFFIC),
]
PUBLIC = {("GET", "/v1/health"), ("GET", "/")}
"""The dashboard's page is public: it holds no data and asks for a key (tests/test_dashboard.py)."""


def _new_op(api: Api) -> str:
    return api.admin.post("/v1/operators", json={"name": f"o{next(counter)}"}).json()["id"]


def test_every_route_is_in_the_table_and_declares_who_may_call_it() -> None:
    from fastapi.routing import APIRoute

    from api.app import create_app
    from services.common.config import Settings

    settings = Settings()
    settings.api.db_path = ":memory:"
    app = create_app(settings, with_bridge=False)
    routes = {(m, r.path): r for r in app.routes if isinstance(r, APIRoute) for m in r.methods}
    v1 = {k for k in routes if k[1].startswith("/v1/")}
    assert v1 == {(m, p) for m, p, _f, _e in TABLE} | {k for k in PUBLIC if k[1].startswith("/v1/")}
    for key, route in routes.items():
        if key in PUBLIC:
            assert route_access(route) is None
            continue
        assert route_access(route), f"{key} does not say who may call it"
        assert "Who may call" in app.openapi()["paths"][key[1]][key[0].lower()]["description"]


def test_roles_against_routes(api: Api) -> None:
    clients = {"none": api.client(None), "badkey": api.client("dacm_000000000000_forged"),
               "alice": api.alice, "bob": api.bob, "tower": api.traffic, "root": api.admin}
    failures = []
    for method, path, make, expected in TABLE:
        for caller in CALLERS:
            url, body = make(api)
            want = expected.get(caller, 401 if caller in ("none", "badkey") else 200)
            if method == "GET" and path == "/v1/events":
                with clients[caller].stream("GET", url, timeout=5) as r:
                    got = r.status_code
            else:
                r = clients[caller].request(method, url, json=body)
                got = r.status_code
            ok = (200 <= got < 300) if want == 200 else got == want
            if not ok:
                failures.append(f"{caller} {method} {url}: {got} (wanted {want})")
    assert not failures, "\n".join(failures)


def test_cross_tenant_lists_hold_nothing_of_the_other(api: Api) -> None:
    drone = _drone(api)
    flight = _flight(api)
    assert all(d["operator_id"] == api.ids["bob"] for d in api.bob.get("/v1/drones").json())
    assert api.bob.get("/v1/flights").json() == []
    assert api.bob.get("/v1/flights", params={"drone": drone}).json() == []
    assert api.bob.get("/v1/alerts", params={"drone": drone}).json() == []
    assert api.bob.get("/v1/commands", params={"drone": drone}).json() == []
    # Bob cannot take Alice's drone by naming it as his, nor plan over her flight's id.
    r = api.bob.post("/v1/drones", json={"id": drone, "transponder": "ZZZ1"})
    assert r.status_code == 409 and drone not in str(api.bob.get("/v1/drones").json())
    r = api.bob.post("/v1/drones", json={"transponder": "ZZZ2", "operator_id": api.ids["alice"]})
    assert r.status_code == 404
    assert api.bob.put(f"/v1/flights/{flight}", json=_route_body()).status_code == 404
    assert api.alice.get(f"/v1/flights/{flight}").json()["state"] == "Accepted"
    # An admin may register a drone for an operator.
    r = api.admin.post("/v1/drones", json={"transponder": "ZZZ3", "operator_id": api.ids["bob"]})
    assert r.status_code == 201 and r.json()["operator_id"] == api.ids["bob"]


def test_a_traffic_operator_limited_to_regions_sees_only_those(api: Api) -> None:
    import json
    import time

    from services.common.keys import Keys
    from services.common.schemas import Alert, encode

    made = json.loads(api.stack.run("admin", "create-operator", "tower-n47", "--role", "traffic",
                                    "--regions", "n47e008"))
    assert made["regions"] == ["n47e008"]
    local = api.client(made["api_key"])
    assert local.get("/v1/me").json()["regions"] == ["n47e008"]
    api.alice.post("/v1/drones", json={"id": "here", "transponder": "HERE1"})
    api.alice.post("/v1/drones", json={"id": "there", "transponder": "THERE1"})
    here = api.alice.post("/v1/flights", json={"drone_id": "here", "route": [{"lat": 47.4, "lon": 8.5, "alt_m": 600}]})
    there = api.alice.post("/v1/flights", json={"drone_id": "there", "route": [{"lat": 46.5, "lon": 7.5, "alt_m": 600}]})
    assert here.json()["regions"] == ["n47e008"] and there.json()["regions"] == ["n46e007"]
    assert [f["id"] for f in local.get("/v1/flights").json()] == [here.json()["id"]]
    assert local.get(f"/v1/flights/{there.json()['id']}").status_code == 404
    assert len(api.traffic.get("/v1/flights").json()) == 2  # the unlimited tower sees both
    assert {d["id"] for d in local.get("/v1/drones").json()} >= {"here", "there"}  # the registry is not regional
    # Alerts of other regions are neither listed nor acknowledged.
    session = api.stack.session()
    time.sleep(0.5)
    now = time.time()
    for ident, drone, region in (("a-here", "here", "n47e008"), ("a-there", "there", "n46e007")):
        session.put(Keys().alert(region, drone), encode(Alert(t=now, id=ident, drone=drone, region=region,
                                                              level="probable", previous="clear")))
    deadline = time.time() + 5
    while time.time() < deadline and len(api.traffic.get("/v1/alerts").json()) < 2:
        time.sleep(0.1)
    assert [a["id"] for a in local.get("/v1/alerts").json()] == ["a-here"]
    assert local.post("/v1/alerts/a-there/ack", json={}).status_code == 404
    assert local.post("/v1/alerts/a-here/ack", json={}).status_code == 200
    # Geofences only inside its regions; traffic snapshots only of its regions.
    fence = {"name": "f", "volumes": [{"volume": {"outline_circle": {
        "center": {"lat": 46.5, "lng": 7.5}, "radius": {"value": 100, "units": "M"}}}}]}
    assert local.post("/v1/geofences", json=fence).status_code == 403
    fence["volumes"][0]["volume"]["outline_circle"]["center"] = {"lat": 47.5, "lng": 8.5}
    assert local.post("/v1/geofences", json=fence).status_code == 201
    snap = local.get("/v1/traffic", params={"lat_lo": 46.2, "lon_lo": 7.2, "lat_hi": 47.8, "lon_hi": 8.8}).json()
    assert snap["regions"] == ["n47e008"]
    r = api.admin.post("/v1/operators", json={"name": "x", "role": "traffic", "regions": ["not-a-tile"]})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"][:2] == ["body", "regions"]
