"""Our alert times against NASA DAIDALUS's alert levels on the library's unresolved encounters.

    python -m services.sim.daidalus --daidalus PATH/DaidalusAlerting [--step 0.1] [NAME ...]

DAIDALUS (``DaidalusAlerting`` of its C++ release, built from NASA's source outside this
repository) reads each encounter flown without resolution as a ``.daa`` file written every
``--step`` seconds, with the project's minima as its alerter: two levels, each a ``CDCylinder``
of the separation (D = ``separation_h_m``, H = ``separation_v_m``), level 1 (FAR) at the
advisory lookahead (``lookahead_s``) and level 2 (NEAR) at the resolution horizon
(``resolve_horizon_s``), lookahead ``lookahead_s``, no hysteresis, persistence or M-of-N (the
rest of its ``cd3d`` configuration, as ``DaidalusAlerting --echo --conf cd3d`` prints it).

DAIDALUS raises a level at the first sample it is given where the time to the volume is within
the alerting time, so a 1 s file reports each onset up to 1 s late: at 1 s three of our alerts
read 5.2 s early that are 4.3-4.6 s early at 0.1 s. Leads are before the unresolved closest
approach; ours are those of the same flight with resolution (the library's seed: first alert,
first avoidance command).
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
import tempfile
from pathlib import Path

from services.common.config import DeconflictConfig
from services.sim.evaluate import LIBRARY, daa_text, evaluate
from services.sim.scenarios import load

ENCOUNTERS = ("head-on", "crossing-45", "crossing-90", "crossing-135", "overtaking", "climbing-through",
              "light-aircraft-100kt", "paper-138kt-vs-125kt", "paper-138kt-vs-138kt", "paper-fa-noncooperative",
              "paper-two-drones-manned")
"""The library's pair and paper encounters with a loss of separation without resolution (the
random airspaces and rings are left out: their first alert and DAIDALUS's are of different pairs)."""


SUM_Z_SCORES = {"h_pos_z_score": "1.5", "h_vel_z_score_min": "0.5", "h_vel_z_score_max": "1.0",
                "h_vel_z_distance": "5.0 [nmi]", "v_pos_z_score": "0.75", "v_vel_z_score": "1.5"}
"""DAIDALUS's sensor uncertainty mitigation as RTCA DO-365A sets it (the values of
``Configurations/DO_365A_SUM.conf`` in DAIDALUS v2.0.4): each volume grown by 1.5 horizontal and
0.75 vertical position sigmas of the pair. Only position sigmas are written to the ``.daa``
(the twins carry no velocity sigma), so the velocity scores act on nothing."""


def alerter(cfg: DeconflictConfig, sum_: bool = False) -> str:
    """The alerter block of a DAIDALUS configuration with the project's minima and alert times:
    each level a ``CDCylinder`` of the separation, or with ``sum_`` the same cylinder as
    ``WCV_TAUMOD_SUM`` (no time threshold: DTHR and ZTHR the separation, TTHR = TCOA = 0), the
    detector that applies sensor uncertainty mitigation."""
    lines = ["alerters = DACM"]
    for level, region, time_s in ((1, "FAR", cfg.lookahead_s), (2, "NEAR", cfg.resolve_horizon_s)):
        p, det = f"DACM_alert_{level}", f"DACM_det_{level}"
        lines += [f"{p}_region = {region}", f"{p}_alerting_time = {time_s} [s]",
                  f"{p}_early_alerting_time = {time_s} [s]", f"{p}_spread_hdir = 0.0 [deg]",
                  f"{p}_spread_hs = 0.0 [knot]", f"{p}_spread_vs = 0.0 [fpm]", f"{p}_spread_alt = 0.0 [ft]",
                  f"{p}_detector = det_{level}"]
        if sum_:
            lines += [f"{det}_WCV_DTHR = {cfg.separation_h_m} [m]", f"{det}_WCV_ZTHR = {cfg.separation_v_m} [m]",
                      f"{det}_WCV_TTHR = 0.0 [s]", f"{det}_WCV_TCOA = 0.0 [s]",
                      f"DACM_load_core_detection_det_{level} = gov.nasa.larcfm.ACCoRD.WCV_TAUMOD_SUM"]
        else:
            lines += [f"{det}_D = {cfg.separation_h_m} [m]", f"{det}_H = {cfg.separation_v_m} [m]",
                      f"DACM_load_core_detection_det_{level} = gov.nasa.larcfm.ACCoRD.CDCylinder"]
    return "\n".join(lines) + "\n"


