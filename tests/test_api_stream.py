"""The live event stream and the traffic snapshot, over real processes."""

from __future__ import annotations

import json
import socket
import threading
import time

import httpx
import pytest

from services.common.keys import Keys
from services.common.schemas import Alert, Command, encode
from tests.conftest import Api


def _listen(client, out: list, stop: threading.Event, kinds: tuple[str, ...] = ()) -> threading.Thread:
    """Collect (event, data) pairs from a client's stream until ``stop``."""

    def run() -> None:
        params = [("kind", k) for k in kinds]
        try:
            with client.stream("GET", "/v1/events", params=params, timeout=None) as r:
                out.append(("status", {"code": r.status_code}))
                event = None
                for line in r.iter_lines():
                    if stop.is_set():
                        return
                    if line.startswith("event: "):
                        event = line[7:]
                    elif line.startswith("data: ") and event:
                        out.append((event, json.loads(line[6:])))
        except httpx.HTTPError:
            if not stop.is_set():
                raise

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def test_stream_is_scoped_to_the_caller(api: Api) -> None:
    assert api.alice.post("/v1/drones", json={"id": "d-a", "transponder": "ECA"}).status_code == 201
    assert api.bob.post("/v1/drones", json={"id": "d-b", "transponder": "ECB"}).status_code == 201
    got: dict[str, list] = {"alice": [], "bob": [], "tower": [], "alerts_only": [], "elsewhere": []}
    elsewhere = json.loads(api.stack.run("admin", "create-operator", "tower-s", "--role", "traffic",
                                         "--regions", "n46e007"))["api_key"]
    stop = threading.Event()
    _listen(api.client(elsewhere), got["elsewhere"], stop)
    _listen(api.alice, got["alice"], stop)
    _listen(api.bob, got["bob"], stop)
    _listen(api.traffic, got["tower"], stop)
    _listen(api.traffic, got["alerts_only"], stop, kinds=("alert",))
    time.sleep(1.0)
    session = api.stack.session()
    keys = Keys()
    now = time.time()
    for drone in ("d-a", "d-b"):
        session.put(keys.alert("n47e008", drone), encode(Alert(
            t=now, id=f"al-{drone}", drone=drone, region="n47e008", level="probable", previous="clear")))
    session.put(keys.cmd("d-a"), encode(Command(id="c1", drone="d-a", seq=1, t=now, expires=now + 5,
                                                type="hold", reason="test")))
    r = api.alice.post("/v1/flights", json={"drone_id": "d-a", "route": [{"lat": 47.4, "lon": 8.5, "alt_m": 600}]})
    assert r.status_code == 201
    deadline = time.time() + 10
    while time.time() < deadline and (len(got["tower"]) < 5 or len(got["alice"]) < 4):
        time.sleep(0.1)
    time.sleep(0.5)
    stop.set()

    def summary(name: str) -> set:
        assert got[name][0] == ("status", {"code": 200})
        return {(kind, body.get("drone") or body.get("id")) for kind, body in got[name][1:]}

    assert summary("alice") == {("alert", "d-a"), ("cmd", "d-a"), ("flight", "d-a")}
    assert summary("bob") == {("alert", "d-b")}
    assert summary("tower") == {("alert", "d-a"), ("alert", "d-b"), ("cmd", "d-a"), ("flight", "d-a")}
    assert summary("alerts_only") == {("alert", "d-a"), ("alert", "d-b")}
    # A traffic operator of another region hears none of these (all in n47e008).
    assert summary("elsewhere") == set()
    assert api.traffic.get("/v1/events", params={"kind": "weather"}).status_code == 422


