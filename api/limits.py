"""Request bodies checked before any route sees them (plain ASGI).

A 13.8 MB body froze other callers for 5.6 s and four 100 MB bodies took the api to 1.56 GB
(the UTM issue): a body over ``api.max_body_bytes`` is refused 413 as soon as its length says
so (or its stream passes the limit), naming the limit. JSON that Python reads but JSON does not
have (NaN, Infinity) and strings that cannot be UTF-8 (a lone UTF-16 surrogate) gave 500s
further in: they are refused 422 here, shaped like FastAPI's validation errors.
"""

from __future__ import annotations

import asyncio
import json

from prometheus_client import Counter

HEADER_TIMEOUTS = Counter("dacm_api_header_timeouts_total",
                          "Connections closed for not finishing their request headers in time")
REFUSED_BODIES = Counter("dacm_api_refused_bodies_total", "Request bodies refused before any route",
                         ["reason"])


LARGE_BODY = 64 * 1024
"""Bodies larger than this are checked and parsed off the event loop."""


class Refused(ValueError):
    pass


def _reject_constant(name: str) -> float:
    raise Refused(f"{name} is not a JSON number")


def _check_strings(value) -> None:
    if isinstance(value, str):
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:
            raise Refused("a string holds a lone UTF-16 surrogate (not UTF-8)") from None
    elif isinstance(value, dict):
        for k, v in value.items():
            _check_strings(k)
            _check_strings(v)
    elif isinstance(value, list):
        for v in value:
            _check_strings(v)


def json_problem(body: bytes) -> str | None:
    """Why a JSON body is refused (None: it may go on; malformed JSON is the route's 400)."""
    try:
        _check_strings(json.loads(body, parse_constant=_reject_constant))
    except Refused as err:
        return str(err)
    except ValueError:
        return None
    return None


class BodyGuard:
    def __init__(self, app, max_bytes: int, offload=None) -> None:
        """``offload``: an executor (api/exact.py's worker processes) that checks large bodies
        off this interpreter's lock; None: a thread."""
        self.app = app
        self.max_bytes = max_bytes
        self.offload = offload

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http" or scope["method"] in ("GET", "HEAD", "OPTIONS", "DELETE"):
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        length = headers.get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.max_bytes:
            REFUSED_BODIES.labels("too_large").inc()
            await self._answer(send, 413, f"the body is {int(length)} bytes, over the limit of "
                                          f"{self.max_bytes} (api.max_body_bytes)")
            return
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                break
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_bytes:
                REFUSED_BODIES.labels("too_large").inc()
                await self._answer(send, 413, f"the body is over the limit of {self.max_bytes} bytes "
                                              "(api.max_body_bytes)")
                return
            chunks.append(chunk)
            if not message.get("more_body"):
                break
        body = b"".join(chunks)
        if b"json" in headers.get(b"content-type", b"") and body:
            # A large body is read in a thread: the event loop serves the other callers meanwhile.
            if len(body) <= LARGE_BODY:
                problem = json_problem(body)
            elif self.offload is not None:
                problem = await asyncio.wrap_future(self.offload.submit(json_problem, body))
            else:
                problem = await asyncio.to_thread(json_problem, body)
            if problem:
                REFUSED_BODIES.labels("not_json_value").inc()
                await self._answer(send, 422, problem, validation=True)
                return
        sent = False

        async def replay():
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    @staticmethod
    async def _answer(send, status: int, detail: str, validation: bool = False) -> None:
        payload = {"detail": [{"type": "value_error", "loc": ["body"], "msg": detail, "input": None}]} \
            if validation else {"detail": detail}
        data = json.dumps(payload).encode()
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(data)).encode())]})
        await send({"type": "http.response.body", "body": data})


def header_timeout_protocol(timeout_s: float):
    """uvicorn's httptools protocol with a deadline on each request's headers: a connection that
    opens a request and never finishes its headers (about 20,000 of them exhausted the file
    descriptors and failed /v1/health for everyone) is closed after ``timeout_s``. uvicorn's
    keep-alive timeout does not cover it: the first byte of a request cancels that timer."""
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    class HeaderDeadline(HttpToolsProtocol):
        _deadline = None

        def _arm(self) -> None:
            self._disarm()
            self._deadline = self.loop.call_later(timeout_s, self._expire)

        def _disarm(self) -> None:
            if self._deadline is not None:
                self._deadline.cancel()
                self._deadline = None

        def _expire(self) -> None:
            self._deadline = None
            if self.transport is not None and not self.transport.is_closing():
                HEADER_TIMEOUTS.inc()
                self.transport.close()

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            self._arm()

        def on_message_begin(self) -> None:
            super().on_message_begin()
            self._arm()

        def on_headers_complete(self) -> None:
            self._disarm()
            super().on_headers_complete()

        def connection_lost(self, exc) -> None:
            self._disarm()
            super().connection_lost(exc)

    return HeaderDeadline

