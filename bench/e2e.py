"""End-to-end latency: a station record arriving at ingest to the MAVLink command leaving the link agent.

Real processes on loopback: router, ingest, tracker, deconflict, api, and for
each of four registered drones a simulated vehicle (MAVLink 2 over UDP) and
its link agent. A trial: a new intruder appears head-on ahead of a drone
that is clear, on a collision course, its records sent to ingest over UDP
five times a second; the latency is from the send of its first record (same
machine, same clock, loopback) to the ``sent_t`` of the first command the
link agent carries out because of it (the agent's ack reports when the
command's first MAVLink message left it). Trials alternate between the
drones and wait until the drone is clear again; with nothing else near it,
the drone's first command after the intruder's first record is the answer.

Baseline in the same run: the same trials with no other traffic. Then the
background: ``--load`` records/s (default 20,000: aircraft spread over the
region, 5 reports a second each, 20 km or more from the drones) from another process,
a warm-up, and the trials again; the resident memory of every service is
read after the warm-up and at the end (the soak: ``--soak`` more seconds
under load before the last reading).

    python bench/e2e.py [--trials 30] [--baseline-trials 10] [--load 20000] [--soak 60] [--burn 1]

``--burn N``: N busy loops (other processes at the same priority) during the loaded trials,
the contention of a shared machine.

Last line: p50 and p99 under load, the ratio to the unloaded p50, memory growth.
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import re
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

from services.common.geodesy import FT, KT, destination, heading_offset_deg  # noqa: E402
from services.common.keys import Keys  # noqa: E402
from services.common.routes import route_arg  # noqa: E402
from services.common.schemas import Alert, Command, CommandAck, TwinBatch, decode  # noqa: E402
from services.ingest.parse import format_record  # noqa: E402
from services.supervisor import rest  # noqa: E402
from tests.stack import Stack, free_port  # noqa: E402

LOAD_SCRIPT = r"""
import socket, sys, time
import numpy as np
from services.ingest.parse import format_record
port, rate, lat0, lon0 = int(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
n = max(1, int(rate / 5))                     # aircraft, 5 reports a second each
rng = np.random.default_rng(1)
# A disc 3-20 km around a point of the drones' region tile ~40 km from them: the same
# region, batches and tracker, but never near a drone (an encounter with the load would
# keep a drone busy and spoil the trials).
r, b = rng.uniform(3_000, 20_000, n), rng.uniform(0, 2 * np.pi, n)
lat = lat0 + np.degrees(r * np.cos(b) / 6_371_000.0)
lon = lon0 + np.degrees(r * np.sin(b) / (6_371_000.0 * np.cos(np.radians(lat0))))
trk, spd = rng.uniform(0, 360, n), rng.uniform(60, 250, n)
ids = [f"B{i:05X}" for i in range(n)]
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
sent, start = 0, time.time()
while True:
    t = time.time()
    dt = t - start
    la = lat + np.degrees(spd * 0.5144 * dt * np.cos(np.radians(trk)) / 6_371_000.0)
    lo = lon + np.degrees(spd * 0.5144 * dt * np.sin(np.radians(trk)) / (6_371_000.0 * np.cos(np.radians(lat0))))
    lines = [format_record(t, ids[i], "ADB", la[i], lo[i], 3000.0, trk[i], spd[i], "LOAD") for i in range(n)]
    for i in range(0, n, 60):
        sock.sendto("\n".join(lines[i:i + 60]).encode(), ("127.0.0.1", port))
    sent += n
    ahead = sent / rate - (time.time() - start)
    if ahead > 0:
        time.sleep(ahead)
    if sent % (n * 10) == 0:
        print(f"{sent / (time.time() - start):.0f}", flush=True)
"""


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return math.nan


class Bench:
    def __init__(self, work: Path, probe_obs: bool = False) -> None:
        self.probe_obs = probe_obs
        self.stack = Stack(work)
        self.keys = Keys()
        self.inbox: queue.Queue = queue.Queue()
        self.drones: list[dict] = []
        self.levels: dict[str, str] = {}
        self.cmd_reason: dict[str, tuple[str, str]] = {}
        self.acks: list[CommandAck] = []
        self.cmd_rx: dict[str, float] = {}
        self.cmd_t: dict[str, float] = {}
        self.urgent_rx: dict[str, float] = {}
        """When the bench first saw each intruder in the fast lane, and each command."""
        self.last_cmd: dict[str, float] = {}
        self.headings: dict[str, list[tuple[float, float]]] = {}
        """Per drone: when it was last commanded; its telemetry headings of the last seconds."""
        self.first_alert: dict[str, str] = {}
        """Per intruder: the level of the first alert that named it."""
        self.first_levels: list[str] = []
        """Per trial: that level (``manoeuvring``: the first assessment already resolved it)."""
        self.stages: list[tuple[float, float, float, float]] = []
        """Per measured trial, seconds: record -> observation batch (ingest; with ``probe_obs``),
        record -> fast lane (ingest and tracker), fast lane -> command (deconflict), command ->
        MAVLink (link agent)."""
        self.probe: bytes = b""
        self.obs_rx: dict[bytes, float] = {}
        """The intruder whose observation batch is awaited (its id as it appears in the JSON),
        and when it was seen: found by a byte search in the callback, as decoding every batch
        at 20,000 records/s would load the machine the bench measures."""

    def start(self) -> None:
        s = self.stack
        # Stations: the trials' station on 127.0.0.1, the background on 127.0.0.1 too (one station).
        s.env["DACM_INGEST__STATION_QUEUE"] = "200000"
        s.start("router", "router")
        self.ingest_metrics = free_port()
        s.start("ingest", "ingest", "--metrics-port", str(self.ingest_metrics))
        for name in ("tracker", "deconflict", "api"):
            s.start(name, name)
        s.wait_api()  # it binds port 0 and says which it got
        key = json.loads(s.run("admin", "create-operator", "e2e-bench"))["api_key"]
        api = f"http://127.0.0.1:{s.api_port}"
        for k, (lat, lon) in enumerate(((47.40, 8.50), (47.40, 8.65), (47.48, 8.50), (47.48, 8.65))):
            drone = f"bench-d{k}"
            end_lat, end_lon = destination(lat, lon, 90.0, 3000.0)
            route = [(lat, lon, 600.0), (float(end_lat), float(end_lon), 600.0)]
            rest("POST", f"{api}/v1/drones", key, {
                "id": drone, "transponder": f"EB00{k:02d}", "mission": "air", "control": "FA",
                "max_speed_ms": 15.0, "climb_ms": 3.0, "descent_ms": 2.0, "diversion_deg": 60.0})
            rest("POST", f"{api}/v1/flights", key, {
                "drone_id": drone, "speed_ms": 8.0, "state": "Activated",
                "route": [{"lat": a, "lon": b, "alt_m": c} for a, b, c in route]})
            port = free_port(socket.SOCK_DGRAM)
            s.start(f"vehicle-{k}", "sim", "vehicle", "--mavlink", f"udpin:127.0.0.1:{port}", "--lat", str(lat),
                    "--lon", str(lon), "--alt", "600", "--route", route_arg(route), "--speed", "8",
                    "--feed", f"127.0.0.1:{s.udp_port}", "--transponder", f"EB00{k:02d}", "--start-in", "3",
                    "--loop")
            s.start(f"link-{k}", "link", "--drone", drone, "--mavlink", f"udpout:127.0.0.1:{port}")
            self.drones.append({"id": drone, "lat": lat, "lon": lon})
        session = s.session()
        for key_expr in (self.keys.alert(), self.keys.cmd(), self.keys.cmd_ack(), self.keys.telemetry(),
                         self.keys.twin_urgent()):
            session.declare_subscriber(key_expr, lambda x: self.inbox.put_nowait(
                (str(x.key_expr), x.payload.to_bytes(), time.time())))  # stamped on arrival
        if self.probe_obs:
            session.declare_subscriber(self.keys.obs(), self._on_obs)
        self.udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.here: dict[str, tuple[float, float, float, float]] = {}

    def _on_obs(self, sample) -> None:
        probe = self.probe
        if probe and probe not in self.obs_rx and probe in sample.payload.to_bytes():
            self.obs_rx[probe] = time.time()

    def pump(self) -> None:
        from services.common.schemas import Telemetry

        while True:
            try:
                key, payload, rx = self.inbox.get_nowait()
            except queue.Empty:
                return
            kind = self.keys.chunk(key, 0)
            if kind == "twin":
                for tw in decode(payload, TwinBatch).twins:
                    self.urgent_rx.setdefault(tw.id, rx)
                continue
            if kind == "alert":
                a = decode(payload, Alert)
                self.levels[a.drone] = a.level
                if a.other:
                    self.first_alert.setdefault(a.other, a.level)
            elif kind == "cmd":
                c = decode(payload, Command)
                self.cmd_reason[c.id] = (c.drone, c.reason)
                self.cmd_rx[c.id] = rx
                self.cmd_t[c.id] = c.t
                self.last_cmd[c.drone] = time.time()
            elif kind == "cmd_ack":
                self.acks.append(decode(payload, CommandAck))
            elif kind == "telemetry":
                t = decode(payload, Telemetry)
                self.here[t.drone] = (t.lat, t.lon, t.alt_m, t.heading_deg)
                seen = self.headings.setdefault(t.drone, [])
                seen.append((time.time(), t.heading_deg))
                del seen[:-50]

    def wait(self, seconds: float, until=None) -> bool:
        end = time.time() + seconds
        while time.time() < end:
            self.pump()
            if until is not None and until():
                return True
            time.sleep(0.01)
        return False

    def steady(self, drone: str) -> bool:
        """Clear, not commanded for 3 s, and its heading steady (within 2 deg) for the last second:
        back on its route, so an intruder head-on along its heading is on a collision course
        with the path it intends. (Started just after a resume, while the drone still turns
        onto its route, the intruder only passes it at ~120 m: an advisory, rightly, and the
        command comes only once the turn makes it a conflict, which is not latency.)"""
        now = time.time()
        recent = [h for t, h in self.headings.get(drone, []) if now - t <= 1.0]
        if self.levels.get(drone, "clear") != "clear" or now - self.last_cmd.get(drone, 0.0) < 3.0 \
                or len(recent) < 3:
            return False
        spread = max(abs(float(heading_offset_deg(h, recent[0]))) for h in recent)
        return spread <= 2.0

    def trial(self, n: int, drone: dict) -> float | None:
        """One intruder for one drone: seconds from its first record to the first MAVLink command."""
        if not self.wait(60.0, lambda: self.steady(drone["id"])):
            return None
        lat, lon, alt, heading = self.here[drone["id"]]
        ilat, ilon = destination(lat, lon, heading, 450.0)
        ident = f"T{n:05X}"
        self.probe = f'"{ident}"'.encode()
        track, speed = (heading + 180.0) % 360.0, 20.0
        first = None
        acked: float | None = None
        t_start = time.time()
        k = 0
        while time.time() - t_start < 6.0 and acked is None:
            t = time.time()
            plat, plon = destination(ilat, ilon, track, speed * (t - t_start))
            line = format_record(t, ident, "ADB", float(plat), float(plon), alt / FT, track, speed / KT, "TRIAL")
            self.udp.sendto(line.encode(), ("127.0.0.1", self.stack.udp_port))
            first = first or t
            k += 1
            deadline = t_start + k * 0.2
            while time.time() < deadline:
                self.pump()
                for ack in self.acks:
                    drone_id, reason = self.cmd_reason.get(ack.id, ("", ""))
                    # The drone was clear and nothing else is near it: its first command after
                    # the intruder's first record is the answer to it (whatever its reason says).
                    if drone_id == drone["id"] and self.cmd_t.get(ack.id, 0.0) >= first and ack.sent_t > 0 \
                            and acked is None:
                        acked = ack.sent_t
                        lane = self.urgent_rx.get(ident, math.nan)
                        cmd_at = self.cmd_rx.get(ack.id, math.nan)
                        obs_at = self.obs_rx.get(self.probe, math.nan)
                        self.stages.append((obs_at - first, lane - first, cmd_at - lane, acked - cmd_at))
                time.sleep(0.002)
        self.first_levels.append(self.first_alert.get(ident, "none"))
        return None if acked is None else acked - first

    def trials(self, count: int, label: str) -> list[float]:
        out = []
        for n in range(count):
            drone = self.drones[n % len(self.drones)]
            lat = self.trial(self._next(), drone)
            if lat is not None:
                out.append(lat)
            p50 = f"{np.median(out) * 1e3:.0f} ms" if out else "-"
            print(f"\r{label}: trial {n + 1}/{count}, {len(out)} measured, p50 {p50}   ",
                  end="", file=sys.stderr, flush=True)
        print(file=sys.stderr)
        return out

    _n = 0

    def _next(self) -> int:
        Bench._n += 1
        return Bench._n


def held_buckets(port: int) -> dict[float, float]:
    """Ingest's ``dacm_ingest_held_seconds`` histogram: cumulative batch counts per bucket bound."""
    text = urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5).read().decode()
    return {float(m.group(1)): float(m.group(2)) for m in re.finditer(
        r'^dacm_ingest_held_seconds_bucket{le="([^"]+)"} (\S+)$', text, re.M)}


