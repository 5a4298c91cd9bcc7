"""Live mode: a scenario through the whole distributed stack, in real time.

Router, ingest, tracker, deconflict and api run as their own processes on
loopback ports of their own; every protected drone is a ``dacm sim vehicle``
(MAVLink 2) with its ``dacm link`` agent, registered with an Activated flight
over REST; intruders come from ``dacm sim feed`` through a simulated station
(the scenario's first station: latency and noise). The vehicles log their true
positions; the intruders' are known from the script. Without resolution the
link agents are not started, so commands never reach the vehicles.

Recorded traffic is replayed by ``dacm sim feed --replay`` with the same
offset and area as fast time; scripted intruders fly the same
:class:`RouteIntruder` model; every station of the scenario (range, drop
rate, latency, noise) stands between the simulated aircraft and ingest. Live
stations report at one rate; a scenario whose stations differ in rate is
refused, saying so.
"""

from __future__ import annotations

import json
import os
import queue
import secrets
import socket
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from api.store import Store
from services.common.config import ZenohConfig
from services.common.geodesy import to_enu
from services.common.keys import Keys
from services.common.routes import route_arg
from services.common.session import open_session, to_queue
from services.sim.fasttime import Recorded, Run, aircraft
from services.sim.intruders import RouteIntruder
from services.sim.scenarios import Resolved, load
from services.sim.station import StationModel
from services.supervisor import Supervisor, dacm, rest, wait_http

LEAD_S = 10.0
"""Seconds between starting the vehicles and their take-off (links connect meanwhile)."""


class LiveUnsupported(ValueError):
    pass


def _port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def check(sc: Resolved) -> None:
    """Refuse what live mode cannot fly as fast time does, saying so."""
    rates = {s.rate_hz for s in sc.stations}
    if len(rates) > 1:
        raise LiveUnsupported(f"{sc.name}: live stations report at one rate (the vehicles' 1 Hz, the feed's "
                              f"rate); these have {sorted(rates)} Hz, which only fast time models")


