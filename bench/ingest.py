"""Ingest throughput: records per second through parse, merge and publish.

Two measures, in the same run:

- **The pipeline in process**: ingest's own intake and merge (``handle_datagram`` then
  ``process``, as its threads call them, the garbage collector settled as the service does)
  over the same datagrams, for this checkout and for two earlier trees exported from this
  repository's history: LANDED (the consensus merge judged one record at a time) and
  PREVIOUS (the merge before the integrity issue: no vote, no authenticated datagrams).
- **The process**: a zenoh router and ``dacm ingest`` (four stations) as processes, fed over
  UDP on loopback in real time: every second, each of AIRCRAFT aircraft is heard by all four
  stations (so 3 of 4 records are copies), stamped at that second as a live station stamps
  them, sent in datagrams of 80 records spread over the second (RATE records/s offered in
  all). A real subscriber counts the published observations and their receipt-to-publish
  latency. Run twice: stations known by address (insecure), and every datagram authenticated
  (datagram_auth). Ingest sustains the load when it takes what was sent with the latency
  staying flat; what it cannot take overflows its socket buffer (counted as lost).

    python bench/ingest.py [RATE] [SECONDS]

Last line: records/s the process sustained with authenticated datagrams, its ratio to the
insecure run, and the in-process pipeline's ratio to PREVIOUS and to LANDED.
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
import tarfile
import tempfile
import time
import urllib.request
from io import BytesIO
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STATIONS = ["127.0.0.2", "127.0.0.3", "127.0.0.4", "127.0.0.5"]
KEYS = [f"{i + 1:02x}" * 32 for i in range(len(STATIONS))]
PREVIOUS = "25f73b0"
"""The last commit before the integrity issue's merge."""
LANDED = "4da3121"
"""The consensus merge as it landed, one record at a time (before the columns)."""
PER_DATAGRAM = 80
SPEED_KT = 400.0
STEP_DEG = SPEED_KT * 1852.0 / 3600.0 / 111_195.0
"""How far north each aircraft flies in a second at SPEED_KT: the stream is plausible."""


def fleet(aircraft: int, seed: int = 0):
    import numpy as np

    rng = np.random.default_rng(seed)
    return 46.0 + rng.uniform(0, 2, aircraft), 6.0 + rng.uniform(0, 4, aircraft)


def tails(aircraft: int, steps: int) -> list[list[str]]:
    """Per second, each aircraft's record after its time field (stamped when sent)."""
    from services.ingest.parse import format_record

    lat, lon = fleet(aircraft)
    out = []
    for k in range(steps):
        out.append([format_record(1.0, f"{i:06X}", "ADB", la + k * STEP_DEG, lo, 30000, 0, SPEED_KT,
                                  "BENCH").split(",", 1)[1]
                    for i, (la, lo) in enumerate(zip(lat.tolist(), lon.tolist(), strict=True))])
    return out


def datagrams(step: list[str], stamp: float) -> list[bytes]:
    lines = [f"{stamp:.3f},{tail}" for tail in step]
    return ["\n".join(lines[i:i + PER_DATAGRAM]).encode() for i in range(0, len(lines), PER_DATAGRAM)]


