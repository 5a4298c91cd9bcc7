"""Risk assessment of one protected drone against N twins: vectorised core vs a per-pair loop.

Prints the pairs/s of both and, on its last line, the speed-up (a ratio measured
in the same run, so a busy machine affects both alike).

    python bench/deconflict_assess.py [N]
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np

from services.common.config import DeconflictConfig
from services.common.geodesy import destination, haversine_m
from services.common.schemas import Twin
from services.deconflict.policy import assess, zone_settings
from services.deconflict.zones import classify, travel_distances


def twins(n: int, rng: np.random.Generator) -> list[Twin]:
    out = []
    for i in range(n):
        lat, lon = destination(47.4, 8.5, rng.uniform(0, 360), rng.uniform(0, 30_000))
        out.append(Twin(t=0.0, id=f"T{i}", lat=float(lat), lon=float(lon),
                        alt_m=float(rng.uniform(100, 3000)), ve=float(rng.normal(0, 50)),
                        vn=float(rng.normal(0, 50)), vu=0.0, sigma_h_m=10.0, sigma_v_m=15.0,
                        t_meas=0.0, source="adsb", region="n47e008"))
    return out


def loop_baseline(me: Twin, others: list[Twin], cfg: DeconflictConfig) -> int:
    """The same zones and bands, one pair at a time in plain Python."""
    s = zone_settings(cfg)
    risky = 0
    me_ictd, me_pctd = (float(v) for v in travel_distances(math.hypot(me.ve, me.vn), s))
    for o in others:
        ground = float(haversine_m(me.lat, me.lon, o.lat, o.lon))
        if ground > cfg.moi_radius_m:
            continue
        d = math.hypot(ground, me.alt_m - o.alt_m)
        o_ictd, o_pctd = (float(v) for v in travel_distances(math.hypot(o.ve, o.vn), s))
        grow = 2.0 * (me.sigma_h_m + o.sigma_h_m)
        risk, _p = classify(d, me_ictd + o_ictd + grow, me_pctd + o_pctd + grow)
        risky += int(risk > 0)
    return risky


def rate(fn, n: int, repeats: int) -> float:
    start = time.perf_counter()
    for _ in range(repeats):
        fn()
    return n * repeats / (time.perf_counter() - start)


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 2000
    rng = np.random.default_rng(0)
    cfg = DeconflictConfig(response_time_s=0.0)
    me = twins(1, rng)[0]
    others = twins(n, rng)
    vec = rate(lambda: assess(me, others, cfg, 0.0), n, 20)
    base = rate(lambda: loop_baseline(me, others, cfg), n, 2)
    print(f"pairs: {n}")
    print(f"vectorised assess: {vec:,.0f} pairs/s")
    print(f"per-pair loop baseline: {base:,.0f} pairs/s")
    print(f"speed-up vectorised/loop: {vec / base:.1f}x")


if __name__ == "__main__":
    main()
