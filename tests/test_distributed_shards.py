"""The sharded layout over three hosts (network namespaces, veth links, mutual TLS, access
control): two deconflict shards, each an active and a standby, on different hosts; two ingest
instances with every station dual-homed. Two drones fly head-on across the border between the
shards' regions; one ingest is SIGKILLed before the encounter and the active of the west shard
at the first avoidance. The encounter is decided once and kept apart, the standby goes on with
the manoeuvre, both drones are handed to the other shard as they cross, and no drone is left
without protection for more than 1.5 s (statuses come twice a second).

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
from tests.netns import API_PORT, UDP_PORT, Hosts, available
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
MAX_UNPROTECTED_S = 1.5
"""Statuses come every 0.5 s: a takeover or handoff that costs one status is 1.0 s apart."""

reason = available()
pytestmark = [pytest.mark.timeout(300),
              pytest.mark.skipif(reason is not None and os.environ.get("DACM_NETNS_OPTIONAL") == "1",
                                 reason=f"multi-host tests: {reason}")]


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
        end = t0 + 2 * HALF_M / SPEED + 25.0
        while time.time() < end:
            time.sleep(0.5)
            if "ingest" not in done and time.time() > t0 + 3.0:
                hosts.send("ingest-1", signal.SIGKILL)
                done["ingest"] = time.time()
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
                    done["deconflict"] = (west[0], time.time(), first["epoch"])
        got = rows()
    finally:
        hosts.close()
    assert "deconflict" in done, "d1 never avoided"
    victim, killed_t, old_epoch = done["deconflict"]
    survivor = next(n for n in ("deconflict-west-1", "deconflict-west-2") if n != victim)
    lines = [ln for ln in hosts.log(survivor).splitlines() if "became active" in ln]
    assert lines and re.search(rf"{DRONES[0]}:(manoeuvring|returning)", lines[-1]), lines  # it took the manoeuvre
    became = re.search(r"^ts=(\S+)Z", lines[-1])
    takeover = datetime.fromisoformat(became.group(1)).replace(tzinfo=UTC).timestamp() - killed_t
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
    results = {r["id"]: r["result"] for r in got if r["kind"] == "cmd_ack"}
    assert "fenced" not in results.values()
    after = [c for c in got if c["kind"] == "cmd" and c["drone"] == DRONES[0] and c["epoch"] > old_epoch]
    assert after and all(results.get(c["id"]) == "accepted" for c in after), [(c["type"], results.get(c["id"])) for c in after]
    # Protection: each drone listed protected by some instance, never more than 1.5 s apart,
    # from its first listing to the end of the run (the ingest kill, the takeover, two handoffs).
    statuses = [r for r in got if r["kind"] == "protection"]
    for drone in DRONES:
        seen = [r["rx"] for r in statuses if drone in r.get("protected", [])]
        assert seen, f"{drone} never protected"
        inside = [t for t in seen if t >= t0]
        gap = max(b - a for a, b in zip(inside, inside[1:], strict=False))
        print(f"{drone}: longest without a protected status {gap:.2f} s")
        assert gap <= MAX_UNPROTECTED_S, (drone, gap)
    unprotected = [r for r in got if r["kind"] == "alert" and r["level"] == "unprotected"]
    assert not unprotected, [(a["drone"], a["reason"]) for a in unprotected]
