"""How close the tracker's twins are to real recorded trajectories fed with noise and delay.

Each recorded position becomes a station report with Gaussian position noise
(per horizontal axis), reaching the tracker ``delay_s`` late. At each arrival
the twin, predicted to that moment, and the newest raw report are both
compared with the true position at that moment (linear interpolation of the
recording). Fast-time and deterministic for a seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.common.config import TrackerConfig
from services.common.geodesy import FPM, FT, KT, destination, haversine_m, plane_offset_m
from services.common.schemas import Observation
from services.sim.feed import RecordedPoint
from services.tracker.twins import TwinTable


@dataclass(frozen=True)
class Accuracy:
    reports: int
    aircraft: int
    raw_rmse_m: float
    twin_rmse_m: float


def resample(points: list[RecordedPoint], step_s: float) -> list[RecordedPoint]:
    """Each track at ``step_s`` by linear interpolation inside gaps of at most 30 s
    (the recording is every 10 s; receivers report ADS-B positions at 1-2 Hz)."""
    tracks: dict[str, list[RecordedPoint]] = {}
    for p in sorted(points, key=lambda p: p.t):
        tracks.setdefault(p.icao24, []).append(p)
    out = []
    for track in tracks.values():
        for a, b in zip(track, track[1:], strict=False):
            if b.t - a.t > 30.0:
                continue
            # The velocity of the interpolated leg itself (the recorded one is a's, which does
            # not match the displacement to b: a report's velocity must agree with its motion).
            de, dn = plane_offset_m(b.lat, b.lon, a.lat, a.lon)
            dt = b.t - a.t
            gs_kt = math.hypot(de, dn) / dt / KT
            track = math.degrees(math.atan2(de, dn)) % 360.0 if gs_kt > 0 else a.track_deg
            vrate = (b.alt_ft - a.alt_ft) / dt * 60.0
            for t in np.arange(a.t, b.t, step_s):
                f = (t - a.t) / dt
                out.append(RecordedPoint(float(t), a.icao24, a.callsign, a.lat + f * (b.lat - a.lat),
                                         a.lon + f * (b.lon - a.lon), a.alt_ft + f * (b.alt_ft - a.alt_ft),
                                         gs_kt, track, vrate))
    return out


def evaluate(points: list[RecordedPoint], noise_m: float = 15.0, delay_s: float = 1.0,
             seed: int = 0, warm_up: int = 3, cfg: TrackerConfig | None = None,
             velocity: bool = True) -> Accuracy:
    """RMSE of the newest raw report and of the twin, both against the truth at arrival.

    ``velocity=False`` feeds positions only (the filter learns the velocity), for
    resampled tracks whose recorded speeds do not match their displacements.
    """
    rng = np.random.default_rng(seed)
    tracks: dict[str, list[RecordedPoint]] = {}
    for p in points:
        tracks.setdefault(p.icao24, []).append(p)
    table = TwinTable(cfg or TrackerConfig())
    raw_sq, twin_sq = [], []
    events = []
    for ident, track in tracks.items():
        track.sort(key=lambda p: p.t)
        for k, p in enumerate(track):
            events.append((p.t + delay_s, ident, k))
    events.sort()
    for arrival, ident, k in events:
        track = tracks[ident]
        p = track[k]
        bearing = float(rng.uniform(0, 360))
        dist = float(np.hypot(*rng.normal(0, noise_m, 2)))
        lat, lon = destination(p.lat, p.lon, bearing, dist)
        table.observe(Observation(t=p.t, id=ident, source="adsb" if velocity else "mlat",
                                  lat=float(lat), lon=float(lon), accuracy_m=noise_m * 2.4477,
                                  alt_m=p.alt_ft * FT, gs_ms=p.gs_kt * KT, track_deg=p.track_deg,
                                  vs_ms=p.vrate_fpm * FPM, rx_t=arrival))
        if k < warm_up or k + 1 >= len(track):
            continue
        nxt = track[k + 1]
        if nxt.t - p.t > 30.0:
            continue  # a gap in the recording: no truth to interpolate
        f = (arrival - p.t) / (nxt.t - p.t)
        true_lat = p.lat + f * (nxt.lat - p.lat)
        true_lon = p.lon + f * (nxt.lon - p.lon)
        twin = table.twin(ident, arrival)
        raw_sq.append(float(haversine_m(lat, lon, true_lat, true_lon)) ** 2)
        twin_sq.append(float(haversine_m(twin.lat, twin.lon, true_lat, true_lon)) ** 2)
    return Accuracy(len(raw_sq), len(tracks), float(np.sqrt(np.mean(raw_sq))),
                    float(np.sqrt(np.mean(twin_sq))))
