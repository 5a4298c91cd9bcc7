"""Live and fast time agree: the same scenario through the whole distributed stack
(real processes, zenoh, MAVLink, REST) and through the cores in-process."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from services.sim.fasttime import run
from services.sim.live import LiveUnsupported, check, run_live
from services.sim.metrics import pairs_of
from services.sim.scenarios import load

SCENARIO = Path(__file__).parent / "scenarios" / "live-head-on.toml"


def test_live_and_fast_time_agree_on_every_pair_losing_separation(tmp_path) -> None:
    sc = load(SCENARIO)
    live: dict[bool, object] = {}
    errors: list[BaseException] = []

    def fly(resolution: bool) -> None:
        try:
            live[resolution] = run_live(sc, resolution, tmp_path / f"r{int(resolution)}")
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=fly, args=(r,)) for r in (True, False)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=240)
    assert not errors, errors
    for resolution in (True, False):
        fast = {(p.a, p.b): p.los_events > 0 for p in pairs_of(run(sc, resolution), sc.metrics)}
        real = {(p.a, p.b): p.los_events > 0 for p in pairs_of(live[resolution], sc.metrics)}
        assert real == fast, (resolution, real, fast)
    # Both outcomes are exercised: the head-on pair loses separation only without resolution.
    head_on = ("g1", "g2")
    assert {(p.a, p.b): p.los_events for p in pairs_of(live[False], sc.metrics)}[head_on] == 1
    assert {(p.a, p.b): p.los_events for p in pairs_of(live[True], sc.metrics)}[head_on] == 0
    # The live deconflict really alerted and commanded the drones.
    assert any(a["level"] == "manoeuvring" for a in live[True].alerts)
    assert any(c["type"] == "reposition" for c in live[True].commands)


def test_live_mode_refuses_what_it_cannot_fly(tmp_path) -> None:
    f = tmp_path / "two-stations.toml"
    f.write_text('name = "z"\nduration_s = 10\n[[drones]]\nid = "a"\nroute = [[0, 0, 100]]\n'
                 '[[stations]]\nid = "s1"\n[[stations]]\nid = "s2"\nrate_hz = 2\n')
    with pytest.raises(LiveUnsupported, match="one rate"):
        check(load(f))
    check(load(Path(__file__).parents[1] / "scenarios" / "paper-two-drones-manned.toml"))  # replay: fine
