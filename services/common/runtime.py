"""What every service process shares: stop on signals, metrics endpoint, liveliness."""

from __future__ import annotations

import logging
import os
import signal
import socket
import threading
import uuid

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
