"""Protection that tells the truth: faults and attacks injected during a head-on encounter,
over real processes (router, ingest with an authenticated station, tracker, deconflict, api,
a simulated autopilot over MAVLink/UDP, its link agent, station feeds over UDP).

Each case passes when separation is kept, or when the drone is said ``unprotected`` with the
right cause within 2 s of the fault and its safe state is carried out; in no case may the
drone come closer than the separation minimum while a protection status lists it protected.
The outcomes are written to ``docs/adversarial.md`` by hand from these runs (the test prints
each case's line).
"""

from __future__ import annotations

import json
import math
import queue
import re
import signal
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import httpx
import numpy as np
import pytest

from services.common.auth import command_seq, drone_key, sign
from services.common.geodesy import haversine_m, region_of
from services.common.keys import Keys
from services.common.routes import route_arg
from services.common.schemas import (
    Alert,
    Command,
    CommandAck,
    LinkState,
    Protection,
    Telemetry,
    decode,
    encode,
)
from services.common.shards import shard_of
from services.ingest.datagram_auth import seal
from services.ingest.parse import format_record
from services.sim.scenario import head_on
from tests.stack import Stack, free_port

SEPARATION_M = 50.0
ENCOUNTER_S = 20.0
TAKEOFF_DELAY_S = 6.0
FAULT_AT_S = 3.0
"""The fault comes this long after take-off, before the resolution has moved the drone far."""
SAY_WITHIN_S = 2.0
TAKEOFF_SEEN_S = 2.0
"""Deconflict sees a drone flying (off the ground, by its link state) within this of its take-off."""
SAFE_AFTER_S = 2.0
"""The registration's safe state (hold) comes after this long unprotected."""
STATION, ROGUE = "grid", "rogue"
KEYS = {STATION: "9a" * 32, ROGUE: "5e" * 32}
DRONE = "adv-drone"
HOLD_SETTLE_S = 7.0


@dataclass
class Run:
    stack: Stack
    scenario: object = None
    t0: float = 0.0
    fault_t: float = 0.0
    telemetry: list[Telemetry] = field(default_factory=list)
    alerts: list[Alert] = field(default_factory=list)
    acks: list[CommandAck] = field(default_factory=list)
    statuses: list[tuple[float, Protection]] = field(default_factory=list)
    links: list[tuple[float, LinkState]] = field(default_factory=list)
    """The link agent's states, each with when it arrived here."""
    healed_t: float = 0.0

    def separation(self, tel: Telemetry) -> float:
        ilat, ilon, ialt = self.scenario.intruder.position(tel.t)
        return math.hypot(float(haversine_m(tel.lat, tel.lon, ilat, ilon)), tel.alt_m - ialt)

    @property
    def min_sep(self) -> float:
        return min(self.separation(t) for t in self.telemetry if t.t > self.t0)

    def protected_at(self, t: float) -> bool:
        """A protection status listed the drone protected within the second before ``t``."""
        return any(DRONE in p.protected for rx, p in self.statuses if t - 1.0 <= rx <= t)

    def losses_while_protected(self) -> list[float]:
        return [round(self.separation(tel), 1) for tel in self.telemetry
                if tel.t > self.t0 and self.separation(tel) < SEPARATION_M and self.protected_at(tel.t)]

    def unprotected_after_fault(self) -> list[Alert]:
        return [a for a in self.alerts if a.level == "unprotected" and a.t >= self.fault_t - 0.5]

    def safe_state_acks(self) -> list[CommandAck]:
        return [a for a in self.acks if a.id.startswith("deadman-") and a.result == "accepted"]


def held_and_unprotected(run: Run) -> bool:
    """Done early: the safe state is carried out and the drone has come to rest in it (the
    simulated copter brakes from 10 m/s and settles on the point in about 6 s), and it is still
    listed unprotected (from here it cannot lose separation while listed protected)."""
    acks = run.safe_state_acks()
    latest = run.statuses[-1][1] if run.statuses else None
    return bool(acks) and time.time() > acks[0].t + HOLD_SETTLE_S and latest is not None and DRONE in latest.unprotected


