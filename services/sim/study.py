"""The side-by-side study (docs/study.md): the same drones with this project's resolution,
without any, and in BlueSky with its Modified Voltage Potential (MVP), judged by one set of
metrics (:mod:`services.sim.metrics`) on the flown tracks.

    python -m services.sim.study [--scenarios NAME.toml ...] [--bluesky-python PATH]
                                 [--record-s 0.5] [--out docs/study.md]

Default scenarios: the library's all-drone ones (rings, random edge-to-edge traffic, the
drone-drone pairs) and the BlueSky random-airspace geometry at 100, 500 and 1000 drones
(scenarios/scale/bluesky-*.toml). BlueSky flies a scenario only when every aircraft in it is
a registered drone on a straight two-point route (it has no stations, recorded traffic or
non-cooperative intruders here); it runs in another interpreter (``--bluesky-python``, or
this one if ``bluesky`` imports), and where there is none the BlueSky columns say "not
installed" and the rest is still measured. Each side's CPU time per simulated second is the
stepping alone: this project's whole fast time (sensors, tracker, deconfliction, autopilots),
BlueSky's simulation step (traffic, detection, resolution).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.common.geodesy import initial_bearing_deg, to_enu
from services.sim import fasttime
from services.sim.evaluate import progress
from services.sim.fasttime import Run
from services.sim.metrics import compare, extra_path, pairs_of
from services.sim.scenarios import Resolved, load

ROOT = Path(__file__).resolve().parents[2]
DEFAULT = [*(f"scenarios/{n}.toml" for n in ("ring-8", "ring-16", "ring-32", "random-5", "random-10", "random-20",
                                             "head-on", "crossing-90")),
           *(f"scenarios/scale/bluesky-{n}.toml" for n in (100, 500, 1000))]
PEER = Path(__file__).with_name("bluesky_peer.py")


@dataclass
class Side:
    """One way of flying a scenario, judged."""

    los: int
    nmacs: int
    min_separation_m: float
    manoeuvring: int
    """Drones that manoeuvred (ours: got an avoidance command; BlueSky: its resolution acted)."""
    actions: int
    """Ours: every command sent; BlueSky: times a drone's resolution became active."""
    median_extra_ratio: float | None
    cpu_per_sim_s: float


def flyable_in_bluesky(sc: Resolved) -> bool:
    return not sc.intruders and not sc.traffic and all(len(d.route) == 2 for d in sc.drones)


def ours(sc: Resolved, record_every: int) -> tuple[Side, Side, Run]:
    """This project's fast time with and without resolution (the same seed: the same noise)."""
    started = time.process_time()
    resolved = fasttime.run(sc, True, record_every=record_every)
    cpu = time.process_time() - started
    started = time.process_time()
    unresolved = fasttime.run(sc, False, record_every=record_every)
    cpu_u = time.process_time() - started
    c = compare(resolved, unresolved, sc.metrics, resolved.twin_ids)
    moved = sum(1 for i, d in enumerate(resolved.ids) if resolved.kinds[i] == "drone"
                and any(cmd["drone"] == d for cmd in resolved.commands))
    return (Side(c.los, c.nmacs, c.min_separation_m, moved, c.commands, c.median_extra_ratio,
                 cpu / sc.duration_s),
            Side(c.los_unresolved, c.nmacs_unresolved, c.min_separation_unresolved_m, 0, 0, None,
                 cpu_u / sc.duration_s), unresolved)


