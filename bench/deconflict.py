"""Deconfliction cycle time at grid scale, against an all-pairs numpy baseline (and BlueSky).

Tracks at the density of 20,000 per 1 x 1 degree tile (about 111 x 75 km; beyond 20k
the area grows; `--fixed-area` keeps one tile and lets the density grow): 10% are
registered drones flying straight routes (the protected ones), 60% other
drones, 25% light aircraft, 5% airliners, at their usual heights and speeds.
The registered drones obey their commands (turning at once to the commanded
target), everything else flies straight, and cycles are timed after 10 s of
flight (the first ones resolve every conflict the random start put in place).
For each N it times :func:`services.deconflict.cycle.cycle` (the very code
the service runs: picture, grid index, pair table, per-drone state machine
where something is going on) over steady-state cycles, and in the same run
the same pair assessment over *every* (protected drone, track) pair, which is
what the cycle would cost without the index. At 100k tracks the baseline is
timed on a sample of the drones and scaled (it is linear in them).

BlueSky's C++ state-based detection (all traffic against all traffic, its
own method) is timed where ``bluesky`` imports, or through
``--bluesky-python`` naming an interpreter that has it (``pip install
bluesky-simulator``), up to 20k tracks (it is quadratic: 100k would take tens
of minutes).

    python bench/deconflict.py [--sizes 1000,10000,20000,100000] [--cycles 5]
                               [--bluesky-python PATH]
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.common.config import DeconflictConfig  # noqa: E402
from services.common.geodesy import EARTH_RADIUS_M, destination  # noqa: E402
from services.common.schemas import DroneInfo, FlightInfo, Twin, Waypoint  # noqa: E402
from services.deconflict.cycle import CycleStats, cycle, fresh_twins  # noqa: E402
from services.deconflict.index import GridIndex  # noqa: E402
from services.deconflict.picture import (  # noqa: E402
    VERTICAL_RATE_MARGIN_MS,
    assess_pairs,
    build_picture,
    neighbours,
    reach_m,
    reach_pair_m,
)
from services.deconflict.policy import DroneState  # noqa: E402
from services.sim.study import bluesky_python  # noqa: E402

LAT0, LON0 = 47.0, 8.0
KINDS = (("protected", 0.10, (5, 20), (30, 150)), ("drone", 0.60, (5, 20), (30, 150)),
         ("light", 0.25, (40, 70), (300, 1500)), ("airliner", 0.05, (100, 250), (1000, 11000)))
BASELINE_PAIRS = 4_000_000
"""Pairs per chunk of the all-pairs baseline (bounded memory)."""
BASELINE_SAMPLE = 400
"""Drones the baseline is timed on when there are more (then scaled)."""
BLUESKY_MAX = 20_000
DENSITY_TRACKS = 20_000
"""Tracks per 1 x 1 degree tile in the default world (1.7 unregistered and 0.24 registered
drones per km2 at 30-150 m, 0.7 light aircraft per km2): beyond 20k the area grows."""


def world(n: int, seed: int = 1, side_deg: float = 1.0) -> dict:
    """N tracks uniform over a ``side_deg`` square from 47 N 8 E."""
    rng = np.random.default_rng(seed)
    counts = [int(round(n * share)) for _k, share, _s, _a in KINDS]
    counts[1] += n - sum(counts)
    kind = np.concatenate([[k] * c for (k, *_), c in zip(KINDS, counts, strict=True)])
    speed = np.concatenate([rng.uniform(*s, c) for (_k, _sh, s, _a), c in zip(KINDS, counts, strict=True)])
    alt = np.concatenate([rng.uniform(*a, c) for (_k, _sh, _s, a), c in zip(KINDS, counts, strict=True)])
    lat = LAT0 + rng.uniform(0, side_deg, n)
    lon = LON0 + rng.uniform(0, side_deg, n)
    track = rng.uniform(0, 360, n)
    rad = np.radians(track)
    return {"kind": kind, "speed": speed, "alt": alt, "lat": lat, "lon": lon, "track": track,
            "ve": speed * np.sin(rad), "vn": speed * np.cos(rad)}


def fly(w: dict, dt: float) -> None:
    w["lat"] = w["lat"] + np.degrees(w["vn"] * dt / EARTH_RADIUS_M)
    w["lon"] = w["lon"] + np.degrees(w["ve"] * dt / (EARTH_RADIUS_M * np.cos(np.radians(w["lat"]))))


def obey(w: dict, i: int, lat: float, lon: float, speed: float) -> None:
    """A commanded drone turns at once towards its target (the bench's autopilot)."""
    de = math.radians(lon - w["lon"][i]) * EARTH_RADIUS_M * math.cos(math.radians(w["lat"][i]))
    dn = math.radians(lat - w["lat"][i]) * EARTH_RADIUS_M
    d = math.hypot(de, dn)
    if d < 1.0 or speed <= 0:
        w["ve"][i] = w["vn"][i] = 0.0
        return
    w["ve"][i], w["vn"][i] = de / d * speed, dn / d * speed


def twins_at(w: dict, t: float) -> list[Twin]:
    """The tracks now, each last measured 1 s ago (the data delay)."""
    lat, lon, ve, vn = w["lat"], w["lon"], w["ve"], w["vn"]
    out = []
    for i in range(len(lat)):
        protected = w["kind"][i] == "protected"
        out.append(Twin(t=t, id=f"T{i}", lat=float(lat[i]), lon=float(lon[i]), alt_m=float(w["alt"][i]),
                        ve=float(ve[i]), vn=float(vn[i]), vu=0.0, sigma_h_m=3.0, sigma_v_m=3.0, t_meas=t - 1.0,
                        source="ec" if protected else "adsb", region="n47e008",
                        drone=f"d{i}" if protected else None))
    return out


def registry(w: dict, rows: np.ndarray | None = None) -> tuple[dict[str, DroneInfo], dict[str, FlightInfo]]:
    """The registered drones (``rows``: these of them; default every protected one) and their
    flights: a straight route from 500 m behind them to 20 km ahead."""
    drones, flights = {}, {}
    for i in (np.flatnonzero(w["kind"] == "protected") if rows is None else rows).tolist():
        d = f"d{i}"
        drones[d] = DroneInfo(id=d, operator="bench", transponder=f"T{i}")
        a = destination(w["lat"][i], w["lon"][i], w["track"][i] + 180.0, 500.0)
        b = destination(w["lat"][i], w["lon"][i], w["track"][i], 20_000.0)
        alt = float(w["alt"][i])
        flights[d] = FlightInfo(id=f"f{i}", drone=d, operator="bench", speed_ms=float(w["speed"][i]),
                                route=[Waypoint(lat=float(a[0]), lon=float(a[1]), alt_m=alt),
                                       Waypoint(lat=float(b[0]), lon=float(b[1]), alt_m=alt)])
    return drones, flights


def time_cycles(w: dict, cfg: DeconflictConfig, cycles: int, warm_s: float
                ) -> tuple[list[float], CycleStats, int]:
    """Cycles over a world whose registered drones obey their commands; only the cycles
    after ``warm_s`` of flight are timed (the first ones find every route leg and
    resolve every conflict the random start put in place at once)."""
    w = {k: v.copy() for k, v in w.items()}
    drones, flights = registry(w)
    states: dict[str, DroneState] = {}
    times, stats, commands = [], CycleStats(), 0
    dt = 1.0 / cfg.cycle_hz
    warm = int(round(warm_s / dt))
    for k in range(warm + cycles):
        t = k * dt
        twins = fresh_twins(twins_at(w, t), cfg, t)
        started = time.perf_counter()
        out = cycle(states, twins, drones, flights.get, cfg, t, stats=stats)
        elapsed = time.perf_counter() - started
        for o in out:
            i = int(o.drone[1:])
            for r in o.responses:
                commands += 1
                if r.type in ("reposition", "return_to_start"):
                    obey(w, i, r.lat, r.lon, r.speed_ms)
                elif r.type == "hold":
                    obey(w, i, 0.0, 0.0, 0.0)
                elif r.type == "resume":
                    wp = flights[o.drone].route[r.waypoint]
                    obey(w, i, wp.lat, wp.lon, flights[o.drone].speed_ms)
        if k >= warm:
            times.append(elapsed)
        fly(w, dt)
    return times, stats, commands


def time_all_pairs(w: dict, cfg: DeconflictConfig) -> tuple[float, bool]:
    """Seconds of the same pair assessment over every (protected, track) pair; scaled when sampled."""
    twins = twins_at(w, 0.0)
    pic = build_picture(twins, 0.0)
    protected = np.flatnonzero(w["kind"] == "protected")
    sampled = len(protected) > BASELINE_SAMPLE and len(twins) > 20_000
    rows = protected[:BASELINE_SAMPLE] if sampled else protected
    n = len(twins)
    per_chunk = max(1, BASELINE_PAIRS // n)
    started = time.perf_counter()
    for c in range(0, len(rows), per_chunk):
        chunk = rows[c:c + per_chunk]
        me = np.repeat(chunk, n)
        other = np.tile(np.arange(n), len(chunk))
        keep = me != other
        assess_pairs(pic, me[keep], other[keep], cfg)
    elapsed = time.perf_counter() - started
    return (elapsed * len(protected) / len(rows) if sampled else elapsed), sampled


class KDTreeIndex:
    """scipy's cKDTree behind the grid index's interface (for :func:`neighbours`)."""

    def __init__(self, xy: np.ndarray) -> None:
        from scipy.spatial import cKDTree

        self.xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        self.tree = cKDTree(self.xy)

    @classmethod
    def build(cls, xy: np.ndarray, _cell_m: float) -> KDTreeIndex:
        return cls(xy)

    def query_distances(self, centres: np.ndarray, radii) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        centres = np.asarray(centres, dtype=float).reshape(-1, 2)
        found = self.tree.query_ball_point(centres, np.broadcast_to(radii, (len(centres),)))
        qi = np.repeat(np.arange(len(centres)), [len(f) for f in found])
        ti = np.fromiter((j for f in found for j in f), dtype=np.int64, count=len(qi))
        return qi, ti, np.hypot(*(self.xy[ti] - centres[qi]).T)


def time_detection(w: dict, cfg: DeconflictConfig, repeats: int = 5) -> dict:
    """The detection part alone, on the same picture and the same protected drones, each
    followed by the same pair assessment: the cycle's grouped grid index; the same groups on
    a k-d tree (scipy's cKDTree); and one plain k-d tree over every track with one radius
    from the fastest track (then the same exact reach test, so the same pairs are assessed)."""
    pic = build_picture(twins_at(w, 0.0), 0.0)
    everyone = np.flatnonzero(w["kind"] == "protected")
    sampled = len(everyone) > BASELINE_SAMPLE and len(pic.twins) > 20_000
    protected = everyone[:BASELINE_SAMPLE] if sampled else everyone
    scale = len(everyone) / len(protected)
    exclude = np.full(len(protected), -1, dtype=np.int64)
    speed = np.maximum(np.hypot(pic.intent[:, 0], pic.intent[:, 1]), np.hypot(pic.vel[:, 0], pic.vel[:, 1]))
    horizon = max(cfg.lookahead_s, cfg.resolve_horizon_s)

    def grid(index=GridIndex) -> int:
        me, other = neighbours(pic, protected, exclude, cfg, index=index)
        return len(assess_pairs(pic, me, other, cfg))

    def plain() -> int:
        qi, ti, d = KDTreeIndex(pic.xy).query_distances(pic.xy[protected],
                                                        reach_m(speed[protected], float(speed.max()), cfg))
        me, other = protected[qi], ti
        climb = (np.abs(pic.vel[me, 2]) + np.abs(pic.vel[other, 2]) + 2 * VERTICAL_RATE_MARGIN_MS) * horizon
        keep = ((me != other) & (d <= reach_pair_m(speed[me], speed[other], cfg))
                & (np.abs(pic.alt[me] - pic.alt[other]) <= max(cfg.advisory_v_m, cfg.separation_v_m) + climb))
        return len(assess_pairs(pic, me[keep], other[keep], cfg))

    out = {}
    for name, fn in (("grid", grid), ("kd_groups", lambda: grid(KDTreeIndex)), ("kd_plain", plain)):
        times = []
        for _ in range(repeats):
            started = time.perf_counter()
            pairs = fn()
            times.append(time.perf_counter() - started)
        out[name] = (float(np.median(times)) * scale, int(pairs * scale))
    out["sampled"] = sampled
    return out


BLUESKY_SCRIPT = r"""
import sys, time, types, numpy as np
from bluesky.traffic.asas import cstatebased
d = np.load(sys.argv[1])


def aircraft(rows):
    return types.SimpleNamespace(lat=d["lat"][rows], lon=d["lon"][rows], trk=d["trk"][rows], gs=d["gs"][rows],
                                 alt=d["alt"][rows], vs=d["vs"][rows], id=[f"A{i}" for i in rows], ntraf=len(rows))


def timed(own, intruder):
    n = own.ntraf
    rpz, hpz, look = np.full(n, 50.0), np.full(n, 15.0), np.full(n, 60.0)  # m, m, s
    t = time.perf_counter()
    cstatebased.detect(own, intruder, rpz, hpz, look)
    return time.perf_counter() - t


every = aircraft(np.arange(len(d["lat"])))
full = timed(every, every)
# Like for like: the protected drones as ownships against every track, where its detection
# takes an ownship set apart from the intruders; else its all-vs-all cost scaled to them
# (linear in the ownships for the same intruders).
try:
    same, how = timed(aircraft(d["protected"]), every), "measured"
except Exception:  # noqa: BLE001 - an older or stricter BlueSky: say so and scale
    same, how = full * len(d["protected"]) / len(d["lat"]), "scaled"
print(full, same, how)
"""


def time_bluesky(w: dict, python: str) -> tuple[float, float, str] | None:
    """BlueSky's detection all against all (its own method) and with the protected drones as
    the ownships (like for like with the cycle), seconds, and how the latter was had."""
    n = len(w["lat"])
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "traffic.npz"
        np.savez(path, lat=w["lat"], lon=w["lon"], trk=w["track"], gs=w["speed"], alt=w["alt"], vs=np.zeros(n),
                 protected=np.flatnonzero(w["kind"] == "protected"))
        try:
            out = subprocess.run([python, "-c", BLUESKY_SCRIPT, str(path)], capture_output=True, text=True,
                                 timeout=1800, check=True)
        except (subprocess.SubprocessError, OSError) as err:
            print(f"  BlueSky run failed: {err}", file=sys.stderr)
            return None
    full, same, how = out.stdout.strip().splitlines()[-1].split()
    return float(full), float(same), how


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="1000,10000,20000,100000")
    ap.add_argument("--cycles", type=int, default=10)
    ap.add_argument("--warm", type=float, default=10.0, help="seconds flown before cycles are timed")
    ap.add_argument("--bluesky-python", default=None)
    ap.add_argument("--json", default=None, help="write the rows here as JSON")
    ap.add_argument("--fixed-area", action="store_true",
                    help="every size in one 1 x 1 degree tile (density grows with N) instead of "
                         f"{DENSITY_TRACKS} tracks per tile (the area grows with N)")
    args = ap.parse_args(argv)
    cfg = DeconflictConfig()
    bs = bluesky_python(args.bluesky_python)
    if bs is None:
        print("BlueSky: not installed here (pip install bluesky-simulator, or --bluesky-python PATH); skipped")
    rows = []
    print(f"{'tracks':>7} {'drones':>6} {'pairs':>9} {'active':>6} {'cycle p50':>10} {'cycle max':>10} "
          f"{'detect':>9} {'k-d grp':>9} {'k-d one':>9} {'all-pairs':>11} {'vs all':>7} {'BlueSky same':>13} {'all x all':>9}")
    for n in (int(s) for s in args.sizes.split(",")):
        side = 1.0 if args.fixed_area else math.sqrt(max(1.0, n / DENSITY_TRACKS))
        w = world(n, side_deg=side)
        times, stats, commands = time_cycles(w, cfg, args.cycles, args.warm)
        base, sampled = time_all_pairs(w, cfg)
        det = time_detection(w, cfg)
        blue = time_bluesky(w, bs) if bs and n <= BLUESKY_MAX else None
        p50 = float(np.median(times))
        (grid_s, grid_pairs), (kd_s, kd_pairs), (one_s, one_pairs) = det["grid"], det["kd_groups"], det["kd_plain"]
        row = {"tracks": n, "protected": stats.protected, "pairs": stats.pairs, "active": stats.active,
               "cycle_p50_ms": round(p50 * 1e3, 1), "cycle_max_ms": round(max(times) * 1e3, 1),
               "detection_ms": round(grid_s * 1e3, 1), "detection_pairs": grid_pairs,
               "kdtree_groups_ms": round(kd_s * 1e3, 1), "kdtree_groups_pairs": kd_pairs,
               "kdtree_plain_ms": round(one_s * 1e3, 1), "kdtree_plain_pairs": one_pairs,
               "kdtree_over_detection": round(kd_s / grid_s, 2), "detection_sampled": det["sampled"],
               "all_pairs_ms": round(base * 1e3, 1), "all_pairs_sampled": sampled,
               "speed_up": round(base / p50, 1),
               "bluesky_all_s": None if blue is None else round(blue[0], 3),
               "bluesky_same_ownships_s": None if blue is None else round(blue[1], 3),
               "bluesky_same_ownships_how": None if blue is None else blue[2],
               "bluesky_same_over_cycle": None if blue is None else round(blue[1] / p50, 2),
               "bluesky_same_over_detection": None if blue is None else round(blue[1] / grid_s, 2),
               "commands": commands}
        rows.append(row)
        if kd_pairs != grid_pairs:
            print(f"  warning: the k-d tree found {kd_pairs} pairs, the grid {grid_pairs}", file=sys.stderr)
        same = "-" if blue is None else f"{blue[1] * 1e3:.1f} ms{'~' if blue[2] == 'scaled' else ' '}"
        every = "-" if blue is None else f"{blue[0] * 1e3:.0f} ms"
        star = "*" if det["sampled"] else " "
        print(f"{n:>7} {stats.protected:>6} {stats.pairs:>9} {stats.active:>6} {p50 * 1e3:>8.1f} ms "
              f"{max(times) * 1e3:>8.1f} ms {grid_s * 1e3:>6.1f} ms{star}{kd_s * 1e3:>6.1f} ms{star}"
              f"{one_s * 1e3:>6.1f} ms{star}"
              f"{base * 1e3:>9.0f} ms{'*' if sampled else ' '} {base / p50:>6.1f}x {same:>13} {every:>9}",
              flush=True)
    print("cycle: the service's whole cycle (picture, index, pairs, every drone's state machine and "
          "resolution); detect: its grid index and pair assessment alone; k-d grp: the same with scipy's "
          "cKDTree in place of the grid (same groups, same pairs); k-d one: one cKDTree over every track "
          "searched with the fastest track's reach, then the same exact reach test and assessment; all-pairs: the same assessment over every (drone, track) "
          "pair; vs all: all-pairs over the cycle. BlueSky same: its C++ detection with the same "
          "ownships (the registered drones) against every track, like for like with detect (a "
          "detection only: no zones, intent, resolution or state machine); all x all: every track against every "
          "track, its own method (not like for like: it protects ten times as many ownships).")
    if any(r["all_pairs_sampled"] or r["detection_sampled"] for r in rows):
        print(f"* timed on {BASELINE_SAMPLE} of the drones and scaled (linear in them)")
    if any(r["bluesky_same_ownships_how"] == "scaled" for r in rows):
        print("~ this BlueSky takes no ownship set apart from its intruders: all x all scaled to them")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    by = {r["tracks"]: r for r in rows}
    key = by.get(20_000) or rows[-1]
    last = by.get(100_000) or rows[-1]
    blue_text = ("" if key["bluesky_same_over_cycle"] is None
                 else f", BlueSky's detection with the same ownships {key['bluesky_same_over_detection']}x "
                      f"this detection and {key['bluesky_same_over_cycle']}x the whole cycle")
    print(f"deconflict: {key['tracks']} tracks {key['cycle_p50_ms']} ms a cycle "
          f"({key['speed_up']}x faster than all-pairs numpy; k-d tree in place of the grid "
          f"{key['kdtree_over_detection']}x the grid's detection{blue_text}); "
          f"{last['tracks']} tracks {last['cycle_p50_ms']} ms ({last['speed_up']}x)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
