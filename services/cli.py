"""The ``dacm`` command: one subcommand per service, ``up`` for all of them."""

from __future__ import annotations

import argparse
import json
import re
import sys
import threading
import time
from typing import Any

from services.common.config import ConfigError, Settings, load_settings


def _common(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("common")
    g.add_argument("--config", help="TOML configuration file (also DACM_CONFIG)")
    g.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="zenoh router endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    g.add_argument("--prefix", help="zenoh key prefix (default dacm)")
    g.add_argument("--metrics-port", type=int, help="serve Prometheus /metrics on this port")
    g.add_argument("--log-level", help="DEBUG, INFO, WARNING, ERROR")
    g.add_argument("--log-json", action="store_true", default=None, help="JSON log lines")


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    _common(common)
    p = argparse.ArgumentParser(prog="dacm", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("router", parents=[common], help="embedded zenoh router")
    r.add_argument("--listen", action="append", metavar="ENDPOINT")
    r.add_argument("--peer", action="append", metavar="ENDPOINT", help="another router to link to")

    i = sub.add_parser("ingest", parents=[common], help="station feeds in, observations out")
    i.add_argument("--udp-host")
    i.add_argument("--udp-port", type=int)

    t = sub.add_parser("tracker", parents=[common], help="Kalman twins per region")
    t.add_argument("--regions", help="comma-separated region tiles, or * for all")
    t.add_argument("--shard", help="k/n: own the regions whose name hashes to k modulo n")
    t.add_argument("--group", help="active/standby group name (default: from regions or shard)")

    dc = sub.add_parser("deconflict", parents=[common], help="DACM for every registered drone")
    dc.add_argument("--regions", help="comma-separated region tiles whose drones it commands, or * for all")
    dc.add_argument("--shard", help="k/n: command the drones of the regions whose name hashes to k modulo n")
    dc.add_argument("--group", help="active/standby group (default: main for all regions, else from regions or shard)")

    lk = sub.add_parser("link", parents=[common], help="MAVLink agent of one drone")
    lk.add_argument("--drone", required=True)
    lk.add_argument("--mavlink", required=True, help="udpout:HOST:PORT, udpin:..., tcp:..., /dev/tty...")
    lk.add_argument("--key", help="the drone's command key (hex), instead of the master secret")
    lk.add_argument("--signing-key", help="MAVLink 2 signing key towards the autopilot (64 hex digits)")
    lk.add_argument("--system-id", type=int, help="our MAVLink system id (default 255)")
    lk.add_argument("--component-id", type=int, help="our MAVLink component id (default 190)")
    lk.add_argument("--upload-route", help="lat,lon,alt;... uploaded as the mission when the link comes up")

    a = sub.add_parser("api", parents=[common], help="REST api with sqlite")
    a.add_argument("--host")
    a.add_argument("--port", type=int)
    a.add_argument("--db", help="sqlite file, or postgresql://... URL")

    sim = sub.add_parser("sim", help="simulated vehicles and stations").add_subparsers(
        dest="sim_command", required=True)
    v = sim.add_parser("vehicle", parents=[common], help="a MAVLink 2 simulated multirotor")
    v.add_argument("--mavlink", required=True, help="e.g. udpin:127.0.0.1:14561")
    v.add_argument("--system-id", type=int, default=1)
    v.add_argument("--lat", type=float, default=47.40)
    v.add_argument("--lon", type=float, default=8.50)
    v.add_argument("--alt", type=float, default=600.0, help="metres W84")
    v.add_argument("--route", default="", help="lat,lon,alt;lat,lon,alt;... (mission items 1..N)")
    v.add_argument("--speed", type=float, default=10.0, help="cruise speed m/s in AUTO")
    v.add_argument("--max-speed", type=float, default=15.0)
    v.add_argument("--loop", action="store_true", help="restart the mission at its end")
    v.add_argument("--feed", help="HOST:PORT[,HOST:PORT...] of ingest to report into, as an EC device "
                                  "(several: dual-homed to each ingest instance)")
    v.add_argument("--transponder", default="", help="EC transponder id reported to the grid")
    v.add_argument("--feed-until", type=float, help="epoch after which its EC reports stop (a deaf station over it)")
    v.add_argument("--start-at", type=float, help="epoch at which to arm and fly the mission")
    v.add_argument("--start-in", type=float, help="seconds from now to arm and fly the mission")
    v.add_argument("--autopilot", choices=["ardupilot", "px4"], default="ardupilot",
                   help="whose MAVLink conventions to follow")
    v.add_argument("--fixed-wing", action="store_true", help="fixed-wing kinematics (ArduPlane modes)")
    v.add_argument("--prearm", type=float, default=0.0,
                   help="seconds after start during which arming is refused")
    v.add_argument("--signing-key", help="MAVLink 2 signing key (64 hex digits)")
    v.add_argument("--seal", type=_seal, help="ID:HEXKEY: authenticate every datagram as ingest's station ID")
    v.add_argument("--station", action="append", default=[],
                   help="ID,lat,lon,range_m,drop_rate,latency_s,noise_m: a station hearing the grid reports "
                        "(repeatable; default one perfect station)")
    v.add_argument("--airborne", action="store_true", help="take off at cruise speed along the first leg")
    v.add_argument("--truth-log", help="append the true position (epoch,lat,lon,alt) at 10 Hz to this file")

    sr = sim.add_parser("run", parents=[common], help="a scenario with and without resolution")
    sr.add_argument("scenario", help="scenario file (TOML), e.g. scenarios/head-on.toml")
    sr.add_argument("--live", action="store_true", help="through the whole distributed stack, in real time")
    sr.add_argument("--out", help="folder for the JSON report and plots")
    sr.add_argument("--daa", action="store_true", help="also export the closest encounter as DAIDALUS .daa")
    sr.add_argument("--seed", type=int, help="override the scenario's seed")
    mc = sim.add_parser("montecarlo", parents=[common], help="a scenario over many seeds, aggregated")
    mc.add_argument("scenario")
    mc.add_argument("--runs", type=int, default=20)
    mc.add_argument("--out", help="JSON file for the aggregate")
    lb = sim.add_parser("library", parents=[common], help="every scenario of a folder, in fast time")
    lb.add_argument("folder", nargs="?", help="default: the repository's scenarios/")
    lb.add_argument("--out", default="docs/simulation", help="table, JSON and plots go here")
    lb.add_argument("--only", action="append", help="scenario names to run (repeatable)")
    f = sim.add_parser("feed", parents=[common], help="station records: intruders, replays")
    f.add_argument("--ingest", default="127.0.0.1:30010",
                   help="HOST:PORT[,HOST:PORT...] of ingest's UDP port (several: the stations are dual-homed)")
    f.add_argument("--intruder", action="append", default=[],
                   help="ID,lat,lon,alt_m,track_deg,speed_ms,t_ref_epoch[,callsign[,receiver]]")
    f.add_argument("--replay", nargs="?", const="bundled",
                   help="recorded trajectory file (CSV or CSV.gz); no value: the bundled extract")
    f.add_argument("--speedup", type=float, default=1.0)
    f.add_argument("--replay-offset", type=float, default=0.0, help="seconds into the recording to start at")
    f.add_argument("--replay-area", help="LAT_LO,LON_LO,LAT_HI,LON_HI: only the recording inside it")
    f.add_argument("--replay-at", type=float, help="epoch at which the offset point of the recording plays")
    f.add_argument("--route-intruder", action="append", default=[],
                   help="ID,SPEED,T_START_EPOCH[,CALLSIGN];lat,lon,alt;lat,lon,alt;... (waypoints)")
    f.add_argument("--rate", type=float, default=2.0, help="intruder report rate, Hz")
    f.add_argument("--station", action="append", default=[],
                   help="ID,lat,lon,range_m,drop_rate,latency_s,noise_m: a station hearing the intruders "
                        "(repeatable; default one perfect station)")
    f.add_argument("--duration", type=float, help="stop after this many seconds")
    f.add_argument("--window", help="START,END epoch when intruders report")
    f.add_argument("--seal", type=_seal, help="ID:HEXKEY: authenticate every datagram as ingest's station ID")

    u = sub.add_parser("up", parents=[common], help="everything on this machine")
    u.add_argument("--demo", action="store_true", help="add simulated drones and traffic")
    u.add_argument("--duration", type=float, help="stop after this many seconds")
    u.add_argument("--single", action="store_true",
                   help="one tracker and one deconflict (default: each with a hot standby)")
    u.add_argument("--metrics-base", type=int, default=9100,
                   help="service i serves /metrics on base+i (0: none)")
    u.add_argument("--mavlink-base", type=int, default=14561,
                   help="demo: simulated vehicle i listens for MAVLink on UDP base+i")

    w = sub.add_parser("watch", parents=[common], help="protection, alerts and commands as JSON lines")
    w.add_argument("--out", help="append to this file instead of stdout")

    ce = sub.add_parser("certs", help="a CA and certificates for the fabric's mutual TLS")
    ce.add_argument("--out", required=True, help="folder (the CA is made there when it has none)")
    ce.add_argument("--router", action="append", default=[], metavar="SITE=HOST[,HOST...]",
                    help="a router certificate router-SITE for these addresses (repeatable)")
    ce.add_argument("--service", action="append", default=[], metavar="ROLE",
                    help="a client certificate with this role as its name: ingest, tracker, deconflict, "
                         "api, station-ID, link-DRONE (repeatable)")
    ac = sub.add_parser("acl", parents=[common], help="the routers' access-control rules (JSON5)")
    ac.add_argument("--station", action="append", default=[], help="station id (repeatable)")
    ac.add_argument("--drone", action="append", default=[], help="registered drone id (repeatable)")
    ac.add_argument("--router-site", action="append", default=[], help="router site name (repeatable)")
    ac.add_argument("--out", help="file to write (default: stdout)")

    ad = sub.add_parser("admin", parents=[common], help="operators and keys").add_subparsers(
        dest="admin_command", required=True)
    co = ad.add_parser("create-operator", parents=[common], help="print a new operator's API key")
    co.add_argument("name")
    co.add_argument("--role", choices=["operator", "traffic", "admin"], default="operator")
    co.add_argument("--regions", default="", help="traffic operators: comma-separated region tiles (default all)")
    co.add_argument("--db", help="sqlite file, or postgresql://... URL")
    rk = ad.add_parser("rotate-key", parents=[common], help="print a new API key; the old one stops")
    rk.add_argument("operator_id")
    rk.add_argument("--db", help="sqlite file, or postgresql://... URL")
    lo = ad.add_parser("list-operators", parents=[common], help="operators and their roles (no keys)")
    lo.add_argument("--db", help="sqlite file, or postgresql://... URL")
    return p


def settings_from(args: argparse.Namespace) -> Settings:
    over: dict[str, Any] = {
        "zenoh.connect": getattr(args, "connect", None),
        "zenoh.prefix": getattr(args, "prefix", None),
        "metrics.port": getattr(args, "metrics_port", None),
        "log.level": getattr(args, "log_level", None),
        "log.as_json": getattr(args, "log_json", None),
    }
    cmd = args.command
    if cmd == "certs":
        return load_settings(None, {})
    if cmd == "router":
        over["router.listen"] = args.listen
        over["router.connect"] = args.peer
    elif cmd == "ingest":
        over["ingest.udp_host"] = args.udp_host
        over["ingest.udp_port"] = args.udp_port
    elif cmd == "tracker":
        if args.regions:
            over["tracker.regions"] = [r.strip() for r in args.regions.split(",") if r.strip()]
        over["tracker.shard"] = args.shard
        over["tracker.group"] = args.group
    elif cmd == "deconflict":
        if args.regions:
            over["deconflict.regions"] = [r.strip() for r in args.regions.split(",") if r.strip()]
        over["deconflict.shard"] = args.shard
        over["deconflict.group"] = args.group
    elif cmd == "api":
        over["api.host"] = args.host
        over["api.port"] = args.port
        if args.db:
            over["api.db_url" if args.db.startswith("postgres") else "api.db_path"] = args.db
    elif cmd == "admin":
        if args.db:
            over["api.db_url" if args.db.startswith("postgres") else "api.db_path"] = args.db
    elif cmd == "link":
        over["link.system_id"] = args.system_id
        over["link.component_id"] = args.component_id
    return load_settings(getattr(args, "config", None), over)


def _hostports(text: str) -> list[tuple[str, int]]:
    return [_hostport(part) for part in text.split(",") if part.strip()]


def _hostport(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    return host or "127.0.0.1", int(port)


NEGATIVE_VALUE = re.compile(r"^-[0-9.]")


def _valued_options(parser: argparse.ArgumentParser) -> set[str]:
    """Every option of the parser and its subcommands that takes one value."""
    names: set[str] = set()
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                names |= _valued_options(sub)
        elif action.option_strings and action.nargs is None and not isinstance(
                action, (argparse._StoreConstAction, argparse._HelpAction)):
            names.update(action.option_strings)
    return names


def joined_values(argv: list[str]) -> list[str]:
    """``--route -35.36,149.16,614`` as ``--route=-35.36,...``: argparse takes a value that starts
    with '-' and is not a plain number for an option, and stops with "expected one argument"
    (a route, a station or an area in the southern or western hemisphere)."""
    valued = _valued_options(build_parser())
    out: list[str] = []
    for arg in argv:
        if out and out[-1] in valued and NEGATIVE_VALUE.match(arg):
            out[-1] = f"{out[-1]}={arg}"
        else:
            out.append(arg)
    return out


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(joined_values(sys.argv[1:] if argv is None else argv))
    try:
        settings = settings_from(args)
    except ConfigError as exc:
        print(f"dacm: {exc}", file=sys.stderr)
        return 2
    cmd = args.command
    if cmd == "certs":
        return _certs(args)
    if cmd == "acl":
        from services.common.acl import render
        from services.common.keys import Keys

        text = render(Keys(settings.zenoh.prefix), args.station, args.drone, args.router_site)
        if args.out:
            from pathlib import Path

            Path(args.out).write_text(text)
        else:
            print(text, end="")
        return 0
    if cmd == "up":
        from services.supervisor import run_up

        return run_up(settings, args)
    if cmd == "admin":
        from api.store import NotFound, Store

        store = Store(settings.api.database(), settings.grid.tile_deg, settings.airspace,
                      settings.security.command_secret)
        if args.admin_command == "create-operator":
            from api.models import RESERVED_NAMES

            if args.name.startswith(RESERVED_NAMES):
                raise SystemExit(f"create-operator: names starting {' or '.join(RESERVED_NAMES)} "
                                 "are the api's own accounts")
            regions = [r.strip() for r in args.regions.split(",") if r.strip()]
            op, key = store.create_operator(args.name, args.role, regions)
            print(json.dumps({"operator_id": op.id, "name": op.name, "role": op.role, "regions": list(op.regions),
                              "api_key": key}))
        elif args.admin_command == "rotate-key":
            try:
                key = store.rotate_key(args.operator_id)
            except NotFound:
                print(f"dacm: no operator {args.operator_id}", file=sys.stderr)
                return 2
            print(json.dumps({"operator_id": args.operator_id, "api_key": key}))
        else:
            print(json.dumps([vars(op) for op in store.list_operators()]))
        return 0
    if cmd == "sim" and args.sim_command in ("run", "montecarlo", "library"):
        return _simulate(args, settings)
    if cmd == "api":
        from services.common.runtime import start_service

        start_service("api", settings)
        from api.app import run

        run(settings)
        return 0

    from services.common.runtime import start_service

    name = cmd if cmd != "sim" else f"sim-{args.sim_command}"
    stop = start_service(name, settings)
    if cmd == "router":
        from services.router.service import run

        run(settings, stop)
    elif cmd == "ingest":
        from services.ingest.service import run

        run(settings, stop)
    elif cmd == "tracker":
        from services.tracker.service import run

        run(settings, stop)
    elif cmd == "deconflict":
        from services.deconflict.service import run

        run(settings, stop)
    elif cmd == "link":
        from services.drone_link.agent import LinkAgent

        key = bytes.fromhex(args.key) if args.key else None
        if key is None and not settings.security.command_secret:
            print("dacm link: give --key or set DACM_SECURITY__COMMAND_SECRET", file=sys.stderr)
            return 2
        from services.common.routes import parse_route

        signing = bytes.fromhex(args.signing_key) if args.signing_key else None
        route = parse_route(args.upload_route) if args.upload_route else None
        LinkAgent(settings, args.drone, args.mavlink, key, signing, route).run(stop)
    elif cmd == "watch":
        from services.watch import run

        if args.out:
            with open(args.out, "a") as out:
                run(settings, stop, out)
        else:
            run(settings, stop)
    elif cmd == "sim" and args.sim_command == "vehicle":
        return _vehicle(args, stop)
    elif cmd == "sim" and args.sim_command == "feed":
        return _feed(args, stop)
    return 0


def _certs(args: argparse.Namespace) -> int:
    from pathlib import Path

    from services.common.pki import make_fabric

    routers = {}
    for spec in args.router:
        site, _, hosts = spec.partition("=")
        if not site:
            print(f"dacm certs: --router wants SITE=HOST[,HOST...], got {spec!r}", file=sys.stderr)
            return 2
        routers[site] = [h for h in hosts.split(",") if h]
    for issued in make_fabric(Path(args.out), routers, args.service):
        print(json.dumps({"name": issued.name, "cert": str(issued.cert), "key": str(issued.key)}))
    return 0


def _simulate(args: argparse.Namespace, settings) -> int:
    from pathlib import Path

    from services.sim import evaluate
    from services.sim.scenarios import ScenarioError

    try:
        if args.sim_command == "run" and args.live:
            from services.sim.live import main_live

            return main_live(args.scenario, args.out, args.seed)
        if args.sim_command == "run":
            return evaluate.main_run(args.scenario, args.out, args.daa, args.seed)
        if args.sim_command == "montecarlo":
            return evaluate.main_montecarlo(args.scenario, args.runs, args.out)
        folder = Path(args.folder) if args.folder else evaluate.LIBRARY
        evs = evaluate.library(folder, Path(args.out), args.only)
        from services.sim import report

        print(report.table([e.comparison for e in evs]))
        print(f"wrote {args.out}/library.md, library.json and runs/")
        return 0
    except ScenarioError as exc:
        print(f"dacm sim: {exc}", file=sys.stderr)
        return 2


def _seal(text: str) -> tuple[str, bytes]:
    """``ID:HEXKEY`` of ``--seal``."""
    ident, _, key = text.partition(":")
    try:
        return ident, bytes.fromhex(key)
    except ValueError:
        raise argparse.ArgumentTypeError("--seal needs ID:HEXKEY (the station's key in hex)") from None


def _vehicle(args: argparse.Namespace, stop: threading.Event) -> int:
    from services.common.autopilots import ARDUCOPTER, ARDUPLANE, PX4
    from services.common.routes import parse_route
    from services.sim.autopilot import FlightLogic
    from services.sim.kinematics import VehicleModel, VehicleState
    from services.sim.station import StationModel
    from services.sim.vehicle import VehicleSim

    start_at = args.start_at
    if args.start_in is not None:
        start_at = time.time() + args.start_in
    family = PX4 if args.autopilot == "px4" else (ARDUPLANE if args.fixed_wing else ARDUCOPTER)
    model = VehicleModel.fixed_wing() if args.fixed_wing else VehicleModel(max_speed_ms=args.max_speed)
    logic = FlightLogic(VehicleState(args.lat, args.lon, args.alt), model, parse_route(args.route),
                        family=family, cruise_ms=args.speed, loop=args.loop,
                        prearm_until=time.time() + args.prearm)
    logic.mission_takeoff = bool(logic.mission)  # a stored mission, as if uploaded with its takeoff
    feed = _hostports(args.feed) if args.feed else None
    key = bytes.fromhex(args.signing_key) if args.signing_key else None
    VehicleSim(args.mavlink, logic, args.system_id, feed, args.transponder, start_at,
               signing_key=key, stations=[StationModel.parse(x) for x in args.station],
               truth_log=args.truth_log, airborne=args.airborne, sealed_as=args.seal,
               feed_until=args.feed_until).run(stop)
    return 0


def _feed(args: argparse.Namespace, stop: threading.Event) -> int:
    from services.sim.feed import read_recording, run_feed
    from services.sim.intruders import Intruder, RouteIntruder
    from services.sim.station import StationModel

    intruders = [Intruder.parse(s) for s in args.intruder] + [RouteIntruder.parse(s) for s in args.route_intruder]
    recording = read_recording(None if args.replay == "bundled" else args.replay) if args.replay else []
    origin = None
    if recording and (args.replay_offset or args.replay_area or args.replay_at):
        from services.sim.feed import select_recording

        area = tuple(float(x) for x in args.replay_area.split(",")) if args.replay_area else None
        recording, origin = select_recording(recording, args.replay_offset, area)
    window = tuple(float(x) for x in args.window.split(",")) if args.window else None
    run_feed(_hostports(args.ingest), intruders, recording, stop, args.rate, args.duration,
             args.speedup, window, [StationModel.parse(x) for x in args.station], origin, args.replay_at,
             sealed_as=args.seal)
    return 0


if __name__ == "__main__":
    sys.exit(main())