def fly(stack: Stack, fault: Callable[[Run], None], vehicle_feeds: bool = True,
        min_telemetry: int = 30, heal: tuple[float, Callable[[Run], None]] | None = None,
        done: Callable[[Run], bool] | None = None,
        trackers: tuple[tuple[str, tuple[str, ...]], ...] = (("tracker", ()),),
        stations: list[dict] | None = None, side_feed: list[str] | None = None,
        feed_until_s: float | None = None, link_env: dict[str, str] | None = None,
        vehicle_feed_until_s: float | None = None) -> Run:
    """A head-on encounter with ``fault`` injected FAULT_AT_S after take-off (and ``heal``'s
    action that many seconds after the fault), until past the closest approach or ``done``;
    ``trackers``: each tracker process's name and arguments (one for every region by default);
    ``stations``: ingest's stations (default: the grid's and the rogue's, both around the drone);
    ``side_feed``: the arguments of a second ``sim feed`` process, ``side-feed``;
    ``feed_until_s``: the station's feed relays the intruder only until this long after
    take-off, and keep-alives after (its receiver dies, its uplink lives); ``link_env``: more
    environment for the link agent's process; ``vehicle_feed_until_s``: the drone's own EC
    reports reach the grid only until this long after take-off."""
    keys = Keys()
    stack.env["DACM_INGEST__STATIONS"] = json.dumps(stations or [
        {"id": STATION, "key": KEYS[STATION], "lat": 47.4, "lon": 8.5, "range_m": 50_000},
        {"id": ROGUE, "key": KEYS[ROGUE], "lat": 47.41, "lon": 8.51, "range_m": 50_000}])
    stack.start("router", "router")
    stack.start("ingest", "ingest")
    for name, args in trackers:
        stack.start(name, "tracker", *args)
    for name in ("deconflict", "api"):
        stack.start(name, name)
    stack.wait_api()
    api_key = json.loads(stack.run("admin", "create-operator", "adv-operator"))["api_key"]
    http = httpx.Client(base_url=f"http://127.0.0.1:{stack.api_port}",
                        headers={"Authorization": f"Bearer {api_key}"}, timeout=10)
    run = Run(stack)
    run.t0 = time.time() + TAKEOFF_DELAY_S
    sc = run.scenario = head_on(run.t0, encounter_s=ENCOUNTER_S)
    r = http.post("/v1/drones", json={"id": DRONE, "transponder": "EC0A01", "max_speed_ms": 15,
                                       "safe_state": "hold", "safe_after_s": SAFE_AFTER_S})
    assert r.status_code == 201, r.text
    r = http.post("/v1/flights", json={"drone_id": DRONE, "speed_ms": sc.cruise_ms, "state": "Activated",
                                        "route": [{"lat": a, "lon": b, "alt_m": c} for a, b, c in sc.route]})
    assert r.status_code == 201, r.text
    session = stack.session()
    queues = {}
    for name, key in {"alert": keys.alert("*", DRONE), "ack": keys.cmd_ack(DRONE),
                      "tel": keys.telemetry(DRONE), "protection": keys.protection(), "link": keys.link(DRONE)}.items():
        queues[name] = stack.subscribe(session, key)
    mav = free_port(socket.SOCK_DGRAM)
    lat, lon, alt = sc.start
    seal_arg = ["--seal", f"{STATION}:{KEYS[STATION]}"]
    stack.start("vehicle", "sim", "vehicle", "--mavlink", f"udpin:127.0.0.1:{mav}", "--lat", str(lat),
                "--lon", str(lon), "--alt", str(alt), "--route", route_arg(sc.route),
                "--speed", str(sc.cruise_ms), "--transponder", "EC0A01", "--start-at", str(run.t0),
                *(["--feed", f"127.0.0.1:{stack.udp_port}", *seal_arg] if vehicle_feeds else []),
                *(["--feed-until", str(run.t0 + vehicle_feed_until_s)] if vehicle_feed_until_s is not None else []))
    stack.start("link", "link", "--drone", DRONE, "--mavlink", f"udpout:127.0.0.1:{mav}", env=link_env)
    stack.start("feed", "sim", "feed", "--ingest", f"127.0.0.1:{stack.udp_port}",
                "--intruder", sc.intruder.spec(), "--rate", "2", *seal_arg,
                *(["--window", f"{run.t0 - 60},{run.t0 + feed_until_s}"] if feed_until_s is not None else []))
    if side_feed:
        stack.start("side-feed", "sim", "feed", "--ingest", f"127.0.0.1:{stack.udp_port}", *side_feed)
    run.fault_t = run.t0 + FAULT_AT_S
    faulted = False
    end = sc.t_cpa + 4.0
    while time.time() < end and not (faulted and done is not None and done(run)):
        time.sleep(0.1)
        if not faulted and time.time() >= run.fault_t:
            run.fault_t = time.time()
            fault(run)
            faulted = True
        if faulted and heal is not None and time.time() >= run.fault_t + heal[0]:
            run.healed_t = time.time()
            heal[1](run)
            heal = None
        for name, (q, _sub) in queues.items():
            while True:
                try:
                    _k, payload, _ = q.get_nowait()
                except queue.Empty:
                    break
                if name == "tel":
                    run.telemetry.append(decode(payload, Telemetry))
                elif name == "alert":
                    run.alerts.append(decode(payload, Alert))
                elif name == "ack":
                    run.acks.append(decode(payload, CommandAck))
                elif name == "link":
                    run.links.append((time.time(), decode(payload, LinkState)))
                else:
                    run.statuses.append((time.time(), decode(payload, Protection)))
    for _q, sub in queues.values():
        sub.undeclare()
    assert len([t for t in run.telemetry if t.t > run.t0]) > min_telemetry, "too little telemetry"
    assert run.statuses, "no protection status at all"
    return run


