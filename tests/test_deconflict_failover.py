"""Failover over real processes, during the head-on encounter: the active deconflict killed,
frozen, or its whole group killed, mid-manoeuvre; one of two ingest instances killed while every
station is dual-homed. The drone keeps its separation, its manoeuvre goes on under the new active,
it comes back to its route, and no command from a deposed instance is obeyed
(services/deconflict/failover.py)."""

from __future__ import annotations

import re
import signal
import time

import pytest

from services.common.keys import Keys
from tests.link_rig import Rig
from tests.stack import Stack
from tests.test_e2e_head_on import SEPARATION_M, fly_encounter

DRONE = "e2e-drone"


def process_of(stack: Stack, names: list[str], instance: str) -> str:
    for name in names:
        if re.search(rf'msg="deconflict running".*instance={re.escape(instance)}\b', stack.log(name)):
            return name
    raise AssertionError(f"no process runs instance {instance}")


def active_at_first_reposition(run: dict):
    """(process name, its claim) of the instance that sent the first avoidance, once it has."""
    ev = run["events"]
    first = next((c for c in ev["cmd"] if c.type == "reposition"), None)
    if first is None:
        return None
    claim = next((c for c in ev["claim"] if c.epoch == first.epoch), None)
    assert claim is not None, "the avoidance carried no claimed epoch"
    return process_of(run["stack"], run["deconflicts"], claim.instance), claim


def assert_returned(out: dict) -> None:
    assert out["min_sep"] > SEPARATION_M, f"closest approach {out['min_sep']:.1f} m"
    accepted = {a.id for a in out["ack"] if a.result == "accepted"}
    resumes = [c for c in out["cmd"] if c.type == "resume"]
    assert resumes and resumes[-1].id in accepted, [(c.type, c.epoch) for c in out["cmd"]]
    after = [t for t in out["telemetry"] if t.t > resumes[-1].t + 1.0]
    assert after and all(t.mode == "AUTO" for t in after[-10:])


def at_first_avoidance(sig: int, done: dict, out_of_play: bool):
    """A fault: ``sig`` to the active instance once it has sent the first avoidance, noted in
    ``done`` (its process, its claim, when); ``out_of_play``: it is not expected to live on."""
    def fault(run: dict) -> bool:
        got = None if done else active_at_first_reposition(run)
        if got:
            name, claim = got
            run["stack"].procs[name].send_signal(sig)
            if out_of_play:
                run["gone"].add(name)
            done.update(name=name, claim=claim, t=time.time())
        return bool(got)
    return fault


def beat_gap(out: dict, since: float) -> float:
    """The longest silence of deconflict's heartbeats to the drone after ``since``."""
    times = sorted(b.t for b in out["beat"] if b.t >= since - 1.0)
    return max(b - a for a, b in zip(times, times[1:], strict=False))


@pytest.mark.timeout(240)
def test_sigkill_of_the_active_mid_manoeuvre_the_standby_goes_on(stack: Stack) -> None:
    done: dict = {}
    out = fly_encounter(stack, True, deconflicts=2, fault=at_first_avoidance(signal.SIGKILL, done, True))
    assert done, "no avoidance command: nothing to fail over"
    newer = [c for c in out["claim"] if c.epoch > done["claim"].epoch]
    assert newer, "the standby never claimed the group"
    takeover = newer[0].t - done["t"]
    gap = beat_gap(out, done["t"])
    print(f"SIGKILL of the active: standby active after {takeover:.2f} s, longest heartbeat gap {gap:.2f} s, "
          f"closest approach {out['min_sep']:.1f} m")
    assert takeover <= 1.0 and gap <= 1.0, (takeover, gap)  # the 1 s for a SIGKILL (measured 0.42 s)
    # The manoeuvre went on under the new epoch, and the drone came back to its route.
    assert any(c.epoch == newer[0].epoch for c in out["cmd"] if c.type in ("reposition", "resume"))
    assert_returned(out)
    survivor = next(n for n in out["run"]["deconflicts"] if n != done["name"])
    line = next(ln for ln in stack.log(survivor).splitlines() if "became active" in ln)
    assert f"{DRONE}:" in line and f"{DRONE}:clear" not in line, line  # it took over the manoeuvre
    assert not [a for a in out["alert"] if a.level == "unprotected"], [a.reason for a in out["alert"]]


