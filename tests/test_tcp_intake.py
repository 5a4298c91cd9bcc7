"""Ingest's TCP intake over real sockets: bounded, first-line timeout, an accept loop that
outlives everything thrown at it (3,000 idle connections made 3,000 threads before)."""

from __future__ import annotations

import socket
import threading
import time

from services.common.config import StationConfig
from services.ingest.tcp_intake import TcpIntake

STATION = StationConfig(id="tcp1", credential="good-token")


def closed_by_peer(sock: socket.socket, within_s: float) -> bool:
    sock.settimeout(within_s)
    try:
        return sock.recv(1) == b""
    except TimeoutError:
        return False
    except ConnectionResetError:
        return True


def test_capped_timed_out_and_still_serving() -> None:
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(512)
    port = server.getsockname()[1]
    got: list[tuple[str, list[str]]] = []
    dropped: list[str] = []
    intake = TcpIntake(server, lambda ip: None,
                       lambda token: STATION if token == "good-token" else None,
                       lambda st, texts, now: got.append((st.id, texts)), dropped.append,
                       max_connections=20, first_line_s=1.0, idle_s=30.0)
    stop = threading.Event()
    thread = threading.Thread(target=intake.run, args=(stop,), daemon=True)
    thread.start()
    try:
        idle = [socket.create_connection(("127.0.0.1", port)) for _ in range(60)]
        time.sleep(0.5)
        assert len(intake.conns) == 20 and dropped.count("tcp_connection_cap") == 40
        assert threading.active_count() < 10  # one thread for them all
        # Those that said nothing are closed after the first-line time.
        assert all(closed_by_peer(s, 3.0) for s in idle[:20])
        assert dropped.count("tcp_first_line_timeout") == 20 and not intake.conns
        # A bad credential is closed at once; a good one is served, after all that.
        bad = socket.create_connection(("127.0.0.1", port))
        bad.sendall(b"AUTH nope\nx\n")
        assert closed_by_peer(bad, 3.0) and "bad_credential" in dropped
        good = socket.create_connection(("127.0.0.1", port))
        good.sendall(b"AUTH good-token\nrecord one\nrecord two\n")
        deadline = time.time() + 3
        while not got and time.time() < deadline:
            time.sleep(0.05)
        assert got == [("tcp1", ["record one", "record two"])]
        assert thread.is_alive()
        for s in (*idle, bad, good):
            s.close()
    finally:
        stop.set()
        thread.join(5)
        server.close()
