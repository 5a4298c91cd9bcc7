"""Ingest and tracker as real processes: UDP in, zenoh out, bad input counted, snapshots."""

from __future__ import annotations

import os
import queue
import random
import signal
import socket
import time
import urllib.request

import pytest

from services.common.keys import Keys
from services.common.schemas import ObsBatch, Surveillance, Tracking, TwinBatch, decode
from services.common.session import get_all
from services.ingest.parse import format_record
from tests.stack import Stack, free_port


def metrics(port: int) -> dict[str, float]:
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    out = {}
    for line in text.splitlines():
        if line and not line.startswith("#"):
            name, _, value = line.rpartition(" ")
            out[name] = float(value)
    return out


def junk(rng: random.Random) -> bytes:
    kinds = [
        lambda: bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))),
        lambda: b"1, 2, 3",
        lambda: b"nan, ABC, ADB, 1, 2, 3, 4, 5, X",
        lambda: b"1700000000, ABC, ADB, 95.0, 2, 3, 4, 5, X",
        lambda: ("\u2603" * rng.randint(1, 50)).encode(),
        lambda: b"x" * 5000,
        lambda: b"1700000000, ABC, ADB, 47, 8, 1e999, 4, 5, X",
    ]
    return rng.choice(kinds)()


def test_ingest_survives_bad_input_counts_it_and_publishes_good_records(stack: Stack) -> None:
    mport = free_port()
    stack.start("router", "router")
    stack.start("ingest", "ingest", "--metrics-port", str(mport))
    keys = Keys()
    session = stack.session()
    obs_q, sub = stack.subscribe(session, keys.obs())
    time.sleep(1.5)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = random.Random(3)
    for _ in range(2000):
        sock.sendto(junk(rng), ("127.0.0.1", stack.udp_port))
    # From a source no station is configured for: rejected.
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.bind(("127.0.0.2", 0))
    now = time.time()
    stranger.sendto(format_record(now, "BAD001", "ADB", 47.5, 8.5, 3000, 90, 120, "X").encode(),
                    ("127.0.0.1", stack.udp_port))
    # Good records, one datagram with two aircraft and a duplicate.
    lines = [format_record(now, "4B1A2F", "ADB", 47.5, 8.5, 3000, 90, 120, "SWR1"),
             format_record(now, "4B1A30", "ADB", 46.5, 7.5, 5000, 180, 200, "SWR2"),
             format_record(now + 0.1, "4B1A2F", "ADB", 47.5, 8.5, 3000, 90, 120, "SWR1")]
    sock.sendto("\n".join(lines).encode(), ("127.0.0.1", stack.udp_port))
    got: dict[str, ObsBatch] = {}
    deadline = time.time() + 5
    while time.time() < deadline and len(got) < 2:
        key, payload, _ = obs_q.get(timeout=5)
        batch = decode(payload, ObsBatch)
        got[batch.region] = batch
    assert set(got) == {"n47e008", "n46e007"}
    assert [o.id for o in got["n47e008"].obs] == ["4B1A2F"]
    assert got["n47e008"].obs[0].alt_m == pytest.approx(914.4)
    assert stack.procs["ingest"].poll() is None, stack.log("ingest")
    m = metrics(mport)
    dropped = {k: v for k, v in m.items() if k.startswith("dacm_ingest_dropped_total")}
    assert dropped['dacm_ingest_dropped_total{reason="unknown_source"}'] == 1
    assert dropped['dacm_ingest_dropped_total{reason="duplicate"}'] == 1
    # Every junk datagram or line is counted under some reason.
    assert sum(dropped.values()) >= 2000
    for reason in ("encoding", "field_count", "time", "latitude", "too_long", "altitude"):
        assert dropped.get(f'dacm_ingest_dropped_total{{reason="{reason}"}}', 0) > 0, reason
    # Its own share of the way: each published batch's longest-held record, under a second here.
    assert m["dacm_ingest_held_seconds_count"] >= 2, m.get("dacm_ingest_held_seconds_count")
    assert m['dacm_ingest_held_seconds_bucket{le="1.0"}'] == m["dacm_ingest_held_seconds_count"]
    sub.undeclare()
    sock.close()
    stranger.close()