def said_in_time(run: Run, cause: str) -> Alert:
    """The first ``unprotected`` after the fault names ``cause`` and came within SAY_WITHIN_S."""
    said = [a for a in run.unprotected_after_fault() if cause in a.reason]
    assert said, f"no unprotected naming {cause!r}: {[(a.level, a.reason) for a in run.alerts]}"
    delay = said[0].t - run.fault_t
    assert delay <= SAY_WITHIN_S, f"said after {delay:.2f} s: {said[0].reason}"
    return said[0]


def report(case: str, run: Run, said: Alert | None) -> None:
    held = "hold carried out" if run.safe_state_acks() else "no safe state"
    print(f"\n| {case} | {run.min_sep:.1f} m | "
          f"{f'{said.t - run.fault_t:.2f} s: {said.reason}' if said else 'protected throughout'} | {held} |")


def assert_safe_state_carried_out(run: Run, said_after_s: float = 2.0) -> None:
    """``said_after_s``: the longest the fault may take to be said (the safe state follows)."""
    acks = run.safe_state_acks()
    assert acks, f"no safe state: acks {[(a.id, a.result, a.detail) for a in run.acks]}"
    assert acks[0].t - run.fault_t <= said_after_s + SAFE_AFTER_S + 2.0, acks[0]
    after = [t for t in run.telemetry if t.t > acks[0].t + 2.0]
    assert after and all(t.mode == "GUIDED" and math.hypot(t.ve, t.vn) < 1.5 for t in after[-5:]), after[-3:]


def pause(name: str) -> Callable[[Run], None]:
    return lambda run: run.stack.procs[name].send_signal(signal.SIGSTOP)


def kill(name: str) -> Callable[[Run], None]:
    return lambda run: run.stack.procs[name].send_signal(signal.SIGKILL)


@pytest.fixture
def cont(stack: Stack):
    """Frozen processes get SIGCONT before the stack stops them."""
    yield
    for proc in stack.procs.values():
        if proc.poll() is None:
            proc.send_signal(signal.SIGCONT)


# -- the services of the chain, frozen or killed -----------------------------------------------
@pytest.mark.timeout(150)
@pytest.mark.parametrize("case, fault, cause", [
    ("ingest frozen (SIGSTOP)", pause("ingest"), "ingest silent"),
    ("ingest killed", kill("ingest"), "ingest silent"),
    ("tracker frozen (SIGSTOP)", pause("tracker"), "tracker of region"),
    ("tracker killed", kill("tracker"), "tracker of region"),
    ("station cut off (its feeds stop)", None, "no healthy station covers the drone"),
])
def test_a_broken_chain_is_said_within_2_s_and_the_drone_holds(stack: Stack, cont, case, fault, cause) -> None:
    if fault is None:  # the station's only senders stop: it goes silent
        def fault(run: Run) -> None:
            run.stack.procs["feed"].send_signal(signal.SIGSTOP)
    run = fly(stack, fault, vehicle_feeds=fault is not None and "station" not in case,
              done=held_and_unprotected)
    said = said_in_time(run, cause)
    assert run.losses_while_protected() == []
    assert_safe_state_carried_out(run)
    report(case, run, said)


