"""Ingest throughput: records per second through parse, merge and publish, one process.

Starts a zenoh router and ``dacm ingest`` (four stations) as processes, sends a
multi-station replay over UDP on loopback as fast as ingest takes it: a fleet
of aircraft, each report heard by the four overlapping stations (so 3 of 4 are
duplicates). A real subscriber counts the published observations and the
receipt-to-publish latency (observation's arrival at ingest to its delivery,
same clock). The baseline, in the same run, is the plain in-process parse and
merge loop on the same records, with this merge (consensus vote, time-step refusals) and with
the previous one (before the integrity issue, read from this repository's history), and the
process is run twice: stations known by address (insecure) and stations whose every datagram
is authenticated (datagram_auth). Last line: records/s through the process with authenticated
datagrams, and its ratio to the insecure run.

    python bench/ingest.py [AIRCRAFT] [STEPS] [RATE]

RATE (records/s) paces the sender, to see the latency below saturation;
without it the sender goes as fast as it can and ingest's socket buffer
overflows (counted), which measures the saturated throughput.
"""

from __future__ import annotations

import json
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.common.config import ZenohConfig  # noqa: E402
from services.common.keys import Keys  # noqa: E402
from services.common.schemas import ObsBatch, decode  # noqa: E402
from services.common.session import open_session  # noqa: E402
from services.ingest.merge import Merger, MergeSettings  # noqa: E402
from services.ingest.parse import format_record, parse_record  # noqa: E402

STATIONS = ["127.0.0.2", "127.0.0.3", "127.0.0.4", "127.0.0.5"]
KEYS = [f"{i + 1:02x}" * 32 for i in range(len(STATIONS))]
PREVIOUS = "25f73b0"
"""The last commit before the integrity issue's merge."""


