"""Fast-time simulation: a scenario through the functional cores, in-process.

The same cores as the live services: the tracker's :class:`TwinTable`, the
deconfliction :func:`cycle` and the simulated autopilot's
:class:`FlightLogic`, with simulated stations (range, drop rate, latency,
position noise) and drone telemetry in between, on a simulated clock. No
sockets, no wall clock, no global random state: the same scenario and seed
give the same result to the metre.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field

import numpy as np

from services.common.autopilots import ARDUCOPTER, ARDUPLANE
from services.common.config import TrackerConfig
from services.common.geodesy import (
    FT,
    KT,
    from_enu,
    haversine_m,
    speed_track,
    to_enu,
)
from services.common.mavlink import mavlink
from services.common.schemas import Command, DroneInfo, FlightInfo, Observation, Telemetry, Waypoint
from services.deconflict.cycle import cycle, fresh_twins
from services.deconflict.policy import DroneState, Response
from services.drone_link.translate import plan_for
from services.sim.autopilot import FlightLogic
from services.sim.feed import read_recording, select_recording
from services.sim.fleet import Autopilots
from services.sim.intruders import RouteIntruder
from services.sim.kinematics import VehicleModel, VehicleState
from services.sim.scenarios import Drone, Resolved
from services.tracker.twins import TwinTable

EPU_PER_SIGMA = 2.4477  # 95% horizontal bound of a 2D Gaussian, in sigmas


@dataclass
class Run:
    """What happened: true tracks, alerts and commands (ENU metres around the origin)."""

    scenario: str
    resolution: bool
    seed: int
    origin: tuple[float, float, float]
    times: np.ndarray
    ids: list[str]
    kinds: list[str]
    """'drone' (protected), 'manned', 'noncoop' (non-cooperative drone), 'hovering'."""
    enu: np.ndarray
    """[aircraft, time, 3], NaN where an aircraft is not in the air."""
    routes: dict[str, np.ndarray]
    """Protected drones' routes, ENU [points, 3]."""
    alerts: list[dict] = field(default_factory=list)
    commands: list[dict] = field(default_factory=list)
    moments: list[dict] = field(default_factory=list)
    """Zones at the key moments (each first IcRz of a pair): for the map plots."""
    twin_ids: dict[str, str] = field(default_factory=dict)
    """A twin's id (a drone's transponder) -> the aircraft id."""
    sigma: np.ndarray | None = None
    """With ``run(record_sigma=True)``: [aircraft, time, 2], the horizontal and vertical position
    sigma (m) of each aircraft's twin as deconflict's last cycle saw it (NaN before its first),
    what a ``.daa`` gives DAIDALUS's sensor uncertainty mitigation (:func:`report.to_daa`)."""


# -- truth ---------------------------------------------------------------------------------
def vehicle_model(d: Drone) -> tuple[VehicleModel, object]:
    if d.model == "fixed_wing":
        return (VehicleModel(max_speed_ms=d.max_speed_ms, accel_ms2=3.0, climb_ms=d.climb_ms,
                             descent_ms=d.descent_ms, turn_rate_dps=d.turn_rate_dps,
                             min_speed_ms=min(d.cruise_ms * 0.7, d.max_speed_ms), loiter_radius_m=80.0),
                ARDUPLANE)
    return (VehicleModel(max_speed_ms=d.max_speed_ms, accel_ms2=4.0, climb_ms=d.climb_ms,
                         descent_ms=d.descent_ms, turn_rate_dps=max(d.turn_rate_dps, 90.0)), ARDUCOPTER)


def _logic(d: Drone) -> FlightLogic:
    """The drone at its first route point, armed; it takes off at cruise at ``start_s``
    (as ``dacm sim vehicle --airborne`` does in live mode)."""
    model, family = vehicle_model(d)
    lat, lon, alt = d.route[0]
    logic = FlightLogic(VehicleState(lat, lon, alt), model, list(d.route), family=family,
                        cruise_ms=d.cruise_ms, armed=True, mission_takeoff=True)
    logic.in_air()
    logic.set_mode(family.reposition_mode)  # holding its point (LOITER would sink with no pilot)
    return logic


