"""Command authentication, the link agent's gate, and the MAVLink translation."""

from __future__ import annotations

import math

import msgspec
import pytest

from services.common.auth import command_seq, drone_key, sign, verify
from services.common.autopilots import ARDUCOPTER, ARDUPLANE, PX4
from services.common.mavlink import mavlink
from services.common.schemas import Command
from services.drone_link.agent import CommandGate, DeadMan
from services.drone_link.translate import plan_for

KEY = drone_key("master-secret", "d1")


def cmd(**kw) -> Command:
    t = kw.pop("t", 100.0)
    base = dict(id="c1", drone="d1", seq=command_seq(t), t=t, expires=t + 5.0, type="reposition",
                lat=47.4, lon=8.5, alt_m=610.0, speed_ms=12.0)
    base.update(kw)
    return sign(Command(**base), KEY)


def test_keys_are_per_drone_and_registration_and_need_a_secret() -> None:
    assert drone_key("m", "d1") != drone_key("m", "d2")
    assert drone_key("m", "d1") != drone_key("n", "d1")
    # The same id registered again (deleted, then taken by another operator): another key.
    assert drone_key("m", "d1", "reg-a") != drone_key("m", "d1", "reg-b")
    with pytest.raises(ValueError, match="command_secret"):
        drone_key("", "d1")


def test_tag_covers_every_field() -> None:
    good = cmd()
    assert verify(good, KEY)
    for field, value in [("lat", 47.41), ("alt_m", 500.0), ("expires", 1e12), ("seq", 11),
                         ("safe_state", "rtl"), ("safe_after_s", 9.0),
                         ("type", "hold"), ("drone", "d2"), ("waypoint", 3)]:
        assert not verify(msgspec.structs.replace(good, **{field: value}), KEY), field
    assert not verify(good, drone_key("master-secret", "d2"))


def test_gate_refuses_forged_expired_and_replayed() -> None:
    gate = CommandGate("d1", KEY)
    assert gate.check(cmd(), now=101.0) is None
    assert gate.check(cmd(), now=101.0) == "replayed"  # same seq again
    assert gate.check(cmd(t=99.9), now=101.0) == "replayed"
    forged = msgspec.structs.replace(cmd(t=100.2), lat=10.0)
    assert gate.check(forged, now=101.0) == "bad_tag"
    assert gate.check(cmd(t=100.3, drone="d2"), now=101.0) == "bad_tag"
    assert gate.check(cmd(t=100.4), now=106.0) == "expired"
    assert gate.check(cmd(t=100.5), now=102.0) is None


def test_a_far_future_seq_is_refused_and_not_remembered() -> None:
    """The poisoning found: one validly signed command with seq 2**62 made every later one
    'replayed' until a restart (closest approach 0.7 m, status protected throughout)."""
    gate = CommandGate("d1", KEY)
    assert gate.check(cmd(seq=2**62), now=100.5) == "future"        # seq is not its time
    assert gate.check(cmd(t=1e9, expires=1e9 + 5), now=100.5) == "future"  # stamped years ahead
    assert gate.check(cmd(t=102.0), now=100.5) is None               # within the skew: fine
    assert gate.check(cmd(t=102.1), now=100.6) is None               # and later ones still pass


def test_heartbeats_and_commands_have_a_guard_each() -> None:
    """They come on two keys: a heartbeat overtaking a command must not make it 'replayed'."""
    gate = CommandGate("d1", KEY)
    assert gate.check(cmd(t=100.2, type="heartbeat"), now=100.3) is None
    assert gate.check(cmd(t=100.1), now=100.3) is None
    assert gate.check(cmd(t=100.1, type="heartbeat"), now=100.3) == "replayed"


def test_the_replay_guard_survives_a_restart() -> None:
    """A restarted agent starts its guard at its own start: what was captured before is old."""
    captured = cmd(t=100.0)
    assert CommandGate("d1", KEY).check(captured, now=100.5) is None
    restarted = CommandGate("d1", KEY, started=102.0)
    assert restarted.check(captured, now=102.1) == "replayed"        # within its TTL, still refused
    assert restarted.check(cmd(t=102.2), now=102.3) is None


def test_the_dead_mans_switch_trips_once_while_flying_and_rearms_on_a_heartbeat() -> None:
    dm = DeadMan("hold", 5.0)
    assert not dm.due(100.0, flying=True)          # never heard a heartbeat: not armed
    assert dm.beat(100.0, "rtl", 3.0) == 0.0
    assert not dm.due(102.9, flying=True)
    assert not dm.due(104.0, flying=False)         # on the ground: nothing to do
    assert dm.due(104.0, flying=True) and dm.safe_state == "rtl"
    assert not dm.due(105.0, flying=True)          # once
    assert dm.beat(106.0, "rtl", 3.0) == 2.0       # heartbeats again: it had been tripped 2 s
    assert not dm.due(108.0, flying=True)


