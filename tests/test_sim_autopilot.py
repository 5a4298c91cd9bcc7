"""The simulated autopilot answers as the real ones do (pure flight logic, time passed in).

Each case is a fact of ArduCopter (SITL 4.7-dev, as the drone-link issue ran it, and its
MAVLink handlers) or PX4's documented conventions; services/sim/autopilot.py names them."""

from __future__ import annotations

import math

from services.common.autopilots import ARDUCOPTER, PX4
from services.common.mavlink import mavlink
from services.sim.autopilot import DISARM_DELAY_S, FlightLogic
from services.sim.kinematics import VehicleModel, VehicleState

ROUTE = [(47.4, 8.5, 620.0), (47.4, 8.503, 620.0)]
OK, DENIED, FAILED = mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_DENIED, mavlink.MAV_RESULT_FAILED


def copter(family=ARDUCOPTER, takeoff_item: bool = True) -> FlightLogic:
    return FlightLogic(VehicleState(47.4, 8.5, 600.0), VehicleModel(), list(ROUTE), family=family,
                       mission_takeoff=takeoff_item)


def fly(logic: FlightLogic, seconds: float, t0: float = 0.0, dt: float = 0.05) -> float:
    t = t0
    for _ in range(int(seconds / dt)):
        t += dt
        logic.tick(dt, t)
    return t


def airborne(alt_m: float, seconds: float) -> tuple[FlightLogic, float]:
    """A copter armed, taken off in GUIDED to ``alt_m`` and flown ``seconds``; and the time."""
    ap = copter()
    ap.arm(True, 0.0)
    ap.set_mode("GUIDED")
    assert ap.takeoff(alt_m) == OK
    return ap, fly(ap, seconds)


def test_on_the_ground_a_reposition_fails_and_auto_needs_a_takeoff_item() -> None:
    ap = copter(takeoff_item=False)
    assert ap.arm(True, 0.0) == OK
    assert ap.reposition(47.401, 8.5, 610.0, 5.0, change_mode=True) == FAILED
    assert ap.set_mode("AUTO") == FAILED and "Auto: Missing Takeoff Cmd" in ap.messages
    assert ap.reposition(47.401, 8.5, 610.0, 5.0, change_mode=False) == DENIED  # not GUIDED, no flag
    # Armed on the ground and not taking off: disarmed after DISARM_DELAY.
    fly(ap, DISARM_DELAY_S + 0.5)
    assert not ap.armed


def test_guided_takeoff_then_the_mission() -> None:
    ap = copter()
    assert ap.takeoff(620.0) == FAILED  # not armed
    ap.arm(True, 0.0)
    assert ap.takeoff(620.0) == FAILED  # STABILIZE has no user takeoff
    assert ap.set_mode("GUIDED") == OK and ap.takeoff(620.0) == OK
    assert ap.landed_state() == mavlink.MAV_LANDED_STATE_TAKEOFF
    fly(ap, 12)
    assert abs(ap.state.alt_m - 620.0) < 0.5 and ap.landed_state() == mavlink.MAV_LANDED_STATE_IN_AIR
    assert ap.set_item(2 + 1) == OK and ap.set_mode("AUTO") == OK  # route point 1: item 3
    fly(ap, 5, 12)
    assert ap.state.lon > 8.5


def test_loiter_sinks_with_no_pilot_but_guided_holds() -> None:
    ap, t = airborne(630.0, 15)
    ap.set_mode("LOITER")
    t = fly(ap, 8, t)
    assert ap.state.alt_m < 618.0  # SITL: 30 m to 12 m in 8 s
    ap.set_mode("GUIDED")
    ap.reposition(*ap.here, 0.0, change_mode=True)
    held = ap.state.alt_m
    fly(ap, 30, t)
    assert abs(ap.state.alt_m - held) < 0.5


def test_a_reposition_ignores_its_speed_and_a_mode_change_drops_a_set_speed() -> None:
    ap, t = airborne(620.0, 10)
    assert ap.reposition(47.405, 8.5, 620.0, 4.0, change_mode=True) == OK
    t = fly(ap, 10, t)
    assert math.hypot(ap.state.ve, ap.state.vn) > 9.0  # param1 ignored: its own 10 m/s
    assert ap.change_speed(4.0) == OK
    t = fly(ap, 5, t)
    assert abs(math.hypot(ap.state.ve, ap.state.vn) - 4.0) < 0.2
    ap.set_mode("AUTO")
    fly(ap, 5, t)
    assert math.hypot(ap.state.ve, ap.state.vn) > 9.0  # 5 m/s became 9.9 in AUTO in SITL
    ap.set_mode("LOITER")
    assert ap.change_speed(4.0) == FAILED and ap.change_speed(0.0) == DENIED


def test_land_descends_and_disarms_and_px4_reads_the_reposition_speed() -> None:
    ap, t = airborne(615.0, 10)
    assert ap.land() == OK and ap.landed_state() == mavlink.MAV_LANDED_STATE_LANDING
    fly(ap, 30, t)
    assert ap.landed and not ap.armed and ap.state.alt_m == 600.0
    px4 = copter(PX4)
    px4.arm(True, 0.0)
    assert px4.takeoff(615.0) == OK and px4.mode == "TAKEOFF"
    t = fly(px4, 10)
    assert px4.mode == "HOLD"  # PX4 holds after its takeoff
    assert px4.reposition(47.405, 8.5, 615.0, 4.0, change_mode=True) == OK
    fly(px4, 10, t)
    assert abs(math.hypot(px4.state.ve, px4.state.vn) - 4.0) < 0.2
