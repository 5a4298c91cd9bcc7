"""Evaluation output: the terminal table, the JSON report, PNG plots and DAIDALUS .daa files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from services.common.geodesy import DAIDALUS_EARTH_RADIUS_M, FPM, FT, KT, from_enu
from services.sim.fasttime import Run
from services.sim.metrics import Comparison

COLUMNS = ("scenario", "NMAC", "NMAC (no res.)", "LoS", "LoS (no res.)", "min sep m", "min sep (no res.)",
           "alert lead s", "decision lead s", "extra path", "manoeuvres", "commands", "reversals", "induced")
"""alert lead: the unresolved CPA minus the first alert; decision lead: minus the first avoidance
command; manoeuvres: avoidance commands; commands: all (returns and resumes too); reversals:
changes of side between successive avoidance commands (measured on the geometry)."""


def row(c: Comparison) -> list[str]:
    def num(x, fmt="{:.1f}"):
        return "-" if x is None or (isinstance(x, float) and math.isinf(x)) else fmt.format(x)

    extra = num(c.median_extra_ratio * 100 if c.median_extra_ratio is not None else None, "{:.1f}%")
    return [c.scenario, str(c.nmacs), str(c.nmacs_unresolved), str(c.los), str(c.los_unresolved),
            num(c.min_separation_m), num(c.min_separation_unresolved_m), num(c.median_lead_s),
            num(c.median_decision_lead_s), extra, str(c.manoeuvres), str(c.commands), str(c.reversals),
            str(len(c.induced_conflicts))]


def table(results: list[Comparison]) -> str:
    """A fixed-width table, one scenario a line."""
    rows = [list(COLUMNS)] + [row(c) for c in results]
    widths = [max(len(r[i]) for r in rows) for i in range(len(COLUMNS))]
    lines = ["  ".join(cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in enumerate(zip(r, widths, strict=True)))
             for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def markdown(results: list[Comparison]) -> str:
    rows = [list(COLUMNS)] + [row(c) for c in results]
    out = ["| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(COLUMNS)]
    out += ["| " + " | ".join(r) + " |" for r in rows[1:]]
    return "\n".join(out)


def write_json(path: Path, results: list[Comparison], extra: dict | None = None) -> None:
    body = {"scenarios": [{**c.summary(), "pairs": c.pairs, "pairs_unresolved": c.pairs_unresolved}
                          for c in results], **(extra or {})}
    path.write_text(json.dumps(body, indent=1, default=_jsonable))


def _jsonable(x):
    if isinstance(x, float) and math.isinf(x):
        return None
    if isinstance(x, np.generic):
        return x.item()
    return str(x)


# -- plots ---------------------------------------------------------------------------------------
def plot(resolved: Run, unresolved: Run, c: Comparison, out_dir: Path, los_h_m: float = 50.0) -> list[Path]:
    """A map view (tracks, routes, manoeuvres, zones at the key moments) and the
    separation against time of every pair that came within the LoS minima or alerted."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    fig, ax = plt.subplots(figsize=(8, 8))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    near = _near_aircraft(resolved, c)
    for n, i in enumerate(near):
        colour = colours[n % len(colours)]
        r, u = resolved.enu[i], unresolved.enu[i]
        ax.plot(u[:, 0], u[:, 1], color=colour, lw=0.8, ls=":", alpha=0.7)
        ax.plot(r[:, 0], r[:, 1], color=colour, lw=1.6, label=f"{resolved.ids[i]} ({resolved.kinds[i]})")
        ident = resolved.ids[i]
        if ident in resolved.routes:
            route = resolved.routes[ident]
            ax.plot(route[:, 0], route[:, 1], color=colour, lw=0.6, ls="--", marker="x", ms=4, alpha=0.6)
        for cmd in resolved.commands:
            if cmd["drone"] == ident and cmd["type"] == "reposition":
                k = min(int(round(cmd["t"] / (resolved.times[1] - resolved.times[0]))), len(resolved.times) - 1)
                ax.plot(r[k, 0], r[k, 1], marker="^" if cmd["reason"].startswith("IcRz") else "o", color=colour,
                        ms=5, mec="black", mew=0.4)
    dt = resolved.times[1] - resolved.times[0]
    for m in resolved.moments[:6]:
        k = min(int(round(m["t"] / dt)), len(resolved.times) - 1)
        for ident, radius in ((m["drone"], m["me_ictd"]), (resolved.twin_ids.get(m["other"], m["other"]), m["other_ictd"])):
            if ident in resolved.ids:
                p = resolved.enu[resolved.ids.index(ident), k]
                if not np.isnan(p).any():
                    ax.add_patch(Circle((p[0], p[1]), radius, fill=False, color="red", lw=0.8, alpha=0.7))
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east of origin (m)")
    ax.set_ylabel("north of origin (m)")
    ax.set_title(f"{resolved.scenario}: with resolution (solid), without (dotted); red: ICTZones at IcRz")
    if 0 < len(near) <= 12:
        ax.legend(fontsize=7, loc="best")
    ax.grid(alpha=0.3)
    p = out_dir / f"{resolved.scenario}-map.png"
    fig.savefig(p, dpi=80, bbox_inches="tight")
    plt.close(fig)
    paths.append(p)
    pairs = [q for q in c.pairs_unresolved if q["los_events"] or q["min_distance_m"] < 200][:8]
    if pairs:
        fig, ax = plt.subplots(figsize=(9, 4.5))
        for q in pairs:
            a, b = resolved.ids.index(q["a"]), resolved.ids.index(q["b"])
            for run, style in ((resolved, "-"), (unresolved, ":")):
                d = np.linalg.norm(run.enu[a] - run.enu[b], axis=1)
                ax.plot(run.times, d, ls=style, lw=1.2, label=f"{q['a']}-{q['b']}" + ("" if style == "-" else " no res."))
        ax.axhline(los_h_m, color="red", lw=0.8, label="LoS horizontal minimum")
        ax.set_ylim(0, max(300, ax.get_ylim()[1] * 0.2))
        ax.set_xlabel("time (s)")
        ax.set_ylabel("separation (m)")
        ax.set_title(f"{resolved.scenario}: separation of the closest pairs")
        ax.legend(fontsize=7, ncol=2)
        ax.grid(alpha=0.3)
        p = out_dir / f"{resolved.scenario}-separation.png"
        fig.savefig(p, dpi=80, bbox_inches="tight")
        plt.close(fig)
        paths.append(p)
    return paths


