"""The one place that opens zenoh sessions from configuration."""

from __future__ import annotations

import json
import queue
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from services.common.config import ConfigError, RouterConfig, TlsConfig, ZenohConfig


def _tls(conf: zenoh.Config, tls: TlsConfig, listening: bool) -> None:
    """Mutual TLS: peers must show a certificate of the fabric's CA, and so must we."""
    for name, path in (("ca", tls.ca), ("cert", tls.cert), ("key", tls.key)):
        if not path or not Path(path).is_file():
            raise ConfigError(f"tls.{name}: no such file {path!r} (all of ca, cert and key are needed)")
    base = "transport/link/tls/"
    conf.insert_json5(base + "root_ca_certificate", json.dumps(tls.ca))
    conf.insert_json5(base + "enable_mtls", "true")
    conf.insert_json5(base + "connect_certificate", json.dumps(tls.cert))
    conf.insert_json5(base + "connect_private_key", json.dumps(tls.key))
    if listening:
        conf.insert_json5(base + "listen_certificate", json.dumps(tls.cert))
        conf.insert_json5(base + "listen_private_key", json.dumps(tls.key))


def _config(mode: str, listen: list[str], connect: list[str], lease_ms: int | None,
            tls: TlsConfig | None = None) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    # Tests, CI and separate deployments must never find each other by multicast.
    conf.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
        # A lost router is tried again after 0.25, 0.5 then every 1 s (zenoh's default, 1, 2,
        # then every 4 s, left a drone's command link down for 4 s after a router that took
        # over a second to restart: tests/test_distributed.py under load). An attempt is one
        # connect: cheap against a router that is down.
        conf.insert_json5("connect/retry", json.dumps(
            {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}))
        if mode == "client":
            # Keep retrying the router forever rather than failing at start.
            conf.insert_json5("connect/timeout_ms", "-1")
            conf.insert_json5("connect/exit_on_failure", "false")
    if mode == "router" and connect:
        # A router keeps retrying the routers it links to: a site may start before the others.
        conf.insert_json5("connect/timeout_ms", "-1")
        conf.insert_json5("connect/exit_on_failure", "false")
    if lease_ms:
        conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
        conf.insert_json5("transport/link/tx/keep_alive", "4")
    if tls is not None and tls.enabled:
        _tls(conf, tls, listening=bool(listen))
    return conf


def open_session(cfg: ZenohConfig) -> zenoh.Session:
    """A client (or peer) session connected to the configured routers."""
    return zenoh.open(_config(cfg.mode, cfg.listen, cfg.connect, cfg.lease_ms, cfg.tls))


def open_router(cfg: RouterConfig) -> zenoh.Session:
    """A session in ``router`` mode: this process is a working zenoh router (with the fabric's
    access control when ``access_control`` names a file)."""
    conf = _config("router", cfg.listen, cfg.connect, cfg.lease_ms, cfg.tls)
    if cfg.access_control:
        path = Path(cfg.access_control)
        if not path.is_file():
            raise ConfigError(f"router.access_control: no such file {cfg.access_control!r}")
        conf.insert_json5("access_control", path.read_text())
    return zenoh.open(conf)


def to_queue(q: queue.Queue) -> Callable[[zenoh.Sample], None]:
    """A subscriber callback that only hands (key, payload, kind) to a queue.

    Zenoh callbacks must not block nor call zenoh, so every service does its
    work on its own thread, reading from the queue.
    """

    def callback(sample: zenoh.Sample) -> None:
        q.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), sample.kind))

    return callback


def to_stamped_queue(q: queue.Queue) -> Callable[[zenoh.Sample], None]:
    """:func:`to_queue` with each message's arrival time (this host's clock) as a fourth
    element: for a consumer that sheds what waited too long (never judged by a sender's clock,
    which may be skewed)."""

    def callback(sample: zenoh.Sample) -> None:
        q.put_nowait((str(sample.key_expr), sample.payload.to_bytes(), sample.kind, time.time()))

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
