"""Active and standby deconflict instances: who commands, with what epoch, from what state (pure).

A group of deconflict instances elects one active through zenoh alone:

- each member holds a liveliness token (``keys.deconflict_member``);
- the active says so twice a second on ``keys.deconflict_claim`` with its **epoch**, a fencing
  token from when it became active (microseconds of that time, above every epoch it has seen);
- a member claims when no live member holds the newest claim it knows of (the active's token
  went: within milliseconds after a SIGKILL, after the lease when it froze) and it is the
  oldest live member without a claim, or when it has heard no claim for ``wait_s`` since it
  started (a cold start); an active that sees a newer epoch than its own stands down at once.

Every command and heartbeat carries its sender's epoch, and the link agent refuses one older
than the newest it has seen (``fenced``): a deposed active that wakes from a freeze, or the
losing side of a partition, cannot command a drone the new active commands, even before it has
heard that it was deposed. Two instances may both believe they are active for a moment (a
partition); they can never both be obeyed by one drone.

The active publishes each drone's state (:class:`DroneState`: level, manoeuvre start, return
point, plan, hysteresis timers) when it changes and every few seconds in full; a standby keeps
the newest and takes it over, so the manoeuvre in progress goes on and the drone is still
brought back to its route. The api keeps the last state of every drone too and answers a query
for them: a cold restart of the whole group recovers from what was published.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import msgspec
import numpy as np

from services.common.auth import command_seq
from services.common.schemas import Claim, Waypoint
from services.deconflict.intent import Intent
from services.deconflict.policy import DroneState, Pair

CLAIM_PERIOD_S = 0.5
CLAIM_WAIT_S = 1.5
"""A new member hears the group's claim (sent every CLAIM_PERIOD_S) before it may claim itself."""
ZENOH_DEFAULT_LEASE_S = 10.0
"""zenoh's transport lease when none is configured (``transport/link/tx/lease``, 10000 ms in
zenoh 1.x's DEFAULT_CONFIG.json5): a peer silent this long is dropped, its tokens with it."""
REHEAR_S = 3 * CLAIM_PERIOD_S
"""After a pause, the least an active hears its group before it acts again: three claim periods
(a successor's claim reached one 0.6 s after a 3.5 s SIGSTOP in tests/test_distributed_shards.py).
It acts again only once it has also heard the fabric since it woke (:class:`Rehear`)."""
FULL_STATE_S = 2.0
"""Every drone's state is published in full this often, besides each change (a new standby, or
the api after a restart, has them all within this)."""


@dataclass
class Failover:
    """One member's view of its group; :meth:`decide` says what it is now."""

    me: str
    started: float
    members: set[str] = field(default_factory=set)
    """Live members (their tokens), besides this one."""
    claim: Claim | None = None
    """The newest claim heard (this member's own included)."""
    epoch: int = 0
    """This member's epoch while it is active (0: standby)."""

    def on_member(self, instance: str, up: bool) -> None:
        if instance != self.me:
            (self.members.add if up else self.members.discard)(instance)

    def on_claim(self, claim: Claim) -> None:
        if self.claim is None or claim.epoch > self.claim.epoch or \
                (claim.epoch == self.claim.epoch and claim.instance < self.claim.instance):
            self.claim = claim

    @property
    def active(self) -> bool:
        return bool(self.epoch) and self.claim is not None and self.claim.instance == self.me \
            and self.claim.epoch == self.epoch

    def decide(self, now: float, group: str) -> tuple[str, Claim | None]:
        """``('active', None)``, ``('standby', None)``, ``('claim', claim)`` (it becomes active
        now: publish the claim) or ``('deposed', None)`` (a newer epoch holds the group)."""
        c = self.claim
        if self.epoch and (c is None or c.instance != self.me or c.epoch != self.epoch):
            self.epoch = 0
            return "deposed", None
        if self.active:
            return "active", None
        holder_alive = c is not None and c.instance in self.members
        if holder_alive:
            return "standby", None
        if c is None and now - self.started < CLAIM_WAIT_S:
            return "standby", None
        if min(self.members | {self.me}) != self.me:
            return "standby", None  # an older member takes it
        self.epoch = max(command_seq(now), (c.epoch if c else 0) + 1)
        self.claim = Claim(t=now, group=group, instance=self.me, epoch=self.epoch)
        return "claim", self.claim