@pytest.mark.timeout(150)
def test_a_frozen_tracker_of_a_neighbouring_region_is_said_though_the_drones_own_is_live(stack: Stack, cont) -> None:
    """Tiles of 0.1 degree in two hash shards: the drone's own tile (and the intruder's) is
    shard 1's, the tiles 10-20 km west of it are shard 0's. Shard 0 frozen: traffic there would
    reach the drone within the lookahead unseen, so it is unprotected though its own region's
    tracker still publishes (it was listed protected before: a frozen neighbour was not a cause),
    the cause names shard 0's regions, and the safe state is carried out."""
    stack.env["DACM_GRID__TILE_DEG"] = "0.1"
    sc = head_on(0.0, encounter_s=ENCOUNTER_S)
    own = region_of(sc.start[0], sc.start[1], 0.1)
    frozen = 1 - shard_of(own, 2)
    assert shard_of(region_of(*sc.intruder.position(0.0)[:2], 0.1), 2) != frozen
    run = fly(stack, pause(f"tracker-{frozen}"), done=held_and_unprotected,
              trackers=tuple((f"tracker-{k}", ("--shard", f"{k}/2")) for k in range(2)))
    said = said_in_time(run, "silent for")
    named = re.findall(r"n\d+p\de\d+p\d", said.reason)
    assert named and own not in named and all(shard_of(r, 2) == frozen for r in named), said.reason
    assert run.losses_while_protected() == []
    assert_safe_state_carried_out(run)
    report("tracker of a neighbouring region frozen (SIGSTOP)", run, said)


@pytest.mark.timeout(150)
def test_a_dead_station_beside_the_drones_own_is_said_though_its_own_hears_it(stack: Stack, cont) -> None:
    """The drone 18 km east of its 20 km station ``grid``; the airspace east of it is heard by
    ``side``, 18 km beyond. ``side`` goes silent (its only sender frozen): traffic from the east
    would be heard only 2 km out, so the drone is unprotected though ``grid`` hears it, the
    cause names the direction and ``side``, and the safe state is carried out."""
    from services.common.geodesy import destination

    west = [float(v) for v in destination(47.4, 8.5, 270.0, 18_000.0)]
    east = [float(v) for v in destination(47.4, 8.5, 90.0, 18_000.0)]
    side_key = "7c" * 32
    stations = [{"id": STATION, "key": KEYS[STATION], "lat": west[0], "lon": west[1], "range_m": 20_000},
                {"id": "side", "key": side_key, "lat": east[0], "lon": east[1], "range_m": 20_000}]
    far = f"4C0001,{east[0] + 0.05},{east[1]},1500.0,0.0,30.0,{time.time():.3f},FARAWAY,ADB"  # harmless, 20 km off
    run = fly(stack, pause("side-feed"), done=held_and_unprotected, stations=stations,
              side_feed=["--intruder", far, "--rate", "2", "--seal", f"side:{side_key}"])
    said = said_in_time(run, "no healthy station hears the airspace")
    assert "east of the drone" in said.reason and "side silent" in said.reason, said.reason
    assert run.losses_while_protected() == []
    assert_safe_state_carried_out(run)
    report("the station beside the drone's goes silent (its sender frozen)", run, said)


