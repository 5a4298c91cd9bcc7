"""End to end over real processes: REST registration, UDP station records, zenoh,
MAVLink over UDP. A head-on intruder is avoided only when deconflict runs."""

from __future__ import annotations

import json
import math
import queue
import socket
import time

import httpx
import pytest

from services.common.geodesy import haversine_m, initial_bearing_deg
from services.common.keys import Keys
from services.common.routes import route_arg
from services.common.schemas import (
    Alert,
    Claim,
    Command,
    CommandAck,
    GuidanceBands,
    LinkState,
    SyncOffset,
    Telemetry,
    decode,
)
from services.deconflict.bands import in_band
from services.sim.scenario import head_on
from tests.stack import Stack, free_port

EMERGENCY_M = 15.0  # the default deconflict.emergency_distance_m
SEPARATION_M = 50.0  # the default deconflict.separation_h_m: kept, not only the emergency floor
ENCOUNTER_S = 28.0
TAKEOFF_DELAY_S = 8.0


def drain(q: queue.Queue) -> list[tuple[str, bytes]]:
    out = []
    while True:
        try:
            key, payload, _ = q.get_nowait()
        except queue.Empty:
            return out
        out.append((key, payload))


def gather(subs: dict, kinds: dict, events: dict[str, list], until: float, period: float, tick=None,
           finished=None) -> None:
    """Until ``until``, or until ``finished()`` says all a test waits for has been seen: every
    ``period`` the messages of each subscription (``subs[name]``: a queue and its subscriber)
    decoded as ``kinds[name]`` onto ``events[name]``, then ``tick()``; the subscribers
    undeclared at the end."""
    while time.time() < until:
        time.sleep(period)
        for name, kind in kinds.items():
            events[name] += [decode(p, kind) for _k, p in drain(subs[name][0])]
        if tick is not None:
            tick()
        if finished is not None and finished():
            break
    for _q, sub in subs.values():
        sub.undeclare()


