"""The InterUSS flight_planning interface over a real api process and both stores,
with RS256 tokens, every body checked against the interface's published shapes."""

from __future__ import annotations

import time
import uuid
from datetime import UTC, datetime

import jsonschema_rs
import jwt
import pytest

from tests import interuss_shapes as shapes
from tests.conftest import Api

PLAN = "interuss.flight_planning.plan"
DIRECT = "interuss.flight_planning.direct_automated_test"


def rfc3339(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).isoformat().replace("+00:00", "Z")


def token(api: Api, scope: str = PLAN, sub: str = "uss_qualifier", key: str | None = None, **claims) -> str:
    body = {"sub": sub, "scope": scope, "aud": "localhost", "iss": "test-authority",
            "exp": int(time.time()) + 600, **claims}
    return jwt.encode(body, key or api.fp_private_key, algorithm="RS256")


def fp(api: Api, tok: str):
    return api.client(None).__class__(base_url=str(api.alice.base_url),
                                      headers={"Authorization": f"Bearer {tok}"}, timeout=10)


def volume(lat: float, lng: float, r: float, t0: float, t1: float, lo=500.0, hi=650.0) -> dict:
    return {"volume": {"outline_circle": {"center": {"lat": lat, "lng": lng}, "radius": {"value": r, "units": "M"}},
                       "altitude_lower": {"value": lo, "reference": "W84", "units": "M"},
                       "altitude_upper": {"value": hi, "reference": "W84", "units": "M"}},
            "time_start": {"value": rfc3339(t0), "format": "RFC3339"},
            "time_end": {"value": rfc3339(t1), "format": "RFC3339"}}


def upsert(usage: str = "Planned", area: list | None = None, priority: int = 0, style: str = "IfAllowed",
           uas: str = "Nominal", request_id: str | None = None) -> dict:
    now = time.time()
    body = {"flight_plan": {"basic_information": {"usage_state": usage, "uas_state": uas,
                                                  "area": area if area is not None else
                                                  [volume(46.5, 7.5, 200, now + 60, now + 900)]},
                            "astm_f3548_21": {"priority": priority},
                            "telemetry": {"states": []}, "extra_field_to_ignore": 1},
            "execution_style": style, "request_id": request_id or uuid.uuid4().hex}
    jsonschema_rs.validate(shapes.UPSERT_REQUEST, body)
    return body


def put_plan(client, plan_id: str, body: dict) -> dict:
    r = client.put(f"/flight_planning/v1/flight_plans/{plan_id}", json=body)
    assert r.status_code == 200, r.text
    jsonschema_rs.validate(shapes.UPSERT_RESPONSE, r.json())
    return r.json()


def test_tokens_are_verified_and_scopes_checked(api: Api) -> None:
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import rsa

    url = "/flight_planning/v1/status"
    assert api.client(None).get(url).status_code == 401
    assert api.alice.get(url).status_code == 401  # an API key is not a token
    stranger = rsa.generate_private_key(public_exponent=65537, key_size=2048).private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()).decode()
    assert fp(api, token(api, key=stranger)).get(url).status_code == 401
    assert fp(api, token(api, exp=int(time.time()) - 10)).get(url).status_code == 401
    assert fp(api, token(api, scope=DIRECT, aud="elsewhere.example")).get(url).status_code == 401
    assert fp(api, token(api, scope=DIRECT, iss="another-authority")).get(url).status_code == 401
    no_iss = {"sub": "x", "scope": DIRECT, "aud": "localhost", "exp": int(time.time()) + 60}
    assert fp(api, jwt.encode(no_iss, api.fp_private_key, algorithm="RS256")).get(url).status_code == 401
    no_aud = {"sub": "x", "scope": DIRECT, "iss": "test-authority", "exp": int(time.time()) + 60}
    assert fp(api, jwt.encode(no_aud, api.fp_private_key, algorithm="RS256")).get(url).status_code == 401
    hs = jwt.encode({"sub": "x", "scope": PLAN, "aud": "localhost", "exp": int(time.time()) + 60},
                    "a-shared-secret-that-must-not-work-0123456789", algorithm="HS256")
    assert fp(api, hs).get(url).status_code == 401
    assert fp(api, token(api, scope="utm.strategic_coordination")).get(url).status_code == 403
    # Scopes per route, as the interface's YAML gives them: the virtual user plans and reads its
    # notifications; the director reads the status and clears the area; DELETE takes either.
    now = time.time()
    user, director = fp(api, token(api, scope=PLAN, sub="s-user")), fp(api, token(api, scope=DIRECT, sub="s-dir"))
    both = fp(api, token(api, scope=f"other {PLAN} {DIRECT}", sub="s-both"))
    area = [volume(40.3, 7.0, 100, now + 60, now + 600)]
    clear = {"request_id": uuid.uuid4().hex, "extent": area[0]}
    assert user.get(url).status_code == 403
    assert user.post("/flight_planning/v1/clear_area_requests", json=clear).status_code == 403
    assert director.put(f"/flight_planning/v1/flight_plans/{uuid.uuid4()}", json=upsert(area=area)).status_code == 403
    assert director.get("/flight_planning/v1/user_notifications",
                        params={"after": rfc3339(now - 60)}).status_code == 403
    for c in (director, both):
        r = c.get(url)
        assert r.status_code == 200
        jsonschema_rs.validate(shapes.STATUS_RESPONSE, r.json())
    for k, c in enumerate((user, both, user)):
        plan_id = str(uuid.uuid4())
        area = [volume(40 + k * 0.05, 7.0, 100, now + 60, now + 600)]
        assert put_plan(c, plan_id, upsert(area=area))["planning_result"] == "Completed"
        r = c.get("/flight_planning/v1/user_notifications", params={"after": rfc3339(now - 60)})
        assert r.status_code == 200
        jsonschema_rs.validate(shapes.USER_NOTIFICATIONS_RESPONSE, r.json())
        closer = (user, both, director)[k]  # its own user with plan, or the director
        r = closer.delete(f"/flight_planning/v1/flight_plans/{plan_id}")
        assert r.status_code == 200, r.text
        jsonschema_rs.validate(shapes.DELETE_RESPONSE, r.json())
        assert api.admin.get(f"/v1/flights/{plan_id}").json()["state"] == "Ended"
    for c in (director, both):
        r = c.post("/flight_planning/v1/clear_area_requests", json={**clear, "request_id": uuid.uuid4().hex})
        assert r.status_code == 200
        jsonschema_rs.validate(shapes.CLEAR_AREA_RESPONSE, r.json())