@pytest.mark.timeout(150)
def test_a_station_whose_receiver_dies_behind_a_live_uplink_is_said_deaf(stack: Stack, cont) -> None:
    """``grid``, over the drone (20 km), relays the intruder until the fault and only its
    keep-alives after: heard, but deaf. ``side``, 16 km east (9 km), hears three parked
    aircraft 8-9 km east of the drone, well inside ``grid``'s range: the evidence. Before,
    ``grid`` stayed healthy and the drone protected with nobody hearing its airspace; now,
    once ``grid`` has relayed nothing for ``deaf_after_s`` (4 s here) while others heard three
    aircraft within half its range, it is not healthy, and the drone is unprotected naming it."""
    from services.common.geodesy import destination

    stack.env["DACM_INGEST__DEAF_AFTER_S"] = "4"
    sc = head_on(0.0, encounter_s=ENCOUNTER_S)
    side = [float(v) for v in destination(sc.start[0], sc.start[1], 90.0, 16_000.0)]
    side_key = "7c" * 32
    stations = [{"id": STATION, "key": KEYS[STATION], "lat": sc.start[0], "lon": sc.start[1], "range_m": 20_000},
                {"id": "side", "key": side_key, "lat": side[0], "lon": side[1], "range_m": 9_000}]
    parked = []
    for k, (bearing, dist) in enumerate(((85.0, 8_500.0), (90.0, 8_000.0), (95.0, 8_800.0))):
        lat, lon = (float(v) for v in destination(sc.start[0], sc.start[1], bearing, dist))
        parked += ["--intruder", f"4C000{k},{lat},{lon},1500.0,0.0,0.0,{time.time():.3f},PARK{k},ADB"]
    run = fly(stack, lambda run: None, vehicle_feeds=False, done=held_and_unprotected, stations=stations,
              side_feed=[*parked, "--rate", "2", "--seal", f"side:{side_key}"], feed_until_s=FAULT_AT_S)
    said = [a for a in run.unprotected_after_fault() if "deaf" in a.reason]
    assert said, [(a.level, a.reason) for a in run.alerts]
    delay = said[0].t - run.fault_t
    assert delay <= 4.0 + SAY_WITHIN_S, f"said after {delay:.2f} s: {said[0].reason}"
    assert f"{STATION} deaf: relayed no aircraft for" in said[0].reason and "heard 3 within 10 km" in said[0].reason
    assert run.losses_while_protected() == []
    assert_safe_state_carried_out(run, said_after_s=4.0 + SAY_WITHIN_S)
    report("the station over the drone goes deaf (its receiver dies, its keep-alives go on; deaf_after_s 4)",
           run, said[0])


@pytest.mark.timeout(150)
def test_a_lone_station_whose_receiver_dies_is_said_by_the_drone_it_no_longer_hears(stack: Stack, cont) -> None:
    """``grid`` is the only station: nobody can hold its hearing against another's. At the fault
    its receiver dies behind a live uplink: neither the intruder nor the drone's own EC
    transponder is relayed any more, its keep-alives go on. Before, the drone stayed protected
    with nobody hearing its airspace; now, once the grid has not heard the drone itself for
    ``deconflict.transponder_silent_s`` (4 s here), it is unprotected, naming its transponder."""
    stack.env["DACM_DECONFLICT__TRANSPONDER_SILENT_S"] = "4"
    sc = head_on(0.0, encounter_s=ENCOUNTER_S)
    stations = [{"id": STATION, "key": KEYS[STATION], "lat": sc.start[0], "lon": sc.start[1], "range_m": 20_000}]
    run = fly(stack, lambda run: None, done=held_and_unprotected, stations=stations,
              feed_until_s=FAULT_AT_S, vehicle_feed_until_s=FAULT_AT_S)
    said = [a for a in run.unprotected_after_fault() if "transponder" in a.reason]
    assert said, [(a.level, a.reason) for a in run.alerts]
    delay = said[0].t - run.fault_t
    assert 3.0 <= delay <= 4.0 + SAY_WITHIN_S, f"said after {delay:.2f} s: {said[0].reason}"
    assert "the grid has not heard the drone's own transponder EC0A01 for" in said[0].reason, said[0].reason
    before = [a for a in run.alerts if a.level == "unprotected" and a.t < run.fault_t]
    assert not before, [(a.t - run.fault_t, a.reason) for a in before]  # heard, it was protected
    assert run.losses_while_protected() == []
    assert_safe_state_carried_out(run, said_after_s=4.0 + SAY_WITHIN_S)
    report("the only station over the drone goes deaf (the drone's own transponder unheard; "
           "transponder_silent_s 4)", run, said[0])