def run_live(sc: Resolved, resolution: bool, workdir: Path, out=None) -> Run:
    """Fly the scenario once through real processes; the true tracks as a :class:`Run`."""
    check(sc)
    workdir.mkdir(parents=True, exist_ok=True)
    router, udp, api_port = _port(), _port(socket.SOCK_DGRAM), _port()
    endpoint = f"tcp/127.0.0.1:{router}"
    env = {**os.environ, "PYTHONUNBUFFERED": "1",
           "DACM_ZENOH__CONNECT": json.dumps([endpoint]), "DACM_ROUTER__LISTEN": json.dumps([endpoint]),
           "DACM_INGEST__UDP_PORT": str(udp), "DACM_API__PORT": str(api_port),
           "DACM_API__DB_PATH": str(workdir / f"live-{int(resolution)}.sqlite3"), "DACM_API__DB_URL": "",
           "DACM_SECURITY__COMMAND_SECRET": secrets.token_hex(16)}
    for field, value in sc.deconflict.model_dump().items():
        env[f"DACM_DECONFLICT__{field.upper()}"] = json.dumps(value)
    log = open(workdir / f"live-{'res' if resolution else 'nores'}.log", "w")  # noqa: SIM115
    sup = Supervisor(out=out or log)
    stations = [arg for s in sc.stations for arg in
                ("--station", StationModel(s.id, s.at[0], s.at[1], s.range_m, s.drop_rate, s.latency_s,
                                           s.noise_m).spec())]
    events: queue.Queue = queue.Queue()
    session = subs = None
    try:
        for name in ("router", "ingest", "tracker", "deconflict", "api"):
            sup.add(name, dacm(name), env)
        api = f"http://127.0.0.1:{api_port}"
        wait_http(f"{api}/v1/health", 60.0)
        keys = Keys()
        session = open_session(ZenohConfig(connect=[endpoint]))
        subs = [session.declare_subscriber(keys.alert(), to_queue(events)),
                session.declare_subscriber(keys.cmd(), to_queue(events))]
        # The simulation files its drones at distinct priorities: its operator is granted them.
        _op, key = Store(env["DACM_API__DB_PATH"]).create_operator("live-sim", max_priority=100)
        t0 = time.time() + LEAD_S
        truth_files = {}
        for n, d in enumerate(sc.drones):
            rest("POST", f"{api}/v1/drones", key, {
                "id": d.id, "transponder": d.transponder, "model": d.model, "max_speed_ms": d.max_speed_ms,
                "climb_ms": d.climb_ms, "descent_ms": d.descent_ms, "diversion_deg": d.diversion_deg,
                "turn_rate_dps": d.turn_rate_dps, "control": d.control, "mission": d.mission})
            rest("POST", f"{api}/v1/flights", key, {
                "drone_id": d.id, "speed_ms": d.cruise_ms, "state": "Activated", "priority": n,
                "route": [{"lat": a, "lon": b, "alt_m": c} for a, b, c in d.route]})
            mav = _port(socket.SOCK_DGRAM)
            truth_files[d.id] = workdir / f"truth-{d.id}-{int(resolution)}.csv"
            truth_files[d.id].unlink(missing_ok=True)
            lat, lon, alt = d.route[0]
            argv = ["sim", "vehicle", "--mavlink", f"udpin:127.0.0.1:{mav}", "--lat", str(lat), "--lon", str(lon),
                    "--alt", str(alt), "--route", route_arg(d.route), "--speed", str(d.cruise_ms),
                    "--max-speed", str(d.max_speed_ms), "--feed", f"127.0.0.1:{udp}",
                    "--transponder", d.transponder, "--start-at", str(t0 + d.start_s),
                    "--truth-log", str(truth_files[d.id]), "--airborne", *stations]
            if d.model == "fixed_wing":
                argv.append("--fixed-wing")
            sup.add(f"vehicle:{d.id}", dacm(*argv), env)
            if resolution:
                sup.add(f"link:{d.id}", dacm("link", "--drone", d.id, "--mavlink", f"udpout:127.0.0.1:{mav}"), env)
        scripted = [_intruder(i, t0) for i in sc.intruders]
        if scripted:
            argv = ["sim", "feed", "--ingest", f"127.0.0.1:{udp}", "--rate", str(sc.stations[0].rate_hz),
                    "--window", f"{t0},{t0 + sc.duration_s}", *stations]
            for it in scripted:
                argv += ["--route-intruder", it.spec()]
            sup.add("feed", dacm(*argv), env)
        for n, spec in enumerate(sc.traffic):
            recorded = Recorded(spec, sc.origin)
            area = ",".join(str(x) for x in recorded.area)
            sup.add(f"replay:{n}", dacm("sim", "feed", "--ingest", f"127.0.0.1:{udp}", "--replay", spec.file,
                                        "--replay-offset", str(spec.offset_s), "--replay-area", area,
                                        "--replay-at", str(t0)), env)
        stop = threading.Event()
        while time.time() < t0 + sc.duration_s and not stop.is_set():
            sup.watch_once()
            stop.wait(0.5)
    finally:
        for sub in subs or []:
            sub.undeclare()
        if session is not None:
            session.close()
        sup.stop_all()
        log.close()
    out_run = _as_run(sc, resolution, t0, truth_files, scripted)
    _add_events(out_run, events, t0)
    return out_run


def _add_events(run: Run, events: queue.Queue, t0: float) -> None:
    """Alerts and commands the live deconflict published, on the run's clock."""
    while True:
        try:
            key, payload, _kind = events.get_nowait()
        except queue.Empty:
            return
        body = json.loads(payload)
        if "/alert/" in key:
            run.alerts.append({"t": body["t"] - t0, "drone": body["drone"], "level": body["level"],
                               "previous": body["previous"], "other": body.get("other", ""),
                               "p_c": body.get("p_c", 0.0), "distance_m": body.get("distance_m", 0.0),
                               "reason": body.get("reason", "")})
        else:
            run.commands.append({"t": body["t"] - t0, "drone": body["drone"], "type": body["type"],
                                 "lat": body["lat"], "lon": body["lon"], "alt_m": body["alt_m"],
                                 "waypoint": body.get("waypoint", -1), "reason": body.get("reason", "")})


