"""Kill the api with SIGKILL in the middle of a write load: every write it
acknowledged is in the store afterwards, for both stores."""

from __future__ import annotations

import signal
import threading
import time

import httpx

from api.store import Store
from tests.conftest import Api


def test_acknowledged_writes_survive_sigkill_under_load(api: Api) -> None:
    acked_drones: list[str] = []
    acked_flights: list[str] = []
    lock = threading.Lock()
    stop = threading.Event()
    key = api.alice.headers["Authorization"]

    def writer(w: int) -> None:
        with httpx.Client(base_url=str(api.alice.base_url), headers={"Authorization": key}, timeout=5) as c:
            n = 0
            while not stop.is_set() and n < 2000:
                n += 1
                drone = f"w{w}-{n}"
                try:
                    r = c.post("/v1/drones", json={"id": drone, "transponder": f"W{w}N{n}"})
                    if r.status_code != 201:
                        continue
                    with lock:
                        acked_drones.append(drone)
                    # Each flight in its own place: all are accepted.
                    lat = 40.0 + w * 0.5 + n * 0.002
                    r = c.post("/v1/flights", json={"drone_id": drone,
                                                    "route": [{"lat": lat, "lon": 5.0, "alt_m": 300}]})
                    if r.status_code == 201:
                        with lock:
                            acked_flights.append(r.json()["id"])
                except httpx.HTTPError:
                    return  # the api is gone

    threads = [threading.Thread(target=writer, args=(w,)) for w in range(6)]
    for t in threads:
        t.start()
    time.sleep(2.5)
    api.stack.stop("api", signal.SIGKILL)
    stop.set()
    for t in threads:
        t.join(timeout=10)
    assert len(acked_drones) > 30 and len(acked_flights) > 15, (len(acked_drones), len(acked_flights))
    # Straight from the store, before anything restarts.
    store = Store(api.stack.db_url)
    have_drones = {d["id"] for d in store.list_drones()}
    have_flights = {f["id"] for f in store.list_flights(limit=100_000)}
    assert set(acked_drones) <= have_drones
    assert set(acked_flights) <= have_flights
    # And the api comes back over the same store and serves them.
    api.stack.start("api", "api")
    api.stack.wait_api()
    listed = {f["id"] for f in api.alice.get("/v1/flights", params={"limit": 10_000}).json()}
    assert set(acked_flights) <= listed
