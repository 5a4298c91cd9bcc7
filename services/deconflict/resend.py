"""The newest command to each drone, sent again when its result says it was not carried out.

A resolution is sent once and kept while it keeps separation (decisive resolution: no
renewal every few seconds), so a command lost on the way would otherwise stay lost: the
link agent answers ``link_down`` when the autopilot has not been heard yet (a drone just
taking off), ``timeout`` when the autopilot did not answer its MAVLink retries, ``expired``
when the command came too late, ``failed`` when the autopilot's target was not the commanded
one. Those are sent again, the same target under a new id and sequence number, after 1, 2, 4
and 8 s, as long as no newer command (sent or not: :meth:`Resender.superseded`) replaced it
and it is at most ``RESEND_WITHIN_S`` old (beyond that the picture it came from has moved on).
The autopilot's own refusals (``denied``,
``unsupported``, ``fenced``) and the safe state are not: the same command would meet the same
answer.
"""

from __future__ import annotations

from dataclasses import dataclass

from services.deconflict.policy import Response

RESEND_RESULTS = frozenset({"link_down", "timeout", "expired", "failed"})
RESEND_AFTER_S = (1.0, 2.0, 4.0, 8.0)
"""Waits before each new attempt; after the last one the failure stands (it was said)."""
RESEND_WITHIN_S = 20.0
"""A command first sent longer ago than this is not sent again (the attempts take 15 s; a drone
out of reach longer gets what the state machine decides then, not a stale manoeuvre)."""


@dataclass
class LastCommand:
    ident: str
    response: Response
    first_t: float
    """When it was first sent (not re-sent)."""
    attempts: int = 0
    """How often it was sent again already."""
    due: float | None = None
    """When to send it again (a result said it was not carried out); None: not to be."""
    result: str = ""


class Resender:
    """Per drone, the newest command and whether it is due to be sent again."""

    def __init__(self) -> None:
        self.last: dict[str, LastCommand] = {}

    def sent(self, drone: str, ident: str, response: Response, now: float, attempts: int = 0,
             first_t: float | None = None) -> None:
        """A command went out: it replaces the one before (whose results no longer matter)."""
        self.last[drone] = LastCommand(ident, response, now if first_t is None else first_t, attempts)

    def superseded(self, drone: str) -> None:
        """A newer intent was not sent (nobody to hear it, or the drone is unprotected): the
        older command must not come back after it."""
        self.last.pop(drone, None)

    def answered(self, drone: str, ident: str, result: str, now: float) -> None:
        last = self.last.get(drone)
        if last is None or last.ident != ident or result == "acknowledged":
            return  # an older command's result, or not the final one yet
        if result in RESEND_RESULTS and last.attempts < len(RESEND_AFTER_S):
            last.due, last.result = now + RESEND_AFTER_S[last.attempts], result
        else:
            last.due = None

    def due(self, now: float) -> list[tuple[str, LastCommand]]:
        """The commands to send again now; one stays due until it is sent (:meth:`sent`
        replaces it) or a newer command takes its place."""
        for drone in [d for d, last in self.last.items() if now - last.first_t > RESEND_WITHIN_S]:
            del self.last[drone]
        return [(drone, last) for drone, last in self.last.items() if last.due is not None and last.due <= now]