@pytest.mark.timeout(150)
def test_a_drone_the_grid_never_hears_is_said_once_it_has_flown_transponder_silent_s(stack: Stack, cont) -> None:
    """The drone's own EC transponder is registered but never relayed (its stations deaf since
    before take-off, out of their range, or its transponder off): the silence check above had
    nothing to time from and left it protected for the whole flight. Now, once it has flown
    ``deconflict.transponder_silent_s`` (4 s here) without the grid hearing it, it is
    unprotected, naming its transponder, and the safe state is carried out."""
    stack.env["DACM_DECONFLICT__TRANSPONDER_SILENT_S"] = "4"
    run = fly(stack, lambda run: None, vehicle_feeds=False, done=held_and_unprotected)
    said = [a for a in run.alerts if a.level == "unprotected" and "never heard" in a.reason]
    assert said, [(a.level, a.reason) for a in run.alerts]
    after = said[0].t - run.t0  # from take-off: seen flying, 4 s, then said
    assert 4.0 <= after <= 4.0 + TAKEOFF_SEEN_S + SAY_WITHIN_S, f"said {after:.2f} s after take-off: {said[0].reason}"
    assert "the grid has never heard the drone's own transponder EC0A01 in" in said[0].reason, said[0].reason
    assert run.losses_while_protected() == []
    assert_safe_state_carried_out(run, said_after_s=max(after - FAULT_AT_S, 0.0))  # (timed from the fault)
    report("the drone's own transponder never heard by the grid (transponder_silent_s 4)", run, said[0])


def faketime(tmp_path) -> tuple:
    """(the offset file, the environment) for a process whose wall clock the test steps by
    rewriting the file ("+2", "-30"): libfaketime preloaded, monotonic time left alone, as an
    NTP step leaves it."""
    from pathlib import Path

    import libfaketime

    offset = tmp_path / "faketime"
    offset.write_text("+0\n")
    lib = Path(libfaketime.__file__).parent / "vendor" / "libfaketime" / "src" / "libfaketime.so.1"
    assert lib.exists(), lib
    return offset, {"LD_PRELOAD": str(lib), "FAKETIME_TIMESTAMP_FILE": str(offset), "FAKETIME_NO_CACHE": "1",
                    "FAKETIME_DONT_FAKE_MONOTONIC": "1"}


@pytest.mark.timeout(150)
def test_a_link_agent_whose_clock_jumps_ahead_is_said(stack: Stack, cont, tmp_path) -> None:
    """The link agent's host clock steps 2 s ahead mid-flight (a real process: libfaketime
    preloaded, its offset read from a file the test rewrites; monotonic time untouched, as an
    NTP step leaves it). Its telemetry, stamped by that clock, would make a stale position look
    fresh and put the drone 2 s behind itself on its track: unprotected, naming the clock."""
    offset, env = faketime(tmp_path)
    run = fly(stack, lambda run: offset.write_text("+2\n"), done=held_and_unprotected, link_env=env)
    said = said_in_time(run, "link agent of adv-drone: its clock 2.0 s ahead of deconflict's")
    # The agent's own timers run on the monotonic clock: the step neither loses the autopilot
    # nor trips its dead-man's switch early (its wall clock did both, 2.5 s "heartbeat age").
    assert not [a for a in run.alerts if a.level == "link_lost"], [(a.level, a.reason) for a in run.alerts]
    assert run.safe_state_acks()[0].t >= said.t + SAFE_AFTER_S - 0.5, (said.t, run.safe_state_acks()[0].t)
    assert run.losses_while_protected() == []
    # The agent stamps its acks by its own clock, 2 s ahead of the test's: 2 s more allowed (a
    # fresh-clone run under load once took 4.1 s, stamped 6.1 s, against the 6 s allowed).
    assert_safe_state_carried_out(run, said_after_s=2.0 + 2.0)
    report("the link agent's clock steps 2 s ahead (libfaketime)", run, said)


