"""Deconflict shards: which drones one shard commands, when it hands one over, and how two
shards plan one encounter across their border (pure).

A shard owns regions (:class:`services.common.shards.Ownership`, ``--regions`` or
``--shard k/n``) and commands the registered drones **whose current position is in them**:
their newest twin's region, or, for a drone never heard, the region of its flight's first
route point. Every shard computes this from the same twins and the same names, so the shards
agree without talking; a drone changes shard once its twin has been ``hold_s`` in the new
region (a drone along a border is not handed to and fro).

**Handoff with the whole state.** The owner publishes each drone's state as it changes
(``keys.drone_state``, the same records its standby mirrors); the shard that takes a drone
starts from the newest record, so a manoeuvre in progress, its return point and its timers go
on. It commands the drone with an epoch above that record's (:func:`take_epoch`): the link
agent, which refuses an older epoch once it has seen a newer one, then obeys only the new
owner; an owner that sees a newer record of one of its drones from another instance lets the
drone go (it was taken).

**One encounter, two shards.** Each shard hears its regions and a halo around them
(``deconflict.halo_m``), so a pair across a border is in both pictures, and each plans its
own drone against the other's published plan (its mirrored state). So that the two do not
decide at the same moment, each against the other's old path (both would turn, then both
see the risk over and turn back, again and again), the drone with the smaller id decides
first (the order one shard uses inside a cycle for two drones of the same urgency): the
other, about to send a command, waits until the first's owner has published its state
since it first wanted to act (:func:`must_wait`), at most ``coord_wait_s``. A pair
across a border is stepped every cycle on both sides (not on the drones' staggered slots), so
the first decides within a cycle and the second follows a cycle or two later.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from services.common.config import DeconflictConfig
from services.common.schemas import Twin
from services.common.shards import Ownership, within_halo
from services.deconflict.picture import reach_m


@dataclass
class DroneOwnership:
    """One shard's view of where each registered drone is, and which it commands."""

    own: Ownership
    hold_s: float = 1.0
    where: dict[str, tuple[str, float]] = field(default_factory=dict)
    """Drone -> (its region, since when: -inf for the first sight, which needs no hold)."""
    mine: set[str] = field(default_factory=set)

    def update(self, now: float, located: dict[str, str], registered: set[str]
               ) -> tuple[set[str], set[str]]:
        """``located``: drone -> region now (a drone not located keeps its last region).
        Returns (taken, released) this time; :attr:`mine` is the drones commanded from now."""
        for drone, region in located.items():
            have = self.where.get(drone)
            if have is None:
                self.where[drone] = (region, -math.inf)
            elif have[0] != region:
                self.where[drone] = (region, now)
        released = {d for d in self.where if d not in registered} & self.mine
        for drone in [d for d in self.where if d not in registered]:
            del self.where[drone]
        taken = set()
        for drone, (region, since) in self.where.items():
            settled = now - since >= self.hold_s
            owns = self.own.owns(region)
            if drone in self.mine and not owns and settled:
                released.add(drone)
            elif drone not in self.mine and owns and settled:
                taken.add(drone)
        self.mine = (self.mine - released) | taken
        return taken, released

    def let_go(self, drone: str) -> None:
        """Another instance took the drone (its newer record says so)."""
        self.mine.discard(drone)

    def reset(self) -> None:
        """A new term as active (or none): every drone is taken again from what was published."""
        self.mine = set()
        self.where = {}


def take_epoch(group_epoch: int, record_epoch: int | None) -> int:
    """The epoch a shard commands a drone with after taking it: its own active term's, and above
    the one the drone's last owner used (which a link agent may have seen: it refuses older)."""
    return max(group_epoch, (record_epoch or 0) + 1)


@dataclass
class Wait:
    """A drone waiting for other shards' drones to decide first: since when (this host's
    clock, for the bound) and the stamp of each partner's newest state record then (its
    owner's clock: only ever compared with that owner's later stamps)."""

    since: float
    stamps: dict[str, float]

    @classmethod
    def begin(cls, now: float, partners: set[str], published_t: dict[str, float]) -> Wait:
        return cls(now, {p: published_t.get(p, -math.inf) for p in partners})


def must_wait(drone: str, partners: set[str], published_t: dict[str, float], wait: Wait | None,
              now: float, wait_s: float) -> bool:
    """Whether ``drone``, about to act (a command) on a pair with ``partners`` that other shards
    command, waits: a partner plans first (the smaller id) and its owner's decision since
    ``drone`` first wanted to act is not known here yet. Known means both: a newer state record
    than the one held then (``published_t``: each partner's newest record stamp; compared with
    that owner's own earlier stamp, whatever the clocks), and stamped at or after that moment
    (compared with this host's clock: the owner's cycle ran after it, with what this shard
    saw). The second alone (as it was) takes a record already held for a decision when the
    owner's clock is ahead by more than a cycle; the first alone, with it 0.3 s behind, took
    the owner's next record, from before it had seen the conflict, and both drones turned
    (tests/test_deconflict_shards.py). Never longer than ``wait_s`` from ``wait.since``: coordination must not cost protection,
    whatever the clocks say."""
    if wait_s <= 0 or (wait is not None and now - wait.since >= wait_s):
        return False
    since, then = (now, published_t) if wait is None else (wait.since, wait.stamps)
    for other in partners:
        if other < drone:
            stamp = published_t.get(other, -math.inf)
            if stamp <= then.get(other, -math.inf) or stamp < since:
                return True
    return False


def halo_keep(twins: Sequence[Twin], regions: frozenset[str] | set[str], top_speed_ms: float,
              cfg: DeconflictConfig, tile_deg: float) -> np.ndarray:
    """Which twins of a neighbouring region can reach a shard's drones within the lookahead:
    each within its own reach (its speed and the registered drones' top one,
    :func:`services.deconflict.picture.reach_m`) of the shard's regions, at most ``halo_m``.
    Most traffic near the ground is slow: a drone at 15 m/s matters from 2-3 km, an airliner
    from 20 km, so the halo costs a shard a fraction of its neighbours' traffic."""
    cols = np.array([(tw.lat, tw.lon, tw.ve, tw.vn) for tw in twins], dtype=float).reshape(-1, 4)
    radius = np.minimum(reach_m(np.hypot(cols[:, 2], cols[:, 3]), top_speed_ms, cfg), cfg.halo_m)
    return within_halo(cols[:, 0], cols[:, 1], regions, radius, tile_deg)
