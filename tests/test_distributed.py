"""The whole system over three hosts (network namespaces, veth links, mutual TLS, access
control), end to end, then under faults: each must leave no flying registered drone
unprotected for more than 3 s, and raise the alerts that say what happened.

One fabric for the module (it takes ~20 s to come up); the tests run in order on
one timeline: the head-on encounter first, then one fault after the other.
What "protected" means is the deconflict service's own status (fresh twin and
command link up, twice a second), read by ``dacm watch`` on host b.
"""

from __future__ import annotations

import json
import os
import signal
import time

import httpx
import pytest
import zenoh

from services.common.acl import access_control
from services.common.auth import command_seq, drone_key, sign
from services.common.config import TlsConfig
from services.common.routes import route_arg
from services.common.schemas import Command, encode
from services.common.session import _config as session_config
from services.sim.scenario import head_on
from services.supervisor import wait_http
from tests.netns import API_PORT, ROUTER_PORT, UDP_PORT, Hosts, available, longest_gap

DRONE = "mesh-d1"
TRANSPONDER = "EC7701"
ENCOUNTER_S = 25.0
MAX_UNPROTECTED_S = 3.0
ONE_PROCESS_KILLED_S = 1.0
"""The issue's bound for a SIGKILL of any one process (measured 0.43 s), also held by a cut
link the mesh routes around (0.43 s); a restarted router (2.8 s) gets MAX_UNPROTECTED_S."""

reason = available()
pytestmark = [pytest.mark.timeout(240),
              pytest.mark.skipif(reason is not None and os.environ.get("DACM_NETNS_OPTIONAL") == "1",
                                 reason=f"multi-host tests: {reason}")]


STATION_KEYS = {"site-a": "a1" * 32, "site-c": "c3" * 32}
"""Each station authenticates its datagrams (services/ingest/datagram_auth.py)."""


@pytest.fixture(scope="module")
def mesh(tmp_path_factory):
    if reason is not None:
        pytest.fail(f"the multi-host harness cannot run: {reason} (DACM_NETNS_OPTIONAL=1 skips it)")
    work = tmp_path_factory.mktemp("mesh")
    hosts = Hosts(work, [DRONE])
    try:
        hosts.up()
        hosts.make_security()
        for h in "abc":
            hosts.start_router(h)
        for h in "abc":
            hosts.wait_log(f"router-{h}", "router running")
        hosts.start("a", "ingest", "ingest", "ingest", env={
            "DACM_INGEST__UDP_HOST": "0.0.0.0", "DACM_INGEST__UDP_PORT": str(UDP_PORT),
            "DACM_INGEST__STATIONS": json.dumps([
                # Both hear the head-on scenario's airspace (it starts at 47.40, 8.50).
                {"id": "site-a", "source": "127.0.0.1", "key": STATION_KEYS["site-a"],
                 "lat": 47.40, "lon": 8.45, "range_m": 50_000},
                {"id": "site-c", "source": hosts.address("c", "a"), "key": STATION_KEYS["site-c"],
                 "lat": 47.45, "lon": 8.55, "range_m": 50_000}])})
        hosts.start("b", "tracker-1", "tracker", "tracker")
        time.sleep(1.0)  # the first shard is the older one: it becomes the active one
        hosts.start("b", "tracker-2", "tracker", "tracker")
        hosts.start("b", "deconflict", "deconflict", "deconflict")
        watch = work / "watch.jsonl"
        hosts.start("b", "watch", "monitor", "watch", "--out", str(watch))
        hosts.start("c", "api", "api", "api", "--host", "0.0.0.0", "--port", str(API_PORT))
        api = f"http://{hosts.mgmt_c}:{API_PORT}"
        try:
            wait_http(f"{api}/v1/health")
        except TimeoutError as err:
            raise AssertionError(hosts.log("api")) from err
        key = json.loads(hosts.run("c", "api", "admin", "create-operator", "mesh-operator"))["api_key"]
        http = httpx.Client(base_url=api, headers={"Authorization": f"Bearer {key}"}, timeout=10)
        t0 = time.time() + 10.0
        sc = head_on(t0, encounter_s=ENCOUNTER_S)
        r = http.post("/v1/drones", json={"id": DRONE, "transponder": TRANSPONDER, "mission": "air",
                                           "control": "FA", "max_speed_ms": 15, "climb_ms": 3,
                                           "descent_ms": 2, "diversion_deg": 60})
        assert r.status_code == 201, r.text
        r = http.post("/v1/flights", json={"drone_id": DRONE, "speed_ms": sc.cruise_ms, "state": "Activated",
                                            "route": [{"lat": a, "lon": b, "alt_m": c} for a, b, c in sc.route]})
        assert r.status_code == 201, r.text
        lat, lon, alt = sc.start
        hosts.start("c", "vehicle", "monitor", "sim", "vehicle", "--mavlink", "udpin:127.0.0.1:14561",
                    "--lat", str(lat), "--lon", str(lon), "--alt", str(alt), "--route", route_arg(sc.route),
                    "--speed", str(sc.cruise_ms), "--feed", f"{hosts.address('a', 'c')}:{UDP_PORT}",
                    "--transponder", TRANSPONDER, "--start-at", str(t0), "--loop",
                    "--seal", f"site-c:{STATION_KEYS['site-c']}")
        hosts.start("c", f"link-{DRONE}", f"link-{DRONE}", "link", "--drone", DRONE,
                    "--mavlink", "udpout:127.0.0.1:14561")
        hosts.start("a", "feed", "monitor", "sim", "feed", "--ingest", f"127.0.0.1:{UDP_PORT}",
                    "--intruder", sc.intruder.spec(), "--rate", "2",
                    "--window", f"{t0},{sc.t_cpa + 30}", "--seal", f"site-a:{STATION_KEYS['site-a']}")
        yield {"hosts": hosts, "watch": watch, "scenario": sc, "t0": t0, "http": http}
    finally:
        hosts.close()