class Recorded:
    """Recorded traffic, shifted in time and kept inside an area, interpolated per track."""

    def __init__(self, spec, origin: tuple[float, float, float]) -> None:
        self.tracks = {}
        area = spec.area or (math.floor(origin[0]), math.floor(origin[1]),
                             math.floor(origin[0]) + 1, math.floor(origin[1]) + 1)
        points, t0 = select_recording(read_recording(None if spec.file == "bundled" else spec.file),
                                      spec.offset_s, area)
        tracks: dict[str, list] = {}
        for p in points:
            tracks.setdefault(p.icao24, []).append(p)
        for ident, ps in tracks.items():
            if len(ps) < 2:
                continue
            ps.sort(key=lambda p: p.t)
            arr = np.array([[p.t - t0, p.lat, p.lon, p.alt_ft * FT, p.gs_kt * KT, p.track_deg] for p in ps])
            self.tracks[ident] = (arr, ps[0].callsign)
        self.area, self.t0 = area, t0

    def state(self, ident: str, t: float) -> tuple[float, float, float, float, float] | None:
        arr, _cs = self.tracks[ident]
        if t < arr[0, 0] or t > arr[-1, 0]:
            return None
        k = int(np.searchsorted(arr[:, 0], t, side="right")) - 1
        if k + 1 < len(arr) and arr[k + 1, 0] - arr[k, 0] > 60:
            return None  # a gap in the recording
        interp = [float(np.interp(t, arr[:, 0], arr[:, c])) for c in (1, 2, 3)]
        return interp[0], interp[1], interp[2], float(arr[k, 4]), float(arr[k, 5])


def aircraft(sc: Resolved) -> tuple[list[Recorded], list[tuple[int, str]], list[str], list[str]]:
    """Every aircraft of a scenario in one order (drones, intruders, recorded tracks), with
    its kind; the recordings and (recording, track) of the recorded ones."""
    recorded = [Recorded(spec, sc.origin) for spec in sc.traffic]
    rec_ids = [(k, ident) for k, r in enumerate(recorded) for ident in r.tracks]
    ids = [d.id for d in sc.drones] + [i.id for i in sc.intruders] + [ident for _k, ident in rec_ids]
    kinds = (["drone"] * len(sc.drones)
             + [{"manned": "manned", "drone": "noncoop", "hovering": "hovering"}[i.kind] for i in sc.intruders]
             + ["manned"] * len(rec_ids))
    return recorded, rec_ids, ids, kinds