def _intruder(i, t0: float) -> RouteIntruder:
    """A scripted intruder as ``sim feed`` flies it: the same model as fast time, on the epoch clock."""
    return RouteIntruder(i.id, tuple(i.route), i.speed_ms, t0 + i.start_s, i.callsign)


def _as_run(sc: Resolved, resolution: bool, t0: float, truth_files: dict[str, Path],
            scripted: list[RouteIntruder]) -> Run:
    times = np.round(np.arange(0, sc.duration_s + 1e-9, 0.1), 6)
    recorded, rec_ids, ids, kinds = aircraft(sc)
    enu = np.full((len(ids), len(times), 3), np.nan)
    for k, d in enumerate(sc.drones):
        rows = np.loadtxt(truth_files[d.id], delimiter=",", ndmin=2) if truth_files[d.id].exists() else np.zeros((0, 4))
        if len(rows) < 2:
            continue
        rel = rows[:, 0] - t0
        for c, col in enumerate((1, 2, 3)):
            series = np.interp(times, rel, rows[:, col], left=np.nan, right=np.nan)
            enu[k, :, c] = series
        ok = ~np.isnan(enu[k, :, 0])
        enu[k, ok] = to_enu(enu[k, ok, 0], enu[k, ok, 1], enu[k, ok, 2], *sc.origin)
    for j, it in enumerate(scripted):
        row = len(sc.drones) + j
        for n, t in enumerate(times):
            st = it.state(t0 + float(t))
            if st is not None:
                enu[row, n] = to_enu(st[0], st[1], st[2], *sc.origin)
    for j, (k, ident) in enumerate(rec_ids):
        row = len(sc.drones) + len(sc.intruders) + j
        for n, t in enumerate(times):
            st = recorded[k].state(ident, float(t))
            if st is not None:
                enu[row, n] = to_enu(st[0], st[1], st[2], *sc.origin)
    routes = {d.id: to_enu(np.array([p[0] for p in d.route]), np.array([p[1] for p in d.route]),
                           np.array([p[2] for p in d.route]), *sc.origin) for d in sc.drones}
    return Run(sc.name, resolution, sc.seed, sc.origin, times, ids, kinds, enu, routes,
               twin_ids={d.transponder: d.id for d in sc.drones})


def main_live(path: str, out: str | None, seed: int | None) -> int:
    """``dacm sim run SCENARIO --live``: both runs at once (each its own stack), then the report."""
    from services.sim import report
    from services.sim.metrics import compare

    sc = load(path)
    if seed is not None:
        sc.seed = seed
    check(sc)
    work = Path(out) if out else Path(tempfile.mkdtemp(prefix="dacm-live-"))
    results: dict[bool, Run] = {}
    errors: list[BaseException] = []

    def fly(res: bool) -> None:
        try:
            results[res] = run_live(sc, res, work)
        except BaseException as exc:  # reported below, after both runs
            errors.append(exc)

    threads = [threading.Thread(target=fly, args=(res,)) for res in (True, False)]
    print(f"live: {sc.name}, {sc.duration_s:.0f} s in real time (+{LEAD_S:.0f} s to take off); logs in {work}")
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    c = compare(results[True], results[False], sc.metrics, results[True].twin_ids)
    print(report.table([c]))
    report.write_json(work / f"{sc.name}-live.json", [c])
    report.plot(results[True], results[False], c, work, sc.metrics.los_h_m)
    print(f"wrote {work}/{sc.name}-live.json and plots")
    return 0
