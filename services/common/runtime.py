"""What every service process shares: stop on signals, metrics endpoint, liveliness."""

from __future__ import annotations

import logging
import os
import queue
import signal
import socket
import threading
import time
import uuid
from collections.abc import Callable

from prometheus_client import start_http_server

from services.common.config import Settings
from services.common.logs import log, setup_logging

logger = logging.getLogger("dacm.runtime")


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
    if settings.metrics.port:
        start_http_server(settings.metrics.port, addr=settings.metrics.host)
    log(logger, logging.INFO, "service starting", service=name, pid=os.getpid(),
        metrics_port=settings.metrics.port, connect=",".join(settings.zenoh.connect))
    return stop_event()


def handle_until(inbox: queue.Queue, deadline: float, handle: Callable[[str, bytes], None],
                 stop: threading.Event, wake: Callable[[], bool] | None = None) -> None:
    """Hand queued (key, payload, kind) messages to ``handle`` until ``deadline`` (epoch s).

    The loop of every service that works in cycles: messages are handled as
    they come, the cycle's own work runs at the deadline (or as soon as ``wake``
    says, after a message: urgent work that cannot wait for the deadline).
    """
    while not stop.is_set():
        timeout = deadline - time.time()
        if timeout <= 0:
            return
        try:
            key, payload, _kind = inbox.get(timeout=min(timeout, 0.05))
        except queue.Empty:
            continue
        handle(key, payload)
        if wake is not None and wake():
            return
