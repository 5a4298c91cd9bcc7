"""Every command through the link agent to simulated ArduCopter, ArduPlane and PX4
autopilots over real MAVLink 2 (UDP and TCP): lifecycle, effects, signing, missions."""

from __future__ import annotations

import math
import signal
import threading
import time

import pytest

from services.common.geodesy import haversine_m
from services.common.mavlink import connect, mavlink
from services.common.schemas import Alert, LinkState
from tests.link_rig import Rig, flown_speed
from tests.stack import Stack, next_of


@pytest.fixture
def rig_factory(stack: Stack):
    rigs = []

    def make(**kw) -> Rig:
        rig = Rig(stack, **kw)
        rigs.append(rig)
        return rig

    yield make
    for rig in rigs:
        rig.close()


@pytest.mark.timeout(150)
def test_every_command_on_arducopter(rig_factory) -> None:
    """Each command, answered as ArduCopter SITL answered it (the drone-link issue)."""
    rig = rig_factory(vehicle=["--prearm", "4"])
    assert rig.wait_connected().autopilot == "arducopter"
    arm = rig.send("arm")
    ack = rig.result(arm, 20)
    assert ack.result == "accepted" and ack.attempts >= 2, ack  # refused by pre-arm, retried
    assert ack.t >= rig.vehicle_started + 4.0  # and armed only once the pre-arm time was over
    # On the ground a reposition is refused (GUIDED needs a takeoff first), as in SITL.
    grounded = rig.result(rig.send("reposition", lat=47.4004, lon=8.5, alt_m=605.0, speed_ms=6.0))
    assert grounded.result == "failed" and "DO_REPOSITION" in grounded.detail, grounded
    up = rig.result(rig.send("takeoff", alt_m=620.0), 40)
    assert up.result == "accepted", up
    assert rig.telemetry(5, lambda t: t.t >= up.t).alt_m >= 619.0
    # The speed asked is the speed flown (ArduCopter ignores DO_REPOSITION's param1: the agent
    # follows it with DO_CHANGE_SPEED), within 10%.
    r = rig.result(rig.send("reposition", lat=47.4020, lon=8.5, alt_m=620.0, speed_ms=6.0))
    assert r.result == "accepted", r
    speeds = flown_speed(rig, (47.4020, 8.5), 12)[8:]
    assert speeds and all(5.4 <= v <= 6.6 for v in speeds), speeds
    # An altitude change keeps the horizontal target: the drone goes on to 47.4020.
    assert rig.result(rig.send("altitude", alt_m=630.0)).result == "accepted"
    there = rig.telemetry(40, lambda t: abs(t.lat - 47.4020) < 2e-5 and abs(t.alt_m - 630.0) < 0.5)
    assert there.mode == "GUIDED"
    assert rig.result(rig.send("speed", speed_ms=4.0)).result == "accepted"
    refused = rig.result(rig.send("speed", speed_ms=0.0))
    assert refused.result == "unsupported" and "hold" in refused.detail
    assert rig.result(rig.send("hold")).result == "accepted"
    # In the air, hold is GUIDED at the point where the drone is (LOITER would follow a
    # pilot's throttle stick and sink with none: see translate.plan_for).
    held = rig.telemetry(10, lambda t: t.mode == "GUIDED" and math.hypot(t.ve, t.vn) < 0.3)
    assert abs(held.alt_m - 630.0) < 1.0
    resume = rig.result(rig.send("resume", waypoint=1, speed_ms=5.0))
    assert resume.result == "accepted", resume
    tel = rig.telemetry(5, lambda t: t.mode == "AUTO" and t.mission_item == 3)
    # The speed is kept after the change to AUTO (a mode change resets it on ArduCopter).
    speeds = flown_speed(rig, (47.4, 8.503), 8)[6:]
    assert speeds and all(4.5 <= v <= 5.5 for v in speeds), speeds
    interim = rig.send("hold")
    first = rig.result(interim, final=False)
    assert first.result == "acknowledged"  # acked, effect not yet seen: not a success yet
    assert rig.result(interim).result == "accepted"
    assert tel.battery_pct >= 0 and tel.battery_v > 13
    assert rig.result(rig.send("rtl")).result == "accepted"
    rig.telemetry(5, lambda t: t.mode == "RTL")
    assert rig.result(rig.send("land")).result == "accepted"
    rig.telemetry(5, lambda t: t.mode == "LAND" and t.vu < -0.5)


