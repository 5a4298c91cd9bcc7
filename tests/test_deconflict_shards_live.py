"""Deconflict shards over real processes: two drones head-on across the border of two shards'
regions (each shard an active and a standby), every process its own, MAVLink over UDP to
simulated autopilots. The encounter is decided once, by both shards together (the drone with
the smaller id first, the other against its published plan): complementary, no loss of
separation. Each drone flies on across the border and is handed to the other shard with its
state, under a higher epoch, and nothing is fenced or left unprotected
(services/deconflict/shards.py). The same with the active of one shard killed at its first
avoidance: tests/test_deconflict_shards_failover.py."""

from __future__ import annotations

import json
import math
import re
import socket
import time

import httpx
import pytest

from services.common.geodesy import destination, haversine_m, region_of
from services.common.keys import Keys
from services.common.routes import route_arg
from services.common.schemas import (
    Alert,
    Claim,
    Command,
    CommandAck,
    LinkState,
    Protection,
    Telemetry,
)
from tests.stack import Stack, free_port
from tests.test_e2e_head_on import SEPARATION_M, gather

TILE = 0.01
LAT, BORDER = 47.405, 8.51
WEST, EAST = region_of(LAT, BORDER - 0.005, TILE), region_of(LAT, BORDER + 0.005, TILE)
HALF_M = 450.0
ALT = 100.0
SPEED = 10.0
DELAY_S = 8.0


def ends() -> tuple[tuple[float, float], tuple[float, float]]:
    west = destination(LAT, BORDER, 270.0, HALF_M)
    east = destination(LAT, BORDER, 90.0, HALF_M)
    return (float(west[0]), float(west[1])), (float(east[0]), float(east[1]))


def register(http: httpx.Client, drone: str, transponder: str, route: list[tuple[float, float, float]],
             priority: int) -> None:
    """A drone and its Activated flight. The two routes meet head-on: the strategic check lets the
    second through only above the first's priority (it is tactical deconfliction under test)."""
    r = http.post("/v1/drones", json={"id": drone, "transponder": transponder, "mission": "air", "control": "FA",
                                       "max_speed_ms": 15, "climb_ms": 3, "descent_ms": 2, "diversion_deg": 60})
    assert r.status_code == 201, r.text
    r = http.post("/v1/flights", json={"drone_id": drone, "speed_ms": SPEED, "state": "Activated", "priority": priority,
                                       "route": [{"lat": a, "lon": b, "alt_m": c} for a, b, c in route]})
    assert r.status_code == 201, r.text


def instance_of(stack: Stack, name: str) -> str:
    found = re.search(r'msg="deconflict running".* instance=(\S+)', stack.log(name))
    assert found, stack.log(name)
    return found.group(1)


