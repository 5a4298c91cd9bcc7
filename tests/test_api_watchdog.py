"""The api's watchdog when the api itself is cut off from the fabric: it cannot see whether
deconflict judges a flying drone, and says so to the operators it serves (its own audit and
stream), instead of leaving them a ``protected`` nobody vouches for. Real router and api
processes; the test's own session plays a deconflict that keeps judging the drone."""

from __future__ import annotations

import json
import signal
import threading
import time

import httpx
import pytest

from services.common.keys import Keys
from services.common.schemas import Protection, encode
from tests.stack import Stack

DRONE = "cut-drone"


def alerts(http: httpx.Client) -> list[dict]:
    r = http.get("/v1/alerts", params={"drone": DRONE})
    assert r.status_code == 200, r.text
    return sorted(r.json(), key=lambda a: a["t"])


def wait_for(http: httpx.Client, level: str, words: str, timeout_s: float) -> dict:
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        found = [a for a in alerts(http) if a["level"] == level and words in a["reason"]]
        if found:
            return found[-1]
        time.sleep(0.2)
    raise AssertionError(f"no {level} alert with {words!r}: {alerts(http)}")


@pytest.mark.timeout(120)
def test_an_api_cut_off_from_the_fabric_says_it_cannot_vouch_for_protection(stack: Stack) -> None:
    stack.start("router", "router")
    stack.start("api", "api")
    stack.wait_api()
    key = json.loads(stack.run("admin", "create-operator", "cut-operator"))["api_key"]
    http = httpx.Client(base_url=f"http://127.0.0.1:{stack.api_port}",
                        headers={"Authorization": f"Bearer {key}"}, timeout=10)
    r = http.post("/v1/drones", json={"id": DRONE, "transponder": "EC0777", "mission": "air", "control": "FA",
                                       "max_speed_ms": 15, "climb_ms": 3, "descent_ms": 2, "diversion_deg": 60})
    assert r.status_code == 201, r.text
    r = http.post("/v1/flights", json={"drone_id": DRONE, "speed_ms": 10, "state": "Activated",
                                        "route": [{"lat": 47.4, "lon": 8.5, "alt_m": 600},
                                                  {"lat": 47.4, "lon": 8.52, "alt_m": 600}]})
    assert r.status_code == 201, r.text

    session = stack.session()
    keys = Keys()
    stop = threading.Event()
    verdict = {"protected": True}

    def judge() -> None:  # a deconflict that judges the drone, twice a second
        while not stop.wait(0.5):
            ok = verdict["protected"]
            session.put(keys.protection("test"), encode(Protection(
                t=time.time(), instance="test", protected=[DRONE] if ok else [],
                unprotected=[] if ok else [DRONE], causes={} if ok else {DRONE: "ingest silent for 1.6 s"})))

    judging = threading.Thread(target=judge, daemon=True)
    judging.start()
    try:
        time.sleep(8.0)  # past the watchdog's start-up grace, judged all along
        assert not [a for a in alerts(http) if a["level"] == "unprotected"], alerts(http)
        router = stack.procs["router"]
        router.send_signal(signal.SIGSTOP)  # the api (and everyone) hears nothing now
        cut = time.time()
        try:
            said = wait_for(http, "unprotected", "the api has heard nothing on the fabric", 10.0)
            print(f"\napi cut off: said {said['t'] - cut:.2f} s after the cut: {said['reason']}")
            assert said["t"] - cut < 2.0, said
            assert "deconflict" in said["reason"]
            verdict["protected"] = False  # back, deconflict will judge it unprotected at first
        finally:
            router.send_signal(signal.SIGCONT)
        # Judged again but unprotected: the watchdog does not call it protected.
        time.sleep(4.0)
        assert not [a for a in alerts(http) if "deconflict judges it again" in a["reason"]], alerts(http)
        verdict["protected"] = True
        back = wait_for(http, "protected", "deconflict judges it again", 20.0)
        assert back["t"] > said["t"]
        # Only once: no second alert while the cut lasted.
        cuts = [a for a in alerts(http) if "heard nothing on the fabric" in a["reason"]]
        assert len(cuts) == 1, cuts
    finally:
        stop.set()
        judging.join(timeout=2)
