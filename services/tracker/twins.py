"""The digital twins of a tracker shard: arrays of filter states, time passed in.

Every twin's state lives in a row of a few numpy arrays, so a batch of
observations is fused with one vectorised predict-and-update
(:mod:`services.tracker.batch`). Each twin filters in its own local
east-north-up frame, moved under it when it has flown far from its origin.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from itertools import repeat
from operator import attrgetter

import numpy as np

from services.common.config import TrackerConfig
from services.common.geodesy import (
    EARTH_RADIUS_M,
    from_enu,
    near_any,
    plane_offset_m,
    region_groups,
    to_enu,
    velocity_enu,
)
from services.common.schemas import Observation, SyncOffset, Telemetry, Twin, TwinHandoff
from services.tracker import batch
from services.tracker.columns import KINDS, TwinColumns, gather

RECENTRE_M = 20_000.0
"""Past this distance from its frame origin a twin's frame is moved under it."""
KIND_CODE = {k: i for i, k in enumerate(KINDS)}
TELEMETRY = KIND_CODE["telemetry"]
RECENT = 4
"""Measurements kept per twin (a ring), replayed onto a handed-off state that arrives late."""
CALLSIGN_EVERY = 16
MANOEUVRE_NIS = 16.27
"""Chi-square, 3 degrees of freedom, 99.9%: a position innovation past it is a manoeuvre."""
MANOEUVRE_GAIN = 5.0
GATE_NIS = 400.0
"""20 standard deviations (NIS over 3 axes): a position innovation past it, even with the
manoeuvre's process noise, is not this twin's (a lying station, a glitch, a corrupt message):
the report is refused and counted, so one outlier cannot move the twin. Set on the recorded
OpenSky traffic resampled to 1 Hz (tests/test_tracker_accuracy.py): at 100 its turns were
refused too (RMSE 21.7 m against 16.9 m); from 400 up no honest report is refused."""
GATE_RESET = 3
GATE_RESET_S = 1.0
"""Refused this many times in a row over at least this long, the twin starts again from the
reports (it really is elsewhere: the refused reports are time steps, not copies). A twin
still tentative (one report so far) starts again from the first report that disagrees, so a
faulty station that hears an aircraft first does not own its twin."""
RECENT_FIELDS = 13
"""t, lat, lon, alt, ve, vn, vu, has_vel, sigma_h, sigma_v, sigma_vel, accel, source."""
EPU_TO_SIGMA = 1.0 / 2.4477
"""A 95% horizontal bound (ADS-B NACp EPU) to one standard deviation per axis."""
OFFSET_SMOOTHING = 0.2


@dataclass(frozen=True)
class Noise:
    """Measurement and process noise of one source kind."""

    sigma_h_m: float
    sigma_v_m: float
    sigma_vel_ms: float
    accel_ms2: float


def noise_table(cfg: TrackerConfig) -> dict[str, Noise]:
    """Noise per source kind: EC error times DoP (ALGORITHM.md section 2); unknown kinds take ``other``."""

    def pick(table: dict[str, float], kind: str) -> float:
        return table.get(kind, table["other"])

    return {
        kind: Noise(
            sigma_h_m=pick(cfg.ec_error_m, kind) * cfg.dop_horizontal,
            sigma_v_m=pick(cfg.ec_error_m, kind) * cfg.dop_vertical,
            sigma_vel_ms=pick(cfg.velocity_sigma_ms, kind),
            accel_ms2=pick(cfg.accel_noise, kind),
        )
        for kind in KINDS
    }


@dataclass
class Measurements:
    """A batch of position (and velocity) measurements, one per twin, as arrays."""

    ids: list[str]
    t: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    alt: np.ndarray
    vel: np.ndarray  # (n, 3) east, north, up
    has_vel: np.ndarray
    sigma_h: np.ndarray
    sigma_v: np.ndarray
    sigma_vel: np.ndarray
    accel: np.ndarray
    source: np.ndarray
    """Source kind codes (index into KINDS)."""
    callsign: list[str]


