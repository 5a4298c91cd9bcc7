"""The live event stream: events from zenoh fanned out to server-sent-event clients.

The bridge's zenoh callbacks hand events to :meth:`Broadcaster.publish` from
their own threads; each client has a bounded asyncio queue on the server's
loop, filled with ``call_soon_threadsafe``. A client too slow to keep up loses
its oldest events, which are counted (``dacm_api_stream_dropped_total``) and
announced to it in a ``dropped`` event, never silently.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import threading
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass

from prometheus_client import Counter, Gauge

DROPPED = Counter("dacm_api_stream_dropped_total", "stream events dropped for slow clients")
CLIENTS = Gauge("dacm_api_stream_clients", "connected stream clients")
REVOKED = Counter("dacm_api_stream_revoked_total", "streams ended because their API key was rotated or revoked")
KEEPALIVE_S = 15.0


@dataclass
class Event:
    kind: str
    body: dict
    drone: str = ""
    operator: str = ""
    """Owner of what the event is about; empty: every caller may see it."""
    region: str = ""
    """The region tile a traffic frame covers."""


@dataclass(eq=False)
class _Client:
    queue: asyncio.Queue
    wants: Callable[[Event], bool]
    dropped: int = 0


class Broadcaster:
    def __init__(self, buffer: int = 1000) -> None:
        self.buffer = buffer
        self.loop: asyncio.AbstractEventLoop | None = None
        self.clients: set[_Client] = set()
        self.seq = 0
        self._lock = threading.Lock()

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        self.loop = loop

    def publish(self, event: Event) -> None:
        """Thread-safe: from any thread."""
        loop = self.loop
        if loop is None or not self.clients:
            return
        with self._lock:
            self.seq += 1
            seq = self.seq
        with contextlib.suppress(RuntimeError):  # the loop closed at shutdown
            loop.call_soon_threadsafe(self._deliver, seq, event)

    def _deliver(self, seq: int, event: Event) -> None:
        for client in list(self.clients):
            if not client.wants(event):
                continue
            if client.queue.full():
                client.queue.get_nowait()
                client.dropped += 1
                DROPPED.inc()
            client.queue.put_nowait((seq, event))

    async def stream(self, wants: Callable[[Event], bool],
                     still_valid: Callable[[], Awaitable[bool]] | None = None,
                     check_s: float = 1.0) -> AsyncIterator[str]:
        """Server-sent events for one client, with keep-alive comments. ``still_valid`` is asked
        every ``check_s``: once its key is rotated or revoked, the stream says so and ends (it
        kept delivering after a rotation: the UTM issue)."""
        client = _Client(asyncio.Queue(self.buffer), wants)
        self.clients.add(client)
        CLIENTS.inc()
        loop = asyncio.get_running_loop()
        next_check = loop.time() + check_s
        quiet_until = loop.time() + KEEPALIVE_S
        try:
            yield ": connected\n\n"
            while True:
                now = loop.time()
                if still_valid is not None and now >= next_check:
                    next_check = now + check_s
                    if not await still_valid():
                        REVOKED.inc()
                        yield f"event: revoked\ndata: {json.dumps({'reason': 'the API key was rotated or revoked'})}\n\n"
                        return
                wait = min(quiet_until, next_check if still_valid is not None else quiet_until) - loop.time()
                try:
                    seq, event = await asyncio.wait_for(client.queue.get(), max(wait, 0.0))
                except TimeoutError:
                    if loop.time() >= quiet_until:
                        quiet_until = loop.time() + KEEPALIVE_S
                        yield ": keep-alive\n\n"
                    continue
                quiet_until = loop.time() + KEEPALIVE_S
                if client.dropped:
                    yield f"event: dropped\ndata: {json.dumps({'count': client.dropped})}\n\n"
                    client.dropped = 0
                yield f"id: {seq}\nevent: {event.kind}\ndata: {json.dumps(event.body)}\n\n"
        finally:
            self.clients.discard(client)
            CLIENTS.dec()
