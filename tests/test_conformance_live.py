"""Conformance monitoring over real processes (router, api, tracker, deconflict; the test's
session is the drone's link agent, publishing its telemetry): a drone that leaves its flight's
volume makes the flight Nonconforming within 2 s, coming back makes it Activated, silence makes
it Contingent; its operator, the traffic operator and the operator of a flight it threatens are
told. A registered drone flying with no flight is flagged to the traffic operator."""

from __future__ import annotations

import signal
import threading
import time

import httpx
import pytest

from services.common.geodesy import destination
from services.common.keys import Keys
from services.common.schemas import Telemetry, encode
from tests.conftest import Api
from tests.test_api_flight_planning import volume

CENTER = (47.40, 8.50)
DRONE_SPEC = {"mission": "air", "control": "FA", "max_speed_ms": 15, "climb_ms": 3, "descent_ms": 2,
              "diversion_deg": 60}


class Flyer:
    """A drone's telemetry at 5 Hz (a thread of the test): it flies east or west at ``speed``
    towards ``target_m`` east of the centre (a real drone does not jump: the tracker gates jumps);
    ``crossed[m]`` is when it first passed ``m`` going east."""

    def __init__(self, session, drone: str, speed: float = 15.0) -> None:
        self.session, self.drone, self.east_m, self.alt_m, self.ve = session, drone, 0.0, 600.0, 0.0
        self.target_m, self.speed = 0.0, speed
        self.crossed: dict[float, float] = {}
        self.marks = (170.0,)
        self.stop, self.speaking = threading.Event(), threading.Event()
        self.speaking.set()
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def run(self) -> None:
        keys = Keys()
        while not self.stop.wait(0.2):
            if not self.speaking.is_set():
                continue
            step = max(-self.speed * 0.2, min(self.speed * 0.2, self.target_m - self.east_m))
            if step:
                self.east_m += step
                self.ve = step / 0.2
            for mark in self.marks:
                if self.east_m >= mark and mark not in self.crossed:
                    self.crossed[mark] = time.time()
            lat, lon = destination(*CENTER, 90.0, self.east_m)
            tel = Telemetry(t=time.time(), drone=self.drone, lat=float(lat), lon=float(lon), alt_m=self.alt_m,
                            ve=self.ve, vn=0.0, vu=0.0, armed=True, mode="AUTO")
            self.session.put(keys.telemetry(self.drone), encode(tel))

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)


def state_of(http: httpx.Client, flight: str) -> str:
    r = http.get(f"/v1/flights/{flight}")
    assert r.status_code == 200, r.text
    return r.json()["state"]


def until_state(http: httpx.Client, flight: str, state: str, timeout_s: float) -> float:
    """Seconds until the flight is in ``state``."""
    start = time.time()
    while time.time() - start < timeout_s:
        if state_of(http, flight) == state:
            return time.time() - start
        time.sleep(0.05)
    raise AssertionError(f"flight {flight} not {state} after {timeout_s} s: {state_of(http, flight)}")


def make_flight(http: httpx.Client, drone: str, transponder: str, lat: float, lon: float, radius: float) -> str:
    r = http.post("/v1/drones", json={"id": drone, "transponder": transponder, **DRONE_SPEC})
    assert r.status_code == 201, r.text
    now = time.time()
    r = http.post("/v1/flights", json={"drone_id": drone, "speed_ms": 5, "state": "Activated",
                                       "route": [{"lat": lat, "lon": lon, "alt_m": 600}],
                                       "volumes": [volume(lat, lon, radius, now - 5, now + 900, 560, 640)]})
    assert r.status_code == 201, r.text
    return r.json()["id"]


