"""The protection watch: who is protected, when a lapse is alerted and when it ends (pure)."""

from __future__ import annotations

from services.deconflict.protection import ProtectionWatch


def test_a_drone_never_seen_is_not_alerted_and_a_lapse_is_alerted_once_then_restored() -> None:
    w = ProtectionWatch(after_s=1.5)
    assert w.update(0.0, {"d1"}, set(), set()) == []          # on the ground, never protected
    assert w.update(1.0, {"d1"}, {"d1"}, {"d1"}) == [] and w.now_protected == {"d1"}
    assert w.update(2.0, {"d1"}, set(), {"d1"}) == []         # 1.0 s without: not yet
    assert w.now_protected == set()
    [ev] = w.update(2.6, {"d1"}, set(), {"d1"})
    assert ev.level == "unprotected" and "no fresh twin for 1.6 s" in ev.reason
    assert w.update(3.0, {"d1"}, set(), {"d1"}) == []         # said once
    [ev] = w.update(4.0, {"d1"}, {"d1"}, {"d1"})
    assert ev.level == "protected" and ev.previous == "unprotected" and "after 3.0 s" in ev.reason


def test_the_command_link_counts_once_it_has_been_seen() -> None:
    w = ProtectionWatch(after_s=1.0)
    w.update(0.0, {"d1"}, {"d1"}, set())                      # no link ever: twin alone suffices
    assert w.now_protected == {"d1"}
    w.update(1.0, {"d1"}, {"d1"}, {"d1"})
    w.update(1.5, {"d1"}, {"d1"}, set())                      # link token gone
    assert w.now_protected == set()
    [ev] = w.update(2.1, {"d1"}, {"d1"}, set())
    assert ev.level == "unprotected" and ev.reason.startswith("no command link")
    assert w.update(2.5, {"d1"}, set(), {"d1"}) == []         # link back, twin now missing: still out
    [ev] = w.update(2.8, {"d1"}, {"d1"}, {"d1"})
    assert ev.level == "protected"


def test_both_missing_are_named_and_a_landed_flight_is_forgotten() -> None:
    w = ProtectionWatch(after_s=0.5)
    w.update(0.0, {"d1", "d2"}, {"d1", "d2"}, {"d1", "d2"})
    events = w.update(1.0, {"d1", "d2"}, {"d2"}, {"d2"})
    assert [(e.drone, e.level) for e in events] == [("d1", "unprotected")]
    assert events[0].reason.startswith("no fresh twin and no command link")
    assert w.update(2.0, {"d2"}, {"d2"}, {"d2"}) == []        # d1's flight ended: no restore, no alert
    assert "d1" not in w.last_protected and "d1" not in w.lapsed