# -- the pipeline in process (runs in a child, against one tree) --------------------------
def pipeline(tree: str, sealed: bool, aircraft: int, steps: int) -> float:
    """Records/s through ``tree``'s Ingest intake and merge, in this process."""
    sys.path.insert(0, tree)
    import gc

    from services.common.config import Settings
    from services.ingest.service import Ingest

    stations = []
    for i, ip in enumerate(STATIONS):
        c = {"id": f"s{i}", "source": ip}
        stations.append({**c, "key": KEYS[i]} if sealed else {**c, "insecure": True})
    try:
        settings = Settings.model_validate({"ingest": {"stations": stations, "station_queue": 10**7}})
    except ValueError:  # a tree before authenticated stations: every station was known by address
        settings = Settings.model_validate({"ingest": {"stations": [
            {"id": c["id"], "source": c["source"]} for c in stations], "station_queue": 10**7}})
    if sealed:
        from services.ingest.datagram_auth import seal
    ingest = Ingest(settings)
    start_t = time.time() - steps - 1.0
    grams = []
    for k, step in enumerate(tails(aircraft, steps)):
        stamp = start_t + k
        for g in datagrams(step, stamp):
            for j, ip in enumerate(STATIONS):
                counter = stamp + len(grams) * 1e-5
                grams.append((seal(f"s{j}", bytes.fromhex(KEYS[j]), g, counter) if sealed else g,
                              ip, stamp + 0.2))
    gc.collect()
    gc.freeze()
    start = time.process_time()  # CPU time: a shared machine's stolen time is not counted
    for k, (g, ip, now) in enumerate(grams):
        ingest.handle_datagram(g, ip, now)
        if k % 16 == 15:
            while ingest.process(now):
                pass
            if k % 400 == 399:
                ingest.merger.take_batches()
    while ingest.process(now):
        pass
    elapsed = time.process_time() - start
    if ingest.merger.accepted != aircraft * steps:
        raise SystemExit(f"{tree}: {ingest.merger.accepted} accepted, {aircraft * steps} expected")
    return aircraft * steps * len(STATIONS) / elapsed


