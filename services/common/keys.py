"""Every zenoh key expression of the system, in one place.

Region and ids are single key chunks, so ``*`` matches exactly one of them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

_CHUNK = re.compile(r"^[A-Za-z0-9_.:-]{1,96}$")


def check_chunk(value: str) -> str:
    """Refuse ids that would break the key space (``/``, ``*``, ``$``, empty)."""
    if not _CHUNK.match(value):
        raise ValueError(f"not a valid key chunk: {value!r}")
    return value


@dataclass(frozen=True)
class Keys:
    prefix: str = "dacm"

    def feed(self, station: str = "*") -> str:
        return f"{self.prefix}/feed/{station}"

    def ingest_status(self) -> str:
        return f"{self.prefix}/status/ingest"

    def surveillance(self, instance: str = "*") -> str:
        """Ingest's status: alive, and which stations feed it (twice a second)."""
        return f"{self.prefix}/surveillance/{instance}"

    def obs(self, region: str = "*") -> str:
        return f"{self.prefix}/obs/{region}"

    def telemetry(self, drone: str = "*") -> str:
        return f"{self.prefix}/telemetry/{drone}"

    def twin(self, region: str = "*") -> str:
        return f"{self.prefix}/twin/{region}"

    def twin_snapshot(self, region: str = "*") -> str:
        return f"{self.prefix}/twin/{region}/snapshot"

    def twin_urgent(self, region: str = "*") -> str:
        """The fast lane: twins near a registered drone, as soon as they are updated."""
        return f"{self.prefix}/twin/{region}/urgent"

    def handoff(self, region: str = "*") -> str:
        return f"{self.prefix}/handoff/{region}"

    def sync(self, drone: str = "*") -> str:
        return f"{self.prefix}/sync/{drone}"

    def shard(self, group: str = "*", instance: str = "*") -> str:
        return f"{self.prefix}/shard/{group}/{instance}"

    def zones(self, region: str = "*", track: str = "*") -> str:
        return f"{self.prefix}/zones/{region}/{track}"

    def bands(self, region: str = "*", drone: str = "*") -> str:
        """A drone's guidance bands while it is in an alert state (deconflict, every step)."""
        return f"{self.prefix}/bands/{region}/{drone}"

    def alert(self, region: str = "*", drone: str = "*") -> str:
        return f"{self.prefix}/alert/{region}/{drone}"

    def conformance(self, region: str = "*", flight: str = "*") -> str:
        """A flight's conformance verdict (deconflict's monitor; the api applies it)."""
        return f"{self.prefix}/conformance/{region}/{flight}"

    def unknown(self, region: str = "*", track: str = "*") -> str:
        """A drone-class track with no flight (for the region's traffic operator)."""
        return f"{self.prefix}/unknown/{region}/{track}"

    def tracking(self, group: str = "*") -> str:
        """A tracker shard's status: alive, and which regions it tracks (every publish cycle)."""
        return f"{self.prefix}/tracking/{group}"

    def protection(self, instance: str = "*") -> str:
        """Which drones a deconflict instance protects now (a status, at most 0.5 s apart)."""
        return f"{self.prefix}/protection/{instance}"

    def cmd(self, drone: str = "*") -> str:
        return f"{self.prefix}/cmd/{drone}"

    def heartbeat(self, drone: str = "*") -> str:
        """Deconflict's signed 'still protected' to one drone, twice a second (its dead-man's
        switch); apart from ``cmd`` so that nobody who follows commands has to skip them."""
        return f"{self.prefix}/heartbeat/{drone}"

    def cmd_ack(self, drone: str = "*") -> str:
        return f"{self.prefix}/cmd_ack/{drone}"

    def link(self, drone: str = "*") -> str:
        return f"{self.prefix}/link/{drone}"

    def registry(self, kind: str = "*", ident: str = "*") -> str:
        return f"{self.prefix}/registry/{kind}/{ident}"

    def registry_all(self) -> str:
        return f"{self.prefix}/registry/**"

    def deconflict_member(self, group: str = "*", instance: str = "*") -> str:
        """Liveliness token of a deconflict instance in its active/standby group."""
        return f"{self.prefix}/deconflict/{group}/member/{instance}"

    def deconflict_claim(self, group: str = "*") -> str:
        """The active deconflict instance of a group says so here, with its epoch, twice a second."""
        return f"{self.prefix}/deconflict/{group}/claim"

    def drone_state(self, drone: str = "*") -> str:
        """A drone's deconfliction state (level, manoeuvre, return point, timers), published by
        the active deconflict for its standby, and kept by the api for a cold restart."""
        return f"{self.prefix}/dstate/{drone}"

    def alive(self, service: str = "*", instance: str = "*") -> str:
        return f"{self.prefix}/alive/{service}/{instance}"

    def last_chunk(self, key: str) -> str:
        return key.rsplit("/", 1)[-1]

    def chunk(self, key: str, index: int) -> str:
        """The ``index``-th chunk after the prefix (0 is the kind: obs, twin, ...)."""
        parts = key[len(self.prefix) + 1:].split("/")
        return parts[index]
