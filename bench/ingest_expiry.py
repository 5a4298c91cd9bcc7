"""Ingest's expiry per flush: the time-ordered expiry against a full scan, in the same run.

Ingest forgets transponders silent for ``max_age_s`` on every 10 ms flush. A full scan of
every remembered transponder cost 5.9 ms at 10k, 26 ms at 50k and 80 ms at 200k (the no-SPOF
issue), longer than the flush period; the merge now keeps them in acceptance order and pops
from the front (``Merger.expire``). Both run here on the same merger state, with 2% of the
transponders going stale between flushes (the steady state of traffic leaving). Last line:
the time per flush at 200k transponders, and the ratio to the full scan.

    python bench/ingest_expiry.py [TRANSPONDERS...]
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.common.schemas import Observation  # noqa: E402
from services.ingest.merge import Merger, _Last  # noqa: E402

FLUSHES = 50


def filled(n: int, now: float) -> Merger:
    m = Merger()
    for i in range(n):  # oldest first, as accepted: the first ones go stale first
        t = now - m.settings.max_age_s + 0.5 * i / n
        obs = Observation(t=t, id=f"{i:06X}", lat=47.0 + i * 1e-5, lon=8.0, alt_m=1000.0, gs_ms=50.0, track_deg=90.0,
                          source="adsb", stations=["s1"])
        m._store(_Last(obs))
    return m


def full_scan(m: Merger, now: float) -> int:
    """The previous expiry: every entry looked at."""
    cutoff = now - m.settings.max_age_s
    gone = [k for k, v in m.last.items() if v.t < cutoff]
    for k in gone:
        del m.last[k]
    return len(gone)


def per_flush(n: int, expire) -> float:
    now = time.time()
    m = filled(n, now)
    step = 0.5 / FLUSHES  # each flush, 2% of them have gone stale
    started = time.perf_counter()
    gone = 0
    for k in range(1, FLUSHES + 1):
        gone += expire(m, now + k * step)
    elapsed = (time.perf_counter() - started) / FLUSHES
    assert gone >= n * 0.9, (gone, n)  # both forget the same transponders
    return elapsed


def main(sizes: list[int]) -> None:
    print(f"{'transponders':>12} {'full scan ms':>13} {'time-ordered ms':>16} {'ratio':>7}")
    for n in sizes:
        old = per_flush(n, full_scan)
        new = per_flush(n, lambda m, now: m.expire(now))
        print(f"{n:>12} {old * 1e3:>13.3f} {new * 1e3:>16.3f} {old / new:>7.1f}")
    print(f"expiry per flush at {sizes[-1]} transponders: {new * 1e3:.3f} ms, "
          f"{old / new:.1f}x faster than the full scan")


if __name__ == "__main__":
    main([int(a) for a in sys.argv[1:]] or [10_000, 50_000, 200_000])
