"""Optional: the link agent's whole command set, a whole flight and the head-on encounter
against a real ArduCopter (ArduPilot SITL), when ``DACM_ARDUPILOT_SITL`` names its binary
(``tests/build_ardupilot_sitl.sh`` builds one from an ArduPilot tree outside this repository).
Skipped otherwise: CI has no SITL (its source is not fetchable there), and these tests say so
as skips, never as passes.

SITL listens for MAVLink on TCP 5760 + 10 * instance; it is started in a temporary folder with
the copter's default parameters (``Tools/autotest/default_params/copter.parm`` of its tree, or
``DACM_ARDUPILOT_DEFAULTS``), at a home 30 m below the route.
"""

from __future__ import annotations

import json
import math
import os
import socket
import subprocess
import time
from pathlib import Path

import httpx
import pytest

from services.common.geodesy import haversine_m
from services.common.keys import Keys
from services.common.mavlink import connect, mavlink
from services.common.routes import route_arg
from services.common.schemas import Alert, CommandAck, LinkState, Telemetry, decode
from services.sim.scenario import head_on
from tests.link_rig import Rig
from tests.stack import Stack
from tests.test_autopilot_flight import ROUTE, fly_whole_flight

SITL = os.environ.get("DACM_ARDUPILOT_SITL", "")
pytestmark = pytest.mark.skipif(not SITL or not os.access(SITL, os.X_OK),
                                reason="DACM_ARDUPILOT_SITL does not name an ArduCopter SITL binary")
FORCE_REBOOT = 20190226
"""MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN param6 that lets ArduPilot reboot while armed (its
handle_preflight_reboot refuses an armed reboot otherwise)."""


def _free_instance() -> int:
    for instance in range(1, 40):
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", 5760 + 10 * instance)) != 0:
                return instance
    raise RuntimeError("no free SITL instance port")


class Sitl:
    """One ArduCopter SITL process at ``home`` (lat, lon, alt AMSL)."""

    def __init__(self, workdir: Path, home: tuple[float, float, float]) -> None:
        binary = Path(SITL).resolve()
        defaults = os.environ.get("DACM_ARDUPILOT_DEFAULTS") or str(
            binary.parents[3] / "Tools" / "autotest" / "default_params" / "copter.parm")
        self.instance = _free_instance()
        self.port = 5760 + 10 * self.instance
        self.log = open(workdir / "sitl.log", "w")  # noqa: SIM115
        self.proc = subprocess.Popen(
            [str(binary), "--model", "+", "--speedup", "1", "--defaults", defaults, "-w",
             f"-I{self.instance}", "--home", f"{home[0]},{home[1]},{home[2]},0"],
            cwd=workdir, stdout=self.log, stderr=subprocess.STDOUT)

    @property
    def uri(self) -> str:
        return f"tcp:127.0.0.1:{self.port}"

    def reboot(self) -> None:
        """A reboot in flight, through a second MAVLink link (forced: it is armed)."""
        gcs = connect(f"tcp:127.0.0.1:{self.port + 2}", 254, 191)  # SITL serial 1 (serial 0 is the agent's)
        try:
            gcs.wait_heartbeat(timeout=10)
            gcs.mav.command_long_send(1, 1, mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 0,
                                      1, 0, 0, 0, 0, FORCE_REBOOT, 0)
        finally:
            gcs.close()

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
        self.log.close()


@pytest.fixture
def sitl(tmp_path: Path):
    lat, lon, alt = (float(x) for x in ROUTE.split(";")[0].split(","))
    sim = Sitl(tmp_path, (lat, lon, alt - 30.0))
    yield sim
    sim.close()


@pytest.mark.timeout(600)
def test_whole_flight_on_arducopter_sitl(stack: Stack, sitl: Sitl) -> None:
    """Takeoff, route, avoidance speed within 10%, a 30 s hold under 2 m, a reboot in flight
    (the mission uploaded again, no 0,0 published), back to the route, land; as against the
    simulated vehicle (tests/test_autopilot_flight.py)."""
    rig = Rig(stack, link=["--upload-route", ROUTE], start_vehicle=False, transport="tcp", uri=sitl.uri)
    try:
        got = fly_whole_flight(rig, sitl.reboot, keeps_flying=False)
    finally:
        rig.close()
    assert got["start"].alt_m - got["lowest"] < 2.0
    assert all(abs(t.lat) > 1 and abs(t.lon) > 1 for t in got["seen"])
    assert got["state"].reboots == 1