def held_summary(before: dict[float, float], after: dict[float, float]) -> str:
    """Of the batches ingest published between two readings, the share whose longest-held
    record was in ingest longer than 50 and 100 ms: ingest's own part of the tail."""
    total = after.get(math.inf, 0.0) - before.get(math.inf, 0.0)
    if total <= 0:
        return "no batches"
    over = {b: 1.0 - (after.get(b, 0.0) - before.get(b, 0.0)) / total for b in (0.05, 0.1)}
    return f"{total:,.0f} batches, longest-held record over 50 ms in {over[0.05]:.1%}, over 100 ms in {over[0.1]:.1%}"


def summary(x: list[float]) -> str:
    if not x:
        return "no samples"
    a = np.array(x) * 1e3
    return f"p50 {np.percentile(a, 50):.0f} ms, p99 {np.percentile(a, 99):.0f} ms, max {a.max():.0f} ms (n={len(a)})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=30)
    ap.add_argument("--baseline-trials", type=int, default=10)
    ap.add_argument("--load", type=float, default=20_000.0, help="background records/s")
    ap.add_argument("--warm", type=float, default=30.0, help="seconds of load before the first memory reading")
    ap.add_argument("--soak", type=float, default=60.0, help="more seconds under load before the last reading")
    ap.add_argument("--burn", type=int, default=0, metavar="CORES",
                    help="keep this many cores busy with other processes during the loaded trials (contention)")
    ap.add_argument("--burn-nice", type=int, default=0, metavar="N",
                    help="the busy loops' nice value: 0 the services' own priority; above 0 the services "
                         "rank above that work (as systemd's Nice= for them would)")
    ap.add_argument("--probe-obs", action="store_true",
                    help="also time ingest's observation batch (the bench then takes every batch too)")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        b = Bench(Path(tmp), args.probe_obs)
        load = None
        burners: list[subprocess.Popen] = []
        try:
            b.start()
            print("waiting for the drones to fly ...", file=sys.stderr)
            b.wait(12.0)
            base = b.trials(args.baseline_trials, "no load")
            load = subprocess.Popen([sys.executable, "-c", LOAD_SCRIPT, str(b.stack.udp_port), str(args.load),
                                     "47.80", "8.20"], cwd=ROOT, stdout=subprocess.PIPE, text=True)
            # Contention: other work on the machine, at the same priority, a busy loop per core.
            burners = [subprocess.Popen([sys.executable, "-c", f"import os\nos.nice({args.burn_nice})\nwhile True: pass"])
                       for _ in range(args.burn)]
            b.wait(args.warm)
            services = {n: p.pid for n, p in b.stack.procs.items() if not n.startswith("vehicle")}
            before = {n: rss_mb(pid) for n, pid in services.items()}
            b.stages.clear()
            b.first_levels.clear()
            held_before = held_buckets(b.ingest_metrics)
            loaded = b.trials(args.trials, f"{args.load:.0f} rec/s")
            held = held_summary(held_before, held_buckets(b.ingest_metrics))
            stages = np.array(b.stages) * 1e3
            mid = {n: rss_mb(pid) for n, pid in services.items()}
            soak = [sum(mid.values())]
            for _ in range(max(1, int(args.soak // 10))):  # the soak, read every 10 s
                b.wait(args.soak / max(1, int(args.soak // 10)))
                soak.append(sum(rss_mb(pid) for pid in services.values()))
            after = {n: rss_mb(pid) for n, pid in services.items()}
            for name, proc in b.stack.procs.items():
                if proc.poll() is not None:
                    print(f"{name} died:\n{b.stack.log(name)[-2000:]}", file=sys.stderr)
                    return 1
            ingest_log = b.stack.log("ingest")
        finally:
            for proc in ([load] if load is not None else []) + burners:
                proc.kill()
                proc.wait()
            b.stack.close()
    print(f"no load:   {summary(base)}")
    print(f"{args.load:.0f} rec/s: {summary(loaded)}")
    print(f"  trials without a command in 6 s: {args.trials - len(loaded)} of {args.trials}")
    levels = {lv: b.first_levels.count(lv) for lv in sorted(set(b.first_levels))}
    print("  first alert naming the intruder: " + ", ".join(f"{lv} {n}" for lv, n in levels.items()))
    if len(stages):
        for k, name in enumerate(("record -> observation batch (ingest)", "record -> fast lane (ingest, tracker)",
                                  "fast lane -> command (deconflict)", "command -> MAVLink (link agent)")):
            col = stages[:, k][np.isfinite(stages[:, k])]
            if len(col):
                print(f"  {name:40s} p50 {np.percentile(col, 50):6.1f} ms  p99 {np.percentile(col, 99):6.1f} ms")
        print(f"  ingest's own hold during the loaded trials (dacm_ingest_held_seconds): {held}")
        for row in stages[np.nansum(stages[:, 1:], axis=1) > 100]:
            print(f"  slow trial: ingest {row[0]:.0f}, to the fast lane {row[1]:.0f}, deconflict {row[2]:.0f}, "
                  f"link {row[3]:.0f} ms")
    print("memory after warm-up -> after the trials -> after the soak (MB):")
    for name in before:
        print(f"  {name:12s} {before[name]:7.1f} -> {mid[name]:7.1f} -> {after[name]:7.1f}  "
              f"({after[name] - before[name]:+.1f})")
    print("  all services during the soak, every 10 s: " + " ".join(f"{v:.1f}" for v in soak))
    dropped = [line for line in ingest_log.splitlines() if "dropped" in line][-1:]
    if dropped:
        print(f"ingest: {dropped[0][:200]}")
    if not loaded or not base:
        print("e2e: not enough samples")
        return 1
    growth = sum(after.values()) - sum(before.values())
    in_soak = sum(after.values()) - sum(mid.values())
    p50, p99 = np.percentile(loaded, 50) * 1e3, np.percentile(loaded, 99) * 1e3
    burn = f" with {args.burn} core(s) kept busy (nice {args.burn_nice})" if args.burn else ""
    print(f"e2e: p50 {p50:.0f} ms, p99 {p99:.0f} ms at {args.load:.0f} rec/s{burn} "
          f"({p50 / (np.median(base) * 1e3):.2f}x the unloaded p50); services' memory {growth:+.1f} MB "
          f"over {args.trials} trials + {args.soak:.0f} s soak ({in_soak:+.1f} MB in the soak)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