@pytest.mark.timeout(240)
def test_a_frozen_active_is_deposed_and_its_commands_are_fenced(stack: Stack) -> None:
    done: dict = {}
    freeze = at_first_avoidance(signal.SIGSTOP, done, False)

    def fault(run: dict) -> None:
        if freeze(run):
            return
        if done and "cont" not in done and time.time() > done["t"] + 4.0:
            run["stack"].procs[done["name"]].send_signal(signal.SIGCONT)
            done["cont"] = time.time()
        elif "cont" in done and "probe" not in done:
            # What a deposed active would send if it had not stood down: a validly signed hold
            # under its old epoch. The agent has seen the new epoch and must refuse it.
            stack = run["stack"]
            done["probe"] = Rig.signed(stack, DRONE, "hold", run["command_key"], epoch=done["claim"].epoch)
            stack.session().put(Keys().cmd(DRONE), done["probe"])

    out = fly_encounter(stack, True, deconflicts=2, deconflict_env={"DACM_ZENOH__LEASE_MS": "1000"},
                        fault=fault)
    assert "cont" in done
    newer = [c for c in out["claim"] if c.epoch > done["claim"].epoch]
    assert newer, "the standby never claimed the group"
    takeover = newer[0].t - done["t"]
    print(f"SIGSTOP of the active: standby active after {takeover:.2f} s (lease 1 s)")
    assert takeover <= 2.5, takeover
    # The woken instance stood down; whatever it still sent under its old epoch was refused.
    assert "standing by: a newer epoch holds the group" in stack.log(done["name"])
    results = {a.id: a.result for a in out["ack"]}
    stale = [c for c in out["cmd"] if c.epoch == done["claim"].epoch and c.t > newer[0].t]
    assert stale, "the probe under the old epoch was not seen"
    assert all(results.get(c.id) == "fenced" for c in stale if c.type != "heartbeat"), \
        [(c.type, c.reason, results.get(c.id)) for c in stale]
    assert_returned(out)


@pytest.mark.timeout(240)
def test_a_cold_restart_of_the_whole_group_goes_on_from_the_published_states(stack: Stack) -> None:
    done: dict = {}

    def fault(run: dict) -> None:
        if done or active_at_first_reposition(run) is None:
            return
        for name in run["deconflicts"]:
            run["stack"].procs[name].send_signal(signal.SIGKILL)
            run["gone"].add(name)
        run["stack"].start("deconflict-new", "deconflict")
        done["t"] = time.time()

    out = fly_encounter(stack, True, deconflicts=2, fault=fault)
    assert done
    line = next(ln for ln in stack.log("deconflict-new").splitlines() if "became active" in ln)
    assert re.search(r"drones_restored=[1-9]", line) and f"{DRONE}:clear" not in line, line
    assert_returned(out)
    # Nobody judged the drone while the whole group was down: the api said so, and it ended.
    levels = [a.level for a in out["alert"] if a.t > done["t"] - 1]
    assert "unprotected" in levels and levels.index("protected") > levels.index("unprotected"), levels


@pytest.mark.timeout(240)
def test_one_of_two_ingests_killed_with_dual_homed_stations_loses_nothing(stack: Stack) -> None:
    """Each station sends every datagram to both ingest instances: the tracker fuses each report
    once (a copy of a time step already fused is refused), and losing one instance mid-manoeuvre
    costs neither the picture nor the drone's protection."""
    done: dict = {}

    def fault(run: dict) -> None:
        if not done and any(c.type == "reposition" for c in run["events"]["cmd"]):
            name = run["ingests"][0]
            run["stack"].procs[name].send_signal(signal.SIGKILL)
            run["gone"].add(name)
            done["t"] = time.time()

    out = fly_encounter(stack, True, fault=fault, ingests=2)
    assert done
    assert_returned(out)
    assert not [a for a in out["alert"] if a.level == "unprotected"], [a.reason for a in out["alert"]]
    print(f"one of two ingests killed mid-manoeuvre: closest approach {out['min_sep']:.1f} m, no unprotected")
