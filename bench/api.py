"""Flight submissions through the real api process, with 10,000 accepted flights in the store.

Starts a zenoh router and ``dacm api`` on loopback, fills the store with
accepted flights (through the store's own strategic check), then concurrent
HTTP clients submit flights at random places and times in the same area
(some conflict and get 409, as they would), 201 and 409 timed alike:

- latency: open loop, ``--rate`` submissions a second offered over up to
  ``--clients`` concurrent connections on a fixed schedule; each latency runs
  from the scheduled send time, so a stalled server is not hidden by clients
  that waited (no coordinated omission);
- throughput: closed loop, every client sending as fast as it is answered.

The baseline, in the same run, is the same load against an empty store: the
ratio shows what 10,000 flights cost. The client is Python (httpx, asyncio) on the
same two cores as the server, so the throughput is a floor.

    python bench/api.py [--flights 10000] [--clients 32] [--rate 100] [--seconds 20] [--db sqlite|postgres]

Last line: p99 submission latency with the filled store, and the ratio.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from api.models import Volume4D  # noqa: E402
from api.store import Plan, Store  # noqa: E402
from services.common.extents import corridor  # noqa: E402
from services.supervisor import wait_http  # noqa: E402

AREA = (47.0, 8.0, 1.0)  # south-west corner and side, degrees
DAY = 86_400.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def random_route(rng: random.Random) -> list[dict]:
    lat = AREA[0] + rng.uniform(0, AREA[2])
    lon = AREA[1] + rng.uniform(0, AREA[2])
    heading = rng.uniform(0, 360)
    dlat = 0.01 * np.cos(np.radians(heading))
    dlon = 0.01 * np.sin(np.radians(heading)) / np.cos(np.radians(lat))
    alt = rng.uniform(450, 650)
    return [{"lat": lat, "lon": lon, "alt_m": alt}, {"lat": lat + dlat, "lon": lon + dlon, "alt_m": alt}]


def fill(db: str, flights: int, seed: int) -> str:
    """An operator and a drone; ``flights`` accepted flights over the next day. Returns the key."""
    store = Store(db)
    op, key = store.create_operator("bench")
    store.create_drone(op, {"id": "bench-drone", "transponder": "BENCH1", "model": "multirotor",
                            "max_speed_ms": 15, "climb_ms": 3, "descent_ms": 2, "diversion_deg": 60,
                            "turn_rate_dps": 90, "control": "FA", "mission": "air", "mavlink": ""})
    rng = random.Random(seed)
    now = time.time()
    step = max(1, flights // 20)
    for i in range(flights):
        route = random_route(rng)
        extents = corridor([(w["lat"], w["lon"], w["alt_m"]) for w in route], 10.0, now + rng.uniform(0, DAY))
        plan = Plan(route=route, extents=extents, speed_ms=10.0, priority=0,
                    volumes=[Volume4D.of(e).model_dump(mode="json", exclude_none=True) for e in extents])
        store.plan_flight(op, "bench-drone", plan, force=True)
        if (i + 1) % step == 0:
            print(f"\r  filling store: {i + 1}/{flights}", end="", file=sys.stderr, flush=True)
    if flights:
        print(file=sys.stderr)
    return key


def _body(rng: random.Random, start_at: float) -> dict:
    """A flight an hour to a day ahead, somewhere in the area."""
    start = start_at + rng.uniform(0, DAY - 7200)
    return {"drone_id": "bench-drone", "route": random_route(rng),
            "time_start": {"value": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(start)), "format": "RFC3339"}}


def load(base: str, key: str, clients: int, total: int, seed: int, rate: float | None) -> dict:
    """``total`` POST /v1/flights over ``clients`` connections: on a schedule of ``rate`` a second
    (latency from the scheduled time), or as fast as answered when ``rate`` is None.

    One asyncio client: Python threads as clients measured their own GIL
    waits (a p99 of hundreds of ms here that the server never saw)."""
    return asyncio.run(_load(base, key, clients, total, seed, rate))


async def _load(base: str, key: str, clients: int, total: int, seed: int, rate: float | None) -> dict:
    rng = random.Random(seed)
    start_at = time.time() + 3600  # an hour ahead: within the filled day
    latencies: list[float] = []
    codes: dict[int, int] = {}
    slots = asyncio.Semaphore(clients)
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=base, headers={"Authorization": f"Bearer {key}"}, timeout=30,
                                 limits=limits) as http:
        t0 = time.perf_counter() + 0.2

        async def submit(i: int) -> None:
            body = _body(rng, start_at)
            if rate:
                due = t0 + i / rate
                await asyncio.sleep(max(0.0, due - time.perf_counter()))
                async with slots:
                    r = await http.post("/v1/flights", json=body)
            else:
                async with slots:
                    due = time.perf_counter()
                    r = await http.post("/v1/flights", json=body)
            latencies.append(time.perf_counter() - due)
            codes[r.status_code] = codes.get(r.status_code, 0) + 1

        await asyncio.gather(*(submit(i) for i in range(total)))
        wall = time.perf_counter() - t0
    lat = np.array(latencies) * 1000
    return {"rate": len(lat) / wall, "p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
            "codes": codes}


def run(db_kind: str, flights: int, clients: int, rate: float, seconds: float, seed: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        if db_kind == "postgres":
            import psycopg

            base_url = os.environ.get("DACM_BENCH_POSTGRES", "postgresql://postgres@127.0.0.1:5432/test")
            schema = f"bench_{uuid.uuid4().hex[:10]}"
            admin = psycopg.connect(base_url, autocommit=True)
            admin.execute(f"CREATE SCHEMA {schema}")
            db = f"{base_url}?options=-csearch_path%3D{schema}"
        else:
            admin, schema = None, ""
            db = str(Path(tmp) / "bench.sqlite3")
        try:
            key = fill(db, flights, seed)
            router, port = free_port(), free_port()
            env = {**os.environ, "DACM_ZENOH__CONNECT": json.dumps([f"tcp/127.0.0.1:{router}"]),
                   "DACM_ROUTER__LISTEN": json.dumps([f"tcp/127.0.0.1:{router}"]),
                   "DACM_API__PORT": str(port), "DACM_LOG__LEVEL": "WARNING",
                   ("DACM_API__DB_URL" if db_kind == "postgres" else "DACM_API__DB_PATH"): db}
            procs = [subprocess.Popen([sys.executable, "-m", "services.cli", name], cwd=ROOT, env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                     for name in ("router", "api")]
            try:
                base = f"http://127.0.0.1:{port}"
                wait_http(f"{base}/v1/health")
                load(base, key, clients, clients * 5, seed + 1, None)  # warm-up
                return {"open": load(base, key, clients, int(rate * seconds), seed, rate),
                        "closed": load(base, key, min(clients, 16), int(rate * seconds / 2), seed + 2, None)}
            finally:
                for p in reversed(procs):
                    p.send_signal(signal.SIGTERM)
                    p.wait(timeout=10)
        finally:
            if admin is not None:
                admin.execute(f"DROP SCHEMA {schema} CASCADE")
                admin.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--flights", type=int, default=10_000)
    p.add_argument("--clients", type=int, default=32)
    p.add_argument("--rate", type=float, default=100.0, help="offered submissions a second (latency)")
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--db", choices=["sqlite", "postgres"], default="sqlite")
    p.add_argument("--seed", type=int, default=1)
    args = p.parse_args()
    print(f"api bench: {args.db}, {args.clients} clients, {args.rate:.0f}/s offered for {args.seconds:.0f} s",
          file=sys.stderr)
    empty = run(args.db, 0, args.clients, args.rate, args.seconds, args.seed)
    full = run(args.db, args.flights, args.clients, args.rate, args.seconds, args.seed)
    for name, r in (("empty store", empty), (f"{args.flights} flights", full)):
        o, c = r["open"], r["closed"]
        print(f"{name:>14}: at {o['rate']:.0f}/s offered p50 {o['p50']:6.1f} ms  p99 {o['p99']:6.1f} ms  "
              f"answers {dict(sorted(o['codes'].items()))};  closed loop {c['rate']:.0f} submissions/s "
              f"(p99 {c['p99']:.0f} ms)")
    print(f"api {args.db}: submission p99 {full['open']['p99']:.1f} ms at {args.rate:.0f}/s with {args.flights} "
          f"flights (target < 50 ms), {full['open']['p99'] / empty['open']['p99']:.2f}x the empty store's "
          f"{empty['open']['p99']:.1f} ms")


if __name__ == "__main__":
    main()
