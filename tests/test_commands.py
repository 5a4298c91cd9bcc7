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
    plan = plan_for(cmd(type="hold"), ARDUCOPTER, here, airborne=True)
    (step,) = plan.steps
    assert step.command == mavlink.MAV_CMD_DO_REPOSITION
    assert step.params[4:] == (474000000, 85000000, 630.0)
    # Its effect check watches the altitude it must keep, and the autopilot's target.
    assert plan.expect_alt_m == 630.0 and plan.expect_target == (47.4, 8.5, 630.0)
    assert plan_for(cmd(type="hold"), ARDUCOPTER, here, airborne=False).steps[0].params[1] == 5


def test_reposition_is_a_command_int_do_reposition_switching_to_guided() -> None:
    plan = plan_for(cmd(), ARDUCOPTER)
    step, speed_step = plan.steps
    assert step.command == mavlink.MAV_CMD_DO_REPOSITION and step.as_int
    speed, flags, _, yaw, x, y, z = step.params
    assert speed == 12.0 and flags == mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
    assert math.isnan(yaw) and (x, y, z) == (474000000, 85000000, 610.0)
    assert step.frame == mavlink.MAV_FRAME_GLOBAL_INT
    # ArduCopter ignores param1: the speed follows as DO_CHANGE_SPEED, once GUIDED is in.
    assert speed_step.command == mavlink.MAV_CMD_DO_CHANGE_SPEED and speed_step.params[:2] == (1, 12.0)
    assert plan.expect_mode == "GUIDED" and plan.expect_target == (47.4, 8.5, 610.0)
    assert plan.speed_ms == 12.0
    px4 = plan_for(cmd(), PX4)
    assert px4.expect_mode == "HOLD" and len(px4.steps) == 1  # PX4 reads param1, flies it in Hold
    with pytest.raises(ValueError):
        plan_for(cmd(lat=95.0), ARDUCOPTER)


def test_resume_jumps_to_the_mission_item_then_auto() -> None:
    plan = plan_for(cmd(type="resume", waypoint=2), ARDUCOPTER)
    jump, mode, speed = plan.steps  # the command's speed (12) follows the mode change
    # Items: 0 home, 1 takeoff, so route point 2 is item 4.
    assert jump.command == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT and jump.params[0] == 4
    assert mode.command == mavlink.MAV_CMD_DO_SET_MODE and mode.params[1] == 3  # AUTO
    assert speed.command == mavlink.MAV_CMD_DO_CHANGE_SPEED
    assert plan.expect_mode == "AUTO" and plan.expect_item == 4
    px4 = plan_for(cmd(type="resume", waypoint=2), PX4)
    assert px4.steps[0].params[0] == 3  # no home item on PX4: 0 is its takeoff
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
        plan_for(cmd(type="altitude", alt_m=650, speed_ms=0), ARDUCOPTER)
    (alt,) = plan_for(cmd(type="altitude", alt_m=650, speed_ms=0), ARDUCOPTER, here).steps
    assert alt.command == mavlink.MAV_CMD_DO_REPOSITION and alt.params[4:] == (471000000, 82000000, 650)
    # In transit, an altitude change keeps the horizontal target (it used to stop the drone).
    (alt,) = plan_for(cmd(type="altitude", alt_m=650, speed_ms=0), ARDUCOPTER, here,
                      target=(47.2, 8.3, 600.0)).steps
    assert alt.params[4:] == (472000000, 83000000, 650)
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


def test_takeoff_by_family() -> None:
    """ArduCopter: GUIDED, arm, NAV_TAKEOFF (height above home, GLOBAL_RELATIVE_ALT), then wait
    for the altitude, then the route; PX4: arm, NAV_TAKEOFF with an AMSL altitude."""
    from services.common.schemas import Telemetry

    ground = Telemetry(t=1, drone="d1", lat=47.1, lon=8.2, alt_m=500, ve=0, vn=0, vu=0, relative_alt_m=0)
    plan = plan_for(cmd(type="takeoff", alt_m=530, waypoint=0), ARDUCOPTER, ground)
    mode, arm, takeoff, wait, jump, auto = plan.steps
    assert mode.params[1] == 4 and arm.retry_rejected  # GUIDED, arming retried through pre-arm
    assert takeoff.command == mavlink.MAV_CMD_NAV_TAKEOFF and takeoff.params[6] == 30
    assert takeoff.frame == mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT
    assert wait.wait_alt_m == 529.0 and jump.params[0] == 2 and auto.params[1] == 3
    assert plan.expect_item == 2 and plan.expect_mode == "AUTO"
    arm, takeoff, wait = plan_for(cmd(type="takeoff", alt_m=530), PX4, ground).steps
    assert takeoff.params[6] == 530 and math.isnan(takeoff.params[4])
    with pytest.raises(ValueError, match="already flying"):
        plan_for(cmd(type="takeoff", alt_m=530), ARDUCOPTER, ground, airborne=True)
    with pytest.raises(ValueError, match="outside"):
        plan_for(cmd(type="takeoff", alt_m=499), ARDUCOPTER, ground)


def test_land_by_family() -> None:
    assert plan_for(cmd(type="land"), ARDUCOPTER).steps[0].params[1] == 9  # LAND
    assert plan_for(cmd(type="land"), PX4).steps[0].command == mavlink.MAV_CMD_NAV_LAND
    assert plan_for(cmd(type="land"), ARDUPLANE).steps[0].command == mavlink.MAV_CMD_DO_LAND_START


def test_missions_start_with_a_takeoff_item() -> None:
    from services.drone_link.mission import mission_items

    route = [(47.0, 8.0, 600.0), (47.1, 8.0, 610.0)]
    items = mission_items(route, ARDUCOPTER)
    assert [i.command for i in items] == [mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_TAKEOFF,
                                          mavlink.MAV_CMD_NAV_WAYPOINT, mavlink.MAV_CMD_NAV_WAYPOINT]
    assert items[1 + ARDUCOPTER.mission_offset].point == route[1]
    px4 = mission_items(route, PX4)
    assert px4[0].command == mavlink.MAV_CMD_NAV_TAKEOFF and px4[PX4.mission_offset].point == route[0]


def test_negative_coordinates_on_the_command_line() -> None:
    """``--route "-35.36,149.16,614"`` stopped with "expected one argument"."""
    from services.cli import build_parser, joined_values

    args = build_parser().parse_args(joined_values(
        ["link", "--drone", "d", "--mavlink", "udpout:127.0.0.1:1", "--upload-route", "-35.36,149.16,614"]))
    assert args.upload_route == "-35.36,149.16,614"
    args = build_parser().parse_args(joined_values(
        ["sim", "vehicle", "--mavlink", "udpin:127.0.0.1:1", "--lat", "-35.3", "--route", "-35.3,-149.1,600"]))
    assert (args.lat, args.route) == (-35.3, "-35.3,-149.1,600")
