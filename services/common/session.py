"""The one place that opens zenoh sessions from configuration."""

from __future__ import annotations

import json
import queue
from collections.abc import Callable
from typing import Any

import zenoh

from services.common.config import RouterConfig, ZenohConfig


def _config(mode: str, listen: list[str], connect: list[str], lease_ms: int | None) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    # Tests, CI and separate deployments must never find each other by multicast.
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
        if mode == "client":
            # Keep retrying the router forever rather than failing at start.
            conf.insert_json5("connect/timeout_ms", "-1")
            conf.insert_json5("connect/exit_on_failure", "false")
    if lease_ms:
        conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
        conf.insert_json5("transport/link/tx/keep_alive", "4")
    return conf


def open_session(cfg: ZenohConfig) -> zenoh.Session:
    """A client (or peer) session connected to the configured routers."""
    return zenoh.open(_config(cfg.mode, cfg.listen, cfg.connect, cfg.lease_ms))


def open_router(cfg: RouterConfig) -> zenoh.Session:
    """A session in ``router`` mode: this process is a working zenoh router."""
    return zenoh.open(_config("router", cfg.listen, cfg.connect, None))


def to_queue(q: queue.Queue) -> Callable[[zenoh.Sample], None]:
    """A subscriber callback that only hands (key, payload, kind) to a queue.

    Zenoh callbacks must not block nor call zenoh, so every service does its
    work on its own thread, reading from the queue.
    """

    def callback(sample: zenoh.Sample) -> None:
        q.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), sample.kind))

    return callback


def get_all(session: zenoh.Session, selector: str, timeout_s: float = 2.0) -> list[tuple[str, bytes]]:
    """Every reply to a query, as (key, payload); errors are skipped."""
    out = []
    for reply in session.get(selector, timeout=timeout_s):
        ok: Any = reply.ok
        if ok is not None:
            out.append((str(ok.key_expr), ok.payload.to_bytes()))
    return out


def is_delete(kind: Any) -> bool:
    return kind == zenoh.SampleKind.DELETE
