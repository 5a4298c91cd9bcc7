"""The sharded layout over three hosts (network namespaces, veth links, mutual TLS, access
control): two deconflict shards, each an active and a standby, on different hosts; two ingest
instances with every station dual-homed. Two drones fly head-on across the border between the
shards' regions, and the faults come one after the other in d1's one manoeuvre:

1. before the encounter one ingest is frozen (SIGSTOP), woken 5 s later with a backlog, and
   SIGKILLed;
2. the active of the west shard is SIGKILLed at the first avoidance: its standby goes on;
3. d1, still manoeuvring, is handed to the east shard, whose active is then frozen (SIGSTOP):
   its standby takes over within the lease, and the frozen one, woken 2 s later, is fenced;
4. the whole east group is SIGKILLed and two new instances started (a cold restart): they take
   d1's manoeuvre from its published state and bring it back to its route.

The encounter is decided once and kept apart, both drones are handed to the other shard as
they cross, and until the freeze no drone is without protection for more than 1.5 s (statuses
come twice a second); each later fault's gap is bounded and printed.

    a: router, ingest-1, tracker          b: router, ingest-2, deconflict west (active, standby)
    c: router, deconflict east (active, standby), api, link agents, vehicles, watch
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import time
from datetime import UTC, datetime

import httpx
import pytest

from services.common.geodesy import haversine_m
from services.common.routes import route_arg
from services.supervisor import wait_http
from tests.netns import API_PORT, LEASE_MS, UDP_PORT, Hosts, available, longest_gap
from tests.test_deconflict_shards_live import (
    ALT,
    DELAY_S,
    EAST,
    HALF_M,
    LAT,
    SPEED,
    TILE,
    WEST,
    ends,
    register,
)
from tests.test_e2e_head_on import SEPARATION_M

DRONES = ["shard-d1", "shard-d2"]
MAX_UNPROTECTED_S = 1.0
"""The issue's bound for a SIGKILL of any one process. Statuses come at most 0.5 s apart (0.4 s
at 5 Hz cycles: services.deconflict.service.STATUS_PERIOD_S): a takeover or handoff that costs
one status leaves 0.8 s (measured here 0.47-0.58 s)."""

reason = available()
pytestmark = [pytest.mark.timeout(300),
              pytest.mark.skipif(reason is not None and os.environ.get("DACM_NETNS_OPTIONAL") == "1",
                                 reason=f"multi-host tests: {reason}")]


EAST_GROUP = ("deconflict-east-1", "deconflict-east-2")
COLD_GROUP = ("deconflict-east-3", "deconflict-east-4")
"""The east group started again from nothing (its first two SIGKILLed together)."""
MAX_FROZEN_S = LEASE_MS / 1000 + 1.5
"""A frozen active is deposed once its lease runs out; one status and one cycle more."""
MAX_COLD_S = 8.0
"""A whole group down: the new processes start (imports, fabric, TLS), claim and restore."""


def log_time(line: str) -> float:
    stamp = re.search(r"^ts=(\S+)Z", line).group(1)
    return datetime.fromisoformat(stamp).replace(tzinfo=UTC).timestamp()


def took_over(text: str, since: float) -> float | None:
    """When this instance's log says it became active at or after ``since`` (None: not yet)."""
    times = [log_time(ln) for ln in text.splitlines() if "became active" in ln]
    return next((t for t in times if t >= since - 0.05), None)


def truth(path) -> list[tuple[float, float, float, float]]:
    out = []
    for line in path.read_text().splitlines():
        parts = line.strip().split(",")
        if len(parts) == 4:
            out.append(tuple(float(p) for p in parts))
    return out


def closest(a: list, b: list) -> float:
    best, j = math.inf, 0
    for t, lat, lon, alt in a:
        while j + 1 < len(b) and abs(b[j + 1][0] - t) <= abs(b[j][0] - t):
            j += 1
        if abs(b[j][0] - t) < 0.2:
            best = min(best, math.hypot(float(haversine_m(lat, lon, b[j][1], b[j][2])), alt - b[j][3]))
    return best


SETTLED_S = 6.0
"""How long the run goes on once d1 has resumed its mission after the cold restart (and d2 is
handed to the west shard): its statuses, alerts and acknowledgements are all seen within it."""


def resumed_after_cold(got: list[dict], hosts: Hosts, cold_t: float) -> bool:
    """Whether d1's resume, sent after the cold restart, was accepted ``SETTLED_S`` ago and d2
    has been taken by the west shard."""
    accepted = {r["id"] for r in got if r["kind"] == "cmd_ack" and r["result"] == "accepted"}
    resumed = [c["rx"] for c in got if c["kind"] == "cmd" and c["drone"] == DRONES[0] and c["type"] == "resume"
               and c["rx"] > cold_t and c["id"] in accepted]
    west_log = "".join(hosts.log(n) for n in ("deconflict-west-1", "deconflict-west-2"))
    return bool(resumed) and time.time() > resumed[-1] + SETTLED_S \
        and re.search(rf'msg="drone taken" drone={DRONES[1]}\b', west_log) is not None