def test_planning_conflicts_priorities_notifications_and_states(api: Api) -> None:
    first = fp(api, token(api, sub="user-1"))
    second = fp(api, token(api, sub="user-2"))
    a, b, c = (str(uuid.uuid4()) for _ in range(3))
    got = put_plan(first, a, upsert())
    assert (got["planning_result"], got["flight_plan_status"]) == ("Completed", "Planned")
    assert got["includes_advisories"] == "NoAdvisoriesOrConditions"
    # Another user at the same priority in the same 4D volume is rejected, naming the flight.
    got = put_plan(second, b, upsert())
    assert (got["planning_result"], got["flight_plan_status"]) == ("Rejected", "NotPlanned")
    assert a in got["notes"]
    # Hypothetically at a higher priority: allowed, nothing stored.
    got = put_plan(second, b, upsert(priority=10, style="Hypothetical"))
    assert got["planning_result"] == "Completed"
    assert api.admin.get(f"/v1/flights/{b}").status_code == 404
    # For real at a higher priority: accepted, and the first user is told.
    t_before = time.time() - 1
    got = put_plan(second, b, upsert(priority=10))
    assert got["planning_result"] == "Completed" and a in got["notes"]
    assert got["includes_advisories"] == "AtLeastOneAdvisoryOrCondition"  # the overlap it was told of
    r = first.get("/flight_planning/v1/user_notifications",
                  params={"after": rfc3339(t_before), "before": rfc3339(time.time() + 1)})
    notes = r.json()["user_notifications"]
    assert len(notes) == 1 and notes[0]["conflicts"] == "Single"
    assert second.get("/flight_planning/v1/user_notifications",
                      params={"after": rfc3339(t_before)}).json()["user_notifications"] == []
    assert first.get("/flight_planning/v1/user_notifications").status_code == 400
    # InReality is recorded even where it conflicts.
    assert put_plan(first, c, upsert(style="InReality"))["planning_result"] == "Completed"
    # Activating the first plan now meets the higher-priority one: refused, still Planned.
    got = put_plan(first, a, upsert(usage="InUse"))
    assert (got["planning_result"], got["flight_plan_status"]) == ("Rejected", "Planned")
    # Usage states map onto flight states and back (elsewhere, free of conflicts).
    d = str(uuid.uuid4())
    now = time.time()
    free = [volume(44.0, 9.0, 200, now + 60, now + 900)]
    assert put_plan(first, d, upsert(area=free))["flight_plan_status"] == "Planned"
    assert put_plan(first, d, upsert(usage="InUse", area=free))["flight_plan_status"] == "OkToFly"
    assert api.admin.get(f"/v1/flights/{d}").json()["state"] == "Activated"
    # Going off-nominal is what happens, conflict or not: it is recorded.
    got = put_plan(first, a, upsert(usage="InUse", uas="OffNominal"))
    assert (got["planning_result"], got["flight_plan_status"]) == ("Completed", "OffNominal")
    assert api.admin.get(f"/v1/flights/{a}").json()["state"] == "Nonconforming"
    got = put_plan(first, d, upsert(usage="InUse", uas="OffNominal", area=free))
    assert got["flight_plan_status"] == "OffNominal"
    assert api.admin.get(f"/v1/flights/{d}").json()["state"] == "Nonconforming"
    assert put_plan(first, d, upsert(usage="Closed", area=free))["flight_plan_status"] == "Closed"
    assert api.admin.get(f"/v1/flights/{d}").json()["state"] == "Ended"
    # One user cannot touch another's plan.
    got = put_plan(first, b, upsert(usage="Closed"))
    assert got["planning_result"] == "Rejected"
    assert first.delete(f"/flight_planning/v1/flight_plans/{b}").status_code == 404
    # Unsupported altitude references are said so, not guessed.
    sfc = volume(46.5, 7.5, 100, time.time() + 60, time.time() + 600)
    sfc["volume"]["altitude_lower"]["reference"] = "SFC"
    assert put_plan(first, str(uuid.uuid4()), upsert(area=[sfc]))["planning_result"] == "NotSupported"