def configuration(base: str, cfg: DeconflictConfig, sum_: bool = False) -> str:
    """DAIDALUS's own ``cd3d`` configuration text (``base``) with our lookahead and alerter, and
    no hysteresis or persistence (its ``cd3d`` has none either; set here so that it stays so);
    with ``sum_`` DO-365A's sensor uncertainty mitigation (:data:`SUM_Z_SCORES`) too."""
    if "alerters =" not in base:
        raise ValueError("not a DAIDALUS configuration (no 'alerters =' line)")
    out = []
    scores = dict(SUM_Z_SCORES) if sum_ else {}
    for line in base[:base.index("alerters =")].splitlines():
        key = line.split("=")[0].strip()
        if key == "lookahead_time":
            line = f"lookahead_time = {cfg.lookahead_s} [s]"
        elif key in ("hysteresis_time", "persistence_time"):
            line = f"{key} = 0.0 [s]"
        elif key in ("alerting_m", "alerting_n"):
            line = f"{key} = 0"
        elif key in scores:
            line = f"{key} = {scores.pop(key)}"
        out.append(line)
    out += [f"{key} = {value}" for key, value in scores.items()]
    return "\n".join(out) + "\n" + alerter(cfg, sum_)


def onsets(rows: list[list[str]]) -> dict[int, float]:
    """The first time of each alert level (1, 2) in DaidalusAlerting's CSV rows (after its two
    header lines: time, ownship, traffic, alerter, alert level, ...)."""
    first: dict[int, float] = {}
    for row in rows:
        if len(row) < 5 or not row[4].strip().lstrip("-").isdigit():
            raise ValueError(f"not a DaidalusAlerting row: {row[:5]}")
        t, level = float(row[0]), int(row[4])
        for k in (1, 2):
            if level >= k and k not in first:
                first[k] = t
    return first


def run_daidalus(binary: Path, conf: Path, daa: Path) -> dict[int, float]:
    out = daa.with_suffix(".csv")
    done = subprocess.run([str(binary), "--conf", str(conf), "--output", str(out), str(daa)],
                          capture_output=True, text=True, timeout=120, cwd=daa.parent)
    if done.returncode != 0 or not out.exists():
        raise RuntimeError(f"DaidalusAlerting failed on {daa.name}: {done.stderr.strip()[-300:]}")
    with out.open() as f:
        return onsets(list(csv.reader(f))[2:])


def compare(binary: Path, names: list[str], step_s: float, work: Path, sum_: bool = False) -> list[dict]:
    """Per encounter: DAIDALUS's level 1 and 2 leads before the unresolved closest approach, and
    ours; ``sum_``: DAIDALUS with its sensor uncertainty mitigation, given our twins' sigmas."""
    base = subprocess.run([str(binary), "--echo", "--conf", "cd3d"], capture_output=True, text=True,
                          timeout=60).stdout
    out = []
    for name in names:
        ev = evaluate(load(LIBRARY / f"{name}.toml"), sigma=sum_)
        conf = work / f"{name}.conf"
        conf.write_text(configuration(base, ev.scenario.deconflict, sum_))
        daa = work / f"{name}.daa"
        daa.write_text(daa_text(ev, ev.unresolved, step_s))
        levels = run_daidalus(binary, conf, daa)
        t_cpa = ev.comparison.pairs_unresolved[0]["t_cpa"]
        out.append({"scenario": name, "level_1_lead_s": t_cpa - levels[1] if 1 in levels else None,
                    "level_2_lead_s": t_cpa - levels[2] if 2 in levels else None,
                    "advisory_lead_s": ev.comparison.median_lead_s,
                    "manoeuvre_lead_s": ev.comparison.median_decision_lead_s})
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--daidalus", required=True, type=Path, help="DaidalusAlerting (C++) binary")
    ap.add_argument("--step", type=float, default=0.1, help=".daa sample interval (s)")
    ap.add_argument("--sum", action="store_true",
                    help="DAIDALUS with DO-365A's sensor uncertainty mitigation, given our twins' position sigmas")
    ap.add_argument("names", nargs="*", default=list(ENCOUNTERS))
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        rows = compare(args.daidalus, args.names, args.step, Path(tmp), args.sum)
    print("| scenario | level 1 / advisory | early | level 2 / manoeuvre | early |\n|---|---|---|---|---|")
    within = 0
    for r in rows:
        cells = []
        for theirs, ours in (("level_1_lead_s", "advisory_lead_s"), ("level_2_lead_s", "manoeuvre_lead_s")):
            a, b = r[theirs], r[ours]
            early = None if a is None or b is None else b - a
            within += early is not None and abs(early) <= 5.0
            cells += [f"{a:.1f} / {b:.1f} s" if early is not None else "-", f"{early:+.1f} s" if early is not None else "-"]
        print(f"| {r['scenario']} | " + " | ".join(cells) + " |")
    print(f"DAIDALUS{' with SUM' if args.sum else ''} at {args.step:g} s: {within} of {2 * len(rows)} of our alert times within 5 s of its levels")
    return 0


if __name__ == "__main__":
    sys.exit(main())