@pytest.mark.timeout(600)
def test_head_on_encounter_on_arducopter_sitl(stack: Stack, tmp_path: Path) -> None:
    """The whole stack with SITL as the drone: registered, taken off through the agent, flown
    along its route, a head-on intruder sent at it once it flies, avoided by more than 50 m."""
    keys = Keys()
    for name in ("router", "ingest", "tracker", "deconflict", "api"):
        stack.start(name, name)
    stack.wait_api()
    api_key = json.loads(stack.run("admin", "create-operator", "sitl-operator"))["api_key"]
    http = httpx.Client(base_url=f"http://127.0.0.1:{stack.api_port}",
                        headers={"Authorization": f"Bearer {api_key}"}, timeout=10)
    sc = head_on(time.time(), alt_m=620.0, encounter_s=40.0)
    drone = "sitl-drone"
    made = http.post("/v1/drones", json={"id": drone, "transponder": "EC5171", "mission": "air", "control": "FA",
                                          "max_speed_ms": 15, "climb_ms": 3, "descent_ms": 2, "diversion_deg": 60})
    assert made.status_code == 201, made.text
    key = bytes.fromhex(made.json()["command_key"])  # its registration's key
    assert http.post("/v1/flights", json={"drone_id": drone, "speed_ms": sc.cruise_ms, "state": "Activated",
                                           "route": [{"lat": a, "lon": b, "alt_m": c} for a, b, c in sc.route]}
                     ).status_code == 201
    lat, lon, alt = sc.route[0]
    sim = Sitl(tmp_path, (lat, lon, alt - 30.0))
    try:
        stack.start("link", "link", "--drone", drone, "--mavlink", sim.uri, "--upload-route", route_arg(sc.route))
        session = stack.session()
        link, s1 = stack.subscribe(session, keys.link(drone))
        tel, s2 = stack.subscribe(session, keys.telemetry(drone))
        acks, s3 = stack.subscribe(session, keys.cmd_ack(drone))
        alerts, s4 = stack.subscribe(session, keys.alert("*", drone))
        from tests.stack import next_of

        next_of(link, LinkState, 120, where=lambda s: s.connected and s.mission == "ok")
        # Deconflict sends no takeoff: the operator does (here the test, signed with the drone's key).
        rig_cmd = Rig.signed(stack, drone, "takeoff", key, alt_m=alt, waypoint=0)
        session.put(keys.cmd(drone), rig_cmd)
        next_of(acks, CommandAck, 120, where=lambda a: a.result == "accepted")
        t0 = time.time()
        sc = head_on(t0, lat=lat, lon=lon, alt_m=alt, encounter_s=40.0)
        stack.start("feed", "sim", "feed", "--ingest", f"127.0.0.1:{stack.udp_port}",
                    "--intruder", sc.intruder.spec(), "--rate", "2")
        flown: list[Telemetry] = []
        end = sc.t_cpa + 20.0
        while time.time() < end:
            try:
                _k, payload, _ = tel.get(timeout=1.0)
            except Exception:  # noqa: BLE001 - a quiet second
                continue
            flown.append(decode(payload, Telemetry))
        levels = []
        while not alerts.empty():
            levels.append(decode(alerts.get_nowait()[1], Alert).level)
        for sub in (s1, s2, s3, s4):
            sub.undeclare()
    finally:
        sim.close()

    def separation(t: Telemetry) -> float:
        ilat, ilon, ialt = sc.intruder.position(t.t)
        return math.hypot(float(haversine_m(t.lat, t.lon, ilat, ilon)), t.alt_m - ialt)

    assert "manoeuvring" in levels, levels
    assert min(separation(t) for t in flown if t.t > t0) > 50.0