def export(commit: str) -> str | None:
    """``commit``'s tree in a temporary directory (None without git or that commit)."""
    try:
        data = subprocess.run(["git", "archive", commit, "services"], cwd=ROOT, capture_output=True,
                              check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    where = tempfile.mkdtemp(prefix=f"bench-ingest-{commit}-")
    with tarfile.open(fileobj=BytesIO(data)) as tar:
        tar.extractall(where, filter="data")
    return where


def pipeline_rate(tree: str, sealed: bool, aircraft: int, steps: int) -> float:
    out = subprocess.run([sys.executable, __file__, "--pipeline", tree, "1" if sealed else "0",
                          str(aircraft), str(steps)], capture_output=True, text=True, cwd=tree)
    if out.returncode:
        raise SystemExit(f"pipeline of {tree} failed:\n{out.stderr[-2000:]}")
    return float(out.stdout.split()[-1])


# -- the process --------------------------------------------------------------------------
def port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def metric(port_: int, name: str) -> float:
    text = urllib.request.urlopen(f"http://127.0.0.1:{port_}/metrics", timeout=5).read().decode()
    return sum(float(m.group(1)) for m in re.finditer(rf"^{name}(?:{{[^}}]*}})? (\S+)$", text, re.M))


def run_process(steps: list[list[str]], rate: float, sealed: bool, tree: Path = ROOT,
                label: str = "") -> dict:
    """One run of router and ingest (from ``tree``) fed in real time; what it took, lost and
    sustained. A tree before authenticated stations knows its stations by address alone."""
    import numpy as np

    from services.common.config import ZenohConfig
    from services.common.keys import Keys
    from services.common.schemas import ObsBatch, decode
    from services.common.session import open_session
    from services.ingest.datagram_auth import seal

    endpoint = f"tcp/127.0.0.1:{port()}"
    udp_port, metrics_port = port(socket.SOCK_DGRAM), port()
    config = Path(tempfile.mkdtemp()) / "bench.toml"
    config.write_text("[ingest]\nstation_queue = 200000\n" + "".join(
        f'[[ingest.stations]]\nid = "s{i}"\nsource = "{ip}"\n'
        + (f'key = "{KEYS[i]}"\n' if sealed else "insecure = true\n" if tree == ROOT else "")
        for i, ip in enumerate(STATIONS)))
    env = {**os.environ, "DACM_ZENOH__CONNECT": json.dumps([endpoint]),
           "DACM_ROUTER__LISTEN": json.dumps([endpoint])}
    cli = [sys.executable, "-m", "services.cli"]
    procs = [subprocess.Popen(cli + ["router"], env=env, cwd=ROOT, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL),
             subprocess.Popen(cli + ["ingest", "--config", str(config), "--udp-port", str(udp_port),
                                     "--metrics-port", str(metrics_port)],
                              env=env, cwd=tree, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    got: queue.Queue = queue.Queue()
    sent = 0
    try:
        with open_session(ZenohConfig(connect=[endpoint])) as session:
            sub = session.declare_subscriber(
                Keys().obs(), lambda s: got.put_nowait((time.time(), s.payload.to_bytes())))
            deadline = time.time() + 20
            while time.time() < deadline:
                try:
                    metric(metrics_port, "dacm_ingest_records_total")
                    break
                except OSError:
                    time.sleep(0.2)
            time.sleep(1.0)
            socks = []
            for ip in STATIONS:
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                s.bind((ip, 0))
                socks.append(s)
            started = time.time()
            for k, step in enumerate(steps):
                second = started + k
                time.sleep(max(0.0, second - time.time()))
                parts = range(0, len(step), PER_DATAGRAM)
                for n, i in enumerate(parts):
                    # Stamped as it is sent, as a live station stamps what it just heard.
                    g = datagrams(step[i:i + PER_DATAGRAM], time.time())[0]
                    for j, s in enumerate(socks):
                        data = seal(f"s{j}", bytes.fromhex(KEYS[j]), g, time.time()) if sealed else g
                        s.sendto(data, ("127.0.0.1", udp_port))
                    sent += len(STATIONS) * g.count(b"\n") + len(STATIONS)
                    ahead = second + (n + 1) / len(parts) * 0.9 - time.time()
                    if ahead > 0:
                        time.sleep(ahead)
                print(f"\rsent second {k + 1}/{len(steps)}", end="", file=sys.stderr, flush=True)
            print(file=sys.stderr)
            last = -1.0
            while True:  # until ingest has taken and published what it received
                time.sleep(1.0)
                taken = metric(metrics_port, "dacm_ingest_records_total")
                dropped = metric(metrics_port, "dacm_ingest_dropped_total")
                published = metric(metrics_port, "dacm_ingest_published_total")
                if taken == last and published + dropped >= taken - 1:
                    break
                last = taken
            reasons = {m.group(1): float(m.group(2)) for m in re.finditer(
                r'^dacm_ingest_dropped_total{reason="([^"]+)"} (\S+)$',
                urllib.request.urlopen(f"http://127.0.0.1:{metrics_port}/metrics", timeout=5).read().decode(),
                re.M)}
            sub.undeclare()
        lat, unique, last_t = [], 0, started
        while not got.empty():
            arrived, payload = got.get_nowait()
            batch = decode(payload, ObsBatch)
            unique += len(batch.obs)
            lat += [arrived - o.rx_t for o in batch.obs]
            last_t = arrived
        cpu_s = cpu_seconds(procs[1].pid)
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
        for p in procs:
            p.wait(timeout=10)
    a = np.array(lat or [float("nan")]) * 1000
    elapsed = max(last_t - started, len(steps))
    merged = published + reasons.get("duplicate", 0.0)
    """Records the merge judged: what quarantine or flow control dropped unread is not counted."""
    result = {"sent": sent, "taken": taken, "unique": unique, "p50": np.percentile(a, 50),
              "p99": np.percentile(a, 99), "rate": merged / elapsed, "dropped": reasons,
              "per_cpu": merged / cpu_s}
    print(f"-- {label or ('authenticated datagrams' if sealed else 'insecure (by source address)')}, "
          f"offered {rate:,.0f} records/s for {len(steps)} s")
    print(f"records sent {sent:,}, taken by ingest {taken:,.0f} (lost in the socket buffer "
          f"{sent - taken:,.0f}), observations published {unique:,} (dedup {taken / max(unique, 1):.2f} : 1)")
    print(f"dropped by reason: {', '.join(f'{k} {v:,.0f}' for k, v in sorted(reasons.items())) or 'none'}")
    print(f"receipt-to-publish latency p50 {result['p50']:.1f} ms, p99 {result['p99']:.1f} ms; "
          f"sustained {result['rate']:,.0f} records/s merged (copies and accepted); "
          f"{result['per_cpu']:,.0f} per CPU second of the ingest process ({cpu_s:.1f} s)")
    other = sum(v for k, v in reasons.items() if k != "duplicate")
    if other > 0.001 * taken:
        print(f"NOT CLEAN: {other:,.0f} records dropped for other reasons than being copies")
    return result


def cpu_seconds(pid: int) -> float:
    """User and system CPU time a process has used (Linux ``/proc``): what it cost, whatever
    else the machine was doing meanwhile."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def best_of(runs: int, trees: dict[str, str | None], aircraft: int, steps: int) -> dict[str, float]:
    """Each tree's best pipeline rate over ``runs`` rounds, the trees interleaved in each round:
    a shared machine's slow moments fall on all of them alike, and the best is the least
    disturbed."""
    best = {name: float("nan") for name in trees}
    for r in range(runs):
        for name, (tree, sealed) in trees.items():
            if tree:
                rate = pipeline_rate(tree, sealed, aircraft, steps)
                best[name] = rate if best[name] != best[name] else max(best[name], rate)
        print(f"\rin-process round {r + 1}/{runs}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    return best


def main() -> None:
    rate = float(sys.argv[1]) if len(sys.argv) > 1 else 250_000.0
    seconds = int(sys.argv[2]) if len(sys.argv) > 2 else 8
    sys.path.insert(0, str(ROOT))
    aircraft = int(rate / len(STATIONS))

    small, small_steps = 10_000, 6
    trees = {name: export(commit) for name, commit in (("PREVIOUS", PREVIOUS), ("LANDED", LANDED))}
    best = best_of(3, {"here": (str(ROOT), False), "here sealed": (str(ROOT), True),
                       "LANDED": (trees["LANDED"], False), "PREVIOUS": (trees["PREVIOUS"], False)},
                   small, small_steps)
    here, before = {False: best["here"], True: best["here sealed"]}, best
    print(f"in-process pipeline ({small:,} aircraft x 4 stations x {small_steps} s, CPU time, best of 3 "
          f"interleaved): this tree {here[False]:,.0f} records/s insecure, {here[True]:,.0f} authenticated; "
          f"LANDED ({LANDED}) {before['LANDED']:,.0f} ({here[False] / before['LANDED']:.2f}x); "
          f"PREVIOUS ({PREVIOUS}) {before['PREVIOUS']:,.0f} ({here[False] / before['PREVIOUS']:.2f}x)")
    steps = tails(aircraft, seconds)
    insecure = run_process(steps, rate, sealed=False)
    sealed = run_process(steps, rate, sealed=True)
    previous = (run_process(steps, rate, sealed=False, tree=Path(trees["PREVIOUS"]),
                            label=f"PREVIOUS ({PREVIOUS}), stations by address")
                if trees["PREVIOUS"] else {"rate": float("nan"), "per_cpu": float("nan")})
    print(f"ingest process, authenticated datagrams: {sealed['rate']:,.0f} records/s sustained of "
          f"{rate:,.0f} offered ({sealed['rate'] / insecure['rate']:.2f}x the insecure run, "
          f"{sealed['rate'] / previous['rate']:.2f}x PREVIOUS's process; per CPU second "
          f"{sealed['per_cpu']:,.0f}, {sealed['per_cpu'] / previous['per_cpu']:.2f}x PREVIOUS's); in process "
          f"{here[False] / before['PREVIOUS']:.2f}x PREVIOUS, {here[False] / before['LANDED']:.2f}x LANDED")


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--pipeline":
        print(pipeline(sys.argv[2], sys.argv[3] == "1", int(sys.argv[4]), int(sys.argv[5])))
    else:
        main()
