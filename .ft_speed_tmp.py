import sys, time, dataclasses
from services.sim.scenarios import load
from services.sim import fasttime
from services.sim.metrics import *  # noqa
sc = load(sys.argv[1])
if len(sys.argv) > 2:
    sc = dataclasses.replace(sc, duration_s=float(sys.argv[2]))
t = time.process_time()
r = fasttime.run(sc, True)
cpu = time.process_time() - t
import numpy as np
print(f"{sc.name}: {len(sc.drones)} drones, {sc.duration_s:.0f} s simulated, cpu {cpu:.1f} s, {cpu/sc.duration_s*1000:.0f} ms per simulated s, x{sc.duration_s/cpu:.1f} real time; commands {len(r.commands)}")