def rows(mesh) -> list[dict]:
    text = mesh["watch"].read_text() if mesh["watch"].exists() else ""
    return [json.loads(line) for line in text.splitlines() if line.strip()]


def drone_alerts(mesh, since: float) -> list[dict]:
    return [r for r in rows(mesh) if r["kind"] == "alert" and r.get("drone") == DRONE and r["rx"] >= since]


def longest_unprotected(mesh, start: float, end: float) -> float:
    """The longest time within [start, end] between two statuses that list the drone as protected."""
    seen = [r["rx"] for r in rows(mesh) if r["kind"] == "protection" and DRONE in r.get("protected", [])]
    assert any(start <= t <= end for t in seen), "the drone was never protected in the window"
    return longest_gap(seen, start, end)


def wait_protected(mesh, timeout_s: float = 60.0) -> float:
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        recent = [r for r in rows(mesh) if r["kind"] == "protection" and r["rx"] > time.time() - 1.0]
        if any(DRONE in r["protected"] for r in recent):
            return time.time()
        time.sleep(0.3)
    raise AssertionError("the drone is not protected:\n" + mesh["hosts"].log("deconflict")[-3000:])


def active_tracker(hosts: Hosts) -> str:
    def last_state(name: str) -> str:
        lines = [line for line in hosts.log(name).splitlines() if "became active" in line or "standing by" in line]
        return lines[-1] if lines else ""
    actives = [n for n in ("tracker-1", "tracker-2") if n in hosts.procs and "became active" in last_state(n)]
    assert len(actives) == 1, {n: last_state(n) for n in ("tracker-1", "tracker-2")}
    return actives[0]


def report(fault: str, mesh, start: float, end: float, limit: float = MAX_UNPROTECTED_S) -> float:
    """The figure of one fault (printed with ``-s``; the note quotes it), and the check."""
    gap = longest_unprotected(mesh, start, end)
    alerts = [f"{a['level']}: {a['reason']}" for a in drone_alerts(mesh, start)
              if a["level"] in ("unprotected", "protected")]
    print(f"\n{fault}: longest without protection {gap:.2f} s; alerts {alerts or 'none'}")
    assert gap <= limit, (fault, gap)
    return gap


