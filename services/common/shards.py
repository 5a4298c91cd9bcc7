"""Which regions a shard owns (pure): one rule for tracker and deconflict shards.

Regions are owned by name (``regions``: a list of tiles, ``*`` for all) or by a
stable hash (``shard = "k/n"``). Every instance, on every machine, computes the
same owner for a region from its name alone, so no coordination is needed to
agree on it. A deconflict shard also hears a **halo**: the tiles within its
advisory reach of its own (:func:`halo_regions`), so an encounter across a
border is seen by the shards on both sides.
"""

from __future__ import annotations

import math
import re
import zlib
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from services.common.geodesy import EARTH_RADIUS_M, regions_in_bbox


class ShardConfig(Protocol):
    regions: list[str]
    shard: str
    group: str


def parse_shard(spec: str) -> tuple[int, int]:
    """``k/n`` to (k, n); ValueError naming the problem."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", spec)
    if not m:
        raise ValueError(f"shard must look like k/n, got {spec!r}")
    k, n = int(m.group(1)), int(m.group(2))
    if n < 1 or not 0 <= k < n:
        raise ValueError(f"shard {spec!r}: need 0 <= k < n")
    return k, n


def shard_of(region: str, n: int) -> int:
    """A stable hash: every shard, on every machine, agrees where a region belongs."""
    return zlib.crc32(region.encode()) % n


@dataclass(frozen=True)
class Ownership:
    regions: frozenset[str]
    shard: tuple[int, int] | None = None

    @classmethod
    def from_config(cls, cfg: ShardConfig) -> Ownership:
        return cls.of(cfg.regions, cfg.shard)

    @classmethod
    def of(cls, regions: list[str], shard: str = "") -> Ownership:
        """By name, or by hash when ``shard`` (``k/n``) is given (a config's or a status's)."""
        if shard:
            return cls(frozenset(), parse_shard(shard))
        return cls(frozenset(regions))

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

    def group(self, cfg: ShardConfig, everything: str = "all") -> str:
        if cfg.group:
            return cfg.group
        if self.shard is not None:
            return f"shard-{self.shard[0]}-of-{self.shard[1]}"
        return everything if "*" in self.regions else "+".join(sorted(self.regions))



_TILE = re.compile(r"([ns])(\d+)(?:p(\d+))?([ew])(\d+)(?:p(\d+))?")


def tile_corner(region: str) -> tuple[float, float]:
    """The south-west corner (lat, lon) of a tile named by :func:`~services.common.geodesy.region_of`;
    ValueError for a name that is not a tile's."""
    m = _TILE.fullmatch(region)
    if not m:
        raise ValueError(f"not a region tile name: {region!r}")
    ns, lat_i, lat_f, ew, lon_i, lon_f = m.groups()
    lat = float(f"{int(lat_i)}.{lat_f or 0}") * (1 if ns == "n" else -1)
    lon = float(f"{int(lon_i)}.{lon_f or 0}") * (1 if ew == "e" else -1)
    return lat, lon


def halo_regions(regions: frozenset[str] | set[str], halo_m: float, tile_deg: float) -> set[str]:
    """The tiles, not in ``regions``, that come within ``halo_m`` of one of them."""
    out: set[str] = set()
    for region in regions:
        lat, lon = tile_corner(region)
        # A point on the far edge lands in the next tile: the box ends a hair inside.
        eps = 1e-9
        out.update(_tiles_around(lat, lon, lat + tile_deg - eps, lon + tile_deg - eps, halo_m, tile_deg))
    return out - set(regions)


def regions_near(lat: float, lon: float, radius_m: float, tile_deg: float) -> list[str]:
    """The tiles that come within ``radius_m`` of a point, its own among them (a box around
    it, a superset): the regions whose traffic can reach a drone there."""
    return _tiles_around(lat, lon, lat, lon, radius_m, tile_deg)


def _tiles_around(lat_lo: float, lon_lo: float, lat_hi: float, lon_hi: float, radius_m: float,
                  tile_deg: float) -> list[str]:
    """The tiles a box grown by ``radius_m`` on every side touches (east-west by the cosine of
    the latitude farthest from the equator, so the growth is never short)."""
    dlat = math.degrees(radius_m / EARTH_RADIUS_M)
    coslat = max(math.cos(math.radians(min(max(abs(lat_lo), abs(lat_hi)) + dlat, 89.9))), 1e-6)
    dlon = min(math.degrees(radius_m / (EARTH_RADIUS_M * coslat)), 180.0)
    return regions_in_bbox(max(lat_lo - dlat, -90.0), lon_lo - dlon, min(lat_hi + dlat, 90.0), lon_hi + dlon,
                           tile_deg)


def within_halo(lat: np.ndarray, lon: np.ndarray, regions: frozenset[str] | set[str],
                radius_m: float | np.ndarray, tile_deg: float) -> np.ndarray:
    """Which points lie within ``radius_m`` (one for all, or one per point) of one of ``regions``
    (inside them included): the part of a neighbouring tile a shard's pairs can reach (a box
    around each tile, a superset)."""
    lat = np.asarray(lat, dtype=float)
    lon = np.asarray(lon, dtype=float)
    radius = np.broadcast_to(np.asarray(radius_m, dtype=float), lat.shape)
    keep = np.zeros(lat.shape, dtype=bool)
    dlat = np.degrees(radius / EARTH_RADIUS_M)
    for region in regions:
        la, lo = tile_corner(region)
        far = max(abs(la), abs(la + tile_deg)) + float(dlat.max(initial=0.0))
        coslat = max(math.cos(math.radians(min(far, 89.9))), 1e-6)
        dlon = np.minimum(np.degrees(radius / (EARTH_RADIUS_M * coslat)), 180.0)
        east = (lon - lo + 180.0) % 360.0 - 180.0  # across the antimeridian too
        keep |= (lat >= la - dlat) & (lat < la + tile_deg + dlat) & (east >= -dlon) & (east < tile_deg + dlon)
    return keep