def test_uas_state_is_optional_since_v0_6_0(api: Api) -> None:
    c = fp(api, token(api, sub="user-4"))
    body = upsert(usage="InUse", area=[volume(44.0, 6.0, 100, time.time(), time.time() + 600)])
    del body["flight_plan"]["basic_information"]["uas_state"]
    jsonschema_rs.validate(shapes.UPSERT_REQUEST, body)
    got = put_plan(c, str(uuid.uuid4()), body)
    assert (got["planning_result"], got["flight_plan_status"]) == ("Completed", "OkToFly"), got


def test_request_ids_are_idempotent_and_clear_area_spares_operators(api: Api) -> None:
    c = fp(api, token(api, sub="user-3"))
    plan_id = str(uuid.uuid4())
    body = upsert(area=[volume(45.0, 6.0, 300, time.time() + 60, time.time() + 900)])
    first = put_plan(c, plan_id, body)
    assert put_plan(c, plan_id, body) == first
    r = c.put(f"/flight_planning/v1/flight_plans/{uuid.uuid4()}", json=body)
    assert r.status_code == 409
    assert c.put("/flight_planning/v1/flight_plans/not-a-uuid", json=body).status_code == 422
    # An operator's own flight in the same area is not cleared; the interface's are.
    api.alice.post("/v1/drones", json={"id": "own", "transponder": "OWN1"})
    assert api.admin.patch(f"/v1/operators/{api.ids['alice']}", json={"max_priority": 50}).status_code == 200
    own = api.alice.post("/v1/flights", json={"drone_id": "own", "priority": 50,
                                              "route": [{"lat": 45.0, "lon": 6.0, "alt_m": 550}]})
    assert own.status_code == 201, own.text
    clear = {"request_id": uuid.uuid4().hex, "extent": volume(45.0, 6.0, 2000, time.time(), time.time() + 3600,
                                                             lo=0, hi=10000)}
    jsonschema_rs.validate(shapes.CLEAR_AREA_REQUEST, clear)
    director = fp(api, token(api, scope=DIRECT, sub="director"))  # the sub no longer maps to the director
    r = director.post("/flight_planning/v1/clear_area_requests", json=clear).json()
    assert r["outcome"]["success"] and r["outcome"]["details"]["flight_plans"] == [plan_id]
    assert api.admin.get(f"/v1/flights/{plan_id}").json()["state"] == "Ended"
    assert api.alice.get(f"/v1/flights/{own.json()['id']}").json()["state"] == "Accepted"
    # A user token whose subject is "director" is one more virtual user, not the director: it
    # reads its own notifications only (it read everyone's when it mapped to the director's account).
    as_director = fp(api, token(api, sub="director"))
    r = as_director.get("/flight_planning/v1/user_notifications", params={"after": rfc3339(time.time() - 3600)})
    assert r.status_code == 200 and r.json()["user_notifications"] == [], r.json()


@pytest.mark.parametrize("db", ["sqlite"], indirect=True)
def test_interface_is_off_without_a_key(stack, db) -> None:
    stack.use_db(db)
    stack.env["DACM_API__FP_PUBLIC_KEY"] = ""
    stack.start("router", "router")
    stack.start("api", "api")
    stack.wait_api()
    import httpx

    r = httpx.get(f"http://127.0.0.1:{stack.api_port}/flight_planning/v1/status",
                  headers={"Authorization": "Bearer x"})
    assert r.status_code == 404
