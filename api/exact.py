"""The strategic check's exact 4D test in worker processes, off the api's interpreter lock.

Python threads share one interpreter lock: a submission at the airspace limits (100 polygons of
100 vertices against the volumes around them) held it for half a second of numpy and Python,
and every other caller's request, which needs the lock dozens of times on its way through the
server, waited about as long (``bench/api.py --hog``: +470 ms at p99). Large batches of pairs
go to a ``spawn`` process pool instead (never fork a process holding a zenoh session); small
ones stay inline, where a process hop would cost more than the test.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor

from services.common.extents import overlaps_4d
from services.common.schemas import Extent, decode, encode

INLINE_PAIRS = 64
"""Fewer pairs than this are tested in the caller's thread."""
CHUNK = 256


def _meets(extent_json: list[bytes], pairs: list[tuple[int, bytes]]) -> list[bool]:
    """In a worker: whether each (extent index, stored shape) pair meets."""
    extents = [decode(e, Extent) for e in extent_json]
    return [overlaps_4d(extents[i], decode(shape, Extent)) for i, shape in pairs]


def _below_the_api() -> None:
    """Workers run at a lower CPU priority than the api's own process: a large submission's
    check waits for the CPU behind everyone else's requests, not the reverse."""
    os.nice(10)


class ExactPool:
    def __init__(self, workers: int = 1) -> None:
        self.executor = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                            initializer=_below_the_api)

    def meets(self, extents: list[Extent], pairs: list[tuple[int, str]]) -> list[bool]:
        encoded = [encode(e) for e in extents]
        raw = [(i, shape.encode()) for i, shape in pairs]
        chunks = [raw[k:k + CHUNK] for k in range(0, len(raw), CHUNK)]
        out: list[bool] = []
        for part in self.executor.map(_meets, [encoded] * len(chunks), chunks):
            out.extend(part)
        return out

    def close(self) -> None:
        self.executor.shutdown(wait=True, cancel_futures=True)