def fly_encounter(stack: Stack, with_deconflict: bool, deconflicts: int = 1,
                  deconflict_env: dict[str, str] | None = None, fault=None, ingests: int = 1) -> dict:
    """The head-on encounter over the whole stack. ``deconflicts``: instances of one active/standby
    group (``deconflict``, or ``deconflict-1``...); ``fault(run)`` is called twice a second with
    what has been seen so far (``run``: the events, ``stack``, ``gone``: processes a fault took
    out of play on purpose). ``ingests``: ingest instances (``ingest``, or ``ingest-1``...), every
    station dual-homed to all of them."""
    keys = Keys()
    stack.start("router", "router")
    feeds = [stack.udp_port] + [free_port(socket.SOCK_DGRAM) for _ in range(ingests - 1)]
    for i, port in enumerate(feeds):
        stack.start("ingest" if ingests == 1 else f"ingest-{i + 1}", "ingest",
                    env={"DACM_INGEST__UDP_PORT": str(port)})
    targets = ",".join(f"127.0.0.1:{port}" for port in feeds)
    stack.start("tracker", "tracker")
    names = ["deconflict"] if deconflicts == 1 else [f"deconflict-{i + 1}" for i in range(deconflicts)]
    for name in names if with_deconflict else []:
        stack.start(name, "deconflict", env=deconflict_env)
    stack.start("api", "api")
    stack.wait_api()
    api_key = json.loads(stack.run("admin", "create-operator", "e2e-operator"))["api_key"]
    http = httpx.Client(base_url=f"http://127.0.0.1:{stack.api_port}",
                        headers={"Authorization": f"Bearer {api_key}"}, timeout=10)

    t0 = time.time() + TAKEOFF_DELAY_S
    sc = head_on(t0, encounter_s=ENCOUNTER_S)
    drone = "e2e-drone"
    r = http.post("/v1/drones", json={"id": drone, "transponder": "EC0001", "mission": "air",
                                       "control": "FA", "max_speed_ms": 15, "climb_ms": 3,
                                       "descent_ms": 2, "diversion_deg": 60})
    assert r.status_code == 201, r.text
    command_key = bytes.fromhex(r.json()["command_key"])
    r = http.post("/v1/flights", json={
        "drone_id": drone, "speed_ms": sc.cruise_ms, "state": "Activated",
        "route": [{"lat": a, "lon": b, "alt_m": c} for a, b, c in sc.route]})
    assert r.status_code == 201, r.text

    session = stack.session()
    subs = {name: stack.subscribe(session, key) for name, key in {
        "alert": keys.alert("*", drone), "cmd": keys.cmd(drone), "ack": keys.cmd_ack(drone),
        "tel": keys.telemetry(drone), "link": keys.link(drone), "sync": keys.sync(drone),
        "claim": keys.deconflict_claim("*"), "beat": keys.heartbeat(drone),
        "bands": keys.bands("*", drone)}.items()}

    mav_port = free_port(socket.SOCK_DGRAM)
    lat, lon, alt = sc.start
    stack.start("vehicle", "sim", "vehicle", "--mavlink", f"udpin:127.0.0.1:{mav_port}",
                "--lat", str(lat), "--lon", str(lon), "--alt", str(alt),
                "--route", route_arg(sc.route), "--speed", str(sc.cruise_ms),
                "--feed", targets, "--transponder", "EC0001",
                "--start-at", str(t0))
    stack.start("link", "link", "--drone", drone, "--mavlink", f"udpout:127.0.0.1:{mav_port}")
    stack.start("feed", "sim", "feed", "--ingest", targets,
                "--intruder", sc.intruder.spec(), "--rate", "2")

    telemetry: list[Telemetry] = []
    events: dict[str, list] = {"alert": [], "cmd": [], "ack": [], "link": [], "sync": [], "claim": [],
                               "beat": [], "bands": []}
    kinds = {"alert": Alert, "cmd": Command, "ack": CommandAck, "link": LinkState,
             "sync": SyncOffset, "claim": Claim, "beat": Command, "bands": GuidanceBands}
    run = {"events": events, "stack": stack, "gone": set(), "deconflicts": names, "t0": t0,
           "ingests": ["ingest"] if ingests == 1 else [f"ingest-{i + 1}" for i in range(ingests)],
           "command_key": command_key, "http": http, "drone": drone}
    kinds["tel"] = Telemetry
    events["tel"] = telemetry
    gather(subs, kinds, events, sc.t_cpa + 30.0, 0.2, (lambda: fault(run)) if fault else None,
           lambda: encounter_over(run, sc.t_cpa, with_deconflict))
    del events["tel"]
    for name in list(stack.procs):
        if name not in run["gone"]:
            assert stack.procs[name].poll() is None, f"{name} died:\n{stack.log(name)}"

    def separation(tel: Telemetry) -> float:
        ilat, ilon, ialt = sc.intruder.position(tel.t)
        return math.hypot(float(haversine_m(tel.lat, tel.lon, ilat, ilon)), tel.alt_m - ialt)

    flying = [t for t in telemetry if t0 < t.t]
    assert len(flying) > 100, f"too little telemetry: {len(flying)}"
    return {"scenario": sc, "telemetry": flying, "min_sep": min(separation(t) for t in flying),
            "run": run, **events}


SETTLED_S = 8.0
"""How long a run goes on once the drone is back on its mission (an accepted resume): its
telemetry in AUTO, its alert state clear, its bands withdrawn and its flight conforming again
are all said within it."""


def encounter_over(run: dict, t_cpa: float, with_deconflict: bool) -> bool:
    """Whether the encounter has shown all it will: without deconflict, the closest approach is
    past; with it, the drone resumed its mission ``SETTLED_S`` ago (the rest of the flight
    along its route adds nothing the tests read)."""
    now = time.time()
    if not with_deconflict:
        return now > t_cpa + 3.0
    ev = run["events"]
    accepted = {a.id for a in ev["ack"] if a.result == "accepted"}
    resumed = [c.t for c in ev["cmd"] if c.type == "resume" and c.id in accepted]
    return bool(resumed) and now > t_cpa and now > resumed[-1] + SETTLED_S


def turned(cmd, telemetry, threshold_deg: float = 20.0) -> bool:
    """Whether a command's target lay off the drone's course when it was sent."""
    at = min(telemetry, key=lambda t: abs(t.t - cmd.t))
    if math.hypot(at.ve, at.vn) < 1.0:
        return True
    course = math.degrees(math.atan2(at.ve, at.vn)) % 360.0
    bearing = initial_bearing_deg(at.lat, at.lon, cmd.lat, cmd.lon)
    return abs((bearing - course + 180.0) % 360.0 - 180.0) > threshold_deg