def bluesky(sc: Resolved, python: str, reso: str, record_s: float) -> tuple[Run, np.ndarray, float]:
    """The scenario flown by BlueSky: its tracks as a :class:`Run`, each drone's resolution
    episodes, its stepping CPU time."""
    drones = [{"id": d.id, "lat": d.route[0][0], "lon": d.route[0][1], "alt_m": d.route[0][2],
               "heading_deg": float(initial_bearing_deg(d.route[0][0], d.route[0][1], d.route[1][0], d.route[1][1])),
               "speed_ms": d.cruise_ms, "start_s": d.start_s} for d in sc.drones]
    spec = {"drones": drones, "duration_s": sc.duration_s, "record_s": record_s, "reso": reso,
            "zone_r_m": sc.metrics.los_h_m, "zone_dh_m": sc.metrics.los_v_m, "dtlook_s": sc.deconflict.lookahead_s}
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "in.json", Path(tmp) / "out.npz"
        src.write_text(json.dumps(spec))
        done = subprocess.run([python, str(PEER), str(src), str(dst)], cwd=tmp, capture_output=True, text=True,
                              timeout=7200)
        if done.returncode != 0:
            raise RuntimeError(f"BlueSky failed: {done.stderr[-2000:]}")
        out = np.load(dst)
        lat, lon, alt, times = out["lat"], out["lon"], out["alt"], out["times"]
        episodes, cpu = out["episodes"], float(out["cpu_s"])
    enu = to_enu(lat, lon, alt, *sc.origin)
    routes = {d.id: to_enu(np.array([p[0] for p in d.route]), np.array([p[1] for p in d.route]),
                           np.array([p[2] for p in d.route]), *sc.origin) for d in sc.drones}
    run = Run(sc.name, reso == "MVP", sc.seed, sc.origin, times, [d.id for d in sc.drones], ["drone"] * len(drones),
              enu, routes)
    return run, episodes, cpu


def until_route_end(track: np.ndarray, route: np.ndarray) -> np.ndarray:
    """A BlueSky track (on a two-point route) up to where it has come as far along its route as
    the route's end (BlueSky flies on past it on its heading; ours holds there), so extra path
    counts the same stretch on both sides."""
    a, b = route[0, :2], route[-1, :2]
    length = float(np.hypot(*(b - a)))
    along = (track[:, :2] - a) @ ((b - a) / max(length, 1e-9))
    past = np.flatnonzero(along >= length)  # NaN (not yet in the air) compares False
    return track[: past[0] + 1] if len(past) else track


def bluesky_sides(sc: Resolved, python: str, record_s: float) -> tuple[Side, Side]:
    mvp, episodes, cpu = bluesky(sc, python, "MVP", record_s)
    off, _none, cpu_off = bluesky(sc, python, "OFF", record_s)
    m = sc.metrics
    pr, pu = pairs_of(mvp, m), pairs_of(off, m)
    ratios = []
    for i, ident in enumerate(mvp.ids):
        if episodes[i] == 0:
            continue
        route = mvp.routes[ident]
        flown, covered = extra_path(until_route_end(mvp.enu[i], route), route)
        flown_u, covered_u = extra_path(until_route_end(off.enu[i], route), route)
        if covered > 0:
            ratios.append(((flown - covered) - (flown_u - covered_u)) / covered)

    def side(pairs, moved, actions, extra, cpu_s) -> Side:
        return Side(sum(p.los_events for p in pairs), sum(p.nmac_events for p in pairs),
                    min((p.min_distance_m for p in pairs), default=math.inf), moved, actions, extra,
                    cpu_s / sc.duration_s)

    return (side(pr, int((episodes > 0).sum()), int(episodes.sum()), float(np.median(ratios)) if ratios else None, cpu),
            side(pu, 0, 0, None, cpu_off))


def bluesky_python(given: str | None) -> str | None:
    """The interpreter that has BlueSky: ``given``, else this one if it imports, else None."""
    if given:
        return given
    try:
        import bluesky.traffic.asas.cstatebased  # noqa: F401, PLC0415 - its C++ detection, which bench/deconflict times
    except ImportError:
        return None
    return sys.executable


def _cell(side: Side | None, what: str) -> str:
    if side is None:
        return "-"
    v = getattr(side, what)
    if v is None:
        return "-"
    if what == "median_extra_ratio":
        return f"{v:.1%}"
    if what == "min_separation_m":
        return f"{v:.0f}" if math.isfinite(v) else "-"
    if what == "cpu_per_sim_s":
        return f"{v * 1000:.0f}"
    return str(v)


