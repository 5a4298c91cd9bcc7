"""Weak scaling of deconflict shards: the same traffic density per region, more regions.

Worlds of 1, 4, 16 and 64 region tiles (1 x 1 degree, squares of them), each tile with
the same traffic (``--per-region`` tracks, 10% of them registered drones; the mix of
``bench/deconflict.py``). Shards own 2 x 2 tiles (one shard per 4 regions; the 1-region
world's shard owns its one tile). For each world it times the cycle of **one** shard, the one
in the middle (the most neighbours: the worst halo), exactly as the service runs it
(:func:`services.deconflict.cycle.cycle` with ``step`` = the drones it owns, the twins of its
tiles and of its halo, the other shards' drones' published states decoded), one shard at a
time on this machine. Included in the shard's time: cutting the neighbouring tiles' twins to
its halo (:func:`services.common.shards.within_halo`) and decoding the published states of
the other shards' drones in it. Counted: the halo twins it hears, the bytes of their batches,
and the drones that cross its border (handoffs) per second with the bytes of their records.

Flat is the target: a shard's cost follows what it owns and its halo, not the grid's size.
The last line is the 64-region shard's cost per owned drone against the 1-region one's (the
same run), and the figure for a country-sized grid (1,000,000 tracks, 100,000 registered
drones at this density): how many shards, and the cores their cycles need.

    python bench/scale.py [--per-region 5000] [--worlds 1,4,16,64] [--cycles 5]
"""

from __future__ import annotations

import argparse
import gc
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from deconflict import KINDS, fly, obey, registry  # noqa: E402

from services.common.config import DeconflictConfig  # noqa: E402
from services.common.geodesy import regions_of  # noqa: E402
from services.common.schemas import DroneStateRecord, Twin, TwinBatch, encode  # noqa: E402
from services.common.shards import halo_regions  # noqa: E402
from services.deconflict.cycle import CycleStats, cycle, fresh_twins  # noqa: E402
from services.deconflict.failover import decode_state, encode_state  # noqa: E402
from services.deconflict.policy import DroneState  # noqa: E402
from services.deconflict.shards import halo_keep  # noqa: E402

LAT0, LON0 = 46.0, 4.0
COUNTRY_TRACKS, COUNTRY_DRONES = 1_000_000, 100_000


def world(side: int, per_region: int, seed: int = 1) -> dict:
    """``side`` x ``side`` tiles from 46 N 4 E, each with ``per_region`` tracks uniform over it."""
    rng = np.random.default_rng(seed)
    n = side * side * per_region
    counts = [int(round(n * share)) for _k, share, _s, _a in KINDS]
    counts[1] += n - sum(counts)
    kind = np.concatenate([[k] * c for (k, *_), c in zip(KINDS, counts, strict=True)])
    rng.shuffle(kind)
    speed = np.empty(n)
    alt = np.empty(n)
    for k, _share, s, a in KINDS:
        m = kind == k
        speed[m] = rng.uniform(*s, m.sum())
        alt[m] = rng.uniform(*a, m.sum())
    tile = np.repeat(np.arange(side * side), per_region)
    lat = LAT0 + tile // side + rng.uniform(0, 1, n)
    lon = LON0 + tile % side + rng.uniform(0, 1, n)
    track = rng.uniform(0, 360, n)
    rad = np.radians(track)
    return {"kind": kind, "speed": speed, "alt": alt, "lat": lat, "lon": lon, "track": track,
            "ve": speed * np.sin(rad), "vn": speed * np.cos(rad)}


