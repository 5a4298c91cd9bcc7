"""Evaluation: a scenario with and without resolution, the library, Monte Carlo.

``dacm sim run SCENARIO`` (one scenario, table + JSON + plots [+ .daa]),
``dacm sim library [DIR]`` (every scenario file; what ``docs/simulation``
holds) and ``dacm sim montecarlo SCENARIO --runs N`` (seeds 1..N, with a
progress bar, aggregated).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.sim import report
from services.sim.fasttime import Run, run
from services.sim.metrics import Comparison, compare
from services.sim.scenarios import Resolved, load

LIBRARY = Path(__file__).resolve().parents[2] / "scenarios"


@dataclass
class Evaluation:
    scenario: Resolved
    comparison: Comparison
    resolved: Run
    unresolved: Run
    seconds: float


def evaluate(sc: Resolved, seed: int | None = None, sigma: bool = False) -> Evaluation:
    """The same traffic and seed flown with and without resolution, compared (``sigma``: the
    twins' position sigmas recorded too, :attr:`Run.sigma`)."""
    start = time.perf_counter()
    resolved = run(sc, resolution=True, seed=seed, record_sigma=sigma)
    unresolved = run(sc, resolution=False, seed=seed, record_sigma=sigma)
    c = compare(resolved, unresolved, sc.metrics, resolved.twin_ids)
    return Evaluation(sc, c, resolved, unresolved, time.perf_counter() - start)


def write(ev: Evaluation, out: Path, daa: bool = False) -> list[Path]:
    """JSON report, plots and (optionally) the closest encounter as .daa, under ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    name = ev.scenario.name
    report.write_json(out / f"{name}.json", [ev.comparison],
                      {"reference": ev.scenario.reference, "seconds": round(ev.seconds, 2),
                       "speedup": round(2 * ev.scenario.duration_s / max(ev.seconds, 1e-9), 1)})
    paths = report.plot(ev.resolved, ev.unresolved, ev.comparison, out, ev.scenario.metrics.los_h_m)
    if daa and ev.comparison.pairs_unresolved:
        for tag, r in (("resolved", ev.resolved), ("unresolved", ev.unresolved)):
            p = out / f"{name}-{tag}.daa"
            p.write_text(daa_text(ev, r))
            paths.append(p)
    return paths


def daa_text(ev: Evaluation, r: Run, step_s: float = 1.0) -> str:
    """The closest encounter of ``ev`` (flown as ``r``) as DAIDALUS ``.daa``: the protected
    drone of the closest unresolved pair is the ownship, with every aircraft that comes within
    the lookahead of it (not only the closest one)."""
    closest = ev.comparison.pairs_unresolved[0]
    drones = {i for i, k in zip(ev.resolved.ids, ev.resolved.kinds, strict=True) if k == "drone"}
    own = closest["a"] if closest["a"] in drones or closest["b"] not in drones else closest["b"]
    others = report.daa_traffic(r, own, ev.scenario.deconflict.lookahead_s, ev.scenario.metrics.los_h_m)
    return report.to_daa(r, own, others, step_s=step_s)


def progress(done: int, total: int, started: float, label: str = "") -> None:
    width = 30
    filled = int(width * done / max(total, 1))
    rate = done / max(time.perf_counter() - started, 1e-9)
    eta = (total - done) / rate if rate > 0 else 0
    print(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} {label:<28} eta {eta:5.0f} s",
          end="" if done < total else "\n", file=sys.stderr, flush=True)


def library(folder: Path = LIBRARY, out: Path | None = None, only: list[str] | None = None) -> list[Evaluation]:
    files = sorted(folder.glob("*.toml"))
    if only:
        files = [f for f in files if f.stem in only]
    started = time.perf_counter()
    evs = []
    for n, f in enumerate(files):
        progress(n, len(files), started, f.stem)
        ev = evaluate(load(f))
        evs.append(ev)
        if out is not None:
            write(ev, out / "runs", daa=True)
    progress(len(files), len(files), started, "done")
    if out is not None:
        results = [e.comparison for e in evs]
        report.write_json(out / "library.json", results)
        (out / "library.md").write_text(report.markdown(results) + "\n")
    return evs


@dataclass
class MonteCarlo:
    scenario: str
    runs: int
    nmacs: int
    nmacs_unresolved: int
    los: int
    los_unresolved: int
    los_reduction: float | None
    median_extra_ratio: float | None
    median_lead_s: float | None
    induced_conflicts: int
    min_separation_m: float
    manoeuvres_per_run: float
    """Avoidance commands, mean over the runs."""
    max_manoeuvres: int
    """The most avoidance commands in one run."""
    max_reversals: int
    """The most changes of side of one drone in one run."""
    median_decision_lead_s: float | None


def montecarlo(sc: Resolved, runs: int, first_seed: int = 1) -> MonteCarlo:
    started = time.perf_counter()
    cs = []
    for k in range(runs):
        progress(k, runs, started, f"seed {first_seed + k}")
        cs.append(evaluate(sc, seed=first_seed + k).comparison)
    progress(runs, runs, started, "done")
    los, los_u = sum(c.los for c in cs), sum(c.los_unresolved for c in cs)
    extras = [c.median_extra_ratio for c in cs if c.median_extra_ratio is not None]
    leads = [t for c in cs for t in c.lead_times_s]
    decisions = [t for c in cs for t in c.decision_leads_s]
    return MonteCarlo(sc.name, runs, sum(c.nmacs for c in cs), sum(c.nmacs_unresolved for c in cs), los, los_u,
                      (1 - los / los_u) if los_u else None, float(np.median(extras)) if extras else None,
                      float(np.median(leads)) if leads else None, sum(len(c.induced_conflicts) for c in cs),
                      min(c.min_separation_m for c in cs), float(np.mean([c.manoeuvres for c in cs])),
                      max(c.manoeuvres for c in cs), max(c.max_reversals for c in cs),
                      float(np.median(decisions)) if decisions else None)


def main_run(path: str, out: str | None, daa: bool, seed: int | None) -> int:
    ev = evaluate(load(path), seed=seed)
    print(report.table([ev.comparison]))
    print(f"fast time: {2 * ev.scenario.duration_s:.0f} s simulated in {ev.seconds:.1f} s "
          f"({2 * ev.scenario.duration_s / ev.seconds:.0f}x real time)")
    if out:
        for p in write(ev, Path(out), daa=daa):
            print(f"wrote {p}")
    return 0


def main_montecarlo(path: str, runs: int, out: str | None) -> int:
    mc = montecarlo(load(path), runs)
    body = vars(mc)
    print(json.dumps(body, indent=1))
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(body, indent=1))
    return 0