def markdown(rows: list[dict], python: str | None) -> str:
    head = ("| scenario | drones | LoS: none / ours / MVP | NMAC: none / ours / MVP | least separation m: ours / MVP "
            "| manoeuvring drones: ours / MVP | actions: ours (commands) / MVP (resolution episodes) "
            "| median extra path: ours / MVP | CPU ms per simulated s: ours / MVP (MVP x ours) |")
    lines = [head, "|" + "---|" * 9]
    for r in rows:
        o, u, b, bu = r["ours"], r["none"], r.get("mvp"), r.get("mvp_off")
        speed = f" ({b.cpu_per_sim_s / o.cpu_per_sim_s:.2f}x)" if b is not None else ""
        check = f" [BlueSky unresolved: {bu.los}]" if bu is not None else ""
        lines.append(
            f"| {r['name']} | {r['drones']} | {u.los} / {o.los} / {_cell(b, 'los')}{check} "
            f"| {u.nmacs} / {o.nmacs} / {_cell(b, 'nmacs')} "
            f"| {_cell(o, 'min_separation_m')} / {_cell(b, 'min_separation_m')} "
            f"| {o.manoeuvring} / {_cell(b, 'manoeuvring')} | {o.actions} / {_cell(b, 'actions')} "
            f"| {_cell(o, 'median_extra_ratio')} / {_cell(b, 'median_extra_ratio')} "
            f"| {_cell(o, 'cpu_per_sim_s')} / {_cell(b, 'cpu_per_sim_s')}{speed} |")
    note = ("BlueSky: not installed here (pip install bluesky-simulator, or --bluesky-python PATH): "
            "its columns are '-'." if python is None else "")
    return "\n".join(lines) + ("\n\n" + note if note else "") + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m services.sim.study", description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", nargs="*", default=DEFAULT)
    ap.add_argument("--bluesky-python", default=None)
    ap.add_argument("--record-s", type=float, default=0.5, help="track sampling for the metrics, both sides")
    ap.add_argument("--out", default=None, help="write the markdown table here (else print it)")
    args = ap.parse_args(argv)
    python = bluesky_python(args.bluesky_python)
    if python is None:
        print("BlueSky: not installed here (pip install bluesky-simulator, or --bluesky-python PATH); skipped")
    rows = []
    started = time.perf_counter()
    for k, path in enumerate(args.scenarios):
        sc = load(ROOT / path if not Path(path).is_absolute() else path)
        progress(k, len(args.scenarios), started, sc.name)
        record_every = max(1, int(round(args.record_s / sc.dt_s)))
        o, u, _ = ours(sc, record_every)
        row = {"name": sc.name, "drones": len(sc.drones), "ours": o, "none": u}
        if python is not None and flyable_in_bluesky(sc):
            row["mvp"], row["mvp_off"] = bluesky_sides(sc, python, args.record_s)
        rows.append(row)
        print(f"\n{sc.name}: LoS none {u.los}, ours {o.los}, MVP {row['mvp'].los if 'mvp' in row else '-'}; "
              f"CPU ms/sim s ours {o.cpu_per_sim_s * 1000:.0f}"
              + (f", MVP {row['mvp'].cpu_per_sim_s * 1000:.0f}" if "mvp" in row else ""), flush=True)
    progress(len(args.scenarios), len(args.scenarios), started, "done")
    text = markdown(rows, python)
    if args.out:
        Path(args.out).write_text(text)
    print("\n" + text)
    big = [r for r in rows if r["drones"] >= 1000]
    if big:
        r = big[-1]
        blue = f", BlueSky MVP {r['mvp'].cpu_per_sim_s * 1000:.0f} ms" if "mvp" in r else ""
        print(f"{r['name']}: ours {r['ours'].cpu_per_sim_s * 1000:.0f} ms CPU per simulated s "
              f"({1 / r['ours'].cpu_per_sim_s:.1f}x real time){blue}; LoS {r['ours'].los} "
              f"(none {r['none'].los}{', MVP ' + str(r['mvp'].los) if 'mvp' in r else ''})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