def shard_tiles(side: int) -> set[str]:
    """The middle 2 x 2 tiles (the whole world when it is smaller)."""
    if side == 1:
        rows = cols = [0]
    else:
        lo = max(0, side // 2 - 1)
        rows = cols = [lo, lo + 1]
    return {regions_of([LAT0 + r + 0.5], [LON0 + c + 0.5])[0] for r in rows for c in cols}


def twins(w: dict, rows: np.ndarray, regions: list[str], t: float) -> list[Twin]:
    out = []
    for i, region in zip(rows.tolist(), regions, strict=True):
        protected = w["kind"][i] == "protected"
        out.append(Twin(t=t, id=f"T{i}", lat=float(w["lat"][i]), lon=float(w["lon"][i]), alt_m=float(w["alt"][i]),
                        ve=float(w["ve"][i]), vn=float(w["vn"][i]), vu=0.0, sigma_h_m=3.0, sigma_v_m=3.0,
                        t_meas=t - 1.0, source="ec" if protected else "adsb", region=region,
                        drone=f"d{i}" if protected else None))
    return out


def run_world(side: int, per_region: int, cycles: int, warm_s: float, cfg: DeconflictConfig) -> dict:
    """One shard's cycles in a ``side`` x ``side`` world (only the timed work is the shard's)."""
    w = world(side, per_region)
    own = shard_tiles(side)
    registered = np.flatnonzero(w["kind"] == "protected")
    drones, flights = registry(w, registered)
    top = max(d.max_speed_ms for d in drones.values())
    states: dict[str, DroneState] = {}
    foreign: dict[str, bytes] = {}
    decoded: dict[str, DroneState] = {}
    """The other shards' drones' published states (records as on the wire): a clear state each."""
    dt = 1.0 / cfg.cycle_hz
    warm = int(round(warm_s / dt))
    times, cuts, halo_twins, halo_bytes, crossings, record_bytes = [], [], [], [], 0, 0
    owner_before: dict[str, bool] = {}
    stats = CycleStats()
    for k in range(warm + cycles):
        t = k * dt
        regions = regions_of(w["lat"], w["lon"])
        mine_tile = np.fromiter((r in own for r in regions), bool, len(regions))
        # What the shard hears: its tiles, and the twins of the others within its halo (cut
        # from their batches at arrival, timed below with the cycle).
        heard_rows = np.flatnonzero(mine_tile)
        own_in = twins(w, heard_rows, [regions[i] for i in heard_rows], t)
        neighbours = set(regions_of(w["lat"][~mine_tile], w["lon"][~mine_tile])) & halo_regions(own, cfg.halo_m, 1.0)
        near_rows = np.flatnonzero(np.fromiter((r in neighbours for r in regions), bool, len(regions)))
        batches = twins(w, near_rows, [regions[i] for i in near_rows], t)  # the neighbours' whole batches
        cut_started = time.perf_counter()  # at each batch's arrival (once a second), not in the cycle
        keep = halo_keep(batches, own, top, cfg, 1.0) if batches else np.zeros(0, bool)
        cut_s = time.perf_counter() - cut_started
        halo = [tw for tw, kk in zip(batches, keep.tolist(), strict=True) if kk]
        halo = twins(w, np.array([int(tw.id[1:]) for tw in halo], dtype=np.int64), [tw.region for tw in halo], t)
        del batches
        gc.collect()  # the world's garbage (tens of thousands of twins made here) is not the shard's
        started = time.perf_counter()
        picture = fresh_twins(own_in + halo, cfg, t)
        for tw in halo:  # a new record decoded once (the service keeps them by their time)
            if tw.drone and tw.drone in foreign and tw.drone not in decoded:
                decoded[tw.drone] = decode_state(foreign[tw.drone])
        others = {tw.drone: decoded[tw.drone] for tw in halo if tw.drone in decoded}
        owned = {tw.drone for tw in own_in if tw.drone}
        out = cycle(states, picture, drones, flights.get, cfg, t, stats=stats, step=owned, foreign=others,
                    foreign_t=dict.fromkeys(others, t - dt), waiting={}, wait_s=cfg.coord_wait_s)
        elapsed = time.perf_counter() - started
        for tw in halo:  # what the drone's own shard publishes: on its route, flying leg 1
            if tw.drone and tw.drone not in foreign:
                foreign[tw.drone] = encode_state(DroneState(since=t, leg=1))
        for o in out:
            i = int(o.drone[1:])
            for r in o.responses:
                if r.type in ("reposition", "return_to_start"):
                    obey(w, i, r.lat, r.lon, r.speed_ms)
                elif r.type == "resume":
                    wp = flights[o.drone].route[r.waypoint]
                    obey(w, i, wp.lat, wp.lon, flights[o.drone].speed_ms)
        for d in owned | set(owner_before):  # a drone that left or entered the shard: a handoff
            now_mine = d in owned
            if d in owner_before and owner_before[d] != now_mine:
                crossings += 1
                if d in states:
                    record_bytes += len(encode(DroneStateRecord(t=t, drone=d, instance="x", epoch=1,
                                                                state=encode_state(states[d]))))
            owner_before[d] = now_mine
        if k >= warm:
            times.append(elapsed)
            cuts.append(cut_s)
            halo_twins.append(len(halo))
            halo_bytes.append(len(encode(TwinBatch(t=t, region="halo", twins=halo))))
        fly(w, dt)
    seconds = (warm + cycles) * dt
    return {"side": side, "regions": side * side, "tracks": len(w["lat"]), "owned": len(owned),
            "picture": len(picture), "p50": statistics.median(times), "max": max(times),
            "halo_twins": statistics.median(halo_twins), "halo_bytes_s": statistics.median(halo_bytes),
            "handoffs_s": crossings / seconds, "handoff_bytes_s": record_bytes / seconds,
            "cut_ms_s": statistics.median(cuts) * 1e3}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--per-region", type=int, default=5_000, help="tracks per 1 x 1 degree tile")
    ap.add_argument("--worlds", default="1,4,16,64", help="regions per world (squares)")
    ap.add_argument("--cycles", type=int, default=5)
    ap.add_argument("--warm-s", type=float, default=4.0)
    args = ap.parse_args(argv)
    cfg = DeconflictConfig()
    rows = []
    print(f"per region {args.per_region} tracks ({args.per_region // 10} registered drones), shards of "
          f"2 x 2 tiles, halo {cfg.halo_m / 1000:.0f} km, cycle budget {1000 / cfg.cycle_hz:.0f} ms")
    print(f"{'regions':>7} {'tracks':>8} {'owned':>6} {'picture':>8} {'cycle p50':>10} {'max':>9} "
          f"{'us/drone':>9} {'halo twins':>10} {'halo kB/s':>9} {'cut ms/s':>8} {'handoffs/s':>10} {'handoff B/s':>11}")
    for n in [int(x) for x in args.worlds.split(",")]:
        side = math.isqrt(n)
        if side * side != n:
            raise SystemExit(f"--worlds: {n} is not a square number of regions")
        r = run_world(side, args.per_region, args.cycles, args.warm_s, cfg)
        rows.append(r)
        # A twin batch per region is published once a second; the halo's share of them.
        print(f"{r['regions']:>7} {r['tracks']:>8} {r['owned']:>6} {r['picture']:>8} {r['p50'] * 1e3:>8.1f} ms "
              f"{r['max'] * 1e3:>6.1f} ms {r['p50'] / max(r['owned'], 1) * 1e6:>9.1f} {r['halo_twins']:>10.0f} "
              f"{r['halo_bytes_s'] / 1e3:>9.1f} {r['cut_ms_s']:>8.1f} {r['handoffs_s']:>10.2f} {r['handoff_bytes_s']:>11.0f}", flush=True)
    first, last = rows[0], rows[-1]
    full = [r for r in rows if r["regions"] >= 4]
    per = [r["p50"] / max(r["owned"], 1) for r in rows]
    ratio = per[-1] / per[0]
    print(f"cycle per owned drone, {last['regions']} regions against {first['regions']}: {ratio:.2f}x "
          f"(the shard's whole cycle: {last['p50'] * 1e3:.1f} ms against "
          + (f"{full[0]['p50'] * 1e3:.1f} ms for the same 4 tiles with no neighbours)" if full else "-)"))
    ref = full[-1] if full else last
    regions = COUNTRY_TRACKS / args.per_region
    shards = math.ceil(regions / 4)
    cores = shards * ref["p50"] * cfg.cycle_hz
    drones_per_shard = COUNTRY_DRONES / shards
    print(f"country grid: {COUNTRY_TRACKS:,} tracks, {COUNTRY_DRONES:,} registered drones at {args.per_region} "
          f"tracks per tile: {regions:.0f} regions, {shards} shards of 4 ({drones_per_shard:,.0f} drones each), "
          f"{ref['p50'] * 1e3:.0f} ms a cycle each, {cores:.1f} cores for {cfg.cycle_hz:.0f} cycles/s "
          f"(+ a standby per shard)")
    print(f"weak scaling: {last['regions']}-region shard per owned drone {ratio:.2f}x the 1-region one "
          f"(target at most 1.20x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
