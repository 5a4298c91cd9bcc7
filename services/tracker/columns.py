"""Twins as columns: what a tracker shard publishes five times a second, made with numpy.

A snapshot of every twin is a handful of arrays per region (positions predicted
to the snapshot's time, velocities, sigmas, the coasting flags) and the rows'
ids, callsigns and drones gathered once. Publishing zips the columns into rows
in the wire order of :class:`~services.common.schemas.Twin` and encodes them in
one call (:func:`~services.common.schemas.encode_twin_rows`): no Python object
per twin is made on the way, where a :class:`Twin` per twin cost three times the
filter update itself (``bench/tracker.py``).
"""

from __future__ import annotations

import gc
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import repeat
from operator import itemgetter

import msgspec
import numpy as np

from services.common.schemas import SCHEMA_VERSION, TWIN_FIELDS, Twin, encode_twin_rows

KINDS = ("adsb", "mlat", "ec", "telemetry", "other", "rid")
"""Source kinds by their code in the table (one home: the table's ``source`` column)."""
KIND_NAMES = np.array(KINDS, dtype=object)


def gather(values: Sequence, rows: list[int]) -> tuple:
    """``values`` at ``rows``, as a tuple (``itemgetter``: one C call, not a Python step per row)."""
    if len(rows) == 1:
        return (values[rows[0]],)
    return itemgetter(*rows)(values) if rows else ()


@dataclass
class TwinColumns:
    """Twins of one region (or of any rows, ``region`` then per twin) at time ``t``."""

    t: float
    region: str
    ids: Sequence[str]
    lat: np.ndarray
    lon: np.ndarray
    alt: np.ndarray
    vel: np.ndarray
    """[N, 3] east, north, up m/s."""
    sigma_h: np.ndarray
    sigma_v: np.ndarray
    t_meas: np.ndarray
    source: np.ndarray
    """Codes into :data:`KINDS`."""
    callsign: Sequence[str]
    drone: Sequence[str | None]
    updates: np.ndarray
    coasting: np.ndarray

    def __len__(self) -> int:
        return len(self.ids)

    def select(self, keep: np.ndarray) -> TwinColumns:
        """These columns at the rows where ``keep`` (a boolean mask) is set."""
        idx = np.flatnonzero(keep).tolist()
        return TwinColumns(self.t, self.region, gather(self.ids, idx), self.lat[keep], self.lon[keep],
                           self.alt[keep], self.vel[keep], self.sigma_h[keep], self.sigma_v[keep],
                           self.t_meas[keep], self.source[keep], gather(self.callsign, idx),
                           gather(self.drone, idx), self.updates[keep], self.coasting[keep])

    def without(self, idents: set[str]) -> TwinColumns:
        """These columns less the twins named in ``idents``."""
        if not idents:
            return self
        return self.select(np.array([i not in idents for i in self.ids], dtype=bool))

    def rows(self) -> list[tuple]:
        """One tuple per twin in ``TWIN_FIELDS`` order."""
        n = len(self.ids)
        by_field = {
            "v": repeat(SCHEMA_VERSION, n), "t": repeat(self.t, n), "id": self.ids, "lat": self.lat.tolist(),
            "lon": self.lon.tolist(), "alt_m": self.alt.tolist(), "ve": self.vel[:, 0].tolist(),
            "vn": self.vel[:, 1].tolist(), "vu": self.vel[:, 2].tolist(), "sigma_h_m": self.sigma_h.tolist(),
            "sigma_v_m": self.sigma_v.tolist(), "t_meas": self.t_meas.tolist(),
            "source": KIND_NAMES[self.source].tolist(), "region": repeat(self.region, n),
            "callsign": self.callsign, "drone": self.drone, "updates": self.updates.tolist(),
            "coasting": self.coasting.tolist(),
        }
        # Tuples are made and dropped at once: the collector's passes over them (a third of
        # the time, measured) find nothing, so they are held off while the rows are built.
        enabled = gc.isenabled()
        gc.disable()
        try:
            return list(zip(*(by_field[f] for f in TWIN_FIELDS), strict=True))
        finally:
            if enabled:
                gc.enable()

    def encode(self, shedding: bool = False) -> bytes:
        """The :class:`~services.common.schemas.TwinBatch` of these twins, as bytes."""
        return encode_twin_rows(self.t, self.region, self.rows(), shedding)

    def twins(self) -> list[Twin]:
        """One :class:`Twin` per twin (for code that works twin by twin: the simulator, a query)."""
        return msgspec.convert(self.rows(), list[Twin])  # array-like: a row converts in C