def _near_aircraft(run: Run, c: Comparison) -> list[int]:
    keep = {run.ids.index(p["a"]) for p in c.pairs} | {run.ids.index(p["b"]) for p in c.pairs
                                                       if p["min_distance_m"] < 2000}
    return sorted(keep)


# -- DAIDALUS ------------------------------------------------------------------------------------
def daa_traffic(run: Run, ownship: str, lookahead_s: float, radius_m: float = 0.0) -> list[str]:
    """Every aircraft that at some moment is within ``lookahead_s`` of the ownship at the
    closure rate then (range <= radius + closing speed x lookahead): what DAIDALUS would look at."""
    i = run.ids.index(ownship)
    p = run.enu[i]
    v = np.gradient(p, run.times, axis=0)
    out = []
    for j, other in enumerate(run.ids):
        if j == i:
            continue
        q, w = run.enu[j], np.gradient(run.enu[j], run.times, axis=0)
        rng = np.linalg.norm(q - p, axis=1)
        closing = np.linalg.norm(w - v, axis=1)
        with np.errstate(invalid="ignore"):
            near = rng <= radius_m + closing * lookahead_s
        if np.any(near & np.isfinite(rng)):
            out.append(other)
    return out


def to_daa(run: Run, ownship: str, others: list[str], step_s: float = 1.0) -> str:
    """An encounter in DAIDALUS's .daa text.

    DAIDALUS takes the first aircraft of each time block as the ownship, so the file starts
    at the ownship's first valid sample and every block opens with it (a block where it is
    not in the air is not written). Positions are on DAIDALUS's own sphere
    (:data:`DAIDALUS_EARTH_RADIUS_M`) so that the distances it computes are the simulated ones.
    With the run's twin sigmas (:attr:`Run.sigma`) each row carries its aircraft's position
    uncertainty as DAIDALUS's ``DaidalusFileWalker`` reads it (``s_EW_std``, ``s_NS_std``,
    ``s_EN_std``, ``sz_std``: standard deviations east, north, their covariance's, and up; ours
    are round, so east and north are the twin's horizontal sigma and the covariance 0), for its
    sensor uncertainty mitigation (SUM).
    """
    sigma = run.sigma
    lines = ["NAME, lat, lon, alt, vx, vy, vz, time" + (", s_EW_std, s_NS_std, s_EN_std, sz_std" if sigma is not None else ""),
             "unitless, [deg], [deg], [ft], [knot], [knot], [fpm], [s]" + (", [m], [m], [m], [m]" if sigma is not None else "")]
    dt = float(run.times[1] - run.times[0])
    every = max(1, int(round(step_s / dt)))
    own = run.ids.index(ownship)
    valid = ~np.isnan(run.enu[own]).any(axis=1)
    valid[:-1] &= valid[1:]  # a velocity needs the next sample too
    valid[-1] = False
    if not valid.any():
        return "\n".join(lines) + "\n"
    idx = [own] + [run.ids.index(o) for o in others]
    for k in range(int(np.argmax(valid)), len(run.times) - 1, every):
        if not valid[k]:
            continue
        for i in idx:
            p, q = run.enu[i, k], run.enu[i, k + 1]
            if np.isnan(p).any() or np.isnan(q).any():
                continue
            v = (q - p) / dt
            lat, lon, alt = from_enu(p, *run.origin, radius_m=DAIDALUS_EARTH_RADIUS_M)
            row = (f"{run.ids[i]}, {float(lat):.9f}, {float(lon):.9f}, {float(alt) / FT:.3f}, "
                   f"{v[0] / KT:.4f}, {v[1] / KT:.4f}, {v[2] / FPM:.2f}, {run.times[k]:.2f}")
            if sigma is not None:
                h, z = np.nan_to_num(sigma[i, k], nan=0.0)
                row += f", {h:.2f}, {h:.2f}, 0.00, {z:.2f}"
            lines.append(row)
    return "\n".join(lines) + "\n"
