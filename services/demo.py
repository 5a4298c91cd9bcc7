"""What ``dacm up --demo`` adds: two simulated drones with link agents, a head-on
intruder for the first drone, and replayed real traffic."""

from __future__ import annotations

import json
import logging
import time

from api.store import Store
from services.common.config import Settings
from services.common.logs import log
from services.common.routes import route_arg
from services.sim.scenario import head_on
from services.supervisor import Supervisor, dacm, rest

logger = logging.getLogger("dacm.demo")

ENCOUNTER_S = 45.0


def demo_seal(env: dict[str, str]) -> list[str]:
    """``--seal ID:KEY`` for the simulated stations, from the first keyed station configured."""
    for station in json.loads(env.get("DACM_INGEST__STATIONS", "[]")):
        if station.get("key"):
            return ["--seal", f"{station['id']}:{station['key']}"]
    return []


def start_demo(sup: Supervisor, settings: Settings, env: dict[str, str], api_url: str,
               common: list[str], mavlink_base: int = 14561) -> None:
    store = Store(settings.api.database())
    _op, key = store.create_operator(f"demo-{int(time.time())}")
    _tower, tower_key = store.create_operator(f"demo-tower-{int(time.time())}", role="traffic")
    t0 = time.time() + 8.0  # let the links connect before the drones take off
    ingest = f"{settings.ingest.udp_host}:{settings.ingest.udp_port}"
    drones = []
    scenario = head_on(t0, encounter_s=ENCOUNTER_S)
    drones.append(("demo-1", "DEMO01", scenario.route, scenario.cruise_ms, mavlink_base))
    far = head_on(t0, lat=47.42, lon=8.52, encounter_s=ENCOUNTER_S, intruder_id="UNUSED")
    drones.append(("demo-2", "DEMO02", far.route, far.cruise_ms, mavlink_base + 1))
    suffix = int(time.time()) % 100000
    seal = demo_seal(env)
    for name, transponder, route, cruise, port in drones:
        drone_id = f"{name}-{suffix}"
        transponder = f"{transponder}{suffix:05d}"
        rest("POST", f"{api_url}/v1/drones", key, {
            "id": drone_id, "transponder": transponder, "mission": "air", "control": "FA",
            "max_speed_ms": 15.0, "climb_ms": 3.0, "descent_ms": 2.0, "diversion_deg": 60.0})
        rest("POST", f"{api_url}/v1/flights", key, {
            "drone_id": drone_id, "speed_ms": cruise, "state": "Activated",
            "route": [{"lat": a, "lon": b, "alt_m": c} for a, b, c in route]})
        lat, lon, alt = route[0]
        sup.add(f"vehicle:{name}", dacm(
            "sim", "vehicle", *common, "--mavlink", f"udpin:127.0.0.1:{port}",
            "--lat", str(lat), "--lon", str(lon), "--alt", str(alt), "--route", route_arg(route),
            "--speed", str(cruise), "--feed", ingest, "--transponder", transponder,
            "--start-at", str(t0), "--loop", *seal), env)
        sup.add(f"link:{name}", dacm("link", *common, "--drone", drone_id,
                                     "--mavlink", f"udpout:127.0.0.1:{port}"), env)
    sup.add("feed", dacm("sim", "feed", *common, "--ingest", ingest,
                         "--intruder", scenario.intruder.spec(), "--replay",
                         "--window", f"{t0},{t0 + ENCOUNTER_S + 60}", *seal), env)
    log(logger, logging.INFO, "demo started", drones=len(drones), takeoff_in_s=8,
        head_on_encounter_in_s=round(t0 + ENCOUNTER_S - time.time()),
        watch="alerts and commands appear in the deconflict and link lines")
    log(logger, logging.INFO, "dashboard", url=f"{api_url}/", traffic_operator_key=tower_key,
        note="a traffic operator made for this demo; sign in with its key")
