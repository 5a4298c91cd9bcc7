"""Ingest as a real process with every feed kind: UDP and TCP ATOM-GRID, SBS-1 as a
client and as a server, aircraft.json over HTTP and from a file, zenoh feed keys;
the station registry, the status query and flow control."""

from __future__ import annotations

import http.server
import json
import socket
import threading
import time

import pytest

from services.common.keys import Keys
from services.common.schemas import ObsBatch, decode
from services.common.session import get_all
from services.ingest.parse import format_record
from tests.stack import Stack, free_port


def sbs_lines(ident: str, t: float, lat: float, lon: float) -> str:
    stamp = time.strftime("%Y/%m/%d,%H:%M:%S", time.gmtime(t)) + f".{int((t % 1) * 1000):03d}"
    date, clock = stamp.split(",")
    return (f"MSG,4,1,1,{ident},1,{date},{clock},{date},{clock},,,300,90,,,0,,,,,0\n"
            f"MSG,3,1,1,{ident},1,{date},{clock},{date},{clock},SBS1,12000,,,{lat},{lon},,,0,0,0,0\n")


@pytest.fixture
def feeds(stack: Stack, tmp_path):
    sbs_server = socket.socket()
    sbs_server.bind(("127.0.0.1", 0))
    sbs_server.listen(1)
    json_file = tmp_path / "aircraft.json"
    http_port = free_port()
    tcp_port = free_port()
    config = tmp_path / "dacm.toml"
    config.write_text(f"""
[ingest]
tcp_port = {tcp_port}
station_queue = 500
[[ingest.stations]]
id = "udp1"
source = "127.0.0.1"
key = "{UDP1_KEY}"
[[ingest.stations]]
id = "tcp-atom"
source = ""
credential = "atom-token"
[[ingest.stations]]
id = "sbs-in"
format = "sbs"
source = ""
credential = "sbs-token"
[[ingest.stations]]
id = "sbs-out"
format = "sbs"
source = ""
connect = "127.0.0.1:{sbs_server.getsockname()[1]}"
[[ingest.stations]]
id = "json-file"
format = "json"
source = ""
url = "{json_file}"
poll_s = 0.5
[[ingest.stations]]
id = "json-http"
format = "json"
source = ""
url = "http://127.0.0.1:{http_port}/data/aircraft.json"
poll_s = 0.5
[[ingest.stations]]
id = "zfeed"
format = "zenoh"
source = ""
[[ingest.stations]]
id = "flood"
source = "127.0.0.3"
insecure = true
""")
    doc = {"now": time.time(), "aircraft": []}

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802
            body = json.dumps({"now": time.time(), "aircraft": [
                {"hex": "aa0002", "lat": 47.3, "lon": 8.3, "alt_baro": 9000, "gs": 250,
                 "track": 180, "seen_pos": 0.2, "type": "mlat"}]}).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, *_args):
            pass

    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", http_port), Handler)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    doc["aircraft"] = [{"hex": "aa0001", "lat": 47.2, "lon": 8.2, "alt_baro": 8000, "gs": 200,
                        "track": 90, "seen_pos": 0.1, "nac_p": 10, "type": "adsb_icao"}]
    json_file.write_text(json.dumps(doc))
    stack.start("router", "router")
    stack.start("ingest", "ingest", "--config", str(config))
    session = stack.session()
    q, sub = stack.subscribe(session, Keys().obs())
    time.sleep(1.5)
    yield stack, session, q, sbs_server, tcp_port, json_file
    sub.undeclare()
    httpd.shutdown()
    sbs_server.close()


def collect(q, seconds: float) -> dict[str, list]:
    seen: dict[str, list] = {}
    deadline = time.time() + seconds
    while time.time() < deadline:
        try:
            _k, payload, _ = q.get(timeout=0.2)
        except Exception:  # noqa: BLE001 - queue.Empty
            continue
        for o in decode(payload, ObsBatch).obs:
            seen.setdefault(o.id, []).append(o)
    return seen


UDP1_KEY = "0d" * 32


def sealed(body: str | bytes) -> bytes:
    """A datagram of station udp1, authenticated (services/ingest/datagram_auth.py)."""
    from services.ingest.datagram_auth import seal

    return seal("udp1", bytes.fromhex(UDP1_KEY), body.encode() if isinstance(body, str) else body, time.time())