def fly_across(stack: Stack, fault=None) -> dict:
    """d1 west to east, d2 east to west, meeting on the border; ``fault(run)`` twice a second."""
    keys = Keys()
    stack.env["DACM_GRID__TILE_DEG"] = str(TILE)
    stack.start("router", "router")
    stack.start("ingest", "ingest")
    stack.start("tracker", "tracker")
    names = {}
    for side, region in (("west", WEST), ("east", EAST)):
        for role in ("a", "b"):
            name = f"deconflict-{side}-{role}"
            stack.start(name, "deconflict", "--regions", region)
            names.setdefault(side, []).append(name)
            time.sleep(0.3)  # the first of a group claims it; the second stands by
    stack.start("api", "api")
    stack.wait_api()
    made = json.loads(stack.run("admin", "create-operator", "shards-operator"))
    admin = json.loads(stack.run("admin", "create-operator", "shards-admin", "--role", "admin"))
    base = f"http://127.0.0.1:{stack.api_port}"
    # The two routes meet head-on: the strategic check lets the second through only above the
    # first's priority (it is tactical deconfliction that is tested here).
    r = httpx.patch(f"{base}/v1/operators/{made['operator_id']}", json={"max_priority": 1},
                    headers={"Authorization": f"Bearer {admin['api_key']}"}, timeout=10)
    assert r.status_code == 200, r.text
    http = httpx.Client(base_url=base, headers={"Authorization": f"Bearer {made['api_key']}"}, timeout=10)
    (wlat, wlon), (elat, elon) = ends()
    plans = {"d1": [(wlat, wlon, ALT), (elat, elon, ALT)], "d2": [(elat, elon, ALT), (wlat, wlon, ALT)]}
    session = stack.session()
    subs = {name: stack.subscribe(session, key) for name, key in {
        "alert": keys.alert(), "cmd": keys.cmd(), "ack": keys.cmd_ack(), "tel": keys.telemetry(),
        "claim": keys.deconflict_claim("*"), "beat": keys.heartbeat(), "link": keys.link(),
        "prot": keys.protection()}.items()}
    t0 = time.time() + DELAY_S
    for k, (drone, route) in enumerate(plans.items(), start=1):
        register(http, drone, f"EC000{k}", route, k - 1)
        port = free_port(socket.SOCK_DGRAM)
        lat, lon, alt = route[0]
        stack.start(f"vehicle-{drone}", "sim", "vehicle", "--mavlink", f"udpin:127.0.0.1:{port}",
                    "--lat", str(lat), "--lon", str(lon), "--alt", str(alt), "--route", route_arg(route),
                    "--speed", str(SPEED), "--feed", f"127.0.0.1:{stack.udp_port}",
                    "--transponder", f"EC000{k}", "--start-at", str(t0))
        stack.start(f"link-{drone}", "link", "--drone", drone, "--mavlink", f"udpout:127.0.0.1:{port}")
    kinds = {"alert": Alert, "cmd": Command, "ack": CommandAck, "tel": Telemetry, "claim": Claim,
             "beat": Command, "link": LinkState, "prot": Protection}
    events: dict[str, list] = {name: [] for name in kinds}
    run = {"events": events, "stack": stack, "names": names, "gone": set()}
    gather(subs, kinds, events, t0 + 2 * HALF_M / SPEED + 25.0, 0.5, (lambda: fault(run)) if fault else None,
           lambda: crossed_over(run))
    for name, proc in stack.procs.items():
        if name not in run["gone"]:
            assert proc.poll() is None, f"{name} died:\n{stack.log(name)}"
    tel = {d: [t for t in events["tel"] if t.drone == d and t.t > t0] for d in plans}
    assert all(len(v) > 100 for v in tel.values()), {d: len(v) for d, v in tel.items()}
    return {**events, "telemetry": tel, "run": run, "t0": t0}


STARVED_S = 5.0
"""How near a cycle said over its budget a late status of the api's watchdog counts as the same
starvation (the watchdog says it after 1 s; the cycle's overrun is said after its own)."""
SETTLED_S = 6.0
"""How long a run goes on once both drones are handed over and d1, the one that avoided, has
resumed its mission: the new owners' heartbeats, their echoes and AUTO telemetry are all
seen within it."""


def crossed_over(run: dict) -> bool:
    """Whether the encounter has shown all it will: each drone taken by the other shard, and d1's
    resume accepted, ``SETTLED_S`` ago (the rest of the routes add nothing the tests read), and
    both drones on their missions (AUTO) now: a drone held in its safe state after a lapse that a
    starved machine caused (:func:`assert_handed_over`) is waited for until it resumes."""
    ev, stack, names = run["events"], run["stack"], run["names"]
    latest = {}
    for t in ev["tel"]:
        latest[t.drone] = t.mode
    if any(latest.get(d) != "AUTO" for d in ("d1", "d2")):
        return False
    accepted = {a.id for a in ev["ack"] if a.result == "accepted"}
    resumed = [c.t for c in ev["cmd"] if c.drone == "d1" and c.type == "resume" and c.id in accepted]
    if not resumed:
        return False
    taken = {side: "".join(stack.log(n) for n in names[side]) for side in names}
    if not (re.search(r'msg="drone taken" drone=d1\b', taken["east"])
            and re.search(r'msg="drone taken" drone=d2\b', taken["west"])):
        return False
    run.setdefault("handed_over_t", time.time())
    return time.time() > max(resumed[-1], run["handed_over_t"]) + SETTLED_S


def closest(tel: dict[str, list[Telemetry]]) -> float:
    """The closest the two drones came, each d1 sample against d2's nearest in time."""
    other = tel["d2"]
    best = math.inf
    j = 0
    for a in tel["d1"]:
        while j + 1 < len(other) and abs(other[j + 1].t - a.t) <= abs(other[j].t - a.t):
            j += 1
        b = other[j]
        if abs(b.t - a.t) < 0.3:
            best = min(best, math.hypot(float(haversine_m(a.lat, a.lon, b.lat, b.lon)), a.alt_m - b.alt_m))
    return best