def assert_alerts_paired(alerts: list[dict]) -> None:
    """Every ``unprotected`` is followed by its ``protected`` (the fault healed), for each of
    the two that say it: deconflict, and the api's watchdog over deconflict. (The watchdog on
    host c may say ``protected`` alone: its ``unprotected`` went out while c was cut off, and
    only its own stream and audit had it.)"""
    for watchdog in (False, True):
        levels = [a["level"] for a in alerts if a["level"] in ("unprotected", "protected")
                  and ("deconflict" in a["reason"]) == watchdog]
        if levels and levels[0] == "protected" and watchdog:
            levels = levels[1:]
        assert levels.count("unprotected") == levels.count("protected"), alerts
        assert all(a != b for a, b in zip(levels, levels[1:], strict=False)), levels


def test_end_to_end_deconfliction_across_three_hosts(mesh) -> None:
    """Intruder records into ingest on a, twins and DACM on b, the command out of the link on c."""
    sc = mesh["scenario"]
    deadline = sc.t_cpa + 25.0
    while time.time() < deadline:
        time.sleep(1.0)
    got = rows(mesh)
    alerts = [r for r in got if r["kind"] == "alert" and r.get("drone") == DRONE]
    # Conformance alerts (the avoidance leaves the corridor, the return comes back) are the
    # flight's, not the encounter's.
    levels = [a["level"] for a in alerts if a["level"] not in ("nonconforming", "conforming", "contingent", "threatened")]
    assert "manoeuvring" in levels and levels[-1] == "clear", levels
    resolving = next(a for a in alerts if a["level"] == "manoeuvring")
    assert resolving["other"] == sc.intruder.id, resolving
    cmds = [r for r in got if r["kind"] == "cmd" and r["drone"] == DRONE and r["type"] == "reposition"]
    assert cmds, "no avoidance command reached the fabric"
    accepted = {r["id"] for r in got if r["kind"] == "cmd_ack" and r["result"] == "accepted"}
    assert cmds[0]["id"] in accepted, "the link agent on c did not carry out the command from b"
    assert any(r["kind"] == "alive" and r["key"].endswith(f"/link/{DRONE}") and r["up"] for r in got)
    assert "unprotected" not in levels, alerts
    for name, proc in mesh["hosts"].procs.items():
        assert proc.poll() is None, f"{name} died:\n{mesh['hosts'].log(name)[-2000:]}"


def test_sigkill_of_the_active_tracker_shard_the_standby_takes_over(mesh) -> None:
    hosts = mesh["hosts"]
    start = wait_protected(mesh)
    victim = active_tracker(hosts)
    hosts.send(victim, signal.SIGKILL)
    hosts.procs[victim].wait(timeout=5)
    time.sleep(8.0)
    survivor = "tracker-2" if victim == "tracker-1" else "tracker-1"
    hosts.procs.pop(victim)
    assert active_tracker(hosts) == survivor
    end = time.time()
    report("SIGKILL active tracker", mesh, start, end, ONE_PROCESS_KILLED_S)
    assert_alerts_paired(drone_alerts(mesh, start))
    # A new standby for the next faults (it joins as the younger one).
    hosts.start("b", victim, "tracker", "tracker")
    hosts.wait_log(victim, "tracker running")
    time.sleep(3.0)  # past its election grace: a standby from here on