@pytest.mark.timeout(60)
def test_every_feed_kind_reaches_the_obs_keys(feeds) -> None:
    stack, session, q, sbs_server, tcp_port, json_file = feeds
    now = time.time()
    # ATOM-GRID over UDP, each datagram authenticated with the station's key ...
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    udp.sendto(sealed(format_record(now, "AB0001", "ADB", 47.1, 8.1, 5000, 90, 200, "UDP1")),
               ("127.0.0.1", stack.udp_port))
    # ... so a plain datagram from its address is not its (anyone can forge the address).
    udp.sendto(format_record(now, "BAD004", "ADB", 47.1, 8.1, 5000, 90, 200, "UDP1").encode(),
               ("127.0.0.1", stack.udp_port))
    # ATOM-GRID over TCP, authenticated by a credential.
    atom = socket.create_connection(("127.0.0.1", tcp_port))
    atom.sendall(b"AUTH atom-token\n" + format_record(now, "AB0002", "ADB", 47.15, 8.1, 5000, 90,
                                                      200, "TCP1").encode() + b"\n")
    # SBS-1 into ingest's TCP port, authenticated.
    sbs_in = socket.create_connection(("127.0.0.1", tcp_port))
    sbs_in.sendall(b"AUTH sbs-token\n" + sbs_lines("AB0003", now, 47.25, 8.25).encode())
    # SBS-1 from a station's own server, which ingest connects to.
    conn, _ = sbs_server.accept()
    conn.sendall(sbs_lines("AB0004", now, 47.35, 8.35).encode())
    # A wrong credential is refused, and so is an unknown address without one.
    bad = socket.create_connection(("127.0.0.1", tcp_port))
    bad.sendall(b"AUTH nope\n" + format_record(now, "BAD001", "ADB", 47.1, 8.1, 1, 1, 1, "X").encode() + b"\n")
    # A feed key.
    session.put(Keys().feed("zfeed"),
                format_record(now, "AB0005", "ADB", 47.45, 8.45, 5000, 90, 200, "ZEN1").encode())
    stranger = socket.create_connection(("127.0.0.1", tcp_port), source_address=("127.0.0.4", 0))
    stranger.sendall(format_record(now, "BAD003", "ADB", 47.1, 8.1, 1, 1, 1, "X").encode() + b"\n")
    # readsb rewrites its aircraft.json every second.
    json_file.write_text(json.dumps({"now": now, "aircraft": [
        {"hex": "aa0001", "lat": 47.2, "lon": 8.2, "alt_baro": 8000, "gs": 200, "track": 90,
         "seen_pos": 0.1, "nac_p": 10, "type": "adsb_icao"}]}))
    session.put(Keys().feed("nobody"),
                format_record(now, "BAD002", "ADB", 47.45, 8.45, 5000, 90, 200, "ZEN1").encode())
    seen = collect(q, 4.0)
    for sock in (udp, atom, sbs_in, conn, bad, stranger):
        sock.close()
    assert {"AB0001", "AB0002", "AB0003", "AB0004", "AB0005", "AA0001", "AA0002"} <= set(seen), seen.keys()
    assert not {"BAD001", "BAD002", "BAD003", "BAD004"} & set(seen)
    assert seen["AB0002"][0].stations == ["tcp-atom"]
    assert seen["AB0003"][0].callsign == "SBS1" and seen["AB0003"][0].gs_ms > 150
    assert seen["AA0001"][0].accuracy_m == 10.0 and seen["AA0002"][0].source == "mlat"
    assert seen["AB0004"][0].stations == ["sbs-out"]
    status = json.loads(get_all(session, Keys().ingest_status(), 5.0)[0][1])
    by_id = {s["id"]: s for s in status["stations"]}
    assert by_id["sbs-out"]["accepted"] >= 1 and by_id["json-http"]["records"] >= 2
    assert by_id["udp1"]["age_s"] is not None and not by_id["udp1"]["quarantined"]


@pytest.mark.timeout(60)
def test_a_flooding_station_does_not_starve_the_others(feeds) -> None:
    stack, session, q, *_ = feeds
    flood = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    flood.bind(("127.0.0.3", 0))
    good = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    now = time.time()
    junk = "\n".join(format_record(now, f"F{i:05X}", "ADB", 47.5, 8.5, 5000, 90, 200, "F")
                     for i in range(100)).encode()
    for k in range(300):  # 30,000 records as fast as possible
        flood.sendto(junk, ("127.0.0.1", stack.udp_port))
        if k % 30 == 0:
            good.sendto(sealed(format_record(time.time(), f"C{k:05X}", "ADB", 47.6, 8.6, 5000, 90, 200,
                                             "GOOD")), ("127.0.0.1", stack.udp_port))
    seen = collect(q, 4.0)
    flood.close()
    good.close()
    assert sum(1 for i in seen if i.startswith("C")) == 10  # every one of the good station's
    assert stack.procs["ingest"].poll() is None


@pytest.mark.timeout(120)
def test_100k_fuzz_lines_per_stream_format_never_crash_the_service(feeds) -> None:
    """The fuzz generator's lines through the running service: ATOM-GRID over UDP and
    SBS-1 over TCP, 100,000 each; every one is counted (published or dropped)."""
    import random

    from tests.test_feed_formats import FUZZ_LINES, junk_line

    stack, session, q, _sbs_server, tcp_port, _json_file = feeds
    rng = random.Random(5)
    atom_good = format_record(time.time(), "4CA2D6", "ADB", 47.1, 8.4, 36000, 275, 420, "RYR12AB")
    udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    lines = [junk_line(rng, atom_good) for _ in range(FUZZ_LINES)]
    for i in range(0, FUZZ_LINES, 50):
        udp.sendto(sealed("\n".join(lines[i:i + 50]).encode("utf-8", "surrogatepass")),
                   ("127.0.0.1", stack.udp_port))
        if i % 5000 == 0:
            time.sleep(0.05)
    udp.close()
    sbs_good = "MSG,3,1,1,4CA2D6,1,2024/05/01,12:00:01.000,2024/05/01,12:00:01.000,X,36000,,,47.1,8.4,,,0,0,0,0"
    sbs = socket.create_connection(("127.0.0.1", tcp_port))
    sbs.sendall(b"AUTH sbs-token\n")
    payload = "\n".join(junk_line(rng, sbs_good).replace("\n", " ") for _ in range(FUZZ_LINES))
    sbs.sendall(payload.encode("utf-8", "surrogatepass") + b"\n")
    time.sleep(3.0)
    sbs.close()
    time.sleep(2.0)
    assert stack.procs["ingest"].poll() is None, stack.log("ingest")
    status = json.loads(get_all(session, Keys().ingest_status(), 5.0)[0][1])
    by_id = {s["id"]: s for s in status["stations"]}
    assert by_id["sbs-in"]["records"] >= FUZZ_LINES * 0.99
    # Datagrams that are not UTF-8 text are dropped whole (reason "encoding").
    assert by_id["udp1"]["records"] > FUZZ_LINES * 0.5
