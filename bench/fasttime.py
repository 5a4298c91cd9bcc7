"""Fast time at scale: CPU per simulated second of this project's fast time in BlueSky's random
airspace (``scenarios/scale/bluesky-N.toml``: uniform positions and headings, 1 drone/km2,
30 kt, 300 ft), against two baselines in the same run: the same scenario with every autopilot
ticking on its own through the same dynamics (``fasttime.run(per_vehicle=True)``: each tick
one ``FlightLogic.tick``, whose ``step_towards`` is ``step_many`` for one vehicle and costs
about three times the scalar code it replaced, then the columns rebuilt once; so this ratio is
the array autopilots' gain over that, not over the tree before them), and, with
``--bluesky-python``, BlueSky 1.1.1 flying the same drones with MVP (:mod:`services.sim.study`),
the issue's yardstick.

    python bench/fasttime.py [--drones 1000] [--seconds 60] [--bluesky-python PATH] [--repeat N]

``--repeat N`` flies ours and BlueSky N times each, alternately, and takes each one's best
(least CPU): on a shared machine another tenant's load only ever adds CPU time, so the best of
a few runs is the cost of the code itself; every run is printed.

Last line: ours in ms of CPU per simulated second and times real time, the per-vehicle form's
ratio to it, and BlueSky's where it ran.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.sim import fasttime  # noqa: E402
from services.sim.scenarios import load  # noqa: E402
from services.sim.study import bluesky, bluesky_python  # noqa: E402


def cpu_per_s(sc, **kw) -> tuple[float, int]:
    started = time.process_time()
    out = fasttime.run(sc, True, **kw)
    return (time.process_time() - started) / sc.duration_s, len(out.commands)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--drones", type=int, choices=(100, 500, 1000), default=1000)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--bluesky-python", default=None)
    ap.add_argument("--repeat", type=int, default=1, help="runs of ours and of BlueSky; the best of each counts")
    args = ap.parse_args()
    if args.repeat < 1:
        ap.error("--repeat must be at least 1")
    sc = dataclasses.replace(load(ROOT / f"scenarios/scale/bluesky-{args.drones}.toml"), duration_s=args.seconds)
    print(f"{sc.name}: {len(sc.drones)} drones, {args.seconds:.0f} simulated s", flush=True)
    python = bluesky_python(args.bluesky_python)
    if python is None:
        print("  BlueSky: not installed here (pip install bluesky-simulator, or --bluesky-python PATH); skipped")
    runs, blues = [], []
    for _k in range(args.repeat):
        ours, cmds = cpu_per_s(sc)
        runs.append(ours)
        print(f"  fleet step:          {ours * 1000:7.0f} ms CPU per simulated s, {cmds} commands", flush=True)
        if python is not None:
            _run, _episodes, cpu = bluesky(sc, python, "MVP", 1.0)
            blues.append(cpu / sc.duration_s)
            print(f"  BlueSky MVP:         {blues[-1] * 1000:7.0f} ms CPU per simulated s", flush=True)
    base, cmds_b = cpu_per_s(sc, per_vehicle=True)
    print(f"  per-vehicle ticks:   {base * 1000:7.0f} ms CPU per simulated s, {cmds_b} commands", flush=True)
    ours, blue = min(runs), (min(blues) if blues else None)
    if args.repeat > 1:
        print(f"  best of {args.repeat}: ours {ours * 1000:.0f} ms"
              + (f", BlueSky MVP {blue * 1000:.0f} ms" if blue is not None else ""))
    tail = f", BlueSky MVP {blue * 1000:.0f} ms ({blue / ours:.2f}x ours)" if blue is not None else ""
    print(f"fast time {sc.name}: {ours * 1000:.0f} ms CPU per simulated s ({1 / ours:.1f}x real time); "
          f"per-vehicle ticks {base / ours:.2f}x that{tail}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
