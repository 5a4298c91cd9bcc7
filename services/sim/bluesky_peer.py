"""Fly the study's drones in BlueSky (TU Delft's open ATM simulator), for the side-by-side
study (:mod:`services.sim.study`). Run by an interpreter that has ``bluesky-simulator``
installed; it imports nothing of this project, only BlueSky, numpy and json.

    python bluesky_peer.py IN.json OUT.npz

IN.json: ``{"drones": [{"id", "lat", "lon", "alt_m", "heading_deg", "speed_ms", "start_s"}],
"duration_s", "record_s", "reso": "MVP" | "OFF", "zone_r_m", "zone_dh_m", "dtlook_s"}``.
Each drone is created at its start time at its first point on its heading at its speed (SI
units: BlueSky's Python API takes metres and m/s), flies straight on with heading hold, and
with ``reso = "MVP"`` BlueSky's state-based detection (``ASAS ON``) and Modified Voltage
Potential resolution (``RESO MVP``) act, with the protected zone ``ZONER`` (nm) and
``ZONEDH`` (ft) and the lookahead ``DTLOOK`` (s) given. OUT.npz: ``lat, lon, alt`` ``[drone,
sample]`` (NaN before a drone exists), ``times``, ``cpu_s`` (process time of the stepping,
not the start-up), ``resolving`` (how many samples each drone spent with its resolution
active) and ``episodes`` (how many times each drone's resolution became active).
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

NM = 1852.0
FT = 0.3048


def main(src: str, dst: str) -> int:
    with open(src) as f:
        spec = json.load(f)
    import bluesky as bs  # noqa: PLC0415 - the interpreter that runs this has it

    bs.init(mode="sim", detached=True)
    stack = bs.stack.stack
    if spec["reso"] == "MVP":
        stack("ASAS ON")
        stack("RESO MVP")
    else:
        stack("ASAS OFF")
    stack(f"ZONER {spec['zone_r_m'] / NM:.6f}")
    stack(f"ZONEDH {spec['zone_dh_m'] / FT:.3f}")
    stack(f"DTLOOK {spec['dtlook_s']:.1f}")
    bs.sim.step()
    bs.sim.op()  # BlueSky's clock stands still until there is traffic; ours starts at once
    drones = spec["drones"]
    order = sorted(range(len(drones)), key=lambda i: drones[i]["start_s"])
    dt = float(bs.sim.simdt)
    record_every = max(1, int(round(spec["record_s"] / dt)))
    steps = int(round(spec["duration_s"] / dt))
    n_rec = steps // record_every + 1
    lat = np.full((len(drones), n_rec), np.nan)
    lon, alt = lat.copy(), lat.copy()
    resolving = np.zeros(len(drones), dtype=np.int64)
    episodes = np.zeros(len(drones), dtype=np.int64)
    was = np.zeros(len(drones), dtype=bool)
    created = 0
    t0 = float(bs.sim.simt)
    cpu = 0.0
    for k in range(steps + 1):
        t = float(bs.sim.simt) - t0
        while created < len(order) and drones[order[created]]["start_s"] <= t + 1e-9:
            d = drones[order[created]]
            bs.traf.cre(d["id"], "M600", d["lat"], d["lon"], d["heading_deg"], d["alt_m"], d["speed_ms"])
            created += 1
        if k % record_every == 0:
            row = k // record_every
            index = {ident: i for i, ident in enumerate(bs.traf.id)}
            for j, d in enumerate(drones):
                i = index.get(d["id"])
                if i is not None:
                    lat[j, row], lon[j, row], alt[j, row] = bs.traf.lat[i], bs.traf.lon[i], bs.traf.alt[i]
                    active = bool(bs.traf.cr.active[i]) if len(bs.traf.cr.active) > i else False
                    resolving[j] += active
                    episodes[j] += active and not was[j]
                    was[j] = active
        started = time.process_time()
        bs.sim.step()
        cpu += time.process_time() - started
    np.savez(dst, lat=lat, lon=lon, alt=alt, times=np.arange(n_rec) * record_every * dt, cpu_s=cpu,
             resolving=resolving, episodes=episodes, dt=dt)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1], sys.argv[2]))
