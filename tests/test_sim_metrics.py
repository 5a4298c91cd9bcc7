"""The evaluation's metrics on hand-computed encounters, scenario validation,
determinism of fast time, and the DAIDALUS export."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from services.common.geodesy import DAIDALUS_EARTH_RADIUS_M, from_enu
from services.sim.fasttime import Run, run
from services.sim.metrics import (
    command_side,
    compare,
    episodes,
    extra_path,
    pair_result,
    pairs_of,
    progress_along,
    reversals,
)
from services.sim.report import daa_traffic, to_daa
from services.sim.scenarios import MetricsSpec, ScenarioError, load

M = MetricsSpec()
T = np.round(np.arange(0, 100.0001, 0.1), 6)


def straight(x0: float, y0: float, vx: float, vy: float, z: float = 100.0) -> np.ndarray:
    return np.stack([x0 + vx * T, y0 + vy * T, np.full_like(T, z)], axis=1)


def test_episodes() -> None:
    assert episodes(np.array([0, 1, 1, 0, 1, 0, 0, 1], bool)) == [(1, 2), (4, 4), (7, 7)]
    assert episodes(np.zeros(5, bool)) == []
    assert episodes(np.ones(3, bool)) == [(0, 2)]


def test_crossing_pair_by_hand() -> None:
    # A east at 10 m/s from x = -500; B north at 6 m/s along x = 30 from y = -300.
    # A - B: r0 = (-530, 300), v = (10, -6): closest at t* = 7100/136 s, d = |r0 x v|/|v| = 180/sqrt(136).
    a, b = straight(-500, 0, 10, 0), straight(30, -300, 0, 6)
    p = pair_result(T, a, b, ("A", "B"), "drone-drone", M)
    t_star, d_min = 7100 / 136, 180 / math.sqrt(136)
    assert p.min_distance_m == pytest.approx(d_min, abs=0.05)
    assert p.t_cpa == pytest.approx(t_star, abs=0.06)
    # Inside 50 m while 136 (t - t*)^2 + d^2 < 2500: one episode starting at t* - 4.078 s.
    assert p.los_events == 1 and p.first_los_t == pytest.approx(t_star - math.sqrt((2500 - d_min**2) / 136), abs=0.1)
    assert p.nmac_events == 0  # 15.4 m > the 15 m drone NMAC
    # 20 m apart vertically: no loss of separation (15 m minimum), the same plan view.
    p = pair_result(T, a, straight(30, -300, 0, 6, z=120.0), ("A", "B"), "drone-drone", M)
    assert p.los_events == 0 and p.min_horizontal_m == pytest.approx(d_min, abs=0.05)
    # With a manned aircraft the NMAC is 500 ft x 100 ft: this pass is one.
    p = pair_result(T, a, b, ("A", "B"), "drone-manned", M)
    assert p.nmac_events == 1


def test_two_separate_losses_count_twice() -> None:
    # B oscillates across A's path: in LoS twice.
    a = np.stack([np.zeros_like(T), np.zeros_like(T), np.full_like(T, 100.0)], axis=1)
    x = 200 * np.cos(2 * np.pi * T / 60)  # passes x = 0 at t = 15, 45, 75
    b = np.stack([x, np.zeros_like(T), np.full_like(T, 100.0)], axis=1)
    assert pair_result(T, a, b, ("A", "B"), "drone-drone", M).los_events == 3


def test_extra_path_and_progress() -> None:
    route = np.array([[0.0, 0, 0], [1000.0, 0, 0]])
    detour = np.array([[0.0, 0, 0], [250, 50, 0], [500, 100, 0], [750, 50, 0], [1000, 0, 0]])
    flown, progress = extra_path(detour, route)
    assert progress == pytest.approx(1000.0)
    assert flown - progress == pytest.approx(4 * math.hypot(250, 50) - 1000, abs=1e-6)
    # Stopped half-way: the progress is half the route, whatever was flown.
    assert progress_along(route, np.array([500.0, 30.0, 0.0])) == pytest.approx(500.0)


def _run(enu: np.ndarray, resolution: bool, alerts=(), commands=()) -> Run:
    return Run("hand", resolution, 1, (47.0, 8.0, 0.0), T, ["A", "B"], ["drone", "drone"], enu,
               {"A": np.array([[-500.0, 0, 100], [500, 0, 100]]), "B": np.array([[30.0, -300, 100], [30, 300, 100]])},
               list(alerts), list(commands), twin_ids={"EC-A": "A", "EC-B": "B"})


def _command(t: float, drone: str, target_enu: tuple[float, float, float], reason: str) -> dict:
    lat, lon, alt = from_enu(np.array(target_enu), 47.0, 8.0, 0.0)
    return {"t": t, "drone": drone, "type": "reposition", "lat": float(lat), "lon": float(lon),
            "alt_m": float(alt), "reason": reason}


def test_command_side_and_reversals_are_measured_on_the_geometry() -> None:
    # A flies east along y = 0 (its route): north of it is its left, south its right.
    route = np.array([[-500.0, 0, 100], [500, 0, 100]])
    at = np.array([-100.0, 0, 100])
    assert command_side(route, at, np.array([100.0, -150, 100])) == 1
    assert command_side(route, at, np.array([100.0, 150, 100])) == -1
    assert command_side(route, at, np.array([300.0, 0, 100])) == 0  # along the route
    assert command_side(route, at, np.array([-100.0, 0, 160])) == 0  # straight up
    a, b = straight(-500, 0, 10, 0), straight(30, -300, 0, 6, z=140.0)
    left = [_command(t, "A", (400.0, 200.0, 100.0), "conflict with EC-B") for t in (20.0, 22.0)]
    right = _command(24.0, "A", (400.0, -200.0, 100.0), "conflict with EC-B")
    back = {**_command(26.0, "A", (400.0, 0.0, 100.0), "risk over: back to the route"), "type": "reposition"}
    # Left, left (no change), right (one), back to the route (not an avoidance), left (two).
    again = _command(30.0, "A", (400.0, 300.0, 100.0), "conflict with EC-B")
    r = _run(np.stack([a, b]), True, [], [*left, right, back, again])
    assert reversals(r, "A") == 2
    assert reversals(_run(np.stack([a, b]), True, [], left), "A") == 0


def test_compare_lead_time_reduction_and_induced_conflicts() -> None:
    a, b = straight(-500, 0, 10, 0), straight(30, -300, 0, 6)
    unresolved = _run(np.stack([a, b]), False)
    b_up = straight(30, -300, 0, 6, z=140.0)
    alert = {"t": 20.0, "drone": "A", "level": "probable", "other": "EC-B", "p_c": 0.3, "reason": "x"}
    cmd = _command(21.0, "A", (0.0, -400.0, 100.0), "IcRz with EC-B")
    resolved = _run(np.stack([a, b_up]), True, [alert], [cmd])
    c = compare(resolved, unresolved, M, resolved.twin_ids)
    assert (c.los, c.los_unresolved, c.los_reduction) == (0, 1, 1.0)
    assert c.lead_times_s == [pytest.approx(7100 / 136 - 20.0, abs=0.06)]
    # The decision lead counts from the first avoidance command, not from the alert.
    assert c.decision_leads_s == [pytest.approx(7100 / 136 - 21.0, abs=0.06)]
    assert c.manoeuvres == 1 and c.induced_conflicts == []
    # A "resolution" that makes a conflict out of a safe pass is counted as induced.
    safe = _run(np.stack([a, b_up]), False)
    worse = compare(_run(np.stack([a, b]), True), safe, M, {})
    assert worse.induced_conflicts == [("A", "B")] and worse.los_reduction is None


def test_fast_time_is_deterministic_to_the_metre() -> None:
    sc = load("scenarios/crossing-90.toml")
    first, again = run(sc), run(sc)
    assert np.array_equal(first.enu, again.enu, equal_nan=True)
    assert first.commands == again.commands
    other = run(sc, seed=sc.seed + 1)
    assert not np.array_equal(first.enu, other.enu, equal_nan=True)


def test_recording_the_twins_sigmas_changes_nothing_flown_and_gives_each_aircraft_its_own() -> None:
    sc = dataclasses.replace(load("scenarios/paper-fa-noncooperative.toml"), duration_s=60.0)
    plain, kept = run(sc), run(sc, record_sigma=True)
    assert plain.sigma is None and kept.sigma.shape == (len(kept.ids), len(kept.times), 2)
    assert np.array_equal(plain.enu, kept.enu, equal_nan=True) and plain.commands == kept.commands
    late = kept.sigma[:, -1]
    assert np.isfinite(late).all() and (late > 0).all(), late
    drone = kept.kinds.index("drone")
    noncoop = kept.kinds.index("noncoop")
    # The drone's twin carries its telemetry; the non-cooperative intruder is seen by the
    # stations alone, with their 25 m noise: far less certain.
    assert late[noncoop, 0] > 3 * late[drone, 0], late
    assert np.isnan(kept.sigma[:, 0]).all()  # before the first cycle no twin has been seen


def test_scenario_errors_name_the_field(tmp_path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nduration_s = 10\n[[drones]]\nid = "a"\nroute = [[0, 0, 0]]\ncruise_ms = -1\n')
    with pytest.raises(ScenarioError, match=r"bad.toml: drones.0.cruise_ms"):
        load(bad)
    bad.write_text('name = "x"\nduration_s = 10\n[deconflict]\nt_imminent_s = 2\ncolour = 1\n'
                   '[[drones]]\nid = "a"\nroute = [[0, 0, 0]]\n')
    with pytest.raises(ScenarioError, match="colour"):
        load(bad)
    bad.write_text('name = "x"\nduration_s = 10\n[[drones]]\nid = "a"\nroute = [[0, 0, 0]]\n'
                   '[[intruders]]\nid = "a"\nroute = [[0, 0, 0]]\n')
    with pytest.raises(ScenarioError, match="unique"):
        load(bad)
    bad.write_text("name = [")
    with pytest.raises(ScenarioError, match="bad.toml"):
        load(bad)


def test_daa_export() -> None:
    r = _run(np.stack([straight(-500, 0, 10, 0), straight(30, -300, 0, 6)]), False)
    lines = to_daa(r, "A", ["B"], step_s=1.0).splitlines()
    assert lines[0].split(", ") == ["NAME", "lat", "lon", "alt", "vx", "vy", "vz", "time"]
    assert lines[1].split(", ")[3:] == ["[ft]", "[knot]", "[knot]", "[fpm]", "[s]"]
    assert [ln.split(",")[0] for ln in lines[2:6]] == ["A", "B", "A", "B"]
    a0 = [float(v) for v in lines[2].split(",")[1:]]
    assert a0[3] == pytest.approx(10 / 0.514444, rel=1e-3) and a0[4] == pytest.approx(0, abs=1e-6)
    assert a0[2] == pytest.approx(100 / 0.3048, rel=1e-6) and a0[6] == 0.0
    assert float(lines[4].split(",")[-1]) == pytest.approx(1.0)


def test_daa_export_carries_each_twins_position_sigma_for_daidalus_sum() -> None:
    r = _run(np.stack([straight(-500, 0, 10, 0), straight(30, -300, 0, 6)]), False)
    r.sigma = np.full((2, len(T), 2), np.nan)
    r.sigma[1, 2:] = (12.5, 3.0)  # B's twin from its third sample on; A never had one
    lines = to_daa(r, "A", ["B"], step_s=1.0).splitlines()
    assert lines[0].split(", ")[-4:] == ["s_EW_std", "s_NS_std", "s_EN_std", "sz_std"]
    assert lines[1].split(", ")[-5:] == ["[s]", "[m]", "[m]", "[m]", "[m]"]
    blocks = _daa_blocks("\n".join(lines))
    first, later = blocks[min(blocks)], blocks[sorted(blocks)[-1]]
    assert [f[-4:] for f in first] == [["0.00"] * 4] * 2  # no twin yet: no uncertainty
    assert later[0][-4:] == ["0.00"] * 4 and later[1][-4:] == ["12.50", "12.50", "0.00", "3.00"]
    assert len(blocks[0.0][0]) == 12 and float(blocks[0.0][0][7]) == 0.0  # time is still the 8th column


def _daa_blocks(text: str) -> dict[float, list[list[str]]]:
    blocks: dict[float, list[list[str]]] = {}
    for ln in text.splitlines()[2:]:
        f = [v.strip() for v in ln.split(",")]
        blocks.setdefault(float(f[7]), []).append(f)
    return blocks


def test_daa_ownship_first_from_its_first_sample_even_when_it_starts_later() -> None:
    # A (the ownship) takes off at t = 10 s; B and C fly from t = 0. DAIDALUS takes the
    # first aircraft of each time block as the ownship: every block must open with A.
    a = straight(-500, 0, 10, 0)
    a[T < 10.0] = np.nan
    c = straight(3000, 3000, 0, 1)  # far away and slow: never within the lookahead
    r = Run("hand", False, 1, (47.0, 8.0, 0.0), T, ["B", "A", "C"], ["drone"] * 3,
            np.stack([straight(30, -300, 0, 6), a, c]), {})
    assert daa_traffic(r, "A", 60.0, 50.0) == ["B"]
    blocks = _daa_blocks(to_daa(r, "A", ["B"]))
    assert min(blocks) == pytest.approx(10.0)
    assert all(rows[0][0] == "A" for rows in blocks.values())
    assert {rows[1][0] for rows in blocks.values()} == {"B"}


def test_daa_positions_are_on_daidalus_sphere() -> None:
    # 1,000 m apart on the ground: read back on DAIDALUS's sphere (larcfm GreatCircle,
    # 1852 m per minute of arc) the distance must be the simulated one, not 0.18% short.
    r = _run(np.stack([straight(0, 0, 0, 0), straight(0, 1000, 0, 0)]), False)
    rows = _daa_blocks(to_daa(r, "A", ["B"]))[0.0]
    lat = [float(f[1]) for f in rows]
    assert pytest.approx(DAIDALUS_EARTH_RADIUS_M, abs=1e-3) == 6_366_707.0195
    assert math.radians(lat[1] - lat[0]) * DAIDALUS_EARTH_RADIUS_M == pytest.approx(1000.0, abs=1e-3)
    assert math.radians(lat[1] - lat[0]) * 6_378_137.0 == pytest.approx(1001.8, abs=0.1)  # the old sphere


@pytest.mark.parametrize("name,drones", [("random-100", 100), ("random-500", 500)])
def test_scale_scenarios_load_outside_the_library(name: str, drones: int) -> None:
    """The scale scenarios load with the drones they say, and ``dacm sim library`` (the top
    folder only) does not run them: at 500 drones one evaluation takes about half an hour."""
    from services.sim.evaluate import LIBRARY

    sc = load(LIBRARY / "scale" / f"{name}.toml")
    assert len(sc.drones) == drones and not list(LIBRARY.glob(f"{name}.toml"))


ENCOUNTERS = sorted(p.stem for p in (Path(__file__).parents[1] / "scenarios").glob("*.toml")
                    if not p.stem.startswith(("random-", "ring-")))


@pytest.mark.parametrize("name", ENCOUNTERS)
def test_library_encounters_start_at_least_120_s_before_their_closest_approach(name: str) -> None:
    """Flown without resolution, every loss of separation of a library encounter comes at least
    120 s into the run: the alert and decision leads then measure a decision, not the first
    track (the paper's scenarios started 60 s before it, the lookahead itself). Half-second
    steps and no recorded traffic: only when the scenario's own aircraft meet is asked."""
    sc = load(Path(__file__).parents[1] / "scenarios" / f"{name}.toml")
    flown = run(dataclasses.replace(sc, dt_s=0.5, traffic=[]), False)
    conflicts = [p for p in pairs_of(flown, sc.metrics) if p.los_events]
    assert conflicts or name == "paper-three-heterogeneous", name  # that one converges without a loss
    for p in conflicts:
        assert p.first_los_t is not None and p.t_cpa >= 120.0 - 1.0, (name, p.a, p.b, p.t_cpa)


@pytest.mark.parametrize("seed", [13, 1, 2])
def test_a_noisy_non_cooperative_crossing_is_advised_once_before_the_manoeuvre(seed: int) -> None:
    """The stations' 25 m noise on the intruder moves its predicted miss by tens of metres from
    one second to the next: the advisory, once raised, must hold until the manoeuvre
    (``advisory_distance_m``'s hysteresis), not go clear and come back."""
    sc = dataclasses.replace(load("scenarios/paper-fa-noncooperative.toml"), duration_s=100.0)
    levels = [a["level"] for a in run(sc, seed=seed).alerts if a["drone"] == "delivery"]
    assert levels[:2] == ["advisory", "manoeuvring"], levels