@pytest.mark.timeout(90)
def test_mission_upload_then_takeoff_into_a_waypoint(rig_factory) -> None:
    route = "47.41,8.5,600;47.41,8.51,600;47.42,8.51,620"
    rig = rig_factory(link=["--upload-route", route])
    rig.wait_connected()
    # The booting autopilot refuses the first upload (MAV_MISSION_NO_SPACE); it is retried.
    state = next_of(rig.link, LinkState, 15, where=lambda s: s.mission == "ok")
    assert "mission upload failed; retrying" in rig.stack.log("link")
    assert "MAV_MISSION_NO_SPACE" in rig.stack.log("link") and state.mission_detail == ""
    up = rig.result(rig.send("takeoff", alt_m=610.0, waypoint=2), 40)
    assert up.result == "accepted", up
    # It flies towards the uploaded third point (item 4: home, takeoff, then the route).
    first = rig.telemetry(5, lambda t: t.mode == "AUTO" and t.mission_item == 4)
    later = rig.telemetry(15, lambda t: t.t > first.t + 5)
    d0 = float(haversine_m(first.lat, first.lon, 47.42, 8.51))
    d1 = float(haversine_m(later.lat, later.lon, 47.42, 8.51))
    assert d1 < d0 - 30
    bad = rig.result(rig.send("resume", waypoint=7))
    assert bad.result == "denied" and "SET_MISSION_CURRENT" in bad.detail


@pytest.mark.timeout(90)
def test_px4_conventions(rig_factory) -> None:
    rig = rig_factory(vehicle=["--autopilot", "px4"])
    assert rig.wait_connected().autopilot == "px4"
    up = rig.result(rig.send("takeoff", alt_m=610.0), 40)  # arm, NAV_TAKEOFF (AMSL)
    assert up.result == "accepted", up
    r = rig.result(rig.send("reposition", lat=47.4003, lon=8.5, alt_m=612.0, speed_ms=4.0))
    assert r.result == "accepted", r
    rig.telemetry(20, lambda t: t.mode == "HOLD" and abs(t.lat - 47.4003) < 2e-5)
    assert rig.result(rig.send("resume", waypoint=0)).result == "accepted"
    rig.telemetry(5, lambda t: t.mode == "MISSION" and t.mission_item == 1)
    assert rig.result(rig.send("hold")).result == "accepted"
    assert rig.result(rig.send("rtl")).result == "accepted"
    rig.telemetry(5, lambda t: t.mode == "RTL")
    assert rig.result(rig.send("land")).result == "accepted"


@pytest.mark.timeout(90)
def test_fixed_wing_circles_its_target_and_never_stalls(rig_factory) -> None:
    rig = rig_factory(vehicle=["--fixed-wing", "--speed", "18", "--airborne"])
    assert rig.wait_connected().autopilot == "arduplane"
    assert rig.result(rig.send("arm")).result == "accepted"
    assert rig.result(rig.send("reposition", lat=47.401, lon=8.5, alt_m=620.0)).result == "accepted"
    samples = []
    since = time.time()
    deadline = since + 25
    while time.time() < deadline:
        t = rig.telemetry(5)
        if t.t > since:  # not what was queued before the reposition
            samples.append(t)
    assert all(t.mode == "GUIDED" for t in samples[-5:]), [t.mode for t in samples[-5:]]
    speeds = [math.hypot(t.ve, t.vn) for t in samples[3:]]
    assert min(speeds) > 11.0, speeds  # at or above its minimum speed
    dists = [float(haversine_m(t.lat, t.lon, 47.401, 8.5)) for t in samples[-20:]]
    assert max(dists) < 150.0 and min(dists) > 20.0, dists  # it circles, it cannot hover