def test_router_restart_services_reconnect_by_themselves(mesh) -> None:
    hosts = mesh["hosts"]
    start = wait_protected(mesh)
    hosts.stop("router-c", signal.SIGKILL)
    hosts.start_router("c")
    hosts.wait_log("router-c", "router running")
    time.sleep(10.0)
    end = time.time()
    got = [r for r in rows(mesh) if r["rx"] >= start]
    link_events = [r["up"] for r in got if r["kind"] == "alive" and r["key"].endswith(f"/link/{DRONE}")]
    assert link_events and link_events[-1] is True, link_events
    report("router c restarted", mesh, start, end)
    alerts = drone_alerts(mesh, start)
    assert_alerts_paired(alerts)
    # The router of the drone's site cut its command path: its token went, and until the
    # agent's subscriptions are back its echo of deconflict's heartbeats lags, and its state
    # may come late once (all three are that path; on a loaded machine the last was seen).
    assert all("no command link" in a["reason"] or "command path" in a["reason"] or "link agent silent" in a["reason"]
               for a in alerts if a["level"] == "unprotected"), [a["reason"] for a in alerts]
    # The api on c is back on the fabric too: the registry still answers from b's side.
    assert mesh["http"].get(f"/v1/drones/{DRONE}").status_code == 200


def test_cut_link_between_b_and_c_reroutes_through_a(mesh) -> None:
    hosts = mesh["hosts"]
    start = wait_protected(mesh)
    hosts.set_link("b", "c", up=False)
    time.sleep(8.0)
    cut_end = time.time()
    hosts.set_link("b", "c", up=True)
    time.sleep(4.0)
    end = time.time()
    report("link b-c down 8 s", mesh, start, end, ONE_PROCESS_KILLED_S)
    assert_alerts_paired(drone_alerts(mesh, start))
    # Commands still flowed b -> c while the direct link was down: protection needs the link token.
    during = [r for r in rows(mesh) if r["kind"] == "protection" and start + 4 <= r["rx"] <= cut_end]
    assert during and all(DRONE in r["protected"] for r in during[-4:]), during[-4:]


def test_sigstop_of_the_active_tracker_the_standby_takes_over_after_the_lease(mesh) -> None:
    hosts = mesh["hosts"]
    start = wait_protected(mesh)
    victim = active_tracker(hosts)
    hosts.send(victim, signal.SIGSTOP)
    try:
        time.sleep(8.0)
        others = [n for n in ("tracker-1", "tracker-2") if n != victim]
        assert any("became active" in hosts.log(n).splitlines()[-1] or "became active" in hosts.log(n)
                   for n in others)
        end = time.time()
    finally:
        hosts.send(victim, signal.SIGCONT)
    report("SIGSTOP active tracker", mesh, start, end)
    assert_alerts_paired(drone_alerts(mesh, start))


def test_a_long_outage_is_alerted_unprotected_then_protected(mesh) -> None:
    """Both shards frozen for 6 s: the region's tracker is silent, so the drone is unprotected,
    and said so with that cause."""
    hosts = mesh["hosts"]
    start = wait_protected(mesh)
    trackers = [n for n in ("tracker-1", "tracker-2") if n in hosts.procs]
    for n in trackers:
        hosts.send(n, signal.SIGSTOP)
    time.sleep(6.0)
    for n in trackers:
        hosts.send(n, signal.SIGCONT)
    wait_protected(mesh, 20.0)
    time.sleep(1.0)
    alerts = [a for a in drone_alerts(mesh, start) if a["level"] in ("unprotected", "protected")]
    assert [a["level"] for a in alerts][:2] == ["unprotected", "protected"], [(a["level"], a["reason"]) for a in alerts]
    assert "tracker of region n47e008 silent" in alerts[0]["reason"], alerts[0]
    print(f"\nboth trackers frozen 6 s: longest without protection "
          f"{longest_unprotected(mesh, start, time.time()):.2f} s; alerts {[a['reason'] for a in alerts]}")


