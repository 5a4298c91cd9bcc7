"""Is every flying registered drone protected? A watch over the deconfliction cycles (pure).

A drone is protected in a cycle when deconflict assessed it against fresh
traffic *and* its command path is up (its link agent's liveliness token is
visible). A drone with an active flight that has been protected once and then
is not for longer than ``after_s`` gets an ``unprotected`` alert with the
reason (no fresh twin, no link, or both); when it is protected again, a
``protected`` alert with how long the lapse lasted. Drones not yet seen (on
the ground before take-off) are not alerted on: they were never protected.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class ProtectionEvent:
    drone: str
    level: str
    """'unprotected' or 'protected'."""
    previous: str
    reason: str


@dataclass
class ProtectionWatch:
    after_s: float = 2.0
    last_protected: dict[str, float] = field(default_factory=dict)
    lapsed: dict[str, float] = field(default_factory=dict)
    """Drones alerted unprotected, with when they were last protected."""
    links_seen: set[str] = field(default_factory=set)
    """Drones whose link has been seen once: from then on their protection needs it."""
    now_protected: set[str] = field(default_factory=set)
    """Drones protected in the last update."""

    def update(self, now: float, flying: set[str], assessed: set[str], links: set[str]
               ) -> list[ProtectionEvent]:
        """``flying``: drones with an active flight; ``assessed``: drones with a fresh twin this
        cycle; ``links``: drones whose link token is up."""
        self.links_seen |= links
        self.now_protected = set()
        events = []
        for drone in sorted(flying):
            link_ok = drone in links or drone not in self.links_seen
            ok = drone in assessed and link_ok
            if ok:
                if drone in self.lapsed:
                    gap = now - self.lapsed.pop(drone)
                    events.append(ProtectionEvent(drone, "protected", "unprotected",
                                                  f"protection restored after {gap:.1f} s"))
                self.last_protected[drone] = now
                self.now_protected.add(drone)
                continue
            since = self.last_protected.get(drone)
            if since is None or drone in self.lapsed or now - since <= self.after_s:
                continue
            missing = [what for what, bad in (("no fresh twin", drone not in assessed),
                                              ("no command link", not link_ok)) if bad]
            self.lapsed[drone] = since
            events.append(ProtectionEvent(drone, "unprotected", "protected",
                                          f"{' and '.join(missing)} for {now - since:.1f} s: not protected"))
        for drone in set(self.last_protected) - flying:
            self.last_protected.pop(drone, None)
            self.lapsed.pop(drone, None)
        return events
