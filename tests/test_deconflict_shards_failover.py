"""A deconflict shard's active killed mid-manoeuvre over real processes: the encounter of
tests/test_deconflict_shards_live.py (two drones head-on across the border of two shards, each
an active and a standby), with the west shard's active SIGKILLed at d1's first avoidance. Its
standby claims the shard within 1 s, takes the manoeuvre over from the published state, and
the drones are still decided once, kept apart and handed over (a file of its own, so that it
runs beside the other on another worker)."""

from __future__ import annotations

import re
import signal
import time

import pytest

from api.bridge import DECONFLICT_SILENT_S
from tests.netns import longest_gap
from tests.stack import Stack
from tests.test_deconflict_shards_live import (
    WEST,
    assert_decided_together,
    assert_handed_over,
    fly_across,
    instance_of,
)


@pytest.mark.timeout(300)
def test_the_standby_of_a_shard_goes_on_with_the_manoeuvre_after_its_active_is_killed(stack: Stack) -> None:
    done: dict = {}

    def fault(run: dict) -> None:
        if done:
            return
        first = next((c for c in run["events"]["cmd"] if c.drone == "d1" and c.type == "reposition"), None)
        if first is None:
            return
        claims = [c for c in run["events"]["claim"] if c.group == WEST]
        holder = claims[-1].instance
        name = next(n for n in run["names"]["west"] if instance_of(run["stack"], n) == holder)
        run["stack"].procs[name].send_signal(signal.SIGKILL)
        run["gone"].add(name)
        done.update(name=name, t=time.time(), epoch=claims[-1].epoch)

    out = fly_across(stack, fault=fault)
    assert done, "d1 never avoided"
    newer = [c for c in out["claim"] if c.group == WEST and c.epoch > done["epoch"]]
    assert newer, "the west standby never claimed its shard"
    takeover = newer[0].t - done["t"]
    print(f"SIGKILL of the west active: its standby active after {takeover:.2f} s")
    assert takeover <= 1.0, takeover
    # The longest a drone went unjudged across the kill, as the api's watchdog sees it (the
    # statuses of every instance): within its tolerance, or it alerts ``unprotected``.
    for drone in ("d1", "d2"):
        judged = sorted(p.t for p in out["prot"] if drone in p.protected or drone in p.unprotected)
        gap = longest_gap(judged, done["t"] - 1.0, done["t"] + 3.0)
        print(f"{drone}: longest time unjudged across the kill {gap:.2f} s")
        assert gap <= DECONFLICT_SILENT_S, (drone, gap)
    assert_decided_together(out)
    survivor = next(n for n in out["run"]["names"]["west"] if n != done["name"])
    line = next(ln for ln in stack.log(survivor).splitlines() if "became active" in ln)
    assert re.search(r"d1:(manoeuvring|returning)", line), line  # it took the manoeuvre over
    assert_handed_over(out, stack)
