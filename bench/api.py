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

With ``--hog``, the filled store's load is run twice more: once as it is, once while another
operator submits, back to back over its own connection, flights at the size limits of
``[airspace]`` (``max_volumes`` polygons of ``max_vertices`` vertices, ``max_side_m`` across)
in the same area: the strategic check's exact test of those runs outside the write lock, so
the others' submissions should wait at most about 100 ms more (the UTM issue's target).

    python bench/api.py [--flights 10000] [--clients 32] [--rate 100] [--seconds 20] [--db sqlite|postgres] [--hog]

Last line: p99 submission latency with the filled store, and the ratio (with ``--hog``: the
p99 and p50 with the hog against without it).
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
from services.common.config import AirspaceConfig  # noqa: E402
from services.common.extents import corridor  # noqa: E402
from services.common.geodesy import destination  # noqa: E402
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


DRONE = {"model": "multirotor", "max_speed_ms": 15, "climb_ms": 3, "descent_ms": 2, "diversion_deg": 60,
         "turn_rate_dps": 90, "control": "FA", "mission": "air", "mavlink": ""}


def fill(db: str, flights: int, seed: int) -> tuple[str, str]:
    """Two operators with a drone each (the bench's and the hog's); ``flights`` accepted flights
    over the next day. Returns their keys."""
    store = Store(db)
    op, key = store.create_operator("bench")
    store.create_drone(op, {"id": "bench-drone", "transponder": "BENCH1", **DRONE})
    hog, hog_key = store.create_operator("hog")
    store.create_drone(hog, {"id": "hog-drone", "transponder": "HOG1", **DRONE})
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
    return key, hog_key


def hog_body(rng: random.Random, start_at: float, cfg: AirspaceConfig) -> dict:
    """A flight at the limits: max_volumes polygons of max_vertices, max_side_m across."""
    volumes = []
    for _ in range(cfg.max_volumes):
        lat = AREA[0] + rng.uniform(0.05, AREA[2] - 0.05)
        lon = AREA[1] + rng.uniform(0.05, AREA[2] - 0.05)
        r = cfg.max_side_m / 2 * 0.99
        pts = [destination(lat, lon, 360.0 * k / cfg.max_vertices, r) for k in range(cfg.max_vertices)]
        t0 = start_at + rng.uniform(0, DAY - 7200)
        volumes.append({"volume": {"outline_polygon": {"vertices": [{"lat": float(a), "lng": float(b)} for a, b in pts]},
                                   "altitude_lower": {"value": 450, "reference": "W84", "units": "M"},
                                   "altitude_upper": {"value": 650, "reference": "W84", "units": "M"}},
                        "time_start": {"value": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t0)), "format": "RFC3339"},
                        "time_end": {"value": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t0 + 3600)),
                                     "format": "RFC3339"}})
    return {"drone_id": "hog-drone", "volumes": volumes}


def hog_bodies(n: int = 40) -> list[bytes]:
    """Made before the load: made during it, in the measuring client's event loop, each one
    (10,000 vertices) stalled that loop and showed up as the others' latency."""
    rng, cfg = random.Random(7), AirspaceConfig()
    return [json.dumps(hog_body(rng, time.time() + 3600, cfg)).encode() for _ in range(n)]


async def _hog(base: str, key: str, stop: asyncio.Event, out: dict, bodies: list[bytes]) -> None:
    """Submits flights at the limits back to back until ``stop``."""
    headers = {"Authorization": f"Bearer {key}", "Content-Type": "application/json"}
    async with httpx.AsyncClient(base_url=base, headers=headers, timeout=600) as http:
        k = 0
        while not stop.is_set():
            body = bodies[k % len(bodies)]
            k += 1
            t = time.perf_counter()
            r = await http.post("/v1/flights", content=body)
            out.setdefault("ms", []).append((time.perf_counter() - t) * 1000)
            out.setdefault("codes", {}).setdefault(r.status_code, 0)
            out["codes"][r.status_code] += 1


def _body(rng: random.Random, start_at: float) -> dict:
    """A flight an hour to a day ahead, somewhere in the area."""
    start = start_at + rng.uniform(0, DAY - 7200)
    return {"drone_id": "bench-drone", "route": random_route(rng),
            "time_start": {"value": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(start)), "format": "RFC3339"}}


def load(base: str, key: str, clients: int, total: int, seed: int, rate: float | None,
         hog_key: str = "") -> dict:
    """``total`` POST /v1/flights over ``clients`` connections: on a schedule of ``rate`` a second
    (latency from the scheduled time), or as fast as answered when ``rate`` is None.

    One asyncio client: Python threads as clients measured their own GIL
    waits (a p99 of hundreds of ms here that the server never saw)."""
    return asyncio.run(_load(base, key, clients, total, seed, rate, hog_key))