def test_hold_on_ardupilot_is_guided_at_the_current_point_not_loiter() -> None:
    """LOITER follows the pilot's throttle: with no pilot the SITL copter sank 18 m in 8 s."""
    from services.common.schemas import Telemetry

    here = Telemetry(t=1.0, drone="d1", lat=47.4, lon=8.5, alt_m=630.0, ve=0, vn=0, vu=0, armed=True,
                     relative_alt_m=30.0)
    (step,) = plan_for(cmd(type="hold"), ARDUCOPTER, here, airborne=True).steps
    assert step.command == mavlink.MAV_CMD_DO_REPOSITION
    assert step.params[4:] == (474000000, 85000000, 630.0)
    assert plan_for(cmd(type="hold"), ARDUCOPTER, here, airborne=False).steps[0].params[1] == 5


def test_reposition_is_a_command_int_do_reposition_switching_to_guided() -> None:
    plan = plan_for(cmd(), ARDUCOPTER)
    (step,) = plan.steps
    assert step.command == mavlink.MAV_CMD_DO_REPOSITION and step.as_int
    speed, flags, _, yaw, x, y, z = step.params
    assert speed == 12.0 and flags == mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
    assert math.isnan(yaw) and (x, y, z) == (474000000, 85000000, 610.0)
    assert step.frame == mavlink.MAV_FRAME_GLOBAL_INT
    assert plan.expect_mode == "GUIDED"
    assert plan_for(cmd(), PX4).expect_mode == "HOLD"  # PX4 flies a reposition in Hold
    with pytest.raises(ValueError):
        plan_for(cmd(lat=95.0), ARDUCOPTER)


def test_resume_jumps_to_the_mission_item_then_auto() -> None:
    plan = plan_for(cmd(type="resume", waypoint=2), ARDUCOPTER)
    jump, mode = plan.steps
    assert jump.command == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT and jump.params[0] == 3
    assert mode.command == mavlink.MAV_CMD_DO_SET_MODE and mode.params[1] == 3  # AUTO
    assert plan.expect_mode == "AUTO" and plan.expect_item == 3
    px4 = plan_for(cmd(type="resume", waypoint=2), PX4)
    assert px4.steps[0].params[0] == 2  # no home item on PX4
    assert px4.steps[1].params[1:3] == (4, 4)  # main AUTO, sub MISSION
    with pytest.raises(ValueError):
        plan_for(cmd(type="resume", waypoint=-1), ARDUCOPTER)


def test_hold_by_family() -> None:
    assert plan_for(cmd(type="hold"), ARDUCOPTER).steps[0].params[1] == 5  # LOITER
    assert plan_for(cmd(type="hold"), ARDUPLANE).steps[0].params[1] == 12  # Plane LOITER
    assert plan_for(cmd(type="hold"), PX4).steps[0].params[1:3] == (4, 3)  # AUTO.LOITER


def test_altitude_speed_rtl_and_arm() -> None:
    from services.common.schemas import Telemetry

    here = Telemetry(t=1, drone="d1", lat=47.1, lon=8.2, alt_m=600, ve=0, vn=0, vu=0)
    with pytest.raises(ValueError, match="telemetry"):
        plan_for(cmd(type="altitude", alt_m=650), ARDUCOPTER)
    (alt,) = plan_for(cmd(type="altitude", alt_m=650), ARDUCOPTER, here).steps
    assert alt.command == mavlink.MAV_CMD_DO_REPOSITION and alt.params[4:] == (471000000, 82000000, 650)
    (speed,) = plan_for(cmd(type="speed", speed_ms=7.5), ARDUCOPTER).steps
    assert speed.command == mavlink.MAV_CMD_DO_CHANGE_SPEED and speed.params[:2] == (1, 7.5)
    with pytest.raises(ValueError, match="positive"):
        plan_for(cmd(type="speed", speed_ms=0.0), ARDUCOPTER)
    rtl = plan_for(cmd(type="rtl"), ARDUCOPTER)
    assert rtl.steps[0].command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH and rtl.expect_mode == "RTL"
    arm = plan_for(cmd(type="arm"), ARDUCOPTER)
    assert arm.steps[0].retry_rejected and arm.expect_armed is True


def test_families_round_trip_their_mode_numbers() -> None:
    for family in (ARDUCOPTER, ARDUPLANE, PX4):
        for name, value in family.modes.items():
            assert family.mode_name(value) == name
            _, p2, p3 = family.set_mode_params(name)
            assert family.mode_from_params(p2, p3) == value
