"""The secured fabric on one machine: a real ``dacm router`` with mutual TLS and the
access-control rules of ``dacm acl``; clients with certificates of each role.

Only the right role gets a publication through; a certificate of another CA,
or no TLS at all, does not even connect.
"""

from __future__ import annotations

import json
import queue
import time
from pathlib import Path

import pytest
import zenoh

from services.common.acl import access_control
from services.common.config import ConfigError, TlsConfig, ZenohConfig
from services.common.keys import Keys
from services.common.pki import common_name, issue, make_ca, make_fabric
from services.common.session import _config as session_config
from services.common.session import open_session
from tests.stack import Stack, free_port

KEYS = Keys()
ROLES = ["ingest", "tracker", "deconflict", "api", "station-s1", "link-d1", "link-d2"]


@pytest.fixture(scope="module")
def fabric(tmp_path_factory):
    work = tmp_path_factory.mktemp("fabric")
    certs = work / "certs"
    make_fabric(certs, {"a": ["127.0.0.1", "localhost"]}, ROLES)
    acl = work / "acl.json5"
    stack = Stack(work)
    assert stack.run("acl", "--station", "s1", "--drone", "d1", "--drone", "d2", "--router-site", "a",
                     "--out", str(acl)) == ""
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    stack.start("router", "router", env={
        "DACM_ROUTER__LISTEN": json.dumps([endpoint]),
        "DACM_ROUTER__TLS__CA": str(certs / "ca.pem"), "DACM_ROUTER__TLS__CERT": str(certs / "router-a.pem"),
        "DACM_ROUTER__TLS__KEY": str(certs / "router-a.key"), "DACM_ROUTER__ACCESS_CONTROL": str(acl)})
    deadline = time.time() + 15
    while "router running" not in stack.log("router") and time.time() < deadline:
        time.sleep(0.1)
    assert "router running" in stack.log("router"), stack.log("router")
    sessions: dict[str, zenoh.Session] = {}

    def client(role: str, ca_dir: Path = certs) -> zenoh.Session:
        if f"{role}@{ca_dir.name}" in sessions:
            return sessions[f"{role}@{ca_dir.name}"]
        tls = TlsConfig(ca=str(certs / "ca.pem"), cert=str(ca_dir / f"{role}.pem"), key=str(ca_dir / f"{role}.key"))
        s = open_session(ZenohConfig(connect=[endpoint], tls=tls))
        sessions[f"{role}@{ca_dir.name}"] = s
        return s

    yield {"endpoint": endpoint, "port": port, "certs": certs, "client": client, "work": work}
    for s in sessions.values():
        s.close()
    stack.close()


def received(sub_q: queue.Queue, wait_s: float = 0.7) -> list[tuple[str, bytes]]:
    time.sleep(wait_s)
    out = []
    while not sub_q.empty():
        key, payload, _kind = sub_q.get_nowait()
        out.append((key, payload))
    return out


def listen(session: zenoh.Session, key: str):
    q: queue.Queue = queue.Queue()
    sub = session.declare_subscriber(key, lambda s: q.put((str(s.key_expr), s.payload.to_bytes(), s.kind)))
    time.sleep(0.3)
    return q, sub


@pytest.mark.parametrize(("role", "key", "allowed"), [
    ("deconflict", KEYS.cmd("d1"), True),
    ("api", KEYS.cmd("d1"), False),
    ("link-d1", KEYS.cmd("d1"), False),
    ("ingest", KEYS.obs("N47E008"), True),
    ("station-s1", KEYS.obs("N47E008"), False),
    ("station-s1", KEYS.feed("s1"), True),
    ("station-s1", KEYS.feed("s2"), False),
    ("link-d1", KEYS.telemetry("d1"), True),
    ("link-d2", KEYS.telemetry("d1"), False),
    ("link-d1", KEYS.cmd_ack("d1"), True),
    ("link-d2", KEYS.cmd_ack("d1"), False),
    ("tracker", KEYS.twin("N47E008"), True),
    ("deconflict", KEYS.twin("N47E008"), False),
    # A tracker shard's word that it tracks a region keeps the region's drones protected.
    ("tracker", KEYS.tracking("shard-0-of-2"), True),
    ("ingest", KEYS.tracking("shard-0-of-2"), False),
    ("link-d1", KEYS.tracking("all"), False),
    ("api", KEYS.registry("drone", "d1"), True),
    ("tracker", KEYS.registry("drone", "d1"), False),
])
def test_only_the_right_role_publishes_on_a_key(fabric, role: str, key: str, allowed: bool) -> None:
    watcher = fabric["client"]("tracker" if role != "tracker" else "api")
    q, sub = listen(watcher, key)
    try:
        fabric["client"](role).put(key, f"from {role}".encode())
        got = received(q)
    finally:
        sub.undeclare()
    assert got == ([(key, f"from {role}".encode())] if allowed else []), (role, key, got)


def test_a_certificate_of_another_ca_or_no_tls_cannot_connect(fabric, tmp_path) -> None:
    other = tmp_path / "other"
    make_ca(other)
    issue(other, "deconflict")  # the right name, the wrong issuer
    assert common_name(other / "deconflict.pem") == "deconflict"
    certs = fabric["certs"]
    foreign = TlsConfig(ca=str(certs / "ca.pem"), cert=str(other / "deconflict.pem"),
                        key=str(other / "deconflict.key"))
    for endpoint, tls in ((fabric["endpoint"], foreign), (f"tcp/127.0.0.1:{fabric['port']}", None)):
        conf = session_config("client", [], [endpoint], None, tls)
        # Fail instead of retrying for ever (what the services do).
        conf.insert_json5("connect/timeout_ms", "3000")
        conf.insert_json5("connect/exit_on_failure", "true")
        with pytest.raises(zenoh.ZError):
            zenoh.open(conf).close()


def test_missing_certificate_files_are_a_config_error(tmp_path) -> None:
    (tmp_path / "ca.pem").write_text("not used")
    with pytest.raises(ConfigError, match="tls.cert"):
        open_session(ZenohConfig(connect=["tls/127.0.0.1:1"], tls=TlsConfig(ca=str(tmp_path / "ca.pem"))))


def test_acl_rules_name_every_role_and_deny_by_default() -> None:
    acl = access_control(KEYS, ["s1"], ["d1"], ["a", "b"])
    assert acl["default_permission"] == "deny" and acl["enabled"] is True
    writes = {r["id"]: r["key_exprs"] for r in acl["rules"] if r["id"].startswith("write ")}
    assert writes["write deconflict"][0] == KEYS.cmd()
    assert writes["write station-s1"] == [KEYS.feed("s1")]
    assert KEYS.telemetry("d1") in writes["write link-d1"]
    assert not any(KEYS.cmd() in keys for rid, keys in writes.items() if rid != "write deconflict")
    assert not any(KEYS.heartbeat() in keys for rid, keys in writes.items() if rid != "write deconflict")
    assert not any(KEYS.surveillance() in keys for rid, keys in writes.items() if rid != "write ingest")
    assert not any(f"{KEYS.prefix}/obs/**" in keys for rid, keys in writes.items() if rid != "write ingest")
    with pytest.raises(ValueError):
        access_control(KEYS, ["bad/station"], [], ["a"])
