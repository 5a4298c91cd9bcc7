"""The api's part of honest protection, over real processes (router, ingest, tracker, api):
transponders heard as manned aircraft are refused, events are filed under the drone their key
names, a drone's history and command key belong to its registration."""

from __future__ import annotations

import socket
import time

import pytest

from services.common.keys import Keys
from services.common.schemas import Alert, encode
from services.ingest.parse import format_record
from tests.conftest import Api


def _alert(drone: str, body_drone: str, ident: str) -> bytes:
    return encode(Alert(t=time.time(), id=ident, drone=body_drone, region="n47e008", level="advisory",
                        previous="clear", reason="test"))


def _wait(fn, timeout: float = 8.0):
    deadline = time.time() + timeout
    while time.time() < deadline:
        got = fn()
        if got:
            return got
        time.sleep(0.2)
    return fn()


@pytest.mark.parametrize("db", ["sqlite"], indirect=True)
def test_a_transponder_heard_as_a_manned_aircraft_is_refused(api: Api) -> None:
    api.stack.start("ingest", "ingest")
    api.stack.start("tracker", "tracker")
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        deadline = time.time() + 15.0
        refused = None
        while time.time() < deadline:
            now = time.time()
            sock.sendto(format_record(now, "4CA123", "ADB", 47.5, 8.5, 9000, 90, 250, "SWR12").encode(),
                        ("127.0.0.1", api.stack.udp_port))
            r = api.alice.post("/v1/drones", json={"id": "not-a-drone", "transponder": "4CA123"})
            if r.status_code == 409:
                refused = r
                break
            assert r.status_code == 201, r.text
            assert api.alice.delete("/v1/drones/not-a-drone").status_code == 204
            time.sleep(0.5)
    finally:
        sock.close()
    assert refused is not None, "the grid never heard the aircraft"
    detail = refused.json()["detail"]
    assert detail["field"] == "transponder" and "adsb" in detail["message"], detail
    # ... and the traffic operators are told (the audit keeps it).
    flags = [r for r in api.admin.get("/v1/audit", params={"kind": "flag"}).json()]
    assert flags and flags[0]["body"]["transponder"] == "4CA123", flags
    # A transponder nobody hears registers as before.
    assert api.alice.post("/v1/drones", json={"id": "real-drone", "transponder": "EC7777"}).status_code == 201


@pytest.mark.parametrize("db", ["sqlite"], indirect=True)
def test_events_are_filed_under_the_drone_the_key_names(api: Api) -> None:
    """A link agent's certificate may publish alerts for its own drone only (the ACL, by key):
    an alert whose body names another drone is not filed, under either."""
    assert api.alice.post("/v1/drones", json={"id": "mine", "transponder": "EC0101"}).status_code == 201
    assert api.bob.post("/v1/drones", json={"id": "theirs", "transponder": "EC0102"}).status_code == 201
    session = api.stack.session()
    keys = Keys()
    time.sleep(1.0)
    session.put(keys.alert("n47e008", "theirs"), _alert("theirs", "mine", "forged-1"))
    session.put(keys.alert("n47e008", "mine"), _alert("mine", "mine", "honest-1"))
    got = _wait(lambda: api.alice.get("/v1/alerts").json())
    assert [a["id"] for a in got] == ["honest-1"], got
    assert api.bob.get("/v1/alerts").json() == []


@pytest.mark.parametrize("db", ["sqlite"], indirect=True)
def test_a_reregistered_id_gets_a_new_key_and_none_of_the_old_history(api: Api) -> None:
    first = api.alice.post("/v1/drones", json={"id": "reused", "transponder": "EC0201"})
    assert first.status_code == 201
    session = api.stack.session()
    time.sleep(1.0)
    session.put(Keys().alert("n47e008", "reused"), _alert("reused", "reused", "old-1"))
    assert _wait(lambda: api.alice.get("/v1/alerts").json())
    assert api.alice.delete("/v1/drones/reused").status_code == 204
    time.sleep(0.05)
    second = api.bob.post("/v1/drones", json={"id": "reused", "transponder": "EC0202"})
    assert second.status_code == 201
    assert second.json()["command_key"] != first.json()["command_key"]
    assert api.bob.get("/v1/alerts").json() == [], "the old registration's alerts"
    assert api.bob.get("/v1/commands").json() == []
