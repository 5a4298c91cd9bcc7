"""Which regions a tracker shard owns, and which shard of a group is active (pure)."""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass, field

from services.common.config import TrackerConfig


def parse_shard(spec: str) -> tuple[int, int]:
    """``k/n`` to (k, n); ValueError naming the problem."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", spec)
    if not m:
        raise ValueError(f"tracker.shard must look like k/n, got {spec!r}")
    k, n = int(m.group(1)), int(m.group(2))
    if n < 1 or not 0 <= k < n:
        raise ValueError(f"tracker.shard {spec!r}: need 0 <= k < n")
    return k, n


def shard_of(region: str, n: int) -> int:
    """A stable hash: every shard, on every machine, agrees where a region belongs."""
    return zlib.crc32(region.encode()) % n


@dataclass(frozen=True)
class Ownership:
    regions: frozenset[str]
    shard: tuple[int, int] | None = None

    @classmethod
    def from_config(cls, cfg: TrackerConfig) -> Ownership:
        if cfg.shard:
            return cls(frozenset(), parse_shard(cfg.shard))
        return cls(frozenset(cfg.regions))

    @property
    def everything(self) -> bool:
        return self.shard is None and "*" in self.regions

    def owns(self, region: str) -> bool:
        if self.shard is not None:
            return shard_of(region, self.shard[1]) == self.shard[0]
        return "*" in self.regions or region in self.regions

    def subscriptions(self) -> list[str]:
        """Region chunks to subscribe to (a hash shard must hear every region and filter)."""
        if self.shard is not None or "*" in self.regions:
            return ["*"]
        return sorted(self.regions)

    def group(self, cfg: TrackerConfig) -> str:
        if cfg.group:
            return cfg.group
        if self.shard is not None:
            return f"shard-{self.shard[0]}-of-{self.shard[1]}"
        return "all" if "*" in self.regions else "+".join(sorted(self.regions))


@dataclass
class Election:
    """Active/standby: the live member with the smallest instance name is active.

    Instance names start with the start time, so the oldest live shard stays
    active and a restarted one rejoins as a standby.
    """

    me: str
    members: set[str] = field(default_factory=set)

    def join(self, member: str) -> None:
        self.members.add(member)

    def leave(self, member: str) -> None:
        self.members.discard(member)

    @property
    def active(self) -> bool:
        return min(self.members | {self.me}) == self.me