def nearest_first(obs: list[Observation], lat_pts: np.ndarray, lon_pts: np.ndarray, radius_m: float
                  ) -> tuple[list[Observation], list[Observation]]:
    """(near, rest): every report of an aircraft with a report within ``radius_m`` of one of
    the points (the registered drones), then the others, each in the order given. An
    aircraft's reports stay together so that it is fused in time order."""
    if not obs or not len(lat_pts):
        return [], obs
    hit = near_any([o.lat for o in obs], [o.lon for o in obs], lat_pts, lon_pts, radius_m)
    ids = {o.id for o, h in zip(obs, hit.tolist(), strict=True) if h}
    if not ids:
        return [], obs
    return [o for o in obs if o.id in ids], [o for o in obs if o.id not in ids]


@dataclass
class TwinTable:
    cfg: TrackerConfig
    tile_deg: float = 1.0
    capacity: int = 1024
    index: dict[str, int] = field(default_factory=dict)
    drone_of_transponder: dict[str, str] = field(default_factory=dict)
    transponder_of_drone: dict[str, str] = field(default_factory=dict)
    offsets: dict[str, SyncOffset] = field(default_factory=dict)
    """The newest grid-versus-telemetry offset of each registered drone."""
    rejected: int = 0
    gated: int = 0
    """Reports refused by the gate (innovation past GATE_NIS)."""
    restarted: int = 0

    def __post_init__(self) -> None:
        self.noise = noise_table(self.cfg)
        c = self.capacity
        self.x = np.zeros((c, 3, 2))
        self.P = np.zeros((c, 3, 3))
        self.t = np.zeros(c)
        self.first_t = np.zeros(c)
        self.origin = np.zeros((c, 3))
        self.accel = np.zeros(c)
        self.updates = np.zeros(c, dtype=np.int64)
        self.gate_run = np.zeros(c, dtype=np.int64)
        self.gate_since = np.zeros(c)
        self.live = np.zeros(c, dtype=bool)
        self.ids: list[str | None] = [None] * c
        self.source = np.full(c, KIND_CODE["other"], dtype=np.int8)
        self.callsign: list[str] = [""] * c
        self.drone: list[str | None] = [None] * c
        self.recent = np.zeros((c, RECENT, RECENT_FIELDS))
        self.free: list[int] = list(range(c - 1, -1, -1))
        self.telemetry_seen: dict[str, deque] = {}

    # -- rows ----------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.index)

    def _grow(self) -> None:
        old = self.capacity
        new = old * 2
        for name in ("x", "P", "t", "first_t", "origin", "accel", "updates", "live", "source",
                     "recent", "gate_run", "gate_since"):
            arr = getattr(self, name)
            grown = np.zeros((new,) + arr.shape[1:], dtype=arr.dtype)
            grown[:old] = arr
            setattr(self, name, grown)
        for name in ("ids", "callsign", "drone"):
            getattr(self, name).extend([None if name in ("ids", "drone") else ""] * old)
        self.free.extend(range(new - 1, old - 1, -1))
        self.capacity = new

    def _allocate(self, ident: str) -> int:
        if not self.free:
            self._grow()
        row = self.free.pop()
        self.index[ident] = row
        self.ids[row] = ident
        self.live[row] = True
        self.updates[row] = 0
        self.gate_run[row] = 0
        self.recent[row] = 0.0
        self.drone[row] = self.drone_of_transponder.get(ident)
        return row

    def remove(self, ident: str) -> None:
        row = self.index.pop(ident)
        self.live[row] = False
        self.ids[row] = None
        self.free.append(row)

    # -- registry --------------------------------------------------------------------------
    def register_drone(self, drone: str, transponder: str) -> None:
        old = self.transponder_of_drone.pop(drone, None)
        if old:
            self.drone_of_transponder.pop(old, None)
            row = self.index.get(old)
            if row is not None and self.drone[row] == drone:
                self.drone[row] = None
        self.drone_of_transponder[transponder] = drone
        self.transponder_of_drone[drone] = transponder
        if transponder in self.index:
            self.drone[self.index[transponder]] = drone

    def forget_drone(self, drone: str) -> None:
        """A registration gone: its transponder's twin is no registered drone's any more."""
        transponder = self.transponder_of_drone.pop(drone, None)
        if transponder:
            self.drone_of_transponder.pop(transponder, None)
            row = self.index.get(transponder)
            if row is not None and self.drone[row] == drone:
                self.drone[row] = None

    # -- measurements ----------------------------------------------------------------------
    def measurements(self, obs: list[Observation]) -> Measurements:
        n = len(obs)
        noise = [self.noise.get(o.source, self.noise["other"]) for o in obs]
        sigma_h = np.array([o.accuracy_m * EPU_TO_SIGMA if o.accuracy_m > 0 else nz.sigma_h_m
                            for o, nz in zip(obs, noise, strict=True)])
        return Measurements(
            ids=[o.id for o in obs],
            t=np.array([o.t for o in obs], dtype=float),
            lat=np.array([o.lat for o in obs]), lon=np.array([o.lon for o in obs]),
            alt=np.array([o.alt_m for o in obs]),
            vel=velocity_enu(np.array([o.gs_ms for o in obs]), np.array([o.track_deg for o in obs]),
                             np.array([o.vs_ms for o in obs])).reshape(n, 3),
            has_vel=np.array([o.source != "mlat" and o.velocity_known for o in obs], dtype=bool),
            sigma_h=sigma_h, sigma_v=np.array([nz.sigma_v_m for nz in noise]),
            sigma_vel=np.array([nz.sigma_vel_ms for nz in noise]),
            accel=np.array([nz.accel_ms2 for nz in noise]),
            source=np.array([KIND_CODE.get(o.source, KIND_CODE["other"]) for o in obs], dtype=np.int8),
            callsign=[o.callsign for o in obs])

    def observe(self, obs: Observation) -> bool:
        """Fuse one grid observation; False when it was not fused."""
        return self.observe_batch([obs]) == 1

    def observe_batch(self, obs: list[Observation]) -> int:
        """Fuse a batch of grid observations; returns how many were fused."""
        fused = 0
        grid: list[Observation] = []
        for o in obs:
            drone = self.drone_of_transponder.get(o.id)
            if drone is not None and self._telemetry_fresh(drone, o.t):
                self._measure_offset(drone, o)
            else:
                grid.append(o)
        # One measurement per twin per vectorised pass; later reports of the same twin next.
        rounds: list[list[Observation]] = []
        seen: dict[str, int] = {}
        for o in sorted(grid, key=lambda o: o.t):
            k = seen.get(o.id, 0)
            seen[o.id] = k + 1
            if k == len(rounds):
                rounds.append([])
            rounds[k].append(o)
        for group in rounds:
            fused += self.fuse(self.measurements(group))
        return fused

    def observe_telemetry(self, tel: Telemetry) -> bool:
        """Fuse a drone's own telemetry into the twin of its EC transponder."""
        return self.observe_telemetry_batch([tel]) == 1

    def observe_telemetry_batch(self, tels: list[Telemetry]) -> int:
        """Fuse drones' own telemetry, each into the twin of its EC transponder, one vectorised
        pass per round (a drone's later samples in the next round); returns how many were fused."""
        rounds: list[list[Telemetry]] = []
        seen: dict[str, int] = {}
        history = self.telemetry_seen
        for tel in sorted(tels, key=attrgetter("t")):
            hist = history.get(tel.drone)
            if hist is None:
                hist = history[tel.drone] = deque(maxlen=64)
            hist.append((tel.t, tel.lat, tel.lon, tel.alt_m))
            k = seen.get(tel.drone, 0)
            seen[tel.drone] = k + 1
            if k == len(rounds):
                rounds.append([])
            rounds[k].append(tel)
        nz = self.noise["telemetry"]
        fused = 0
        transponder = self.transponder_of_drone
        for group in rounds:
            n = len(group)
            drones = [tel.drone for tel in group]
            # (not .get(d, f"drone:{d}"): that formats the default for every sample)
            ids = [transponder[d] if d in transponder else f"drone:{d}" for d in drones]  # noqa: SIM401
            cols = np.array([(tel.t, tel.lat, tel.lon, tel.alt_m, tel.ve, tel.vn, tel.vu) for tel in group],
                            dtype=float)
            m = Measurements(ids=ids, t=cols[:, 0], lat=cols[:, 1], lon=cols[:, 2], alt=cols[:, 3],
                             vel=cols[:, 4:7].copy(), has_vel=np.ones(n, bool),
                             sigma_h=np.full(n, nz.sigma_h_m), sigma_v=np.full(n, nz.sigma_v_m),
                             sigma_vel=np.full(n, nz.sigma_vel_ms), accel=np.full(n, nz.accel_ms2),
                             source=np.full(n, TELEMETRY, dtype=np.int8), callsign=[""] * n)
            fused += self.fuse(m)
            index, drone_of_row = self.index, self.drone
            for ident, drone in zip(ids, drones, strict=True):
                drone_of_row[index[ident]] = drone
        return fused

    def _telemetry_fresh(self, drone: str, t: float) -> bool:
        hist = self.telemetry_seen.get(drone)
        return bool(hist) and abs(t - hist[-1][0]) <= self.cfg.telemetry_fresh_s

    def _measure_offset(self, drone: str, o: Observation) -> None:
        hist = self.telemetry_seen[drone]
        if len(hist) < 2 or o.t < hist[0][0]:
            return
        # The drone's own position at the report's time: linear between the two samples
        # around it (the newest when the report is later), found from the newest back.
        j = len(hist) - 1
        if o.t >= hist[j][0]:
            lat, lon, alt = hist[j][1], hist[j][2], hist[j][3]
        else:
            while hist[j - 1][0] > o.t:
                j -= 1
            (t0, la0, lo0, al0), (t1, la1, lo1, al1) = hist[j - 1], hist[j]
            f = (o.t - t0) / (t1 - t0) if t1 > t0 else 1.0
            lat, lon, alt = la0 + f * (la1 - la0), lo0 + f * (lo1 - lo0), al0 + f * (al1 - al0)
        e, n = plane_offset_m(o.lat, o.lon, lat, lon)
        u = o.alt_m - alt
        prev = self.offsets.get(drone)
        a = OFFSET_SMOOTHING
        smooth = ((e, n, u) if prev is None else
                  (prev.smoothed_east_m + a * (e - prev.smoothed_east_m),
                   prev.smoothed_north_m + a * (n - prev.smoothed_north_m),
                   prev.smoothed_up_m + a * (u - prev.smoothed_up_m)))
        self.offsets[drone] = SyncOffset(
            t=o.t, drone=drone, transponder=o.id, east_m=float(e), north_m=float(n), up_m=float(u),
            horizontal_m=float(math.hypot(e, n)), smoothed_east_m=float(smooth[0]),
            smoothed_north_m=float(smooth[1]), smoothed_up_m=float(smooth[2]),
            grid_delay_s=o.rx_t - o.t if o.rx_t else 0.0,
            samples=(prev.samples + 1) if prev else 1)

    def fuse(self, m: Measurements) -> int:
        """One vectorised pass: new twins start, known ones predict and update."""
        n = len(m.ids)
        index = self.index
        rows = np.fromiter(map(index.get, m.ids, repeat(-1)), dtype=np.int64, count=n)
        new = rows < 0
        for i in np.flatnonzero(new):
            rows[i] = self._allocate(m.ids[i])
        old = ~new
        fresh = new | (m.t > self.t[rows])
        self.rejected += int(n - fresh.sum())
        if new.any():
            r = rows[new]
            self.origin[r] = np.stack([m.lat[new], m.lon[new], m.alt[new]], axis=1)
            self.first_t[r] = m.t[new]
        upd = old & fresh
        if upd.any():
            r = rows[upd]
            far = np.hypot(self.x[r, 0, 0], self.x[r, 1, 0]) > RECENTRE_M
            if far.any():
                self._recentre(r[far])
        z = np.empty((n, 3, 2))
        z[:, :, 0] = to_enu(m.lat, m.lon, m.alt, self.origin[rows, 0], self.origin[rows, 1],
                            self.origin[rows, 2])
        z[:, :, 1] = m.vel
        h2, v2 = m.sigma_h * m.sigma_h, m.sigma_v * m.sigma_v
        r_pos = np.stack([h2, h2, v2], axis=1)
        r_vel = np.repeat((m.sigma_vel * m.sigma_vel)[:, None], 3, axis=1)
        start = new.copy()
        if upd.any():
            idx = np.flatnonzero(upd)
            r = rows[idx]
            sel = slice(None) if len(idx) == n else idx  # every report updates a twin: views, not copies
            xn, Pn, nis = self._step(self.x[r], self.P[r], m.t[sel] - self.t[r], m.accel[sel], z[sel],
                                     r_pos[sel], r_vel[sel], m.has_vel[sel])
            bad = nis > GATE_NIS
            if bad.any():
                run = self.gate_run[r]
                again = bad & ((self.updates[r] < 2) | ((run + 1 >= GATE_RESET)
                                                        & (m.t[idx] - self.gate_since[r] >= GATE_RESET_S)))
                refuse = bad & ~again
                first = refuse & (run == 0)
                self.gate_since[r[first]] = m.t[sel][first]
                self.gate_run[r[refuse]] += 1
                self.gate_run[r[~refuse]] = 0
                self.gated += int(refuse.sum())
                self.restarted += int(again.sum())
                fresh[idx[refuse]] = False
                start[idx[again]] = True
                self.updates[r[again]] = 0  # tentative again
                keep = ~bad
                self.x[r[keep]], self.P[r[keep]] = xn[keep], Pn[keep]
            else:
                self.x[r], self.P[r] = xn, Pn
                self.gate_run[r] = 0
        if start.any():
            x0, p0 = batch.initial(z[start], r_pos[start], r_vel[start], m.has_vel[start])
            self.x[rows[start]], self.P[rows[start]] = x0, p0
        ok = rows[fresh]
        self.t[ok] = m.t[fresh]
        self.accel[ok] = m.accel[fresh]
        self.updates[ok] += 1
        # The finest source seen sticks: telemetry is not replaced by a grid report.
        cur = self.source[ok]
        src = m.source[fresh]
        self.source[ok] = np.where((src == TELEMETRY) | (cur != TELEMETRY) | new[fresh], src, cur)
        # Callsigns: set when a twin has none yet, refreshed every CALLSIGN_EVERY updates.
        due = np.flatnonzero(fresh & ((self.updates[rows] % CALLSIGN_EVERY == 1) | new))
        callsign = self.callsign
        for i in due.tolist():
            cs = m.callsign[i]
            if cs:
                callsign[rows[i]] = cs
        # Young twins keep their last raw measurements, for replay onto a handed-off state
        # that arrives after this shard started them cold at a region border.
        young = fresh & (self.updates[rows] <= RECENT)
        if young.any():
            y = rows[young]
            self.recent[y, (self.updates[y] - 1) % RECENT] = np.column_stack([
                m.t[young], m.lat[young], m.lon[young], m.alt[young], m.vel[young],
                m.has_vel[young], m.sigma_h[young], m.sigma_v[young], m.sigma_vel[young],
                m.accel[young], m.source[young]])
        return int(fresh.sum())

    def _step(self, x, P, dt, accel, z, r_pos, r_vel, has_vel):  # noqa: N803
        """Predict and update; a twin whose position innovation is implausible for its
        process noise is manoeuvring, and is predicted again with MANOEUVRE_GAIN times the
        acceleration noise (an adaptive-Q step: a constant-velocity model otherwise lags
        every turn). Returns the updated x, P and each row's position NIS (with the manoeuvre's
        noise where it was turning), for the gate: against the plain model, real turns in the
        recording's 10 s steps were refused. Over such gaps the merge's dead-reckoning check
        (services/ingest/merge.py) is what keeps a 2-4 km glitch out."""
        xp, Pp = batch.predict(x, P, dt, accel)
        innov = z[..., 0] - xp[..., 0]
        nis = np.sum(innov * innov / (Pp[..., 0] + r_pos), axis=1)
        turning = nis > MANOEUVRE_NIS

        if turning.any():
            xt, Pt = batch.predict(x[turning], P[turning], dt[turning], accel[turning] * MANOEUVRE_GAIN)
            xp[turning], Pp[turning] = xt, Pt
            it = z[turning, :, 0] - xt[..., 0]
            nis[turning] = np.sum(it * it / (Pt[..., 0] + r_pos[turning]), axis=1)
        xu, Pu = batch.update(xp, Pp, z, r_pos, r_vel, has_vel)
        return xu, Pu, nis

    def _recentre(self, rows: np.ndarray) -> None:
        lat, lon, alt = from_enu(self.x[rows, :, 0], self.origin[rows, 0], self.origin[rows, 1],
                                 self.origin[rows, 2])
        self.origin[rows] = np.stack([lat, lon, alt], axis=1)
        self.x[rows, :, 0] = 0.0

    # -- output ----------------------------------------------------------------------------
    def expire(self, now: float) -> list[str]:
        rows = np.flatnonzero(self.live & (now - self.t > self.cfg.timeout_s))
        gone = [self.ids[r] for r in rows]
        for ident in gone:
            self.remove(ident)
        return gone

    def _predicted(self, rows: np.ndarray, now: float):
        x, P = batch.predict(self.x[rows], self.P[rows], now - self.t[rows], self.accel[rows])
        lat, lon, alt = from_enu(x[:, :, 0], self.origin[rows, 0], self.origin[rows, 1],
                                 self.origin[rows, 2])
        return x, P, lat, lon, alt

    def _columns(self, rows: np.ndarray, now: float) -> dict[str, TwinColumns]:
        """The twins of these rows predicted to ``now``, as columns per region (a few numpy
        calls for all of them: the snapshot runs five times a second and holds up the fast
        lane while it runs)."""
        if not len(rows):
            return {}
        t_meas = self.t[rows]
        x = self.x[rows]
        vel = x[:, :, 1]
        pos, pp = batch.predict_position(x, self.P[rows], now - t_meas, self.accel[rows])
        lat, lon, alt = from_enu(pos, self.origin[rows, 0], self.origin[rows, 1], self.origin[rows, 2])
        names, which = region_groups(lat, lon, self.tile_deg)
        # A radix sort where the regions fit 16 bits (numpy's stable sort of small integers).
        order = np.argsort(which.astype(np.int16) if len(names) < 2**15 else which, kind="stable")
        cuts = np.flatnonzero(np.diff(which[order])) + 1
        sig_h = np.sqrt(np.maximum(pp[:, 0], pp[:, 1]))
        sig_v = np.sqrt(pp[:, 2])
        coast = now - t_meas > self.cfg.coast_s
        out = {}
        for part in np.split(order, cuts):
            mine = rows[part].tolist()
            region = names[int(which[part[0]])]
            out[region] = TwinColumns(
                now, region, gather(self.ids, mine), lat[part], lon[part], alt[part], vel[part], sig_h[part],
                sig_v[part], t_meas[part], self.source[rows[part]], gather(self.callsign, mine),
                gather(self.drone, mine), self.updates[rows[part]], coast[part])
        return out

    def _twins(self, rows: np.ndarray, now: float) -> list[Twin]:
        """The twins of these rows predicted to ``now``, one :class:`Twin` each."""
        return [tw for cols in self._columns(rows, now).values() for tw in cols.twins()]

    def columns(self, now: float) -> dict[str, TwinColumns]:
        """Every twin predicted to ``now``, as columns per current region (what is published)."""
        return self._columns(np.flatnonzero(self.live), now)

    def snapshot(self, now: float) -> dict[str, list[Twin]]:
        """Every twin predicted to ``now``, grouped by its current region, one :class:`Twin` each."""
        return {region: cols.twins() for region, cols in self.columns(now).items()}

    def provisional(self, now: float, wait_s: float) -> set[str]:
        """Twins born here less than ``wait_s`` ago near a tile edge: maybe the far side of a
        handoff still on its way, so not published yet (they must not appear cold)."""
        rows = np.flatnonzero(self.live & (now - self.first_t < wait_s))
        if not len(rows):
            return set()
        _x, _P, lat, lon, _alt = self._predicted(rows, now)
        tile = self.tile_deg
        speed = np.hypot(self.x[rows, 0, 1], self.x[rows, 1, 1])
        margin = np.maximum(1_000.0, speed * 2 * wait_s)
        to_lat = np.minimum(lat - np.floor(lat / tile) * tile, np.ceil(lat / tile) * tile - lat)
        to_lon = np.minimum(lon - np.floor(lon / tile) * tile, np.ceil(lon / tile) * tile - lon)
        edge_m = np.minimum(np.radians(to_lat) * EARTH_RADIUS_M,
                            np.radians(to_lon) * EARTH_RADIUS_M * np.cos(np.radians(lat)))
        return {self.ids[r] for r in rows[edge_m < margin]}

    def near_drones(self, idents: set[str], radius_m: float, now: float) -> dict[str, TwinColumns]:
        """The twins among ``idents`` (predicted to ``now``) within ``radius_m`` of a registered
        drone's twin, the drones' own excluded, per region: what the fast lane publishes at once."""
        rows = np.array([r for r in (self.index.get(i, -1) for i in idents) if r >= 0 and self.drone[r] is None],
                        dtype=np.int64)
        dlat, dlon = self.drone_positions(now)
        if not len(rows) or not len(dlat):
            return {}
        _x, _P, lat, lon, _alt = self._predicted(rows, now)
        return self._columns(rows[near_any(lat, lon, dlat, dlon, radius_m)], now)

    def drone_positions(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        """Where the registered drones' twins are predicted at ``now`` (lat, lon arrays)."""
        # A registered drone's twin is its transponder's or, from its telemetry, "drone:ID".
        mine = {self.index.get(ident, -1) for drone, transponder in self.transponder_of_drone.items()
                for ident in (transponder, f"drone:{drone}")}
        drones = np.array([r for r in mine if r >= 0 and self.drone[r] is not None], dtype=np.int64)
        if not len(drones):
            return np.empty(0), np.empty(0)
        _x, _P, dlat, dlon, _alt = self._predicted(drones, now)
        return dlat, dlon

    def twin(self, ident: str, now: float) -> Twin:
        """One twin predicted to ``now``; KeyError for an unknown one."""
        return self._twins(np.array([self.index[ident]]), now)[0]

    # -- handoff ---------------------------------------------------------------------------
    def export(self, ident: str, region: str, sender: str = "") -> TwinHandoff:
        row = self.index[ident]
        return TwinHandoff(t=float(self.t[row]), id=ident, region=region,
                           origin=self.origin[row].tolist(), x=self.x[row].reshape(6).tolist(),
                           P=self.P[row].reshape(9).tolist(), source=KINDS[self.source[row]],
                           callsign=self.callsign[row], drone=self.drone[row],
                           updates=int(self.updates[row]), sender=sender)

    def adopt(self, h: TwinHandoff) -> bool:
        """Take a twin's state from the shard it leaves.

        A twin this shard already started cold from the first reports in its
        region gets the handed-off state, with those reports replayed onto it;
        a twin that already holds a better (older-started) state keeps it.
        """
        row = self.index.get(h.id)
        replay = np.zeros((0, RECENT_FIELDS))
        if row is not None:
            if self.first_t[row] <= h.t <= self.t[row]:
                return False  # ours was tracking it before, and is as new: keep it
            held = self.recent[row][: min(int(self.updates[row]), RECENT)]
            replay = held[np.argsort(held[:, 0])]
            replay = replay[replay[:, 0] > h.t]
        else:
            row = self._allocate(h.id)
        self.x[row] = np.array(h.x).reshape(3, 2)
        self.P[row] = np.array(h.P).reshape(3, 3)
        self.origin[row] = h.origin
        self.t[row] = h.t
        self.first_t[row] = h.t
        self.updates[row] = h.updates
        self.source[row] = KIND_CODE.get(h.source, KIND_CODE["other"])
        self.callsign[row] = h.callsign or self.callsign[row]
        self.drone[row] = h.drone or self.drone[row]
        self.accel[row] = self.noise.get(h.source, self.noise["other"]).accel_ms2
        for r in replay:
            self.fuse(Measurements([h.id], r[0:1], r[1:2], r[2:3], r[3:4], r[None, 4:7],
                                   r[7:8].astype(bool), r[8:9], r[9:10], r[10:11], r[11:12],
                                   r[12:13].astype(np.int8), [""]))
        return True
