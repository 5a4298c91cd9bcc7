"""Command authentication, the link agent's gate, and the MAVLink translation."""

from __future__ import annotations

import math

import msgspec
import pytest

from services.common.auth import drone_key, sign, verify
from services.common.mavlink import COPTER_MODES, mavlink
from services.common.schemas import Command
from services.drone_link.agent import CommandGate
from services.drone_link.translate import steps_for

KEY = drone_key("master-secret", "d1")


def cmd(**kw) -> Command:
    base = dict(id="c1", drone="d1", seq=10, t=100.0, expires=105.0, type="reposition",
                lat=47.4, lon=8.5, alt_m=610.0, speed_ms=12.0)
    base.update(kw)
    return sign(Command(**base), KEY)


def test_keys_are_per_drone_and_need_a_secret() -> None:
    assert drone_key("m", "d1") != drone_key("m", "d2")
    assert drone_key("m", "d1") != drone_key("n", "d1")
    with pytest.raises(ValueError, match="command_secret"):
        drone_key("", "d1")


def test_tag_covers_every_field() -> None:
    good = cmd()
    assert verify(good, KEY)
    for field, value in [("lat", 47.41), ("alt_m", 500.0), ("expires", 1e12), ("seq", 11),
                         ("type", "hold"), ("drone", "d2"), ("waypoint", 3)]:
        assert not verify(msgspec.structs.replace(good, **{field: value}), KEY), field
    assert not verify(good, drone_key("master-secret", "d2"))


def test_gate_refuses_forged_expired_and_replayed() -> None:
    gate = CommandGate("d1", KEY)
    assert gate.check(cmd(), now=101.0) is None
    assert gate.check(cmd(), now=101.0) == "replayed"  # same seq again
    assert gate.check(cmd(seq=9), now=101.0) == "replayed"
    forged = msgspec.structs.replace(cmd(seq=20), lat=10.0)
    assert gate.check(forged, now=101.0) == "bad_tag"
    assert gate.check(cmd(seq=21, drone="d2"), now=101.0) == "bad_tag"
    assert gate.check(cmd(seq=22), now=106.0) == "expired"
    assert gate.check(cmd(seq=23), now=102.0) is None


def test_reposition_is_a_command_int_do_reposition_switching_to_guided() -> None:
    (step,) = steps_for(cmd())
    assert step.command == mavlink.MAV_CMD_DO_REPOSITION and step.as_int
    speed, flags, _, yaw, x, y, z = step.params
    assert speed == 12.0 and flags == mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
    assert math.isnan(yaw) and (x, y, z) == (474000000, 85000000, 610.0)
    assert step.frame == mavlink.MAV_FRAME_GLOBAL_INT


def test_resume_jumps_to_the_mission_item_then_auto() -> None:
    jump, mode = steps_for(cmd(type="resume", waypoint=2))
    assert jump.command == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT and jump.params[0] == 3
    assert mode.command == mavlink.MAV_CMD_DO_SET_MODE and mode.params[1] == COPTER_MODES["AUTO"]
    with pytest.raises(ValueError):
        steps_for(cmd(type="resume", waypoint=-1))


def test_hold_is_loiter() -> None:
    (step,) = steps_for(cmd(type="hold"))
    assert step.params[1] == COPTER_MODES["LOITER"]
