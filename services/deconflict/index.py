"""A uniform grid over the region: which tracks can matter to which protected drone.

The cost of a cycle must grow with local density, not with the square of the
traffic. Tracks are binned in square cells (keys sorted once per cycle); a
query is a disc per protected drone, answered with one ``searchsorted`` per
column of cells it touches, so the whole search is a handful of numpy calls
whatever the number of drones. Keys put the column in the high bits, so the
cells of one column are contiguous in the sorted order.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_SPAN = 1 << 21
"""Cells per axis offset: enough for 1 km cells over 2000 km."""


def _keys(cx: np.ndarray, cy: np.ndarray) -> np.ndarray:
    return (cx.astype(np.int64) + _SPAN) * (2 * _SPAN) + (cy.astype(np.int64) + _SPAN)


@dataclass(frozen=True)
class GridIndex:
    cell_m: float
    order: np.ndarray
    """Track indices sorted by cell key."""
    sorted_keys: np.ndarray
    sorted_x: np.ndarray
    sorted_y: np.ndarray
    """East and north of the tracks in ``order``."""

    @classmethod
    def build(cls, xy: np.ndarray, cell_m: float) -> GridIndex:
        """``xy``: ``[N, 2]`` metres in one plane (east, north) of the region."""
        xy = np.asarray(xy, dtype=float).reshape(-1, 2)
        cells = np.floor(xy / cell_m).astype(np.int64)
        keys = _keys(cells[:, 0], cells[:, 1])
        order = np.argsort(keys, kind="stable")
        return cls(cell_m, order, keys[order], np.ascontiguousarray(xy[order, 0]), np.ascontiguousarray(xy[order, 1]))

    def query(self, centres: np.ndarray, radii: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Every (query, track) with the track within ``radii`` of the query centre.

        Returns two index arrays of equal length (query index, track index),
        exact in the plane (candidate cells first, then the distance test).
        """
        qi, ti, _d = self.query_distances(centres, radii)
        return qi, ti

    def query_distances(self, centres: np.ndarray, radii: np.ndarray | float
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`query` and each pair's distance in the plane (the caller's next test needs it)."""
        centres = np.asarray(centres, dtype=float).reshape(-1, 2)
        radii = np.broadcast_to(np.asarray(radii, dtype=float), (len(centres),))
        none = np.empty(0, np.int64)
        if len(centres) == 0 or len(self.order) == 0:
            return none, none, np.empty(0)
        reach = np.ceil(radii / self.cell_m).astype(np.int64)
        cells = np.floor(centres / self.cell_m).astype(np.int64)
        width = int(reach.max()) if len(reach) else 0
        offsets = np.arange(-width, width + 1)
        # One column (dx) per row: queries x columns, masked where beyond the query's reach.
        q = np.repeat(np.arange(len(centres)), len(offsets))
        dx = np.tile(offsets, len(centres))
        keep = np.abs(dx) <= reach[q]
        q, dx = q[keep], dx[keep]
        cx = cells[q, 0] + dx
        lo = np.searchsorted(self.sorted_keys, _keys(cx, cells[q, 1] - reach[q]), side="left")
        hi = np.searchsorted(self.sorted_keys, _keys(cx, cells[q, 1] + reach[q]), side="right")
        counts = hi - lo
        total = int(counts.sum())
        if total == 0:
            return none, none, np.empty(0)
        qi = np.repeat(q, counts)
        at = np.repeat(lo - np.concatenate([[0], np.cumsum(counts)[:-1]]), counts) + np.arange(total)
        # Sorted order: the candidates' coordinates are contiguous slices, cheap to gather.
        de = self.sorted_x[at] - centres[qi, 0]
        dn = self.sorted_y[at] - centres[qi, 1]
        d2 = de * de + dn * dn
        near = np.flatnonzero(d2 <= radii[qi] ** 2)
        return qi[near], self.order[at[near]], np.sqrt(d2[near])