def poll_bands(run: dict) -> None:
    """Twice a second: the drone's bands as its pilot reads them over REST (200 while an alert
    is on, 404 otherwise)."""
    r = run["http"].get(f"/v1/drones/{run['drone']}/bands")
    assert r.status_code in (200, 404), r.text
    run.setdefault("rest_bands", []).append((time.time(), r.status_code, r.json()))


def check_bands(out: dict, stack: Stack) -> None:
    """Guidance bands came while the drone was in an alert: at the step that commanded the
    avoidance the course flown was in conflict, and once the drone flew the avoidance (its
    heading and speed, the bands' "present state") its course was in a free band. The pilot
    reads them over REST; another operator cannot."""
    bands = out["bands"]
    assert bands, "no guidance bands published"
    first = next(c for c in out["cmd"] if c.type == "reposition")
    at = min(out["telemetry"], key=lambda t: abs(t.t - first.t))
    heading = initial_bearing_deg(at.lat, at.lon, first.lat, first.lon)
    step = min(bands, key=lambda b: abs(b.t - first.t))
    assert abs(step.t - first.t) < 1e-3, (step.t, first.t)  # the step that commanded it
    assert in_band(step.horizontal, step.heading_deg, circular=True) in ("near", "far"), step
    following = next((c.t for c in out["cmd"] if c.t > first.t and c.type != "heartbeat"), math.inf)
    flying = [b for b in bands if first.t < b.t < following and abs(b.speed_ms - first.speed_ms) < 0.1 * first.speed_ms
              and abs((b.heading_deg - heading + 180) % 360 - 180) < 5.0]
    assert flying, [(round(b.t - first.t, 1), b.heading_deg, b.speed_ms) for b in bands]
    wrong = [(round(b.t - first.t, 1), b.heading_deg, [(r.lo, r.hi, r.region) for r in b.horizontal])
             for b in flying if in_band(b.horizontal, b.heading_deg, circular=True) != "none"]
    assert not wrong, wrong
    rest = out["run"]["rest_bands"]
    served = [body for _t, code, body in rest if code == 200]
    assert served and all(b["drone"] == out["run"]["drone"] and b["horizontal"] for b in served), rest[:3]
    assert rest[-1][1] == 404 and "no alert state" in rest[-1][2]["detail"], rest[-1]  # over: none
    other = json.loads(stack.run("admin", "create-operator", "other-operator"))["api_key"]
    r = httpx.get(f"http://127.0.0.1:{stack.api_port}/v1/drones/{out['run']['drone']}/bands",
                  headers={"Authorization": f"Bearer {other}"}, timeout=10)
    assert r.status_code == 404, r.text
    print(f"guidance bands: {len(bands)} published, {len(served)} read over REST; course "
          f"{step.heading_deg:.0f} in conflict at the first command, the avoidance course {heading:.0f} "
          f"free in all {len(flying)} bands while flown")


