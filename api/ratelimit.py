"""Per-operator rate limits: a token bucket per API key's operator (the UTM issue: one caller
could stall the api for everyone). Over the limit a request is answered 429 with Retry-After
(RFC 6585 section 4) before it does any work."""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass

from prometheus_client import Counter

LIMITED = Counter("dacm_api_rate_limited_total", "Requests answered 429: over the operator's rate", ["role"])


@dataclass
class _Bucket:
    tokens: float
    t: float


class RateLimiter:
    def __init__(self, rate_per_s: float, burst: int) -> None:
        self.rate, self.burst = rate_per_s, float(burst)
        self.buckets: dict[str, _Bucket] = {}
        self.lock = threading.Lock()

    def take(self, who: str, now: float | None = None) -> float:
        """0 when the request may go; else the seconds until it would."""
        now = time.monotonic() if now is None else now
        with self.lock:
            b = self.buckets.get(who)
            if b is None:
                b = self.buckets[who] = _Bucket(self.burst, now)
            b.tokens = min(self.burst, b.tokens + (now - b.t) * self.rate)
            b.t = now
            if b.tokens >= 1.0:
                b.tokens -= 1.0
                return 0.0
            return (1.0 - b.tokens) / self.rate


def retry_after(wait_s: float) -> str:
    return str(max(1, math.ceil(wait_s)))