@pytest.mark.timeout(150)
def test_a_link_agent_whose_clock_steps_back_keeps_its_heartbeats_link_states_and_retries(stack: Stack, cont,
                                                                                          tmp_path) -> None:
    """The link agent's host clock steps 30 s back mid-flight (libfaketime as above). Its loop
    timed the heartbeats to the autopilot and its link states on the wall clock: both stopped
    for as long as the step (30 s here; an hour's step, an hour), and with them every command
    retry. Now they are timed on the monotonic clock: the link states go on twice a second,
    deconflict says the agent's stamps 30 s behind, and the safe state (the agent's own, since
    deconflict's commands now look 30 s ahead of its clock and are refused) is carried out."""
    offset, env = faketime(tmp_path)
    # (its telemetry is stamped 30 s back from the step on: little of it is later than take-off)
    behind = "link agent of adv-drone: its stamps 30."

    def clock_said(run: Run) -> list[float]:
        return [rx - run.fault_t for rx, p in run.statuses if rx > run.fault_t and behind in p.causes.get(DRONE, "")]

    run = fly(stack, lambda run: offset.write_text("-30\n"), link_env=env, min_telemetry=5,
              done=lambda run: held_and_unprotected(run) and bool(clock_said(run)))
    # First said: deconflict's heartbeats, 30 s ahead of the agent's clock now, are refused and
    # not echoed; the clock itself once its least lag over 10 s shows it.
    echo = [a for a in run.unprotected_after_fault() if "the link agent echoed no heartbeat" in a.reason]
    assert echo and echo[0].t - run.fault_t <= 2.0 + SAY_WITHIN_S, [(a.level, a.reason) for a in run.alerts]
    said = echo[0]
    assert clock_said(run) and clock_said(run)[0] <= 10.0 + SAY_WITHIN_S, [p.causes for _rx, p in run.statuses[-2:]]
    arrived = [rx for rx, st in run.links if rx > run.fault_t and st.t < rx - 25.0]  # stamped by the stepped clock
    assert arrived and arrived[-1] > run.fault_t + 8.0, (len(run.links), arrived[-3:])
    gaps = np.diff([run.fault_t, *arrived])
    assert gaps.max() < 1.5, f"link states stopped for {gaps.max():.1f} s after the step"
    assert run.losses_while_protected() == []
    assert_safe_state_carried_out(run, said_after_s=SAFE_AFTER_S + SAY_WITHIN_S)
    report("the link agent's clock steps 30 s back (libfaketime)", run, said)


@pytest.mark.timeout(150)
def test_a_killed_deconflict_is_said_by_the_api_and_the_link_agent_holds(stack: Stack, cont) -> None:
    # No deconflict, no status saying protected: done once the drone has come to rest in its hold.
    run = fly(stack, kill("deconflict"),
              done=lambda r: bool(r.safe_state_acks()) and time.time() > r.safe_state_acks()[0].t + HOLD_SETTLE_S)
    said = said_in_time(run, "no deconflict has judged it")
    assert run.losses_while_protected() == []
    assert_safe_state_carried_out(run)
    assert any(a.level == "safe_state" and "link agent puts the drone" in a.reason for a in run.alerts)
    report("deconflict killed", run, said)


@pytest.mark.timeout(150)
def test_a_frozen_deconflict_holds_the_drone_and_sends_it_on_when_it_thaws(stack: Stack, cont) -> None:
    run = fly(stack, pause("deconflict"),
              heal=(7.0, lambda r: r.stack.procs["deconflict"].send_signal(signal.SIGCONT)))
    said = said_in_time(run, "no deconflict has judged it")
    assert run.losses_while_protected() == []
    acks = run.safe_state_acks()
    assert acks and acks[0].t < run.healed_t, "held before deconflict came back"
    # Back: protected again, and sent on (a resume to its route, or the avoidance the intruder
    # now needs), never from the stale picture of the first cycle after the thaw.
    back = [a for a in run.alerts if a.level == "protected" and a.t > run.healed_t]
    assert back, [(a.level, a.reason) for a in run.alerts]
    moved = [a for a in run.acks if a.t > run.healed_t and a.result == "accepted" and not a.id.startswith("deadman-")]
    assert moved, "the held drone was not sent on"
    lines = run.stack.log("deconflict").splitlines()
    lapse = max(i for i, line in enumerate(lines) if "level_=unprotected" in line)
    restored = next(i for i, line in enumerate(lines) if i > lapse and "level_=protected" in line)
    assert not [line for line in lines[lapse:restored] if "msg=command " in line], "sent from a stale picture"
    report("deconflict frozen (SIGSTOP), thawed 7 s later", run, said)


@pytest.mark.timeout(150)
def test_a_frozen_autopilot_link_is_said(stack: Stack, cont) -> None:
    """The drone's telemetry stops (its simulated autopilot frozen): no position, no link.
    Nothing on the ground can move it then; the autopilot's own GCS failsafe must."""
    run = fly(stack, pause("vehicle"), min_telemetry=10)
    said = said_in_time(run, "no fresh twin of the drone")
    assert run.losses_while_protected() == []
    report("autopilot frozen (telemetry stops)", run, said)


