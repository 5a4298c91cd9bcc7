"""``dacm router``: an embedded zenoh router (a Python process in router mode)."""

from __future__ import annotations

import logging
import threading

from services.common.config import Settings
from services.common.logs import log
from services.common.session import open_router

logger = logging.getLogger("dacm.router")


def run(settings: Settings, stop: threading.Event) -> None:
    with open_router(settings.router):
        log(logger, logging.INFO, "router running", listen=",".join(settings.router.listen),
            connect=",".join(settings.router.connect), multicast_scouting=False)
        stop.wait()
