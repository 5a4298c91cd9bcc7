"""Station records over TCP: one thread for every connection, bounded, that never dies.

A thread per connection let 3,000 idle connections make about 3,000 threads, and when one
could not start, the accept thread died for good (the no-SPOF issue). Here one selector loop
accepts and reads every connection: at most ``max_connections`` (one more is accepted and
closed at once, counted), a connection that has not sent its first line within
``first_line_s`` is closed (counted), as is one silent for ``idle_s``; an error on one
connection closes that connection only, and an error in the loop is logged and the loop goes on.
"""

from __future__ import annotations

import contextlib
import logging
import selectors
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from services.common.config import StationConfig
from services.common.logs import log

logger = logging.getLogger("dacm.ingest.tcp")

MAX_TCP_LINE = 4096


@dataclass
class StreamLines:
    """One stream's bytes into record lines (pure). A station unknown by its address names
    itself with ``AUTH <credential>`` as its first line."""

    station: StationConfig | None
    by_credential: Callable[[str], StationConfig | None]
    drop: Callable[[str], None]
    buf: bytes = b""
    first: bool = True

    def feed(self, chunk: bytes) -> tuple[list[str], bool]:
        """The complete lines of the stream so far, and whether to keep the stream open."""
        self.buf += chunk
        *lines, self.buf = self.buf.split(b"\n")
        if len(self.buf) > MAX_TCP_LINE:
            self.drop("too_long")
            self.buf = b""
        texts = []
        for raw in lines:
            try:
                text = raw.decode("utf-8").strip("\r")
            except UnicodeDecodeError:
                self.drop("encoding")
                continue
            if not text.strip():
                continue
            if self.first:
                self.first = False
                if text.startswith("AUTH "):
                    self.station = self.by_credential(text[5:].strip())
                    if self.station is None:
                        self.drop("bad_credential")
                        return texts, False
                    continue
            if self.station is None:
                self.drop("unknown_source")
                return texts, False
            texts.append(text)
        return texts, True


@dataclass
class _Conn:
    sock: socket.socket
    lines: StreamLines
    opened: float
    last_rx: float
    peer: str = ""


@dataclass
class TcpIntake:
    server: socket.socket
    by_address: Callable[[str], StationConfig | None]
    by_credential: Callable[[str], StationConfig | None]
    take: Callable[[StationConfig, list[str], float], None]
    drop: Callable[[str], None]
    max_connections: int = 256
    first_line_s: float = 5.0
    idle_s: float = 60.0
    conns: dict[int, _Conn] = field(default_factory=dict)

    def run(self, stop: threading.Event) -> None:
        self.server.setblocking(False)
        sel = selectors.DefaultSelector()
        sel.register(self.server, selectors.EVENT_READ)
        try:
            while not stop.is_set():
                try:
                    for key, _ in sel.select(0.25):
                        if key.fileobj is self.server:
                            self._accept(sel)
                        else:
                            self._read(sel, key.fileobj)
                    self._sweep(sel, time.time())
                except Exception:  # noqa: BLE001 - the loop must not die; the error is logged
                    logger.exception("tcp intake error; going on")
        finally:
            for c in list(self.conns.values()):
                self._close(sel, c.sock)
            sel.close()

    def _accept(self, sel: selectors.BaseSelector) -> None:
        while True:
            try:
                sock, (ip, _port) = self.server.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as err:  # EMFILE and the like: this accept only
                self.drop("tcp_accept_failed")
                log(logger, logging.WARNING, "tcp accept failed", error=str(err))
                return
            if len(self.conns) >= self.max_connections:
                self.drop("tcp_connection_cap")
                sock.close()
                continue
            sock.setblocking(False)
            now = time.time()
            lines = StreamLines(self.by_address(ip), self.by_credential, self.drop)
            self.conns[sock.fileno()] = _Conn(sock, lines, now, now, ip)
            sel.register(sock, selectors.EVENT_READ)

    def _read(self, sel: selectors.BaseSelector, sock: socket.socket) -> None:
        conn = self.conns.get(sock.fileno())
        if conn is None:
            return
        try:
            chunk = sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._close(sel, sock)
            return
        if not chunk:
            self._close(sel, sock)
            return
        now = time.time()
        conn.last_rx = now
        texts, keep = conn.lines.feed(chunk)
        if texts and conn.lines.station is not None:
            self.take(conn.lines.station, texts, now)
        if not keep:
            self._close(sel, sock)

    def _sweep(self, sel: selectors.BaseSelector, now: float) -> None:
        for conn in list(self.conns.values()):
            if conn.lines.first and now - conn.opened > self.first_line_s:
                self.drop("tcp_first_line_timeout")
                self._close(sel, conn.sock)
            elif now - conn.last_rx > self.idle_s:
                self.drop("tcp_idle")
                self._close(sel, conn.sock)

    def _close(self, sel: selectors.BaseSelector, sock: socket.socket) -> None:
        self.conns.pop(sock.fileno(), None)
        with contextlib.suppress(KeyError, ValueError):
            sel.unregister(sock)
        sock.close()
