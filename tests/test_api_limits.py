"""The api under abusive bodies, over a real api process: too large (announced or streamed) is
413 naming the limit, NaN/Infinity and lone surrogates are 422 (they were 500s), and the store
file is its owner's alone."""

from __future__ import annotations

import stat
from pathlib import Path

import httpx
import pytest

DRONE = {"id": "lim-1", "transponder": "EC7001", "mission": "air", "control": "FA", "max_speed_ms": 15,
         "climb_ms": 3, "descent_ms": 2, "diversion_deg": 60}


@pytest.mark.parametrize("db", ["sqlite"], indirect=True)
def test_oversized_bodies_are_refused_and_others_are_served(api) -> None:
    big = b'{"id": "' + b"x" * 3_000_000 + b'"}'
    r = api.alice.post("/v1/drones", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413 and "api.max_body_bytes" in r.text, r.text

    def stream():  # no Content-Length: chunked, refused once past the limit
        for _ in range(40):
            yield b" " * 100_000

    r = api.alice.post("/v1/drones", content=stream(), headers={"content-type": "application/json"})
    assert r.status_code == 413 and "api.max_body_bytes" in r.text, r.text
    assert api.bob.get("/v1/health").status_code == 200
    assert api.alice.post("/v1/drones", json=DRONE).status_code == 201  # a normal body still goes


@pytest.mark.parametrize("db", ["sqlite"], indirect=True)
@pytest.mark.parametrize("body", [
    b'{"id": "lim-2", "transponder": "EC7002", "mission": "air", "control": "FA", "max_speed_ms": NaN}',
    b'{"id": "lim-2", "transponder": "EC7002", "mission": "air", "control": "FA", "max_speed_ms": Infinity}',
    b'{"id": "lim-\\ud800", "transponder": "EC7002", "mission": "air", "control": "FA"}',
])
def test_values_json_does_not_have_are_422(api, body: bytes) -> None:
    r = api.alice.post("/v1/drones", content=body, headers={"content-type": "application/json"})
    assert r.status_code == 422, (r.status_code, r.text)
    assert r.json()["detail"][0]["loc"] == ["body"]
    assert api.alice.get("/v1/drones/lim-2").status_code == 404  # nothing was stored


@pytest.mark.parametrize("db", ["sqlite"], indirect=True)
def test_the_store_is_readable_by_its_owner_only(api) -> None:
    assert api.alice.post("/v1/drones", json=DRONE).status_code == 201
    for path in [Path(api.stack.db_url), *Path(api.stack.db_url).parent.glob("*.sqlite3-*")]:
        mode = stat.S_IMODE(path.stat().st_mode)
        assert mode & 0o077 == 0, (path.name, oct(mode))



def test_a_connection_that_never_finishes_its_headers_is_closed(stack) -> None:
    """Held open with no timeout before: about 20,000 of them exhausted the file descriptors."""
    import socket
    import time

    stack.start("router", "router")
    stack.start("api", "api", env={"DACM_API__HEADER_TIMEOUT_S": "1.0"})
    stack.wait_api()
    slow = [socket.create_connection(("127.0.0.1", stack.api_port)) for _ in range(50)]
    for s in slow:
        s.sendall(b"GET /v1/health HTTP/1.1\r\nHost: x\r\n")  # and never the blank line
        s.settimeout(5.0)
    started = time.time()
    assert all(s.recv(100) == b"" for s in slow)  # closed by the api ...
    assert time.time() - started < 3.0  # ... about a second after they opened
    with httpx.Client(base_url=f"http://127.0.0.1:{stack.api_port}", timeout=5) as c:
        assert all(c.get("/v1/health").status_code == 200 for _ in range(3))  # kept alive, served
    for s in slow:
        s.close()