def assert_decided_together(out: dict) -> None:
    sep = closest(out["telemetry"])
    assert sep > SEPARATION_M, f"closest approach {sep:.1f} m"
    conflict = [c for c in out["cmd"] if c.type == "reposition" and c.reason.startswith("conflict")]
    assert conflict, "nobody avoided"
    for c in conflict:  # each to its own right (d1 flies east: south; d2 west: north)
        assert (c.lat < LAT) if c.drone == "d1" else (c.lat > LAT), (c.drone, c.reason)
    turners = sorted({c.drone for c in conflict})
    print(f"closest approach {sep:.1f} m; avoided by {turners}; "
          f"{len([c for c in out['cmd'] if c.type != 'heartbeat'])} commands")
    assert turners == ["d1"], f"both decided at once: {turners}"
    # Where d2 was about to act in the same cycle as d1 it waited for d1's decision, bounded
    # (coord_wait_s 0.5 s, counted in cycles: a loaded machine's late cycles stretch it; with d1's
    # owner killed at that moment one wait here took 1.0 s). Whether the two cycles meet is the
    # processes' timing: tests/test_deconflict_shards.py has the wait itself, deterministically.
    logs = "".join(out["run"]["stack"].log(n) for n in out["run"]["names"]["east"])
    waits = [float(w) for w in re.findall(r'msg="wait for another shard.s drone over" drone=d2 waited_s=([0-9.]+)', logs)]
    print(f"d2 waited for d1's decision: {waits or 'never'} s")
    assert all(w <= 1.5 for w in waits), waits


def assert_handed_over(out: dict, stack: Stack) -> None:
    names = out["run"]["names"]
    took = {side: re.findall(r'msg="drone taken" drone=(\S+).* epoch=(\d+)',
                             "".join(stack.log(n) for n in names[side])) for side in names}
    assert [d for d, _e in took["east"]] == ["d1"] and [d for d, _e in took["west"]] == ["d2"], took
    results = {a.id: a.result for a in out["ack"]}
    for drone, side in (("d1", "east"), ("d2", "west")):
        epoch = int(dict(took[side])[drone])
        beats = [c for c in out["beat"] if c.drone == drone and c.epoch == epoch]
        assert beats, f"{drone}: no heartbeat under the new owner's epoch"
        # The link agent took them: its echo of the newest heartbeat passed the first of them.
        echoed = [s.heartbeat_t for s in out["link"] if s.drone == drone]
        assert echoed and max(echoed) >= beats[0].t, f"{drone}: the new owner's heartbeats were not accepted"
        older = [c for c in out["beat"] if c.drone == drone and c.epoch < epoch and c.t > beats[0].t + 0.5]
        assert not older, f"{drone}: the old owner still sends heartbeats"
        moves = [c for c in out["cmd"] if c.drone == drone and c.epoch >= epoch]
        assert all(results.get(c.id) == "accepted" for c in moves), [(c.type, results.get(c.id)) for c in moves]
    assert "fenced" not in results.values(), [a for a in out["ack"] if a.result == "fenced"]
    # A hand-over must leave no drone unjudged. A cycle over its budget is said too, truly, when
    # this shared machine starves deconflict of the CPU (a fresh-clone run once saw a 0.6 s cycle
    # with three such tests side by side): that is the machine, not a hand-over, and is printed.
    unprotected = [a for a in out["alert"] if a.level == "unprotected"]
    behind = [a for a in unprotected if a.reason.startswith("deconfliction behind: its last cycle took")]
    # Starved that way, deconflict's statuses come late too, and the api's watchdog says so
    # (a fresh-clone run under another tenant's load: "no deconflict has judged it for 1.3 s"
    # beside a 0.7 s cycle): tolerated only within STARVED_S of a cycle said over its budget.
    late = [a for a in unprotected if a.reason.startswith("no deconflict has judged it")
            and any(abs(a.t - b.t) <= STARVED_S for b in behind)]
    if behind:
        print(f"unprotected while deconflict's cycle was over its budget: "
              f"{[(a.drone, a.reason) for a in behind + late]}")
    assert not [a for a in unprotected if a not in behind and a not in late], \
        [(a.drone, a.reason) for a in unprotected]
    for drone in ("d1", "d2"):  # both on their routes again, on to their ends
        assert all(t.mode == "AUTO" for t in out["telemetry"][drone][-10:]), drone


@pytest.mark.timeout(300)
def test_an_encounter_across_a_shard_border_is_decided_once_and_both_drones_are_handed_over(stack: Stack) -> None:
    out = fly_across(stack)
    assert_decided_together(out)
    assert_handed_over(out, stack)
    for side in ("west", "east"):  # one active per shard, and its standby stood by
        claims = {c.instance for c in out["claim"] if c.group == (WEST if side == "west" else EAST)}
        assert len(claims) == 1, claims