def previous_merger():
    """The merge as it was at PREVIOUS, from this repository's own history (None without git)."""
    import types

    try:
        src = subprocess.run(["git", "show", f"{PREVIOUS}:services/ingest/merge.py"], cwd=ROOT,
                             capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    module = types.ModuleType("previous_merge")
    sys.modules["previous_merge"] = module  # dataclasses look their module up
    exec(compile(src, "previous_merge.py", "exec"), module.__dict__)  # noqa: S102 - our own history
    return module


def loop_rate(records: list[list[str]], merger, t0: float) -> float:
    total = sum(len(step) for step in records) * len(STATIONS)
    start = time.perf_counter()
    for step in records:
        for st in range(len(STATIONS)):
            for line in step:
                merger.offer(parse_record(line, f"s{st}", t0), t0)
    return total / (time.perf_counter() - start)


def port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def replay(aircraft: int, steps: int, t0: float) -> list[list[str]]:
    """Per time step, the records of every aircraft."""
    rng = np.random.default_rng(0)
    lat = 46.0 + rng.uniform(0, 2, aircraft)
    lon = 6.0 + rng.uniform(0, 4, aircraft)
    out = []
    for k in range(steps):
        t = t0 + k
        out.append([format_record(t, f"{i:06X}", "ADB", la + k * 0.001, lo, 30000, 0, 400, "BENCH")
                    for i, (la, lo) in enumerate(zip(lat, lon, strict=True))])
    return out


def metric(port_: int, name: str) -> float:
    text = urllib.request.urlopen(f"http://127.0.0.1:{port_}/metrics", timeout=5).read().decode()
    return sum(float(m.group(1)) for m in re.finditer(rf"^{name}(?:{{[^}}]*}})? (\S+)$", text, re.M))


def main() -> None:
    aircraft = int(sys.argv[1]) if len(sys.argv) > 1 else 20_000
    steps = int(sys.argv[2]) if len(sys.argv) > 2 else 8
    rate = float(sys.argv[3]) if len(sys.argv) > 3 else 0.0
    t0 = time.time() + 5.0
    records = replay(aircraft, steps, t0)
    total = aircraft * steps * len(STATIONS)

    # Baselines: the plain parse-and-merge loop, in process, this merge and the previous one.
    base = loop_rate(records, Merger(MergeSettings(max_age_s=1e9, max_future_s=1e9)), t0)
    old = previous_merger()
    before = (loop_rate(records, old.Merger(old.MergeSettings(max_age_s=1e9, max_future_s=1e9)), t0)
              if old is not None else float("nan"))
    print(f"in-process parse+merge loop: this merge {base:,.0f} records/s, the previous one "
          f"{before:,.0f} records/s ({base / before:.2f}x)")
    insecure = run_process(records, time.time() + 3.0, total, aircraft, steps, rate, sealed=False)
    sealed = run_process(records, time.time() + 3.0, total, aircraft, steps, rate, sealed=True)
    print(f"ingest process, authenticated datagrams: {sealed:,.0f} records/s "
          f"({sealed / insecure:.2f}x the insecure run, {sealed / base:.2f}x the loop)")


def run_process(records: list[list[str]], t0: float, total: int, aircraft: int, steps: int,
                rate: float, sealed: bool) -> float:
    """One run of router and ingest; returns the records per second ingest took."""
    from services.ingest.datagram_auth import seal

    shift = t0 - float(records[0][0].split(",", 1)[0])
    if shift:  # the same records, stamped for this run's time
        records = [[f"{float(r.split(',', 1)[0]) + shift:.3f},{r.split(',', 1)[1]}" for r in step]
                   for step in records]
    endpoint = f"tcp/127.0.0.1:{port()}"
    udp_port, metrics_port = port(socket.SOCK_DGRAM), port()
    config = Path(tempfile.mkdtemp()) / "bench.toml"
    # The replay plays STEPS seconds of traffic as fast as ingest takes it: its later steps are
    # stamped ahead of the clock, so the future bound is opened for the bench.
    config.write_text("[ingest]\nstation_queue = 2000000\nmax_future_s = 60.0\n" + "".join(
        f'[[ingest.stations]]\nid = "s{i}"\nsource = "{ip}"\n'
        + (f'key = "{KEYS[i]}"\n' if sealed else "insecure = true\n") for i, ip in enumerate(STATIONS)))
    env = {**os.environ, "DACM_ZENOH__CONNECT": json.dumps([endpoint]),
           "DACM_ROUTER__LISTEN": json.dumps([endpoint])}
    cli = [sys.executable, "-m", "services.cli"]
    procs = [subprocess.Popen(cli + ["router"], env=env, cwd=ROOT, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL),
             subprocess.Popen(cli + ["ingest", "--config", str(config), "--udp-port", str(udp_port),
                                     "--metrics-port", str(metrics_port)],
                              env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    got: queue.Queue = queue.Queue()
    try:
        with open_session(ZenohConfig(connect=[endpoint])) as session:
            sub = session.declare_subscriber(
                Keys().obs(), lambda s: got.put_nowait((time.time(), s.payload.to_bytes())))
            time.sleep(max(0.0, t0 - time.time()))
            socks = []
            for ip in STATIONS:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind((ip, 0))
                socks.append(s)
            sent = 0
            started = time.time()
            for k, step in enumerate(records):
                # Each station's datagrams for this time step, interleaved.
                grams = ["\n".join(step[i:i + 80]).encode() for i in range(0, len(step), 80)]
                for g in grams:
                    n = g.count(b"\n") + 1
                    for j, s in enumerate(socks):
                        data = seal(f"s{j}", bytes.fromhex(KEYS[j]), g, time.time()) if sealed else g
                        s.sendto(data, ("127.0.0.1", udp_port))
                        sent += n
                    if rate:
                        ahead = sent / rate - (time.time() - started)
                        if ahead > 0:
                            time.sleep(ahead)
                    elif sent % 40_000 < 400:
                        time.sleep(0.001)  # let the kernel buffer drain a little
                print(f"\rsent step {k + 1}/{steps}", end="", file=sys.stderr, flush=True)
            print(file=sys.stderr)
            # Wait until ingest has taken everything it received.
            last = -1.0
            while True:
                time.sleep(1.0)
                taken = metric(metrics_port, "dacm_ingest_records_total")
                dropped = metric(metrics_port, "dacm_ingest_dropped_total")
                published = metric(metrics_port, "dacm_ingest_published_total")
                if taken == last and published + dropped >= taken - 1:
                    break
                last = taken
            sub.undeclare()
        lat, unique, last_t = [], 0, None
        while not got.empty():
            arrived, payload = got.get_nowait()
            batch = decode(payload, ObsBatch)
            unique += len(batch.obs)
            lat += [arrived - o.rx_t for o in batch.obs]
            last_t = arrived
        elapsed = last_t - started
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
        for p in procs:
            p.wait(timeout=10)
    a = np.array(lat) * 1000
    print(f"-- {'authenticated datagrams' if sealed else 'insecure (by source address)'}")
    print(f"records sent: {sent:,} ({len(STATIONS)} stations x {aircraft:,} aircraft x {steps} steps)"
          + (f", paced at {rate:,.0f}/s" if rate else ", unpaced"))
    print(f"records taken by ingest: {taken:,.0f} (lost in the socket buffer: {sent - taken:,.0f})")
    print(f"observations published: {unique:,}; dedup ratio {taken / max(unique, 1):.2f} : 1")
    print(f"receipt-to-publish latency: p50 {np.percentile(a, 50):.1f} ms, p99 {np.percentile(a, 99):.1f} ms")
    print(f"ingest process: {taken / elapsed:,.0f} records/s")
    return taken / elapsed


if __name__ == "__main__":
    main()
