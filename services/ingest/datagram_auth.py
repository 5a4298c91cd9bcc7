"""Authenticated station datagrams (pure): a station proves each UDP datagram is its own.

A station's datagram starts with one header line, then its records::

    #DACM1 <station id> <counter> <tag>\n<records...>

``tag`` is HMAC-SHA256 (hex) with the station's own key over
``DACM1 <station id> <counter>\n`` and the records' bytes. ``counter`` is the
sender's clock in microseconds at sending (strictly increasing, so a station
that restarts goes on above its last value with no state of its own). Ingest
refuses a datagram whose tag does not verify (``bad_tag``), whose counter it
has already seen (``replayed``) or that is further from its own clock than
the window allows (``stale_datagram``: a captured datagram cannot be replayed
later). None of these count against the station: only its authenticated
data can get it flagged or quarantined. The scheme is ours (no standard
exists for ATOM-GRID over UDP); it follows the shape of RFC 4303's
anti-replay window with a time-bound counter instead of a sequence number.
"""

from __future__ import annotations

import hashlib
import hmac
from collections import deque
from dataclasses import dataclass, field

MAGIC = b"#DACM1 "
WINDOW_PAST_S = 30.0
"""As old as the stalest report ingest accepts (``ingest.max_age_s``' default)."""
WINDOW_FUTURE_S = 2.0


def _tag(key: bytes, header: bytes, body: bytes) -> str:
    return hmac.new(key, header + body, hashlib.sha256).hexdigest()


def seal(station: str, key: bytes, body: bytes, now: float) -> bytes:
    """A datagram of ``body`` (records) from ``station``, stamped and tagged."""
    header = b"DACM1 %s %d\n" % (station.encode(), int(now * 1e6))
    return b"#" + header[:-1] + b" " + _tag(key, header, body).encode() + b"\n" + body


@dataclass
class Opened:
    station: str
    body: bytes


class AuthError(ValueError):
    def __init__(self, reason: str, station: str = "") -> None:
        super().__init__(reason)
        self.reason = reason
        self.station = station


def header_station(data: bytes) -> str | None:
    """The station a sealed datagram claims to be from (None: not sealed)."""
    if not data.startswith(MAGIC):
        return None
    end = data.find(b"\n")
    parts = data[len(MAGIC):end if end >= 0 else len(data)].split(b" ")
    return parts[0].decode("ascii", "replace") if len(parts) == 3 else ""


@dataclass
class Verifier:
    """Each keyed station's counters seen, for the replay window."""

    seen: dict[str, deque] = field(default_factory=dict)
    seen_set: dict[str, set] = field(default_factory=dict)

    def open(self, data: bytes, key_of, now: float) -> Opened:
        """Verify a sealed datagram; ``key_of(station) -> bytes | None``. AuthError if refused."""
        end = data.find(b"\n")
        if not data.startswith(MAGIC) or end < 0:
            raise AuthError("unauthenticated")
        parts = data[len(MAGIC):end].split(b" ")
        if len(parts) != 3:
            raise AuthError("bad_header")
        station = parts[0].decode("ascii", "replace")
        key = key_of(station)
        if key is None:
            raise AuthError("unknown_station", station)
        try:
            counter = int(parts[1])
        except ValueError:
            raise AuthError("bad_header", station) from None
        header = b"DACM1 " + parts[0] + b" " + parts[1] + b"\n"
        body = data[end + 1:]
        if not hmac.compare_digest(_tag(key, header, body).encode(), parts[2]):
            raise AuthError("bad_tag", station)
        t = counter / 1e6
        if not now - WINDOW_PAST_S <= t <= now + WINDOW_FUTURE_S:
            raise AuthError("stale_datagram", station)
        seen = self.seen_set.setdefault(station, set())
        if counter in seen:
            raise AuthError("replayed", station)
        ring = self.seen.setdefault(station, deque())
        ring.append(counter)
        seen.add(counter)
        floor = (now - WINDOW_PAST_S) * 1e6  # older counters are refused by time: forget them
        while ring and ring[0] < floor:
            seen.discard(ring.popleft())
        return Opened(station, body)
