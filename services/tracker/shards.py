"""Which shard of a tracker group is active (pure); region ownership is :mod:`services.common.shards`."""

from __future__ import annotations

from dataclasses import dataclass, field

from services.common.shards import Ownership, parse_shard, shard_of

__all__ = ["Election", "Ownership", "parse_shard", "shard_of"]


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