def test_traffic_snapshot_by_bounding_box(api: Api) -> None:
    from services.ingest.parse import format_record

    api.stack.start("ingest", "ingest")
    api.stack.start("tracker", "tracker", "--regions", "n47e008,n46e007")
    south = json.loads(api.stack.run("admin", "create-operator", "tower-south", "--role", "traffic",
                                     "--regions", "n46e007"))["api_key"]
    frames: dict[str, list] = {"tower": [], "south": [], "alice": []}
    stop = threading.Event()
    _listen(api.traffic, frames["tower"], stop, kinds=("traffic",))
    _listen(api.client(south), frames["south"], stop, kinds=("traffic",))
    _listen(api.alice, frames["alice"], stop, kinds=("traffic",))
    time.sleep(1.5)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0 = time.time()
    for k in range(4):
        now = t0 + k * 0.5
        sock.sendto("\n".join([
            format_record(now, "4B1A2F", "ADB", 47.5 + k * 0.0005, 8.5, 3000, 0, 120, "SWR1"),
            format_record(now, "4B1A30", "ADB", 46.5, 7.5, 5000, 180, 200, "SWR2"),
        ]).encode(), ("127.0.0.1", api.stack.udp_port))
        time.sleep(max(0.0, now + 0.5 - time.time()))
    sock.close()
    deadline = time.time() + 10
    body = {}
    while time.time() < deadline:
        body = api.bob.get("/v1/traffic", params={"lat_lo": 47.4, "lon_lo": 8.4, "lat_hi": 47.6,
                                                   "lon_hi": 8.6}).json()
        if body.get("tracks"):
            break
        time.sleep(0.3)
    assert [t["id"] for t in body["tracks"]] == ["4B1A2F"] and body["regions"] == ["n47e008"]
    # The stream's traffic frames (the dashboard's live picture): every region for the
    # traffic operator, its own region only for a regional one, nothing for a drone operator.
    deadline = time.time() + 10
    while time.time() < deadline and len({f["region"] for e, f in frames["tower"] if e == "traffic"}) < 2:
        time.sleep(0.3)
    stop.set()
    tower = [f for e, f in frames["tower"] if e == "traffic"]
    assert {f["region"] for f in tower} == {"n47e008", "n46e007"}
    row = dict(zip(tower[-1]["fields"], next(f for f in reversed(tower) if f["region"] == "n47e008")["tracks"][0],
                   strict=True))
    assert row["id"] == "4B1A2F" and row["kind"] == "manned" and row["ictd_m"] == pytest.approx(120 * 0.514444 * 2.5, rel=0.1)
    assert {f["region"] for e, f in frames["south"] if e == "traffic"} == {"n46e007"}
    assert [e for e, _f in frames["alice"] if e == "traffic"] == []
    both = api.traffic.get("/v1/traffic", params={"lat_lo": 46, "lon_lo": 7, "lat_hi": 48, "lon_hi": 9}).json()
    assert sorted(t["id"] for t in both["tracks"]) == ["4B1A2F", "4B1A30"]
    r = api.traffic.get("/v1/traffic", params={"lat_lo": 40, "lon_lo": 0, "lat_hi": 50, "lon_hi": 9})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "lat_hi"]
    r = api.traffic.get("/v1/traffic", params={"lat_lo": 47, "lon_lo": 8, "lat_hi": 46, "lon_hi": 9})
    assert r.status_code == 422


def test_deconflicts_protection_status_reaches_traffic_operators_only(api: Api) -> None:
    """kind=protection: each second, the drones the live deconflict instances judge, with the cause
    of each unprotected one, to traffic operators (regional ones for their regions) and admins;
    never to a drone operator (it names every operator's drones)."""
    from services.common.schemas import Protection

    south = json.loads(api.stack.run("admin", "create-operator", "tower-south-p", "--role", "traffic",
                                     "--regions", "n46e007"))["api_key"]
    got: dict[str, list] = {"tower": [], "south": [], "alice": []}
    stop = threading.Event()
    _listen(api.traffic, got["tower"], stop, kinds=("protection",))
    _listen(api.client(south), got["south"], stop, kinds=("protection",))
    _listen(api.alice, got["alice"], stop, kinds=("protection",))
    session = api.stack.session()
    keys = Keys()
    deadline = time.time() + 10
    while time.time() < deadline and not [b for e, b in got["tower"] if e == "protection"]:
        session.put(keys.protection("test"), encode(Protection(
            t=time.time(), instance="test", protected=["p-drone-1"], unprotected=["p-drone-2"],
            causes={"p-drone-2": "ingest silent for 1.6 s"})))
        time.sleep(0.5)
    time.sleep(1.5)
    stop.set()
    [first, *_] = [b for e, b in got["tower"] if e == "protection"]
    assert first["protected"] == ["p-drone-1"] and first["unprotected"] == {"p-drone-2": "ingest silent for 1.6 s"}
    assert first["region"] == "unknown"  # no twin or alert has placed them: only the region-wide see them
    assert [e for e, _b in got["south"] if e == "protection"] == []
    assert [e for e, _b in got["alice"] if e == "protection"] == []
    assert got["alice"][0] == ("status", {"code": 200})