@pytest.mark.parametrize("db", ["sqlite"], indirect=True)  # the store's part is one call, tested on both
@pytest.mark.timeout(150)
def test_leaving_returning_and_going_silent_drive_the_flights_state(api: Api) -> None:
    stack = api.stack
    stack.start("tracker", "tracker", "--regions", "n47e008")
    stack.start("deconflict", "deconflict", env={"DACM_CONFORMANCE__CONTINGENT_AFTER_S": "4",
                                                 "DACM_CONFORMANCE__UNKNOWN_AFTER_S": "1"})
    flight = make_flight(api.alice, "conf-drone", "EC0A01", *CENTER, 150.0)
    # Bob's flight 600 m east: out of reach while alice's drone conforms, within reach once it
    # has left its volume.
    blat, blon = destination(*CENTER, 90.0, 600.0)
    bob_flight = make_flight(api.bob, "bob-drone", "EC0B01", float(blat), float(blon), 100.0)
    session = stack.session()
    flyer = Flyer(session, "conf-drone", speed=25.0)
    try:
        time.sleep(4.0)  # heard, judged inside for several periods
        assert state_of(api.alice, flight) == "Activated"

        # Out to 450 m east at 25 m/s: 300 m outside the 150 m circle, 150 m from bob's. The
        # tolerance is 10 m + 2 sigma (about 3 m here): it has left once 170 m east.
        flyer.target_m = 450.0
        until_state(api.alice, flight, "Nonconforming", 30.0)
        took = time.time() - flyer.crossed[170.0]
        print(f"conformance: Nonconforming {took:.2f} s after leaving")
        assert took <= 2.0, f"Nonconforming {took:.2f} s after leaving"
        while flyer.east_m < 450.0:
            time.sleep(0.2)

        alerts = api.alice.get("/v1/alerts", params={"drone": "conf-drone"}).json()
        said = [a for a in alerts if a["level"] == "nonconforming"]
        assert said and "left its volumes" in said[-1]["reason"] and bob_flight in said[-1]["reason"]
        tower = api.traffic.get("/v1/alerts", params={"drone": "conf-drone"}).json()
        assert any(a["level"] == "nonconforming" for a in tower)
        assert api.bob.get("/v1/alerts", params={"drone": "conf-drone"}).json() == []
        warned = api.bob.get("/v1/alerts", params={"drone": "bob-drone"}).json()
        assert any(a["level"] == "threatened" and a["other"] == "conf-drone" and flight in a["reason"]
                   for a in warned), warned
        changes = api.admin.get("/v1/audit", params={"kind": "change"}).json()
        assert any(c["body"].get("id") == flight and c["body"].get("state") == "Nonconforming"
                   for c in changes)

        flyer.target_m = 0.0
        until_state(api.alice, flight, "Activated", 40.0)
        assert flyer.east_m <= 165.0, f"Activated again at {flyer.east_m:.0f} m east, outside"

        # A frozen tracker silences the drone's twin: the service is blind, the drone is not
        # silent, and the flight is not made Contingent (it could only end after that).
        tracker = stack.procs["tracker"]
        tracker.send_signal(signal.SIGSTOP)
        try:
            time.sleep(6.0)  # longer than contingent_after_s
            assert state_of(api.alice, flight) == "Activated"
        finally:
            tracker.send_signal(signal.SIGCONT)
        time.sleep(2.0)
        assert state_of(api.alice, flight) == "Activated"

        flyer.speaking.clear()
        took = until_state(api.alice, flight, "Contingent", 15.0)
        print(f"conformance: Contingent {took:.2f} s after the telemetry stopped (contingent_after_s 4)")
        assert 3.0 <= took <= 8.0, f"Contingent {took:.2f} s after the telemetry stopped"
    finally:
        flyer.close()


@pytest.mark.parametrize("db", ["sqlite"], indirect=True)
@pytest.mark.timeout(120)
def test_a_registered_drone_flying_with_no_flight_is_flagged_to_the_traffic_operator(api: Api) -> None:
    stack = api.stack
    stack.start("tracker", "tracker", "--regions", "n47e008")
    stack.start("deconflict", "deconflict", env={"DACM_CONFORMANCE__UNKNOWN_AFTER_S": "1"})
    r = api.alice.post("/v1/drones", json={"id": "rogue-drone", "transponder": "EC0C01", **DRONE_SPEC})
    assert r.status_code == 201, r.text
    session = stack.session()
    flyer = Flyer(session, "rogue-drone")
    flyer.target_m = 2_000.0  # it flies east: not standing on the ground
    try:
        deadline = time.time() + 20
        flags = []
        while time.time() < deadline and not flags:
            time.sleep(0.5)
            flags = [f for f in api.admin.get("/v1/audit", params={"kind": "flag"}).json()
                     if f["body"].get("what") == "unknown_drone"]
        assert flags, "no unknown-drone flag"
        body = flags[0]["body"]
        assert body["drone"] == "rogue-drone" and body["region"] == "n47e008"
        assert "no Activated flight" in body["reason"]
    finally:
        flyer.close()
