"""The digital twins of a tracker shard: a pure table, time passed in by the caller."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.common.config import TrackerConfig
from services.common.geodesy import from_enu, region_of, to_enu, velocity_enu
from services.common.schemas import Observation, Telemetry, Twin
from services.tracker.kalman import Noise, initial, predict, predict_update

RECENTRE_M = 20_000.0
"""Past this distance from its frame origin a twin's frame is moved under it."""


def noise_table(cfg: TrackerConfig) -> dict[str, Noise]:
    """Measurement and process noise per source kind; unknown kinds take ``other``."""

    def pick(table: dict[str, float], kind: str) -> float:
        return table.get(kind, table["other"])

    return {
        kind: Noise(
            sigma_h_m=pick(cfg.ec_error_m, kind) * cfg.dop_horizontal,
            sigma_v_m=pick(cfg.ec_error_m, kind) * cfg.dop_vertical,
            sigma_vel_ms=pick(cfg.velocity_sigma_ms, kind),
            accel_ms2=pick(cfg.accel_noise, kind),
        )
        for kind in ("adsb", "mlat", "ec", "telemetry", "other")
    }


@dataclass
class TwinState:
    id: str
    x: np.ndarray
    P: np.ndarray
    origin: tuple[float, float, float]
    t: float
    source: str
    callsign: str = ""
    drone: str | None = None
    updates: int = 1


@dataclass
class TwinTable:
    cfg: TrackerConfig
    tile_deg: float = 1.0
    twins: dict[str, TwinState] = field(default_factory=dict)
    drone_of_transponder: dict[str, str] = field(default_factory=dict)
    transponder_of_drone: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.noise = noise_table(self.cfg)

    def register_drone(self, drone: str, transponder: str) -> None:
        old = self.transponder_of_drone.pop(drone, None)
        if old:
            self.drone_of_transponder.pop(old, None)
        self.drone_of_transponder[transponder] = drone
        self.transponder_of_drone[drone] = transponder
        if transponder in self.twins:
            self.twins[transponder].drone = drone

    def forget_drone(self, drone: str) -> None:
        transponder = self.transponder_of_drone.pop(drone, None)
        if transponder:
            self.drone_of_transponder.pop(transponder, None)

    def _measure(self, ident: str, t: float, lat: float, lon: float, alt: float,
                 vel: np.ndarray, source: str, callsign: str) -> bool:
        noise = self.noise[source]
        twin = self.twins.get(ident)
        if twin is None:
            origin = (lat, lon, alt)
            z = np.concatenate([[0.0, 0.0, 0.0], vel])
            x, P = initial(z, noise.R())
            twin = TwinState(ident, x, P, origin, t, source, callsign,
                             self.drone_of_transponder.get(ident))
            self.twins[ident] = twin
            return True
        if t <= twin.t:
            return False  # older than what the twin already holds
        pos = to_enu(lat, lon, alt, *twin.origin)
        if math.hypot(pos[0], pos[1]) > RECENTRE_M:
            self._recentre(twin)
            pos = to_enu(lat, lon, alt, *twin.origin)
        twin.x, twin.P = predict_update(twin.x, twin.P, np.concatenate([pos, vel]), t - twin.t, noise)
        twin.t = t
        twin.updates += 1
        twin.source = source if source == "telemetry" or twin.source != "telemetry" else twin.source
        if callsign:
            twin.callsign = callsign
        return True

    def _recentre(self, twin: TwinState) -> None:
        x = twin.x
        lat, lon, alt = from_enu(np.array([x[0], x[2], x[4]]), *twin.origin)
        twin.origin = (float(lat), float(lon), float(alt))
        twin.x = np.array([0.0, x[1], 0.0, x[3], 0.0, x[5]])

    def observe(self, obs: Observation) -> bool:
        """Fuse a grid observation; False when it is older than the twin."""
        vel = velocity_enu(obs.gs_ms, obs.track_deg, obs.vs_ms)
        return self._measure(obs.id, obs.t, obs.lat, obs.lon, obs.alt_m, vel, obs.source,
                             obs.callsign)

    def observe_telemetry(self, tel: Telemetry) -> bool:
        """Fuse a drone's own telemetry into the same twin as its EC transponder."""
        ident = self.transponder_of_drone.get(tel.drone, f"drone:{tel.drone}")
        ok = self._measure(ident, tel.t, tel.lat, tel.lon, tel.alt_m,
                           np.array([tel.ve, tel.vn, tel.vu]), "telemetry", "")
        self.twins[ident].drone = tel.drone
        return ok

    def expire(self, now: float) -> list[str]:
        gone = [k for k, tw in self.twins.items() if now - tw.t > self.cfg.timeout_s]
        for k in gone:
            del self.twins[k]
        return gone

    def twin_at(self, twin: TwinState, now: float) -> Twin:
        """The twin predicted to ``now`` (delay compensation for consumers)."""
        x, P = predict(twin.x, twin.P, now - twin.t, self.noise[twin.source].accel_ms2)
        lat, lon, alt = from_enu(np.array([x[0], x[2], x[4]]), *twin.origin)
        lat, lon, alt = float(lat), float(lon), float(alt)
        return Twin(
            t=now, id=twin.id, lat=lat, lon=lon, alt_m=alt,
            ve=float(x[1]), vn=float(x[3]), vu=float(x[5]),
            sigma_h_m=float(math.sqrt(max(P[0, 0], P[2, 2]))), sigma_v_m=float(math.sqrt(P[4, 4])),
            t_meas=twin.t, source=twin.source, region=region_of(lat, lon, self.tile_deg),
            callsign=twin.callsign, drone=twin.drone, updates=twin.updates,
        )

    def snapshot(self, now: float) -> dict[str, list[Twin]]:
        """Every twin predicted to ``now``, grouped by its current region."""
        out: dict[str, list[Twin]] = {}
        for twin in self.twins.values():
            tw = self.twin_at(twin, now)
            out.setdefault(tw.region, []).append(tw)
        return out
