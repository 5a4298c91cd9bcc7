"""``dacm watch``: what the fabric says about protection, alerts and commands, as JSON lines.

For operators on call (and the multi-host tests): every protection status,
alert, command, command result and link liveliness change, decoded, one
JSON object per line with the time it was received (``rx``), to stdout or a
file (flushed per line, so a reader sees it at once). Read-only: it holds
no tokens and publishes nothing, so a ``monitor`` certificate suffices.
"""

from __future__ import annotations

import json
import logging
import queue
import sys
import threading
import time
from typing import IO

import msgspec

from services.common.config import Settings
from services.common.keys import Keys
from services.common.logs import log
from services.common.schemas import Alert, Command, CommandAck, DecodeError, Protection, decode
from services.common.session import is_delete, open_session

logger = logging.getLogger("dacm.watch")

KINDS: dict[str, type[msgspec.Struct]] = {"protection": Protection, "alert": Alert, "cmd": Command,
                                          "cmd_ack": CommandAck}


def line(kind: str, key: str, payload: bytes, rx: float) -> dict:
    """One received message as a plain dict (``error`` instead of fields when it does not decode)."""
    try:
        fields = msgspec.to_builtins(decode(payload, KINDS[kind]))
    except DecodeError as err:
        fields = {"error": str(err)[:200]}
    return {"rx": rx, "kind": kind, "key": key, **fields}


def run(settings: Settings, stop: threading.Event, out: IO[str] | None = None) -> None:
    out = out or sys.stdout
    keys = Keys(settings.zenoh.prefix)
    inbox: queue.Queue = queue.Queue()

    def queued(kind: str):
        return lambda s: inbox.put_nowait((kind, str(s.key_expr), s.payload.to_bytes(), is_delete(s.kind)))

    with open_session(settings.zenoh) as session:
        subs = [session.declare_subscriber(keys.protection(), queued("protection")),
                session.declare_subscriber(keys.alert(), queued("alert")),
                session.declare_subscriber(keys.cmd(), queued("cmd")),
                session.declare_subscriber(keys.cmd_ack(), queued("cmd_ack")),
                session.liveliness().declare_subscriber(keys.alive(), queued("alive"), history=True)]
        log(logger, logging.INFO, "watching", connect=",".join(settings.zenoh.connect))
        try:
            while not stop.is_set():
                try:
                    kind, key, payload, deleted = inbox.get(timeout=0.2)
                except queue.Empty:
                    continue
                rx = time.time()
                if kind == "alive":
                    row = {"rx": rx, "kind": "alive", "key": key, "up": not deleted}
                else:
                    row = line(kind, key, payload, rx)
                out.write(json.dumps(row) + "\n")
                out.flush()
        finally:
            for s in subs:
                s.undeclare()