@pytest.mark.timeout(180)
def test_head_on_is_avoided_and_drone_returns_to_route(stack: Stack) -> None:
    out = fly_encounter(stack, with_deconflict=True, fault=poll_bands)
    check_bands(out, stack)
    sc = out["scenario"]
    flight_levels = {"nonconforming", "conforming", "contingent", "threatened"}
    levels = [a.level for a in out["alert"] if a.level not in flight_levels]
    # The lookahead resolves the conflict before any zone meets: advisory, then manoeuvring
    # on the predicted loss of separation, then the return; no IcRz is needed.
    assert levels[:2] == ["advisory", "manoeuvring"] and levels[-2:] == ["returning", "clear"], levels
    # Conformance monitoring: the avoidance takes the drone out of its 50 m corridor (said, as
    # it is true), and back on its route the flight conforms again.
    conformance = [a.level for a in out["alert"] if a.level in flight_levels]
    assert "contingent" not in conformance, conformance
    if "nonconforming" in conformance:
        assert conformance[-1] == "conforming", conformance
    resolving = next(a for a in out["alert"] if a.level == "manoeuvring")
    assert resolving.other == sc.intruder.id and "conflict with" in resolving.reason
    repositions = [c for c in out["cmd"] if c.type == "reposition"]
    assert repositions, "no avoidance command"
    accepted = {a.id for a in out["ack"] if a.result == "accepted"}
    assert repositions[0].id in accepted, out["ack"]
    # The vehicle executed it: it left its straight eastbound track, in GUIDED.
    guided = [t for t in out["telemetry"] if t.mode == "GUIDED"]
    assert guided, "vehicle never flew GUIDED"
    # At the resolution's speed (ArduCopter ignores DO_REPOSITION's: the agent sets it), within
    # 10%, once it has accelerated and while it is not yet braking at the target.
    cruising = []
    motions = [c for c in out["cmd"] if c.type in ("reposition", "return_to_start", "resume", "hold")]
    for t in out["telemetry"]:
        before = [c for c in motions if c.t < t.t]
        if t.mode != "GUIDED" or not before or before[-1].type not in ("reposition", "return_to_start"):
            continue
        cmd = before[-1]
        # Settled since the first of the latest run of commands at this speed (a renewal ahead on
        # the same course must not slow the drone), or since the latest of them that turned it:
        # a turn slows a copter, and how long it takes grew with the machine's load.
        since = cmd.t
        for c in reversed(before):
            if c.speed_ms != cmd.speed_ms:
                break
            since = c.t
            if turned(c, out["telemetry"]):
                break
        settled = t.t - since > 3.0  # 5 m/s of change at 4 m/s^2, after the DO_CHANGE_SPEED is acked
        if settled and float(haversine_m(t.lat, t.lon, cmd.lat, cmd.lon)) > 30.0:
            cruising.append((math.hypot(t.ve, t.vn), cmd.speed_ms, round(t.t - since, 2), cmd.type,
                             round(float(haversine_m(t.lat, t.lon, cmd.lat, cmd.lon)))))
    assert repositions[0].speed_ms > 0 and len(cruising) >= 5, (repositions, cruising)
    off = [(round(v, 2), want, *rest) for v, want, *rest in cruising if abs(v - want) > 0.1 * want]
    assert not off, (off, len(cruising), [(round(c.t - motions[0].t, 2), c.type, c.speed_ms) for c in motions])
    worst = max(abs(v - want) / want for v, want, *_ in cruising)
    print(f"resolution speeds {sorted({want for _, want, *_ in cruising})} m/s flown within "
          f"{worst:.1%} ({len(cruising)} samples)")
    assert out["min_sep"] > SEPARATION_M, f"closest approach {out['min_sep']:.1f} m"
    # And went back to its route: a resume accepted, AUTO again, and on to the last waypoint.
    resumes = [c for c in out["cmd"] if c.type == "resume"]
    assert resumes and resumes[-1].id in accepted, out["cmd"]
    after = [t for t in out["telemetry"] if t.t > resumes[-1].t + 1.0]
    assert after and all(t.mode == "AUTO" for t in after[-10:])
    # Back on the route line (the route runs due east), flying along it towards its end.
    (a_lat, a_lon, a_alt), (b_lat, b_lon, _) = sc.route
    last = out["telemetry"][-1]
    cross_track = float(haversine_m(last.lat, a_lon, a_lat, a_lon))
    assert cross_track < 3.0 and abs(last.alt_m - a_alt) < 3.0, (cross_track, last)
    assert abs(last.heading_deg - 90.0) < 10.0 and math.hypot(last.ve, last.vn) > 5.0, last
    assert float(haversine_m(last.lat, last.lon, b_lat, b_lon)) < float(
        haversine_m(sc.intruder.lat, sc.intruder.lon, b_lat, b_lon))
    print(f"closest approach with deconflict: {out['min_sep']:.1f} m")
    assert any(s.connected for s in out["link"])
    # The grid's view of the drone (its EC device) against its own telemetry: the
    # paper's synchronisation, published by the tracker. Both are the true position here.
    assert len(out["sync"]) > 10
    assert all(s.transponder == "EC0001" for s in out["sync"])
    assert sorted(s.horizontal_m for s in out["sync"])[len(out["sync"]) // 2] < 5.0


@pytest.mark.timeout(180)
def test_without_deconflict_the_same_encounter_comes_closer(stack: Stack) -> None:
    out = fly_encounter(stack, with_deconflict=False)
    assert not out["cmd"]
    # Nobody protects it, and the api's watchdog says so (deconflict cannot report its own
    # absence): unprotected, once, naming deconflict.
    [alert] = out["alert"]
    assert alert.level == "unprotected" and "no deconflict has judged it" in alert.reason, out["alert"]
    assert out["min_sep"] < EMERGENCY_M, f"closest approach {out['min_sep']:.1f} m"
    print(f"closest approach without deconflict: {out['min_sep']:.1f} m")