@pytest.mark.timeout(90)
def test_signing_on_both_sides(rig_factory, stack: Stack) -> None:
    key = "ab" * 32
    rig = rig_factory(vehicle=["--signing-key", key], link=["--signing-key", key])
    rig.wait_connected()
    assert rig.result(rig.send("arm")).result == "accepted"
    assert rig.result(rig.send("hold")).result == "accepted"


@pytest.mark.timeout(90)
@pytest.mark.parametrize("link_key", [None, "cd" * 32])
def test_unsigned_or_wrongly_signed_commands_do_not_reach_a_signing_autopilot(
        rig_factory, link_key: str | None) -> None:
    rig = rig_factory(vehicle=["--signing-key", "ab" * 32],
                      link=["--signing-key", link_key] if link_key else [])
    if link_key is None:
        rig.wait_connected()  # it hears the signed heartbeats...
        r = rig.result(rig.send("arm"), 15)
        assert r.result == "timeout"  # ...but its unsigned commands are dropped
    else:
        with pytest.raises(AssertionError):
            rig.wait_connected(5)  # bad signatures both ways: never connected
        assert rig.result(rig.send("arm"), 15).result == "link_down"


@pytest.mark.timeout(60)
def test_an_ack_without_effect_is_not_success(rig_factory, stack: Stack) -> None:
    """An autopilot that acknowledges everything but never changes mode."""
    rig = rig_factory(start_vehicle=False)
    liar = connect(rig.vehicle_uri, 1, 1)
    done = threading.Event()

    def autopilot() -> None:
        last = 0.0
        while not done.is_set():
            if time.time() - last > 0.5:
                liar.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                        mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | 128, 0, 0)
                last = time.time()
            msg = liar.recv_match(blocking=True, timeout=0.1)
            if msg is not None and msg.get_type() in ("COMMAND_LONG", "COMMAND_INT"):
                liar.mav.command_ack_send(msg.command, mavlink.MAV_RESULT_ACCEPTED)

    thread = threading.Thread(target=autopilot, daemon=True)
    thread.start()
    try:
        rig.wait_connected()
        r = rig.result(rig.send("hold"), 10)
    finally:
        done.set()
        thread.join()
        liar.close()
    assert r.result == "failed" and "not in effect" in r.detail and "LOITER" in r.detail


@pytest.mark.timeout(90)
def test_link_loss_alert_within_3s_and_recovery_over_tcp(rig_factory, stack: Stack) -> None:
    rig = rig_factory(transport="tcp")
    rig.wait_connected()
    rig.telemetry(5)
    stack.stop("vehicle", signal.SIGKILL)
    t_kill = time.time()
    lost = next_of(rig.alerts, Alert, 6.0, where=lambda a: a.level == "link_lost")
    assert lost.t - t_kill < 3.0 and lost.region == "n47e008"  # raised within 3 s
    rig.start_vehicle()
    back = next_of(rig.alerts, Alert, 20.0, where=lambda a: a.level == "link_restored")
    assert back.t > lost.t
    rig.wait_connected(5)
    assert rig.result(rig.send("arm")).result == "accepted"


@pytest.mark.timeout(60)
def test_a_newer_motion_command_supersedes_a_queued_one(rig_factory) -> None:
    rig = rig_factory(vehicle=["--airborne"])
    rig.wait_connected()
    assert rig.result(rig.send("arm")).result == "accepted"
    cmds = [rig.send("reposition", lat=47.4 + 0.0001 * i, lon=8.5, alt_m=600.0) for i in range(1, 6)]
    results = [rig.result(c) for c in cmds]
    assert results[-1].result == "accepted" and results[-1].detail == ""
    assert {r.result for r in results[:-1]} <= {"accepted", "superseded"}
    assert any(r.result == "superseded" or "superseded" in r.detail for r in results[:-1])
