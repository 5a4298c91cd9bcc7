"""``dacm router``: an embedded zenoh router (a Python process in router mode)."""

from __future__ import annotations

import logging
import threading

from services.common.config import Settings
from services.common.logs import log
from services.common.session import open_router

logger = logging.getLogger("dacm.router")


def run(settings: Settings, stop: threading.Event) -> None:
    cfg = settings.router
    with open_router(cfg):
        log(logger, logging.INFO, "router running", listen=",".join(cfg.listen),
            connect=",".join(cfg.connect), multicast_scouting=False, tls=cfg.tls.enabled,
            access_control=cfg.access_control or "none")
        stop.wait()
