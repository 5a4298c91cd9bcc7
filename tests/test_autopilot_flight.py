"""A whole flight through the link agent, as the drone-link issue asks it of a real autopilot:
take off, fly the route, an avoidance at a commanded speed the drone flies (within 10%), a
30 s hold losing under 2 m, an autopilot reboot mid-flight (the mission uploaded again, the
drone put back where it was, no position at 0,0 ever published), back to the route, and land.
Against the simulated ArduCopter here; tests/test_ardupilot_sitl.py runs the same flight
against ArduPilot SITL where one is built."""

from __future__ import annotations

import math
import signal
import time

import pytest

from services.common.schemas import Alert, LinkState, Telemetry, decode
from tests.link_rig import Rig, flown_speed
from tests.stack import Stack, next_of

ROUTE = "47.4,8.5,620;47.4,8.503,620;47.402,8.503,620;47.402,8.5,620"


def fly_whole_flight(rig: Rig, reboot, keeps_flying: bool = True) -> dict:
    """The flight; ``reboot()`` restarts the autopilot. ``keeps_flying``: the autopilot goes on
    flying through its reboot (the simulator holds; a real copter's motors stop, so against SITL
    it is taken off again instead of restored). Returns what was measured."""
    seen: list[Telemetry] = []

    def tel(timeout: float = 10.0, where=lambda t: True) -> Telemetry:
        def keep(t: Telemetry) -> bool:
            seen.append(t)
            return where(t)
        return rig.telemetry(timeout, keep)

    rig.wait_connected(20)
    next_of(rig.link, LinkState, 20, where=lambda s: s.mission == "ok")
    up = rig.result(rig.send("takeoff", alt_m=620.0, waypoint=0), 60)
    assert up.result == "accepted", up
    tel(10, lambda t: t.mode == "AUTO" and t.alt_m > 619.0)
    # The avoidance: a reposition at 6 m/s, flown at 6 m/s.
    avoid = rig.result(rig.send("reposition", lat=47.3985, lon=8.5015, alt_m=620.0, speed_ms=6.0))
    assert avoid.result == "accepted", avoid
    speeds = flown_speed(rig, (47.3985, 8.5015), 14)[8:]
    assert speeds and all(5.4 <= v <= 6.6 for v in speeds), speeds
    print(f"avoidance at 6.0 m/s flown at {min(speeds):.2f}..{max(speeds):.2f} m/s ({len(speeds)} samples)")
    # Hold 30 s: position and altitude kept.
    hold = rig.result(rig.send("hold"))
    assert hold.result == "accepted", hold
    start = tel(10, lambda t: t.t > hold.t and math.hypot(t.ve, t.vn) < 0.3)  # at rest (from 6 m/s)
    end = start.t + 30.0
    lowest = start.alt_m
    while time.time() < end:
        lowest = min(lowest, tel(5).alt_m)
    held = tel(5)
    moved = math.hypot(held.lat - start.lat, (held.lon - start.lon) * math.cos(math.radians(47.4))) * 111_195
    # Reboot mid-flight: the mission again, the hold point again, never a position at 0,0.
    t_reboot = time.time()
    reboot()
    rebooted = next_of(rig.alerts, Alert, 20, where=lambda a: a.level == "rebooted")
    state = next_of(rig.link, LinkState, 20, where=lambda s: s.reboots == 1 and s.mission == "ok")
    print(f"reboot seen after {rebooted.t - t_reboot:.1f} s, mission back after {state.t - t_reboot:.1f} s")
    if keeps_flying:
        restored = rig.result_of(lambda a: a.id.startswith("restore-"), 20, name="the restore")
        assert restored.result == "accepted", restored
        back = rig.result(rig.send("resume", waypoint=2), 15)
    else:
        next_of(rig.link, LinkState, 60, where=lambda s: not s.airborne)
        back = rig.result(rig.send("takeoff", alt_m=620.0, waypoint=2), 90)
    assert back.result == "accepted", back
    tel(10, lambda t: t.mode == "AUTO" and t.mission_item == 4)
    down = rig.result(rig.send("land"))
    assert down.result == "accepted", down
    landed = next_of(rig.link, LinkState, 60, where=lambda s: not s.airborne and not s.armed)
    seen += drain_telemetry(rig)
    return dict(lowest=lowest, start=start, held=held, moved=moved, rebooted=rebooted, state=state,
                landed=landed, seen=seen)


def drain_telemetry(rig: Rig) -> list[Telemetry]:
    out = []
    while not rig.tel.empty():
        _key, payload, *_ = rig.tel.get_nowait()
        out.append(decode(payload, Telemetry))
    return out


@pytest.mark.timeout(240)
def test_a_whole_flight_on_the_simulated_arducopter(stack: Stack) -> None:
    rig = Rig(stack, link=["--upload-route", ROUTE])
    try:
        got = fly_whole_flight(rig, lambda: stack.procs["vehicle"].send_signal(signal.SIGUSR2))
    finally:
        rig.close()
    assert got["start"].alt_m - got["lowest"] < 2.0, (got["start"].alt_m, got["lowest"])
    assert got["moved"] < 2.0, got["moved"]
    print(f"30 s hold: {got['start'].alt_m - got['lowest']:.2f} m of altitude lost, {got['moved']:.2f} m moved")
    assert "rebooted" in got["rebooted"].reason and "then reposition" in got["rebooted"].reason
    assert all(abs(t.lat) > 1 and abs(t.lon) > 1 for t in got["seen"]), "a position at 0,0 was published"
    assert "lat 0, lon 0" in stack.log("link")  # there were some, refused
    assert got["state"].reboots == 1
    log = stack.log("link")
    assert log.count("mission uploaded") >= 2  # at link-up and after the reboot
