"""Twin updates per second for one tracker shard, batched, against filterpy one track at a time.

Prints the rates of the batched filter core (arrays in, arrays out), of the
shard's whole table path (ids, frames, filter, bookkeeping), of the table path
with one snapshot of every twin per round (the columns a shard publishes:
every twin updated once and published once), of the same with the snapshot
encoded (the bytes put), and of filterpy's
``KalmanFilter`` stepping one track at a time (the baseline, same run), the
memory per twin, and on its last line the speed-up with the snapshot over filterpy.

    python bench/tracker.py [TWINS] [ROUNDS]
"""

from __future__ import annotations

import sys
import time
import tracemalloc

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter

from services.common.config import TrackerConfig
from services.common.geodesy import EARTH_RADIUS_M
from services.tracker import batch
from services.tracker.twins import Measurements, TwinTable

WARM_UP = 6


def measurements(n: int, t: float, rng: np.random.Generator, ids: list[str]) -> Measurements:
    """Reports of n aircraft flying straight at 80-250 m/s, with 15 m position noise."""
    seed = np.random.default_rng(1)  # the same fleet every call
    lat0 = 47.0 + seed.uniform(0, 1, n)
    lon0 = 8.0 + seed.uniform(0, 1, n)
    speed = seed.uniform(80, 250, n)
    track = np.radians(seed.uniform(0, 360, n))
    ve, vn = speed * np.sin(track), speed * np.cos(track)
    lat = lat0 + np.degrees((vn * t + rng.normal(0, 15, n)) / EARTH_RADIUS_M)
    lon = lon0 + np.degrees((ve * t + rng.normal(0, 15, n)) / (EARTH_RADIUS_M * np.cos(np.radians(lat0))))
    return Measurements(
        ids=ids, t=np.full(n, t), lat=lat, lon=lon, alt=np.full(n, 10_000.0) + rng.normal(0, 20, n),
        vel=np.stack([ve, vn, np.zeros(n)], axis=1) + rng.normal(0, 2, (n, 3)),
        has_vel=np.ones(n, dtype=bool), sigma_h=np.full(n, 15.0), sigma_v=np.full(n, 22.5),
        sigma_vel=np.full(n, 5.0), accel=np.full(n, 3.0), source=np.zeros(n, dtype=np.int8),
        callsign=["SWR1"] * n)


def filterpy_rate(steps: int) -> float:
    kf = KalmanFilter(dim_x=6, dim_z=6)
    kf.H = np.eye(6)
    kf.R = np.diag([225.0, 2.0, 225.0, 2.0, 506.0, 2.0])
    kf.P *= 100.0
    z = np.zeros(6)
    start = time.perf_counter()
    for k in range(steps):
        dt = 1.0 + (k % 3) * 0.1
        kf.F = np.kron(np.eye(3), np.array([[1.0, dt], [0.0, 1.0]]))
        kf.Q = Q_discrete_white_noise(dim=2, dt=dt, var=9.0, block_size=3, order_by_dim=True)
        kf.predict()
        kf.update(z)
    return steps / (time.perf_counter() - start)


def core_rate(n: int, rounds: int, rng: np.random.Generator) -> float:
    x = rng.normal(size=(n, 3, 2))
    P = np.tile(np.array([225.0, 0.0, 4.0]), (n, 3, 1))
    z = rng.normal(size=(n, 3, 2))
    r_pos = np.full((n, 3), 225.0)
    r_vel = np.full((n, 3), 4.0)
    has_vel = np.ones(n, dtype=bool)
    dt = np.full(n, 1.0)
    accel = np.full(n, 3.0)
    start = time.perf_counter()
    for _ in range(rounds):
        x, P = batch.predict(x, P, dt, accel)
        x, P = batch.update(x, P, z, r_pos, r_vel, has_vel)
    return n * rounds / (time.perf_counter() - start)


def table_rate(n: int, rounds: int, rng: np.random.Generator) -> tuple[float, float, float, float, int]:
    """(table path, with the snapshot, with the snapshot encoded, bytes per twin, memory per twin)."""
    ids = [f"{i:06X}" for i in range(n)]
    tracemalloc.start()
    table = TwinTable(TrackerConfig(), capacity=n)
    table.fuse(measurements(n, 0.0, rng, ids))
    _cur, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    for k in range(WARM_UP):  # steady state: twins tracked for a while
        table.fuse(measurements(n, float(k + 1), rng, ids))
    batches = [measurements(n, float(WARM_UP + k + 1), rng, ids) for k in range(rounds)]
    fused = snapped = encoded = 0.0
    size = 0
    for k, m in enumerate(batches):  # each round: every twin updated, then published once
        start = time.perf_counter()
        table.fuse(m)
        middle = time.perf_counter()
        columns = table.columns(float(WARM_UP + k + 1) + 0.05)
        snap = time.perf_counter()
        size = sum(len(cols.encode()) for cols in columns.values())
        fused += middle - start
        snapped += snap - middle
        encoded += time.perf_counter() - snap
    return (n * rounds / fused, n * rounds / (fused + snapped), n * rounds / (fused + snapped + encoded),
            size / n, peak / n)


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 100_000
    rounds = int(sys.argv[2]) if len(sys.argv) > 2 else 10
    rng = np.random.default_rng(0)
    base = filterpy_rate(3000)
    core = core_rate(n, rounds, rng)
    table, with_snapshot, published, size, per_twin = table_rate(n, rounds, rng)
    print(f"twins: {n}, rounds: {rounds}")
    print(f"filterpy one track at a time: {base:,.0f} updates/s")
    print(f"batched filter core: {core:,.0f} updates/s ({core / base:.0f}x filterpy)")
    print(f"shard table path (ids, frames, filter, bookkeeping): {table:,.0f} updates/s")
    print(f"table path and one snapshot of every twin a round (the columns published): {with_snapshot:,.0f} updates/s")
    print(f"table path, snapshot and its encoding (the bytes put): {published:,.0f} updates/s, {size:.0f} bytes/twin")
    print(f"memory per twin (table, first fill): {per_twin:,.0f} bytes")
    print(f"speed-up table path with its snapshot / filterpy: {with_snapshot / base:.0f}x "
          f"({with_snapshot / 1e6:.2f}M updates/s; encoded too {published / 1e6:.2f}M; the table path alone "
          f"{table / 1e6:.2f}M)")


if __name__ == "__main__":
    main()