def paused(gap_s: float, lease_s: float | None) -> bool:
    """Whether a loop that last ran ``gap_s`` ago was paused long enough to have been deposed
    unawares. The router drops a session it has heard nothing from for the lease, and with it
    the member's token (the standby claims then); zenoh's keep-alives go four times a lease from
    its own threads, which a busy Python loop does not stop, only a frozen process does
    (SIGSTOP, a stalled VM, swapping). So the earliest a frozen active can have lost its token is
    after 0.75 of the lease (the last keep-alive up to a quarter lease before the freeze); 0.7
    is taken. A process cannot see its own freeze except as this gap in its monotonic clock;
    until it has heard its group again, what it would say is a deposed active's: alerts,
    statuses and commands the link agents would refuse (the fencing) but operators would read."""
    return gap_s > 0.7 * (lease_s or ZENOH_DEFAULT_LEASE_S)


@dataclass
class Rehear:
    """A woken active's hold: it acts again only when its group can have told it that it was
    deposed. Time alone does not prove that: a session the router dropped during the freeze
    takes its own while to come back, and until then a newer claim cannot reach it. So the hold
    ends when both (a) ``REHEAR_S`` has passed since the wake and (b) two claim periods have
    passed since the first message stamped after the wake arrived from another process (a twin
    batch, a link agent's state, a surveillance status, a claim): the fabric is delivering again,
    and a successor's claim, sent every claim period, would have come with it. A newer claim
    ends it at once (the member is deposed, :meth:`Failover.decide`). A message another host
    stamped with a clock behind this one's lengthens the hold by that skew; one ahead shortens
    it by at most that skew."""

    woke_t: float
    """Wall time of the wake (stamps are compared with it)."""
    woke_mono: float
    back_mono: float | None = None
    """Monotonic time of the first message stamped after the wake."""

    def heard(self, stamp: float, mono: float) -> None:
        if self.back_mono is None and stamp > self.woke_t:
            self.back_mono = mono

    def holding(self, mono: float) -> bool:
        return mono - self.woke_mono < REHEAR_S or self.back_mono is None or \
            mono - self.back_mono < 2 * CLAIM_PERIOD_S


# -- a DroneState on the wire -------------------------------------------------------------
def _plain(value):
    if isinstance(value, Intent):
        return {"points": np.asarray(value.points, dtype=float).tolist(), "speed_ms": value.speed_ms,
                "kind": value.kind}
    if isinstance(value, Waypoint):
        return msgspec.to_builtins(value)
    if isinstance(value, Pair):
        return [getattr(value, f.name) for f in fields(Pair)]
    if isinstance(value, list):
        return [_plain(v) for v in value]
    return value


def encode_state(state: DroneState) -> bytes:
    """msgpack of every field (it carries infinities, which JSON cannot)."""
    return msgspec.msgpack.encode({f.name: _plain(getattr(state, f.name)) for f in fields(DroneState)})


def decode_state(data: bytes) -> DroneState:
    """The state :func:`encode_state` wrote; unknown fields are ignored, missing ones default."""
    raw = msgspec.msgpack.decode(data)
    known = {f.name for f in fields(DroneState)}
    kw = {k: v for k, v in raw.items() if k in known}
    for name in ("manoeuvre_start", "return_target"):
        if kw.get(name) is not None:
            kw[name] = msgspec.convert(kw[name], Waypoint)
    if kw.get("plan") is not None:
        p = kw["plan"]
        kw["plan"] = Intent(np.asarray(p["points"], dtype=float).reshape(-1, 3), float(p["speed_ms"]), p["kind"])
    kw["pairs"] = [Pair(*row) for row in kw.get("pairs", [])]
    return DroneState(**kw)