# -- the run -------------------------------------------------------------------------------
def run(sc: Resolved, resolution: bool = True, seed: int | None = None, record_every: int = 1,
        per_vehicle: bool = False, record_sigma: bool = False) -> Run:
    """Fly a scenario in fast time; ``resolution=False`` alerts but never commands.
    ``per_vehicle``: each autopilot ticks on its own (:meth:`FlightLogic.tick`), as before the
    fleet step: the same flight, the baseline of ``bench/fasttime.py``. ``record_sigma``: keep
    each twin's position sigma too (:attr:`Run.sigma`; off by default: a loop over the twins
    every cycle)."""
    seed = sc.seed if seed is None else seed
    rng = np.random.default_rng(seed)
    dt = sc.dt_s
    steps = int(round(sc.duration_s / dt)) + 1
    cfg = sc.deconflict
    table = TwinTable(TrackerConfig())
    logics = {d.id: _logic(d) for d in sc.drones}
    infos = {d.id: DroneInfo(id=d.id, operator="sim", transponder=d.transponder,
                             model=d.model, max_speed_ms=d.max_speed_ms, climb_ms=d.climb_ms,
                             descent_ms=d.descent_ms, diversion_deg=d.diversion_deg,
                             turn_rate_dps=d.turn_rate_dps, control=d.control, mission=d.mission)
             for d in sc.drones}
    flights = {d.id: FlightInfo(id=f"f-{d.id}", drone=d.id, operator="sim", state="Activated",
                                route=[Waypoint(lat=p[0], lon=p[1], alt_m=p[2]) for p in d.route],
                                speed_ms=d.cruise_ms) for d in sc.drones}
    for d in sc.drones:
        table.register_drone(d.id, d.transponder)
    paths = {i.id: RouteIntruder(i.id, tuple(i.route), i.speed_ms, i.start_s, i.callsign) for i in sc.intruders}
    recorded, rec_ids, ids, kinds = aircraft(sc)
    n_rec = (steps + record_every - 1) // record_every
    enu = np.full((len(ids), n_rec, 3), np.nan)
    times = np.arange(n_rec) * dt * record_every
    transponder_of = {d.id: d.transponder for d in sc.drones}
    sender_ids = [transponder_of.get(i, i) for i in ids]
    noncoop = np.array([k in ("noncoop", "hovering") for k in kinds])
    # Each station samples each aircraft at its rate with its own phase.
    next_sample = rng.uniform(0, 1, (len(sc.stations), len(ids))) / np.array(
        [[stn.rate_hz] for stn in sc.stations])
    next_tel = rng.uniform(0, 1, len(sc.drones))
    events: list = []
    seq = 0
    pending: list = []  # (due, seq, drone, Response)
    states: dict[str, DroneState] = {}
    out = Run(sc.name, resolution, seed, sc.origin, times, ids, kinds, enu,
              {d.id: _enu(np.array(d.route), sc.origin) for d in sc.drones},
              twin_ids={d.transponder: d.id for d in sc.drones})
    if record_sigma:
        out.sigma = np.full((len(ids), n_rec, 2), np.nan)
        seen_sigma = np.full((len(ids), 2), np.nan)
        aircraft_of_twin = {tid: j for j, tid in enumerate(sender_ids)}
    cycle_every = max(1, int(round(1.0 / (cfg.cycle_hz * dt))))
    sens = sc.sensors
    imminent_seen: set[tuple[str, str]] = set()
    autopilots = Autopilots([logics[d.id] for d in sc.drones])
    starts = np.array([d.start_s for d in sc.drones], dtype=float)
    n_d = len(sc.drones)
    drone_row = {d.id: i for i, d in enumerate(sc.drones)}
    drone_ids = [d.id for d in sc.drones]

    for k in range(steps):
        t = k * dt
        # 1. Truth: where everything is now.
        for i in np.flatnonzero(np.abs(t - starts) < dt / 2).tolist():
            with autopilots.editing(i) as lg:
                lg.set_mode(lg.family.mission_mode)
                lg.take_off_at_cruise()
        f = autopilots.fleet
        truth: list[tuple[float, float, float, float, float, float] | None] = []
        for i in sc.intruders:
            truth.append(paths[i.id].state(t))
        for rk, ident in rec_ids:
            st = recorded[rk].state(ident, t)
            if st is None:
                truth.append(None)
                continue
            lat, lon, alt, gs, track = st
            truth.append((lat, lon, alt, gs * math.sin(math.radians(track)), gs * math.cos(math.radians(track)), 0.0))
        alive = np.concatenate([t >= starts - dt / 2, [tr is not None for tr in truth]]).astype(bool)
        cols = np.concatenate([np.column_stack([f.lat, f.lon, f.alt, f.ve, f.vn, f.vu]),
                               np.array([tr if tr is not None else (np.nan,) * 6 for tr in truth],
                                        dtype=float).reshape(-1, 6)])
        if k % record_every == 0 and alive.any():
            enu[alive, k // record_every] = _enu(cols[alive, :3], sc.origin)
        if record_sigma and k % record_every == 0:
            out.sigma[:, k // record_every] = seen_sigma  # the last cycle's (this step's comes below)
        # 2. Sensors: station samples and telemetry, delivered after their latency (each
        # station's sample of a step, and a step's telemetry, one event: they arrive together).
        for si, stn in enumerate(sc.stations):
            sampled = sample_station(stn, si, cols, alive, next_sample, t, rng, kinds, sender_ids,
                                     noncoop, sens.noncooperative_noise_m)
            if sampled:
                heapq.heappush(events, (t + stn.latency_s, seq, "obs", sampled))
                seq += 1
        if sens.telemetry_hz > 0:
            due = np.flatnonzero(t + 1e-9 >= next_tel)
            next_tel[due] += 1.0 / sens.telemetry_hz
            due = due[alive[due]] if n_d else due
            if len(due):
                c = cols[due]
                d_en = rng.normal(0.0, sens.telemetry_noise_m, (len(due), 2))
                lat, lon, _ = from_enu(np.column_stack([d_en, np.zeros(len(due))]), c[:, 0], c[:, 1], 0.0)
                sent = [Telemetry(t=t, drone=drone_ids[i], lat=la, lon=lo, alt_m=al, ve=ve, vn=vn, vu=vu)
                        for i, la, lo, al, ve, vn, vu in zip(due.tolist(), lat.tolist(), lon.tolist(),
                                                            *c[:, 2:6].T.tolist(), strict=True)]
                heapq.heappush(events, (t + sens.telemetry_latency_s, seq, "tel", sent))
                seq += 1
        due_tel: list[Telemetry] = []
        due_obs: list[Observation] = []
        while events and events[0][0] <= t + 1e-9:
            _at, _s, what, msgs = heapq.heappop(events)
            (due_obs if what == "obs" else due_tel).extend(msgs)
        if due_tel:  # the drones' own first: a grid report of one is then judged against it
            table.observe_telemetry_batch(due_tel)
        if due_obs:
            table.observe_batch(due_obs)
        # 3. Deconflict on its cycle.
        if k % cycle_every == 0:
            if k % int(round(1.0 / dt)) == 0:
                table.expire(t)
            twins = fresh_twins([tw for ts in table.snapshot(t).values() for tw in ts], cfg, t)
            if record_sigma:
                for tw in twins:
                    if (j := aircraft_of_twin.get(tw.id)) is not None:
                        seen_sigma[j] = (tw.sigma_h_m, tw.sigma_v_m)
            for o in cycle(states, twins, infos, flights.get, cfg, t):
                for tr in o.transitions:
                    out.alerts.append({"t": t, "drone": o.drone, "level": tr.level, "previous": tr.previous,
                                       "other": tr.other, "p_c": tr.p_c, "distance_m": tr.distance_m,
                                       "reason": tr.reason})
                    if tr.level == "imminent" and (o.drone, tr.other) not in imminent_seen:
                        imminent_seen.add((o.drone, tr.other))
                        pair = next((p for p in o.state.pairs if p.other == tr.other), None)
                        out.moments.append({"t": t, "drone": o.drone, "other": tr.other,
                                            "me_ictd": pair.me_ictd if pair else 0.0,
                                            "other_ictd": pair.other_ictd if pair else 0.0,
                                            "me_pctd": pair.me_pctd if pair else 0.0,
                                            "other_pctd": pair.other_pctd if pair else 0.0})
                for resp in o.responses:
                    out.commands.append({"t": t, "drone": o.drone, "type": resp.type, "lat": resp.lat,
                                         "lon": resp.lon, "alt_m": resp.alt_m, "waypoint": resp.waypoint,
                                         "reason": resp.reason})
                    if resolution:
                        heapq.heappush(pending, (t + sens.command_latency_s, seq, o.drone, resp))
                        seq += 1
        while pending and pending[0][0] <= t + 1e-9:
            _due, _s, drone, resp = heapq.heappop(pending)
            with autopilots.editing(drone_row[drone]) as lg:
                apply(lg, resp)
        # 4. Fly on: the autopilots as arrays (their logic where it cannot be).
        if per_vehicle:
            autopilots.tick_one_by_one(dt, t)
        else:
            autopilots.tick(dt, t)
    return out


SOURCE_OF_KIND = {"drone": "ec", "manned": "adsb"}


def sample_station(stn, si: int, cols: np.ndarray, alive: np.ndarray, next_sample: np.ndarray, t: float,
                   rng: np.random.Generator, kinds: list[str], sender_ids: list[str], noncoop: np.ndarray,
                   noncoop_noise_m: float) -> list[Observation]:
    """One station's reports this step, as arrays: every aircraft due at its rate (its own
    phase), in range, not dropped, with the station's noise (a non-cooperative one's
    detection noise); ``cols``: every aircraft's lat, lon, alt, ve, vn, vu."""
    due = alive & (t + 1e-9 >= next_sample[si])
    rows = np.flatnonzero(due)
    if not len(rows):
        return []
    next_sample[si, rows] += 1.0 / stn.rate_hz
    c = cols[rows]
    heard = haversine_m(stn.at[0], stn.at[1], c[:, 0], c[:, 1]) <= stn.range_m
    heard &= rng.random(len(rows)) >= stn.drop_rate
    rows, c = rows[heard], c[heard]
    if not len(rows):
        return []
    noise = np.where(noncoop[rows], noncoop_noise_m, stn.noise_m)
    d_en = rng.normal(0.0, 1.0, (len(rows), 2)) * noise[:, None]
    lat, lon, _ = from_enu(np.column_stack([d_en, np.zeros(len(rows))]), c[:, 0], c[:, 1], 0.0)
    alt = c[:, 2] + rng.normal(0.0, 1.0, len(rows)) * noise / 3
    gs, track = speed_track(c[:, 3], c[:, 4])
    out = []
    for k, a in enumerate(rows.tolist()):
        nz = float(noise[k])
        out.append(Observation(t=t, id=sender_ids[a], source=SOURCE_OF_KIND.get(kinds[a], "other"),
                               lat=float(lat[k]), lon=float(lon[k]), alt_m=float(alt[k]), gs_ms=float(gs[k]),
                               track_deg=float(track[k]), vs_ms=float(c[k, 5]), stations=[stn.id],
                               rx_t=t + stn.latency_s, accuracy_m=nz * EPU_PER_SIGMA if nz else 0.0))
    return out


def apply(logic: FlightLogic, resp: Response) -> None:
    """The link agent's own MAVLink plan for the response (:func:`plan_for`), carried out on the
    autopilot's flight logic: fast time flies what a real autopilot would be told."""
    s = logic.state
    here = Telemetry(t=1.0, drone="", lat=s.lat, lon=s.lon, alt_m=s.alt_m, ve=s.ve, vn=s.vn, vu=s.vu,
                     relative_alt_m=s.alt_m - logic.ground_alt, armed=logic.armed)
    cmd = Command(id="", drone="", seq=0, t=0.0, expires=0.0, type=resp.type, lat=resp.lat, lon=resp.lon,
                  alt_m=resp.alt_m, speed_ms=resp.speed_ms, waypoint=resp.waypoint)
    try:
        plan = plan_for(cmd, logic.family, here, airborne=not logic.landed, target=logic.position_target())
    except ValueError:
        return
    for step in plan.steps:
        if step.wait_alt_m is None and logic.command(step.command, step.params, 0.0, as_int=step.as_int,
                                                     frame=step.frame) != mavlink.MAV_RESULT_ACCEPTED:
            return


def _enu(latlonalt: np.ndarray, origin: tuple[float, float, float]) -> np.ndarray:
    return to_enu(latlonalt[:, 0], latlonalt[:, 1], latlonalt[:, 2], *origin)
