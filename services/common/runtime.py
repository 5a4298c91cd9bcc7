"""What every service process shares: stop on signals, metrics endpoint, liveliness."""

from __future__ import annotations

import gc
import logging
import os
import queue
import signal
import socket
import threading
import time
import uuid
from collections.abc import Callable

from prometheus_client import Histogram, start_http_server

from services.common.config import Settings
from services.common.logs import log, setup_logging

logger = logging.getLogger("dacm.runtime")

GC_PAUSE = Histogram("dacm_gc_pause_seconds", "Python garbage-collector pauses", ["generation"],
                     buckets=(0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25))
SLOW_GC_S = 0.01
"""Collections longer than this are logged at DEBUG (they hold up the fast lane)."""


def watch_gc() -> None:
    """Time every garbage collection into ``dacm_gc_pause_seconds`` (and DEBUG-log long ones)."""
    started: list[float] = [0.0]

    def on_gc(phase: str, info: dict) -> None:
        if phase == "start":
            started[0] = time.perf_counter()
            return
        took = time.perf_counter() - started[0]
        GC_PAUSE.labels(str(info.get("generation", -1))).observe(took)
        if took >= SLOW_GC_S and logger.isEnabledFor(logging.DEBUG):
            logger.debug("slow gc", extra={"fields": {"generation": info.get("generation"),
                                                       "ms": round(took * 1e3, 1),
                                                       "collected": info.get("collected")}})

    gc.callbacks.append(on_gc)


def settle_gc() -> None:
    """Collect once, then freeze what is alive (modules, sessions, the service's own setup):
    the collector no longer scans it. Without it the full collections of a service with
    everything imported took 20-30 ms every few seconds, with nothing to collect, and a
    report waiting behind one waited that long. Called once a service is set up."""
    gc.collect()
    gc.freeze()
    log(logger, logging.DEBUG, "gc settled", frozen=gc.get_freeze_count())


def instance_id() -> str:
    return f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}".replace(".", "-")


def stop_event() -> threading.Event:
    """An event set by SIGTERM or SIGINT, so a service leaves its loop and closes zenoh."""
    stop = threading.Event()

    def handler(signum: int, _frame: object) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return stop


def start_service(name: str, settings: Settings) -> threading.Event:
    """Logging, the Prometheus endpoint and the stop event of one service process."""
    setup_logging(settings.log.level, settings.log.as_json)
    watch_gc()
    if settings.metrics.port:
        start_http_server(settings.metrics.port, addr=settings.metrics.host)
    log(logger, logging.INFO, "service starting", service=name, pid=os.getpid(),
        metrics_port=settings.metrics.port, connect=",".join(settings.zenoh.connect))
    return stop_event()


def handle_until(inbox: queue.Queue, deadline: float, handle: Callable[..., None],
                 stop: threading.Event, wake: Callable[[], bool] | None = None) -> None:
    """Hand queued (key, payload, kind) messages to ``handle`` until ``deadline`` (epoch s)
    (``(key, payload, kind, arrived)`` from :func:`~services.common.session.to_stamped_queue`:
    ``handle`` then gets the arrival time too).

    The loop of every service that works in cycles: messages are handled as
    they come, the cycle's own work runs at the deadline (or as soon as ``wake``
    says, after a message: urgent work that cannot wait for the deadline).
    """
    while not stop.is_set():
        timeout = deadline - time.time()
        if timeout <= 0:
            return
        try:
            item = inbox.get(timeout=min(timeout, 0.05))
        except queue.Empty:
            continue
        handle(item[0], item[1], *item[3:])  # the arrival time, where the queue stamps it
        if wake is not None and wake():
            return


def next_slot(scheduled: float, period: float, now: float) -> float:
    """The next slot of a periodic loop after one just served: one period on, or, after a late
    cycle, one period from now (slots missed are skipped: ``max(scheduled + period, now)`` ran the
    next cycle at once, and published two batches 1 ms apart)."""
    nxt = scheduled + period
    return nxt if nxt > now else now + period