def test_a_backlog_that_waited_past_the_bound_is_shed_and_the_next_report_goes_out_at_once(stack: Stack) -> None:
    """Ingest frozen 1.6 s while 300 datagrams reach its socket (a machine short of CPU): woken,
    it drops them unmerged as ``overload`` (their age counts from the kernel's receive time, past
    ``queue_wait_s``) instead of publishing seconds-old reports ahead of new ones, and the report
    sent after it woke is published within a second (a few flushes; the bound leaves room for a
    loaded machine)."""
    mport = free_port()
    stack.start("router", "router")
    stack.start("ingest", "ingest", "--metrics-port", str(mport))
    session = stack.session()
    obs_q, sub = stack.subscribe(session, Keys().obs())
    health_q, health_sub = stack.subscribe(session, Keys().surveillance())
    time.sleep(1.5)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ingest = stack.procs["ingest"]
    os.kill(ingest.pid, signal.SIGSTOP)
    try:
        for k in range(300):
            sock.sendto(format_record(time.time(), f"BK{k:04d}", "ADB", 47.5, 8.5 + k * 1e-4, 3000, 90, 120,
                                      "X").encode(), ("127.0.0.1", stack.udp_port))
        time.sleep(1.6)
    finally:
        os.kill(ingest.pid, signal.SIGCONT)
    sent = time.time()
    sock.sendto(format_record(sent, "FRESH1", "ADB", 47.5, 8.5, 3000, 90, 120, "NEW").encode(),
                ("127.0.0.1", stack.udp_port))
    seen: dict[str, float] = {}
    deadline = time.time() + 3
    while time.time() < deadline and "FRESH1" not in seen:
        try:
            _key, payload, _ = obs_q.get(timeout=1)
        except queue.Empty:
            continue
        for o in decode(payload, ObsBatch).obs:
            seen.setdefault(o.id, time.time())
    assert "FRESH1" in seen and seen["FRESH1"] - sent < 1.0, seen.get("FRESH1")
    assert not [i for i in seen if i.startswith("BK")], "the backlog was merged and published"
    dropped = metrics(mport)
    assert dropped['dacm_ingest_dropped_total{reason="overload"}'] == 300
    # Its station's reports did not reach the tracker: ingest says so (the drones it covers are
    # not called protected meanwhile), not "healthy" because the station is heard.
    said: list[tuple[bool, str]] = []
    deadline = time.time() + 1.0  # surveillance comes four times a second
    while time.time() < deadline and not any("overload" in why for _ok, why in said):
        try:
            said += [(st.healthy, st.reason) for st in decode(health_q.get(timeout=0.5)[1], Surveillance).stations]
        except queue.Empty:
            continue
    assert (False, "overload: ingest is behind, its reports waited too long and were dropped") in said, said
    health_sub.undeclare()
    sub.undeclare()
    sock.close()


def test_tracker_publishes_twins_and_answers_snapshots(stack: Stack) -> None:
    """Also the feed's two ends (what deconflict's FeedWatch sets against each other): ingest
    says which regions it sent to and when, the tracker what it took from that ingest, by the
    ingest's clock, of the regions it owns only."""
    stack.start("router", "router")
    stack.start("ingest", "ingest")
    stack.start("tracker", "tracker", "--regions", "n47e008")
    keys = Keys()
    session = stack.session()
    twins_q, sub = stack.subscribe(session, keys.twin())
    said_q, said_sub = stack.subscribe(session, keys.surveillance())
    took_q, took_sub = stack.subscribe(session, keys.tracking())
    time.sleep(1.5)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    t0 = time.time()
    for k in range(4):
        now = t0 + k * 0.5
        lat = 47.5 + k * 0.0005
        sock.sendto("\n".join([
            format_record(now, "4B1A2F", "ADB", lat, 8.5, 3000, 0, 120, "SWR1"),
            format_record(now, "4B1A30", "ADB", 46.5, 7.5, 5000, 180, 200, "SWR2"),  # not ours
        ]).encode(), ("127.0.0.1", stack.udp_port))
        time.sleep(max(0.0, now + 0.5 - time.time()))
    batch = None
    deadline = time.time() + 5
    while time.time() < deadline:
        batch = decode(twins_q.get(timeout=5)[1], TwinBatch)
        if batch.twins and batch.twins[0].updates >= 4:
            break
    assert batch is not None and batch.region == "n47e008"
    assert [tw.id for tw in batch.twins] == ["4B1A2F"]
    tw = batch.twins[0]
    assert tw.vn > 50 and abs(tw.ve) < 5 and tw.callsign == "SWR1"
    snap = get_all(session, keys.twin_snapshot("*"), 5.0)
    assert [k for k, _ in snap] == [keys.twin_snapshot("n47e008")]
    assert [t.id for t in decode(snap[0][1], TwinBatch).twins] == ["4B1A2F"]
    assert get_all(session, keys.twin_snapshot("n46e007"), 2.0) == []
    said = [decode(said_q.get_nowait()[1], Surveillance) for _ in range(said_q.qsize())]
    took = [decode(took_q.get_nowait()[1], Tracking) for _ in range(took_q.qsize())]
    assert len(said) >= 4 and took, (len(said), len(took))
    ingest_id = said[-1].instance
    assert set(said[-1].published) == {"n47e008", "n46e007"}
    assert t0 - 1.0 < said[-1].published["n47e008"] <= said[-1].t
    heard = took[-1].heard
    assert list(heard) == [ingest_id] and list(heard[ingest_id]) == ["n47e008"], heard  # not n46e007
    assert heard[ingest_id]["n47e008"] >= max(s.published.get("n47e008", 0.0) for s in said[:-2]), (heard, said)
    said_sub.undeclare()
    took_sub.undeclare()
    sub.undeclare()
    sock.close()