async def _load(base: str, key: str, clients: int, total: int, seed: int, rate: float | None,
                hog_key: str = "") -> dict:
    rng = random.Random(seed)
    start_at = time.time() + 3600  # an hour ahead: within the filled day
    latencies: list[float] = []
    codes: dict[int, int] = {}
    slots = asyncio.Semaphore(clients)
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    hog: dict = {}
    stop = asyncio.Event()
    hogging = asyncio.ensure_future(_hog(base, hog_key, stop, hog, hog_bodies())) if hog_key else None
    if hogging is not None:
        await asyncio.sleep(1.0)  # its first submission under way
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
    if hogging is not None:
        stop.set()
        await hogging
    lat = np.array(latencies) * 1000
    return {"rate": len(lat) / wall, "p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
            "codes": codes, "hog": hog}


def run(db_kind: str, flights: int, clients: int, rate: float, seconds: float, seed: int,
        with_hog: bool = False) -> dict:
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
            key, hog_key = fill(db, flights, seed)
            router, port = free_port(), free_port()
            env = {**os.environ, "DACM_ZENOH__CONNECT": json.dumps([f"tcp/127.0.0.1:{router}"]),
                   "DACM_ROUTER__LISTEN": json.dumps([f"tcp/127.0.0.1:{router}"]),
                   "DACM_API__PORT": str(port), "DACM_LOG__LEVEL": "WARNING",
                   # One bench operator submits thousands of flights as fast as it is answered:
                   # the per-operator caps would (rightly) stop it; they are not what is measured.
                   "DACM_API__RATE_PER_S": "1000000", "DACM_API__RATE_BURST": "1000000",
                   "DACM_AIRSPACE__MAX_LIVE_FLIGHTS": "10000000", "DACM_AIRSPACE__MAX_HELD_KM2": "1e12",
                   ("DACM_API__DB_URL" if db_kind == "postgres" else "DACM_API__DB_PATH"): db}
            procs = [subprocess.Popen([sys.executable, "-m", "services.cli", name], cwd=ROOT, env=env,
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                     for name in ("router", "api")]
            try:
                base = f"http://127.0.0.1:{port}"
                wait_http(f"{base}/v1/health")
                load(base, key, clients, clients * 5, seed + 1, None)  # warm-up
                out = {"open": load(base, key, clients, int(rate * seconds), seed, rate),
                       "closed": load(base, key, min(clients, 16), int(rate * seconds / 2), seed + 2, None)}
                if with_hog:
                    out["hogged"] = load(base, key, clients, int(rate * seconds), seed + 3, rate, hog_key)
                    out["unhogged"] = load(base, key, clients, int(rate * seconds), seed + 3, rate)
                return out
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
    p.add_argument("--hog", action="store_true", help="also: another operator submitting flights at the limits")
    args = p.parse_args()
    print(f"api bench: {args.db}, {args.clients} clients, {args.rate:.0f}/s offered for {args.seconds:.0f} s",
          file=sys.stderr)
    empty = run(args.db, 0, args.clients, args.rate, args.seconds, args.seed)
    full = run(args.db, args.flights, args.clients, args.rate, args.seconds, args.seed, args.hog)
    for name, r in (("empty store", empty), (f"{args.flights} flights", full)):
        o, c = r["open"], r["closed"]
        print(f"{name:>14}: at {o['rate']:.0f}/s offered p50 {o['p50']:6.1f} ms  p99 {o['p99']:6.1f} ms  "
              f"answers {dict(sorted(o['codes'].items()))};  closed loop {c['rate']:.0f} submissions/s "
              f"(p99 {c['p99']:.0f} ms)")
    if args.hog:
        h, u = full["hogged"], full["unhogged"]
        hog = h["hog"]
        ms = np.array(hog.get("ms", [0.0]))
        print(f"  with the hog: p50 {h['p50']:6.1f} ms  p99 {h['p99']:6.1f} ms  answers {dict(sorted(h['codes'].items()))}")
        print(f"  without it:   p50 {u['p50']:6.1f} ms  p99 {u['p99']:6.1f} ms  answers {dict(sorted(u['codes'].items()))}")
        print(f"  the hog: {len(ms)} submissions at the limits, answers {dict(sorted(hog.get('codes', {}).items()))}, "
              f"each {np.median(ms):.0f} ms (median)")
        print(f"api {args.db}: another operator's submission p99 {h['p99']:.1f} ms with a hog at the limits "
              f"against {u['p99']:.1f} ms without (+{h['p99'] - u['p99']:.1f} ms, {h['p99'] / u['p99']:.2f}x; "
              f"p50 +{h['p50'] - u['p50']:.1f} ms; target +100 ms)")
        return
    print(f"api {args.db}: submission p99 {full['open']['p99']:.1f} ms at {args.rate:.0f}/s with {args.flights} "
          f"flights (target < 50 ms), {full['open']['p99'] / empty['open']['p99']:.2f}x the empty store's "
          f"{empty['open']['p99']:.1f} ms")


if __name__ == "__main__":
    main()