def test_two_shards_on_two_hosts_decide_once_fail_over_and_hand_over(tmp_path) -> None:
    if reason is not None:
        pytest.fail(f"the multi-host harness cannot run: {reason} (DACM_NETNS_OPTIONAL=1 skips it)")
    hosts = Hosts(tmp_path, DRONES)
    grid = {"DACM_GRID__TILE_DEG": str(TILE)}
    key = "c3" * 32  # the station's datagrams are sealed (services/ingest/datagram_auth.py)

    def stations(via: str) -> str:
        return json.dumps([{"id": "site-c", "source": via, "key": key, "lat": LAT, "lon": 8.51, "range_m": 50_000}])
    try:
        hosts.up()
        hosts.make_security()
        for h in "abc":
            hosts.start_router(h)
        for h in "abc":
            hosts.wait_log(f"router-{h}", "router running")
        for host, name in (("a", "ingest-1"), ("b", "ingest-2")):  # one station, heard by both
            hosts.start(host, name, "ingest", "ingest", env={
                **grid, "DACM_INGEST__UDP_HOST": "0.0.0.0", "DACM_INGEST__UDP_PORT": str(UDP_PORT),
                "DACM_INGEST__STATIONS": stations(hosts.address("c", host))})
        hosts.start("a", "tracker", "tracker", "tracker", env=grid)
        shards = {"west": ("b", WEST), "east": ("c", EAST)}
        for side, (host, region) in shards.items():
            for k in (1, 2):
                hosts.start(host, f"deconflict-{side}-{k}", "deconflict", "deconflict", "--regions", region,
                            env=grid)
                time.sleep(0.5)  # the first of a group claims it
        watch = tmp_path / "watch.jsonl"
        hosts.start("c", "watch", "monitor", "watch", "--out", str(watch), env=grid)
        hosts.start("c", "api", "api", "api", "--host", "0.0.0.0", "--port", str(API_PORT), env=grid)
        api = f"http://{hosts.mgmt_c}:{API_PORT}"
        try:
            wait_http(f"{api}/v1/health")
        except TimeoutError as err:
            raise AssertionError(hosts.log("api")) from err
        made = json.loads(hosts.run("c", "api", "admin", "create-operator", "shards-operator"))
        admin = json.loads(hosts.run("c", "api", "admin", "create-operator", "shards-admin", "--role", "admin"))
        r = httpx.patch(f"{api}/v1/operators/{made['operator_id']}", json={"max_priority": 1},
                        headers={"Authorization": f"Bearer {admin['api_key']}"}, timeout=10)
        assert r.status_code == 200, r.text
        http = httpx.Client(base_url=api, headers={"Authorization": f"Bearer {made['api_key']}"}, timeout=10)
        (wlat, wlon), (elat, elon) = ends()
        routes = {DRONES[0]: [(wlat, wlon, ALT), (elat, elon, ALT)], DRONES[1]: [(elat, elon, ALT), (wlat, wlon, ALT)]}
        t0 = time.time() + DELAY_S + 4.0
        feeds = f"{hosts.address('a', 'c')}:{UDP_PORT},{hosts.address('b', 'c')}:{UDP_PORT}"  # dual-homed
        for k, (drone, route) in enumerate(routes.items(), start=1):
            register(http, drone, f"EC770{k}", route, k - 1)
            lat, lon, alt = route[0]
            port = 14570 + k
            hosts.start("c", f"vehicle-{drone}", "monitor", "sim", "vehicle", "--mavlink", f"udpin:127.0.0.1:{port}",
                        "--lat", str(lat), "--lon", str(lon), "--alt", str(alt), "--route", route_arg(route),
                        "--speed", str(SPEED), "--feed", feeds, "--transponder", f"EC770{k}",
                        "--start-at", str(t0), "--truth-log", str(tmp_path / f"truth-{drone}.csv"),
                        "--seal", f"site-c:{key}")
            hosts.start("c", f"link-{drone}", f"link-{drone}", "link", "--drone", drone,
                        "--mavlink", f"udpout:127.0.0.1:{port}", env=grid)

        def rows() -> list[dict]:
            text = watch.read_text() if watch.exists() else ""
            return [json.loads(line) for line in text.splitlines() if line.strip()]

        done: dict = {}
        end = t0 + 2 * HALF_M / SPEED + 35.0
        while time.time() < end:
            time.sleep(0.5)
            now = time.time()
            # ingest-1 frozen, woken 5 s later with a socket full of old datagrams (refused as
            # late, not merged), then killed: the dual-homed stations' copies through ingest-2
            # keep the picture whole throughout.
            for fault, at, sig in (("ingest-frozen", 3.0, signal.SIGSTOP), ("ingest-woken", 8.0, signal.SIGCONT),
                                   ("ingest", 11.0, signal.SIGKILL)):
                if fault not in done and now > t0 + at:
                    hosts.send("ingest-1", sig)
                    done[fault] = now
            if "deconflict" not in done:
                got = rows()
                first = next((c for c in got if c["kind"] == "cmd" and c["drone"] == DRONES[0]
                              and c["type"] == "reposition"), None)
                if first is not None:
                    # The west shard's active: the one that signed it (its epoch is its claim's).
                    west = [n for n in ("deconflict-west-1", "deconflict-west-2")
                            if re.search(rf"became active.* epoch={first['epoch']}\b", hosts.log(n))]
                    assert west, "the avoidance came from no west active"
                    hosts.send(west[0], signal.SIGKILL)
                    done["deconflict"] = (west[0], now, first["epoch"])
            elif "freeze" not in done:
                # d1, mid-manoeuvre, handed to the east shard: its active is frozen.
                for name in EAST_GROUP:
                    taken = re.search(rf'^.*msg="drone taken" drone={DRONES[0]}\b.* epoch=(\d+)', hosts.log(name), re.M)
                    if taken and now > log_time(taken.group(0)) + 2.0:  # its statuses list d1 by then
                        hosts.send(name, signal.SIGSTOP)
                        done["freeze"] = (name, now, int(taken.group(1)))
                        break
            elif "thaw" not in done:
                frozen, frozen_t, _ = done["freeze"]
                other = next(n for n in EAST_GROUP if n != frozen)
                if "takeover" not in done and took_over(hosts.log(other), frozen_t):
                    done["takeover"] = (other, took_over(hosts.log(other), frozen_t))
                if "takeover" in done and now > done["takeover"][1] + 2.0:
                    hosts.send(frozen, signal.SIGCONT)  # it wakes deposed: what it sends is fenced
                    done["thaw"] = now
            elif "cold" not in done and now > done["thaw"] + 2.0:
                # The whole east group at once, still mid-manoeuvre: a cold restart.
                for name in EAST_GROUP:
                    hosts.send(name, signal.SIGKILL)
                done["cold"] = now
                for name in COLD_GROUP:
                    hosts.start("c", name, "deconflict", "deconflict", "--regions", EAST, env=grid)
                    time.sleep(0.5)
            elif "cold" in done and resumed_after_cold(rows(), hosts, done["cold"]):
                break  # all the test reads has happened: the rest of the routes adds nothing
        end = min(end, time.time())
        got = rows()
    finally:
        hosts.close()
    assert "deconflict" in done, "d1 never avoided"
    victim, killed_t, old_epoch = done["deconflict"]
    survivor = next(n for n in ("deconflict-west-1", "deconflict-west-2") if n != victim)
    lines = [ln for ln in hosts.log(survivor).splitlines() if "became active" in ln]
    assert lines and re.search(rf"{DRONES[0]}:(manoeuvring|returning)", lines[-1]), lines  # it took the manoeuvre
    takeover = log_time(lines[-1]) - killed_t
    print(f"\nwest active SIGKILLed: its standby active {takeover:.2f} s later")
    assert takeover <= 1.0, takeover
    # Separation, from the vehicles' own truth.
    sep = closest(truth(tmp_path / f"truth-{DRONES[0]}.csv"), truth(tmp_path / f"truth-{DRONES[1]}.csv"))
    conflict = [c for c in got if c["kind"] == "cmd" and c["type"] == "reposition" and c["reason"].startswith("conflict")]
    turners = sorted({c["drone"] for c in conflict})
    print(f"\nsharded over three hosts: closest approach {sep:.1f} m, avoided by {turners}")
    assert sep > SEPARATION_M, sep
    assert turners == [DRONES[0]], turners
    # Handoffs: each drone to the other shard, nothing fenced, the manoeuvre's return accepted.
    west_log = "".join(hosts.log(n) for n in ("deconflict-west-1", "deconflict-west-2"))
    east_log = "".join(hosts.log(n) for n in ("deconflict-east-1", "deconflict-east-2"))
    assert re.search(rf'msg="drone taken" drone={DRONES[0]}\b', east_log), east_log[-2000:]
    assert re.search(rf'msg="drone taken" drone={DRONES[1]}\b', west_log), west_log[-2000:]
    assert {"freeze", "takeover", "thaw", "cold"} <= set(done), sorted(done)
    frozen, frozen_t, frozen_epoch = done["freeze"]
    successor, takeover_t = done["takeover"]
    results = {r["id"]: r["result"] for r in got if r["kind"] == "cmd_ack"}
    stale = [c for c in got if c["kind"] == "cmd" and c["drone"] == DRONES[0] and c["epoch"] <= frozen_epoch
             and c["rx"] > takeover_t]
    """What the frozen east active sent once woken, deposed: each may only be fenced."""
    fenced = [c["id"] for c in got if c["kind"] == "cmd" and results.get(c["id"]) == "fenced"]
    assert set(fenced) <= {c["id"] for c in stale}, fenced
    after = [c for c in got if c["kind"] == "cmd" and c["drone"] == DRONES[0] and c["epoch"] > old_epoch
             and c not in stale]
    assert after and all(results.get(c["id"]) == "accepted" for c in after), [(c["type"], results.get(c["id"])) for c in after]
    # Protection: each drone listed protected by some instance, never more than 1.5 s apart,
    # from its first listing to the freeze (the ingest kill, the takeover, two handoffs), and
    # the west shard's d2 to the end (the east shard's faults are not its).
    cold_t = done["cold"]
    statuses = [r for r in got if r["kind"] == "protection"]
    seen = {d: [r["rx"] for r in statuses if d in r.get("protected", [])] for d in DRONES}
    for drone, until in ((DRONES[0], frozen_t), (DRONES[1], time.time())):
        assert seen[drone], f"{drone} never protected"
        first = next((t for t in seen[drone] if t >= t0), until)  # from its first listing (it starts at t0)
        longest = longest_gap(seen[drone], first, min(until, seen[drone][-1]))
        print(f"{drone}: longest without a protected status {longest:.2f} s (to {'the freeze' if drone == DRONES[0] else 'the end'})")
        assert longest <= MAX_UNPROTECTED_S, (drone, longest)
    before = [r for r in got if r["kind"] == "alert" and r["level"] == "unprotected" and r["rx"] < frozen_t]
    assert not before, [(a["drone"], a["reason"]) for a in before]
    # The east active frozen with d1 mid-manoeuvre: its standby takes over within the lease,
    # goes on with the manoeuvre, and the frozen one, woken, commands nobody.
    line = next(ln for ln in hosts.log(successor).splitlines() if "became active" in ln and log_time(ln) >= takeover_t - 0.05)
    assert re.search(rf"{DRONES[0]}:(manoeuvring|returning)", line), line
    print(f"east active frozen: its standby active {takeover_t - frozen_t:.2f} s later")
    assert takeover_t - frozen_t <= MAX_FROZEN_S, takeover_t - frozen_t
    frozen_gap = longest_gap(seen[DRONES[0]], frozen_t, cold_t)
    print(f"{DRONES[0]}: longest without a protected status, frozen active to the cold restart {frozen_gap:.2f} s")
    assert frozen_gap <= MAX_FROZEN_S + 0.5, frozen_gap
    # Woken, it saw its own pause and held until it heard its group: no alert, status or
    # command of a deposed active (the link agent would fence the commands; operators would
    # read the rest).
    woken = hosts.log(frozen).split('msg="paused: acts again once it has heard its group"', 1)
    assert len(woken) == 2, hosts.log(frozen)[-3000:]
    assert "standing by: a newer epoch holds the group" in woken[1], woken[1][:3000]
    assert "msg=alert" not in woken[1].split("standing by")[0], woken[1][:3000]
    assert not [c for c in stale if results.get(c["id"]) == "accepted"], [(c["type"], results.get(c["id"])) for c in stale]
    # The cold restart: the new group takes d1 from its published state (not from scratch),
    # the api says it was unprotected meanwhile and protected again, and d1 returns to its route.
    restored = next((ln for name in COLD_GROUP for ln in hosts.log(name).splitlines() if "became active" in ln), "")
    assert re.search(rf"drones_restored=[1-9].*{DRONES[0]}:(manoeuvring|returning)", restored), restored
    cold_gap = longest_gap(seen[DRONES[0]], cold_t - 1.0, end)
    print(f"{DRONES[0]}: whole east group SIGKILLed and started again: {cold_gap:.2f} s without a protected status")
    assert cold_gap <= MAX_COLD_S, cold_gap
    levels = [a["level"] for a in got if a["kind"] == "alert" and a["drone"] == DRONES[0] and a["rx"] >= cold_t
              and a["level"] in ("protected", "unprotected")]
    assert "unprotected" in levels and "protected" in levels[levels.index("unprotected"):], levels
    resumes = [c for c in got if c["kind"] == "cmd" and c["drone"] == DRONES[0] and c["type"] == "resume"]
    assert resumes and resumes[-1]["rx"] > cold_t and results.get(resumes[-1]["id"]) == "accepted", \
        [(c["type"], c["rx"] - cold_t, results.get(c["id"])) for c in got if c["kind"] == "cmd" and c["drone"] == DRONES[0]]