@pytest.mark.timeout(150)
def test_an_autopilot_that_loses_its_position_is_said(stack: Stack, cont) -> None:
    """As in a reboot: GLOBAL_POSITION_INT says lat 0, lon 0 for 6 s. The agent publishes none of
    it (the twin was dragged across 70 tiles before), and the drone is unprotected for it."""
    run = fly(stack, lambda r: r.stack.procs["vehicle"].send_signal(signal.SIGUSR1))
    said = said_in_time(run, "no valid position: lat 0, lon 0")
    assert all(abs(t.lat - 47.4) < 0.1 for t in run.telemetry), "a 0/0 position was published"
    assert run.losses_while_protected() == []
    report("autopilot position lost (lat 0, lon 0)", run, said)


# -- attacks that must change nothing -------------------------------------------------------------
def poisoned_seq(run: Run) -> None:
    """A validly signed command with seq 2**62 (a leaked key, or a clock jump on the sender)."""
    session = run.stack.session()
    now = time.time()
    cmd = sign(Command(id="poison-1", drone=DRONE, seq=2**62, t=now, expires=now + 5, type="speed",
                       speed_ms=1.0), drone_key(run.stack.secret, DRONE, registration(run)))
    session.put(Keys().cmd(DRONE), encode(cmd))
    future = sign(Command(id="poison-2", drone=DRONE, seq=command_seq(now + 3600), t=now + 3600,
                          expires=now + 3605, type="speed", speed_ms=1.0),
                  drone_key(run.stack.secret, DRONE, registration(run)))
    session.put(Keys().cmd(DRONE), encode(future))


def registration(run: Run) -> str:
    import sqlite3

    with sqlite3.connect(run.stack.db) as db:
        return db.execute("SELECT registration FROM drones WHERE id = ?", (DRONE,)).fetchone()[0]


def rogue_station(run: Run) -> None:
    """A registered station (its own key) that stamps the intruder 3 s ahead, and one that
    puts it 4 km away: neither may win the merge."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    intruder = run.scenario.intruder
    end = time.time() + 6.0
    while time.time() < end:
        now = time.time()
        lat, lon, alt = intruder.position(now + 3.0)
        ahead = format_record(now + 3.0, intruder.id, "ADB", lat, lon, alt / 0.3048, 270.0, 39.0, "INTRUDR")
        lat, lon, alt = intruder.position(now)
        off = format_record(now, intruder.id, "ADB", lat + 0.036, lon, alt / 0.3048, 270.0, 39.0, "INTRUDR")
        for line in (ahead, off):
            sock.sendto(seal(ROGUE, bytes.fromhex(KEYS[ROGUE]), line.encode(), now),
                        ("127.0.0.1", run.stack.udp_port))
        # And forged plain datagrams claiming to be the station (by source address).
        sock.sendto(f"{now:.3f}, {intruder.id}, ADB, 10.0, 10.0, 3000, 0, 100, X".encode(),
                    ("127.0.0.1", run.stack.udp_port))
        time.sleep(0.25)
    sock.close()


@pytest.mark.timeout(150)
@pytest.mark.parametrize("case, attack", [("command with seq 2**62 and one an hour ahead", poisoned_seq),
                                          ("rogue station: future stamps, 4 km off; forged datagrams",
                                           rogue_station)])
def test_attacks_change_nothing(stack: Stack, case, attack) -> None:
    run = fly(stack, attack)
    assert run.min_sep > SEPARATION_M, f"closest approach {run.min_sep:.1f} m"
    assert run.losses_while_protected() == []
    assert not run.unprotected_after_fault() and not run.safe_state_acks(), run.alerts
    if attack is poisoned_seq:
        assert {a.id: a.result for a in run.acks if a.id.startswith("poison")} == {
            "poison-1": "future", "poison-2": "future"}
    else:  # the rogue's reports were refused and counted against it, the honest one's were not
        rogue, grid = station_health(run, ROGUE), station_health(run, STATION)
        assert rogue["implausible"] > 10 and rogue["accepted"] == 0, rogue
        assert grid["implausible"] == 0 and grid["accepted"] > 20, grid
    report(case, run, None)


def station_health(run: Run, station: str) -> dict:
    from services.common.session import get_all

    session = run.stack.session()
    for _key, payload in get_all(session, Keys().ingest_status(), 3.0):
        for st in json.loads(payload)["stations"]:
            if st["id"] == station:
                return st
    raise AssertionError(f"no status of {station}")