def test_forged_publications_from_another_host_are_refused(mesh) -> None:
    """From the operators' network (not one of the three hosts): a fabric certificate of the
    wrong role, and one of another CA, try to command the drone."""
    hosts = mesh["hosts"]
    certs = hosts.certs
    forged = Command(id="forged-0001", drone=DRONE, seq=command_seq(time.time()), t=time.time(),
                     expires=time.time() + 30, type="hold", reason="forged")
    # Even with the right HMAC (a leaked master secret), the router refuses the publisher.
    payload = encode(sign(forged, drone_key(hosts.secret, DRONE)))
    endpoint = f"tls/{hosts.mgmt_c}:{ROUTER_PORT}"
    conf = session_config("client", [], [endpoint], None,
                          TlsConfig(ca=str(certs / "ca.pem"), cert=str(certs / f"link-{DRONE}.pem"),
                                    key=str(certs / f"link-{DRONE}.key")))
    with zenoh.open(conf) as session:
        time.sleep(1.0)
        for _ in range(5):
            session.put(hosts.keys.cmd(DRONE), payload)
            time.sleep(0.2)
    time.sleep(2.0)
    got = rows(mesh)
    assert not [r for r in got if r["kind"] == "cmd" and r.get("id") == "forged-0001"]
    assert not [r for r in got if r["kind"] == "cmd_ack" and r.get("id") == "forged-0001"]
    assert "forged-0001" not in hosts.log(f"link-{DRONE}")
    # A certificate of another CA does not get a session at all.
    from services.common.pki import issue, make_ca

    other = hosts.workdir / "other-ca"
    make_ca(other)
    issue(other, "deconflict")
    conf = session_config("client", [], [endpoint], None,
                          TlsConfig(ca=str(certs / "ca.pem"), cert=str(other / "deconflict.pem"),
                                    key=str(other / "deconflict.key")))
    conf.insert_json5("connect/timeout_ms", "3000")
    conf.insert_json5("connect/exit_on_failure", "true")
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf).close()


def test_an_access_rule_that_starves_the_trackers_of_observations_is_said(mesh) -> None:
    """A bad access rule on host b's router denies the trackers the observations only (rules
    cannot change at runtime, so the router restarts with it). The trackers still run and
    publish fresh batches, the drone's twin stays fresh from its telemetry, but the traffic's
    twins age out: the sky they show is empty. Before deconflict held the trackers' statuses to
    what ingest said it had sent, the drone was listed protected again once the restart was
    over; now it stays unprotected, naming the starved region, until the rule is put right."""
    hosts = mesh["hosts"]
    wait_protected(mesh)
    rules = access_control(hosts.keys, [], hosts.drones, list("abc"))
    rules["rules"].append({"id": "no observations", "permission": "deny", "flows": ["ingress", "egress"],
                           "messages": ["declare_subscriber", "put"], "key_exprs": [f"{hosts.keys.prefix}/obs/**"]})
    rules["subjects"].append({"id": "trackers", "cert_common_names": ["tracker"]})
    rules["policies"].append({"id": "trackers starved", "rules": ["no observations"], "subjects": ["trackers"]})
    starving = hosts.workdir / "acl-starving.json5"
    starving.write_text(json.dumps(rules))
    hosts.stop("router-b", signal.SIGKILL)
    hosts.start_router("b", acl=starving)
    hosts.wait_log("router-b", "router running")
    cut = time.time()
    time.sleep(12.0)  # reconnected (about 3 s), and past every twin's age of the traffic
    recent = [r for r in rows(mesh) if r["kind"] == "protection" and r["rx"] > time.time() - 4.0]
    assert recent and all(DRONE not in r["protected"] for r in recent), [r.get("causes") for r in recent]
    causes = recent[-1]["causes"][DRONE]
    assert causes.startswith("tracker of region n47e008 not fed: it "), causes
    # Its lapse was alerted once, at the restart, with the causes of then; none says it is back.
    assert not [a for a in drone_alerts(mesh, cut + 6.0) if a["level"] == "protected"], drone_alerts(mesh, cut)
    first = min(r["rx"] for r in rows(mesh) if r["kind"] == "protection" and r["rx"] > cut
                and "not fed" in r.get("causes", {}).get(DRONE, ""))
    print(f"\ntrackers starved by an access rule: said {first - cut:.2f} s after router b was back: {causes!r}")
    # The rule put right: fed, and protected again.
    hosts.stop("router-b", signal.SIGKILL)
    hosts.start_router("b")
    hosts.wait_log("router-b", "router running")
    wait_protected(mesh, 30.0)
