"""A command not carried out is sent again (``services.deconflict.resend``): decisive
resolution sends a manoeuvre once, so one lost on the way must not stay lost."""

from __future__ import annotations

from services.deconflict.policy import Response
from services.deconflict.resend import RESEND_AFTER_S, RESEND_WITHIN_S, Resender

TURN = Response("reposition", 47.4, 8.5, 100.0, 10.0, reason="conflict with X in 28 s: heading 130")


def test_a_path_failure_is_sent_again_with_backoff_until_the_attempts_run_out() -> None:
    r = Resender()
    r.sent("d1", "a", TURN, 0.0)
    r.answered("d1", "a", "acknowledged", 0.0)
    assert r.due(10.0) == [], "acknowledged is not final"
    r.answered("d1", "a", "link_down", 0.0)
    assert r.due(RESEND_AFTER_S[0] - 0.1) == []
    (drone, last), = r.due(RESEND_AFTER_S[0])
    assert drone == "d1" and last.response == TURN and last.result == "link_down"
    assert r.due(RESEND_WITHIN_S - 1.0), "still due until it is sent (the drone was out of reach)"
    for attempt in range(1, len(RESEND_AFTER_S) + 1):
        r.sent("d1", f"again-{attempt}", TURN, 1.0, attempts=attempt, first_t=0.0)
        r.answered("d1", f"again-{attempt}", "timeout", 1.0)
        due = r.due(1.0 + RESEND_AFTER_S[-1])
        assert bool(due) == (attempt < len(RESEND_AFTER_S)), attempt
        if due:
            assert due[0][1].due == 1.0 + RESEND_AFTER_S[attempt]


def test_refusals_successes_and_older_results_send_nothing() -> None:
    r = Resender()
    r.sent("d1", "a", TURN, 0.0)
    r.answered("d1", "a", "denied", 0.0)
    assert r.due(10.0) == []
    r.sent("d1", "b", TURN, 0.0)
    r.answered("d1", "b", "accepted", 0.0)
    assert r.due(10.0) == []
    r.sent("d1", "c", TURN, 0.0)
    newer = Response("resume", waypoint=2, reason="back on the route")
    r.sent("d1", "d", newer, 0.0)
    r.answered("d1", "c", "link_down", 0.0)  # the replaced command's result: it no longer matters
    assert r.due(10.0) == []
    r.answered("d1", "d", "expired", 0.0)
    assert [last.response for _d, last in r.due(10.0)] == [newer]


def test_a_stale_or_superseded_command_is_never_sent_again() -> None:
    """A command whose drone stayed out of reach past RESEND_WITHIN_S, or after which a newer
    intent was suppressed (no link, unprotected), must not come back: the picture it was made
    from is gone."""
    r = Resender()
    r.sent("d1", "a", TURN, 0.0)
    r.answered("d1", "a", "link_down", 0.0)
    assert r.due(RESEND_WITHIN_S - 1.0)
    assert r.due(RESEND_WITHIN_S + 0.1) == [] and "d1" not in r.last
    r.sent("d1", "b", TURN, 100.0)
    r.answered("d1", "b", "timeout", 100.0)
    r.superseded("d1")
    assert r.due(110.0) == []
