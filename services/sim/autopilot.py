"""A simulated autopilot's flight logic and its answers to MAVLink commands, without any I/O.

It follows what real autopilots do, not what would be convenient; each convention is written
beside the code with its source. "SITL" is ArduCopter SITL 4.7-dev as the drone-link issue ran
it; handler names are ArduPilot's ``ArduCopter/GCS_MAVLINK_Copter.cpp`` and modes; PX4 facts
are its documented MAVLink conventions (not run here). The I/O shell is
:mod:`services.sim.vehicle`; fast time (:mod:`services.sim.fasttime`) drives the same logic
through the link agent's own plans.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import msgspec
import numpy as np

from services.common.autopilots import ARDUCOPTER, Autopilot
from services.common.geodesy import initial_bearing_deg
from services.common.mavlink import mavlink
from services.sim.kinematics import VehicleModel, VehicleState, step_towards

ACCEPT_RADIUS_M = 2.0
BATTERY_FULL_V = 16.8
BATTERY_EMPTY_V = 13.2
LOITER_SINK_MS = 2.25
"""ArduCopter LOITER follows the pilot's throttle stick; with none (throttle low) it descended
30 m to 12 m in 8 s in SITL. PX4's Hold and ArduPlane's LOITER keep their altitude."""
TAKEOFF_CLIMB_MS = 2.5
"""ArduCopter's takeoff climb (PILOT_SPEED_UP / WPNAV_SPEED_UP default 250 cm/s)."""
LAND_SPEED_HIGH_MS, LAND_SPEED_MS, LAND_ALT_LOW_M = 1.5, 0.5, 10.0
"""ArduCopter LAND: WPNAV_SPEED_DN above LAND_ALT_LOW, then LAND_SPEED (defaults)."""
DISARM_DELAY_S = 10.0
"""Armed on the ground and not taking off: disarmed after this (ArduCopter DISARM_DELAY,
PX4 COM_DISARM_PRFLT, both 10 s by default). SITL disarmed itself so after refusing AUTO."""
GROUND_M = 0.3
LAUNCHED_AGL_M = 30.0
DRAIN_V_PER_S = 0.0005
"""The battery's fall in flight (a 4S pack over about two hours: a figure for the display)."""


def drained(battery_v, dt: float):
    """The battery after ``dt`` s of flight (a float or, in fast time, an array of them)."""
    return np.maximum(BATTERY_EMPTY_V, battery_v - DRAIN_V_PER_S * dt)


@dataclass
class FlightLogic:
    """The vehicle's flight logic, time passed in."""

    state: VehicleState
    model: VehicleModel
    mission: list[tuple[float, float, float]]
    """Route points; the mission item of point i is ``i + family.mission_offset``."""
    family: Autopilot = ARDUCOPTER
    cruise_ms: float = 10.0
    """The autopilot's own speed (WPNAV_SPEED): what a mode change goes back to."""
    home: tuple[float, float, float] = (0.0, 0.0, 0.0)
    armed: bool = False
    mode: str = ""
    current: int = 0
    """Index of the route point flown to in the mission mode."""
    guided_target: tuple[float, float, float] | None = None
    hold_target: tuple[float, float, float] | None = None
    speed_ms: float | None = None
    """A DO_CHANGE_SPEED (or PX4's reposition speed) in force; a mode change drops it on ArduPilot."""
    loop: bool = False
    prearm_until: float = 0.0
    battery_v: float = BATTERY_FULL_V
    landed: bool = True
    takeoff_alt: float | None = None
    """Climbing to this (AMSL) in a takeoff."""
    mission_takeoff: bool = False
    """The uploaded mission has its takeoff item (ArduCopter needs one to enter AUTO landed)."""
    landed_since: float = 0.0
    ground_alt: float | None = None
    """Where the ground is (AMSL); home's altitude unless it was launched in the air."""
    messages: list[str] = field(default_factory=list)
    """STATUSTEXT lines, as the autopilot would say them."""

    def __post_init__(self) -> None:
        if self.home == (0.0, 0.0, 0.0):
            self.home = (self.state.lat, self.state.lon, self.state.alt_m)
        if not self.mode:
            self.mode = next(iter(self.family.modes))
        if self.ground_alt is None:
            self.ground_alt = self.home[2]

    @property
    def here(self) -> tuple[float, float, float]:
        return (self.state.lat, self.state.lon, self.state.alt_m)

    @property
    def ardupilot(self) -> bool:
        return self.family.name != "px4"

    def in_air(self, agl_m: float = LAUNCHED_AGL_M) -> None:
        """Already flying, ``agl_m`` above the ground (a pilot launched it, or it entered the
        scene flying): its route may run at its start altitude without touching the ground."""
        self.landed, self.takeoff_alt = False, None
        self.ground_alt = min(self.ground_alt, self.state.alt_m - agl_m)

    # -- commands: each returns the MAV_RESULT the family gives ------------------------
    def arm(self, arm: bool, now: float) -> int:
        if arm and now < self.prearm_until:
            self.messages.append("PreArm: Need Position Estimate")
            return mavlink.MAV_RESULT_FAILED
        self.armed = arm
        if arm:
            self.landed_since = now
        return mavlink.MAV_RESULT_ACCEPTED

    def set_mode(self, mode: str) -> int:
        f = self.family
        if mode not in f.modes:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if mode == f.mission_mode and not self.mission:
            return mavlink.MAV_RESULT_FAILED
        if mode == f.mission_mode and self.landed and self.armed and not self.mission_takeoff:
            # ModeAuto::init on the ground: the first command must be a takeoff.
            self.messages.append("Auto: Missing Takeoff Cmd")
            return mavlink.MAV_RESULT_FAILED
        if mode in (f.hold_mode, "BRAKE") and mode != self.mode:
            self.hold_target = self.here
        if mode == f.reposition_mode and (self.guided_target is None or mode != self.mode):
            self.guided_target = self.here
        if mode != self.mode and self.ardupilot:
            self.speed_ms = None  # SITL: 5 m/s set in GUIDED became 9.9 m/s in AUTO
        if mode != self.mode:
            self.takeoff_alt = None if mode != f.takeoff_mode else self.takeoff_alt
        self.mode = mode
        return mavlink.MAV_RESULT_ACCEPTED

    def reposition(self, lat: float, lon: float, alt: float, speed: float, change_mode: bool) -> int:
        """DO_REPOSITION. ArduCopter: DENIED outside GUIDED without the change-mode flag;
        refused on the ground (SITL: after arming, a reposition on the ground is refused and
        the copter disarms itself); param1 is ignored (``set_destination`` takes no speed).
        PX4 reads param1 as the ground speed and flies it in Hold."""
        target_mode = self.family.reposition_mode
        if self.mode != target_mode and not change_mode:
            return mavlink.MAV_RESULT_DENIED
        if self.landed:
            return mavlink.MAV_RESULT_FAILED
        if self.mode != target_mode:
            self.set_mode(target_mode)
        if target_mode == self.family.hold_mode:
            self.hold_target = (lat, lon, alt)  # PX4: Hold flies to the new point
        self.guided_target = (lat, lon, alt)
        self.takeoff_alt = None  # a destination ends a GUIDED takeoff (ModeGuided wp_control_start)
        if self.family.reposition_reads_speed:
            self.speed_ms = speed if speed > 0 else None
        return mavlink.MAV_RESULT_ACCEPTED

    def change_speed(self, speed: float) -> int:
        """DO_CHANGE_SPEED: DENIED for a speed <= 0; FAILED in a mode that takes none
        (ArduCopter: ``flightmode->set_speed_xy_cms`` is only AUTO, GUIDED, RTL)."""
        if speed <= 0:
            return mavlink.MAV_RESULT_DENIED
        if self.mode not in self.family.speed_modes:
            return mavlink.MAV_RESULT_FAILED
        self.speed_ms = min(speed, self.model.max_speed_ms)
        return mavlink.MAV_RESULT_ACCEPTED

    def takeoff(self, alt_amsl: float) -> int:
        """NAV_TAKEOFF. ArduCopter's ``do_user_takeoff``: armed, landed, in a mode with a user
        takeoff (GUIDED) and above where it is, else FAILED. PX4 takes it armed on the ground
        and flies it in AUTO.TAKEOFF. ArduPlane takes off along its mission (not here)."""
        if self.family.name == "arduplane":
            return mavlink.MAV_RESULT_UNSUPPORTED
        if not self.armed or not self.landed or alt_amsl <= self.state.alt_m + 0.5:
            return mavlink.MAV_RESULT_FAILED
        if self.family.name == "px4":
            self.mode = self.family.takeoff_mode
        elif self.mode != self.family.takeoff_mode:
            return mavlink.MAV_RESULT_FAILED
        self.takeoff_alt = alt_amsl
        self.guided_target = (self.state.lat, self.state.lon, alt_amsl)
        self.landed = False
        return mavlink.MAV_RESULT_ACCEPTED

    def land(self) -> int:
        if self.family.land_mode not in self.family.modes or self.family.name == "arduplane":
            return mavlink.MAV_RESULT_FAILED  # ArduPlane: DO_LAND_START needs a landing sequence
        return self.set_mode(self.family.land_mode)

    def set_item(self, item: int) -> int:
        index = item - self.family.mission_offset
        if self.family.name == "arduplane" and item == 1 and self.mission_takeoff:
            index = 0  # the takeoff item: fly the first point after it
        if not 0 <= index < len(self.mission):
            return mavlink.MAV_RESULT_DENIED
        self.current = index
        return mavlink.MAV_RESULT_ACCEPTED

    def command(self, command: int, params: tuple[float, ...], now: float, as_int: bool = False,
                frame: int = mavlink.MAV_FRAME_GLOBAL_INT) -> int:
        """A COMMAND_LONG (params 1..7) or COMMAND_INT (params 1..4, x, y, z)."""
        p = params
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            return self.arm(p[0] >= 0.5, now)
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            return self.set_mode(self.family.mode_name(self.family.mode_from_params(p[1], p[2])))
        if command == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            return self.set_item(int(p[0]))
        if command == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            return self.change_speed(p[1])
        if command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self.set_mode(self.family.rtl_mode) if self.armed and not self.landed else \
                mavlink.MAV_RESULT_FAILED
        if command == mavlink.MAV_CMD_NAV_TAKEOFF:
            if self.family.name == "px4":
                return self.takeoff(p[6] if math.isfinite(p[6]) else self.home[2] + 2.5)
            if frame not in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
                return mavlink.MAV_RESULT_DENIED  # handle_MAV_CMD_NAV_TAKEOFF
            return self.takeoff(self.home[2] + p[6])
        if command == mavlink.MAV_CMD_NAV_LAND:
            return self.land()
        if command == mavlink.MAV_CMD_DO_LAND_START:
            return mavlink.MAV_RESULT_FAILED  # no landing sequence in the mission
        if command == mavlink.MAV_CMD_DO_REPOSITION and (as_int or self.family.reposition_as_long):
            lat, lon = (p[4] / 1e7, p[5] / 1e7) if as_int else (p[4], p[5])
            alt = p[6]
            if frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
                alt += self.home[2]
            elif frame not in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT):
                return mavlink.MAV_RESULT_DENIED
            if (lat == 0 and lon == 0) or not (-90 <= lat <= 90 and -180 <= lon <= 180) or \
                    not math.isfinite(alt):
                return mavlink.MAV_RESULT_DENIED  # check_latlng, sanitize
            change = bool(int(p[1]) & mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE)
            return self.reposition(lat, lon, alt, p[0], change)
        return mavlink.MAV_RESULT_UNSUPPORTED  # ArduPilot: DO_REPOSITION as COMMAND_LONG too

    # -- what it flies -----------------------------------------------------------------
    @property
    def mission_item(self) -> int:
        return self.current + self.family.mission_offset

    def target(self) -> tuple[tuple[float, float, float] | None, float]:
        """Where it is going and how fast."""
        target, speed, _steady = self._aim()
        return target, speed

    def steady_target(self) -> tuple[tuple[float, float, float], float] | None:
        """:meth:`target` where it stays put while nothing is commanded: GUIDED's destination,
        RTL's home, a hold point. None where the target moves with the vehicle or the mission
        moves it on (a takeoff, LAND, a sinking LOITER, AUTO). Fast time flies the steady ones
        and the mission as arrays (:class:`services.sim.fleet.Autopilots`), the rest one by one."""
        target, speed, steady = self._aim()
        return (target, speed) if steady and target is not None else None

    def _aim(self) -> tuple[tuple[float, float, float] | None, float, bool]:
        f = self.family
        speed = self.speed_ms or self.cruise_ms
        if not self.armed or self.landed:
            return None, 0.0, False
        if self.takeoff_alt is not None:
            return (self.state.lat, self.state.lon, self.takeoff_alt), TAKEOFF_CLIMB_MS, False
        if self.mode == f.mission_mode and self.mission:
            return self.mission[self.current], speed, False
        if self.mode == f.reposition_mode and self.mode != f.hold_mode:
            return self.guided_target, speed, True
        if self.mode == f.rtl_mode:
            return self.home, self.cruise_ms, True
        if self.mode == f.land_mode and f.name != "arduplane":
            rel = self.state.alt_m - self.ground_alt
            down = LAND_SPEED_HIGH_MS if rel > LAND_ALT_LOW_M else LAND_SPEED_MS
            return (self.state.lat, self.state.lon, self.state.alt_m - down * 0.5), 0.0, False  # m/s
        if self.mode == f.hold_mode and self.ardupilot and self.model.min_speed_ms == 0:
            return (self.state.lat, self.state.lon, self.state.alt_m - LOITER_SINK_MS * 0.5), 0.0, False
        if self.mode in (f.hold_mode, "BRAKE"):
            return self.hold_target, speed, True
        return self.hold_target or self.here, self.cruise_ms, self.hold_target is not None

    def position_target(self) -> tuple[float, float, float] | None:
        """What POSITION_TARGET_GLOBAL_INT reports: ArduCopter sends its waypoint target in
        GUIDED and AUTO (``flightmode->get_wp``), nothing in other modes."""
        f = self.family
        if not self.armed or self.landed or self.takeoff_alt is not None:
            return None  # (no target in GUIDED's TakeOff submode either)
        if self.mode == f.mission_mode and self.mission:
            return self.mission[self.current]
        if self.mode == f.reposition_mode:
            return self.guided_target
        return None

    def landed_state(self) -> int:
        if self.landed:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.takeoff_alt is not None:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if self.mode == self.family.land_mode and self.family.name != "arduplane":
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def tick(self, dt: float, now: float = 0.0) -> None:
        move = self.prepare()
        if move is not None:
            target, speed = move
            self.flown(step_towards(self.state, target, speed, self.model, dt), dt, now)
        else:
            self.grounded(now)

    def flying_mission(self) -> bool:
        return self.armed and not self.landed and self.mode == self.family.mission_mode and bool(self.mission)

    @property
    def accept_radius_m(self) -> float:
        """How near a mission item counts as reached: a fixed wing circles it at its loiter radius."""
        return ACCEPT_RADIUS_M if self.model.min_speed_ms == 0 else self.model.loiter_radius_m

    def prepare(self) -> tuple[tuple[float, float, float] | None, float] | None:
        """The first half of a tick: the mission's next item, a takeoff from the ground; then
        where to fly and how fast, or None when the vehicle does not fly this tick (fast time
        steps the kinematics of every vehicle that ticks alone between :meth:`prepare` and
        :meth:`settle`: :class:`services.sim.fleet.Autopilots`)."""
        if self.flying_mission() and self.state.distance_to(*self.mission[self.current]) <= self.accept_radius_m:
            if self.current < len(self.mission) - 1:
                self.current += 1
            elif self.loop:
                self.current = 0
        if self.armed and self.landed and self.mode == self.family.mission_mode and self.mission_takeoff \
                and self.family.name != "arducopter":
            # PX4 and ArduPlane fly the mission's takeoff item from the ground in their mission
            # mode; ArduCopter waits for the pilot's throttle (auto_armed), and so disarms.
            self.landed, self.takeoff_alt = False, self.mission[0][2]
        target, speed = self.target()
        return (target, speed) if self.armed and not self.landed else None

    def flown(self, state: VehicleState, dt: float, now: float = 0.0) -> None:
        """The second half of a tick in the air: the new kinematic state, the battery, the end
        of a takeoff, a touchdown."""
        self.state = state
        self.battery_v = float(drained(self.battery_v, dt))
        self.settle(now)

    def may_settle(self) -> bool:
        """Whether :meth:`settle` can change anything: a takeoff to end, or a multirotor at
        the ground descending (fast time asks this of its array rows, as arrays)."""
        s = self.state
        return self.takeoff_alt is not None or (s.alt_m <= self.ground_alt + GROUND_M and s.vu <= 0
                                                and self.model.min_speed_ms == 0)

    def settle(self, now: float) -> None:
        """After a move: the end of a takeoff, a touchdown."""
        if self.takeoff_alt is not None and self.state.alt_m >= self.takeoff_alt - 0.2:
            self.takeoff_alt = None
            if self.family.name == "px4":  # PX4 holds after its takeoff
                self.mode, self.hold_target = self.family.hold_mode, self.here
            else:
                self.guided_target = self.here
        if self.takeoff_alt is None and self.state.alt_m <= self.ground_alt + GROUND_M and \
                self.state.vu <= 0 and self.model.min_speed_ms == 0:
            self.state = msgspec.structs.replace(self.state, alt_m=self.ground_alt, ve=0.0, vn=0.0, vu=0.0)
            self.landed, self.landed_since = True, now
            if self.mode == self.family.land_mode:
                self.armed = False  # LAND disarms once it is down

    def grounded(self, now: float) -> None:
        """A tick on the ground: an armed vehicle left there disarms."""
        if self.armed and self.landed and now - self.landed_since > DISARM_DELAY_S:
            self.armed = False
            self.messages.append("Disarming motors (auto disarm)")

    def take_off_at_cruise(self) -> None:
        """Be in the air at cruise speed towards the next route point (no acceleration run)."""
        self.in_air()
        ahead = self.mission[min(1, len(self.mission) - 1)] if self.mission else None
        if ahead is None or self.state.distance_to(*ahead) < 1.0:
            return
        track = math.radians(float(initial_bearing_deg(self.state.lat, self.state.lon, ahead[0], ahead[1])))
        self.state = msgspec.structs.replace(self.state, ve=self.cruise_ms * math.sin(track),
                                             vn=self.cruise_ms * math.cos(track))
        self.current = min(1, len(self.mission) - 1)

    @property
    def battery_pct(self) -> int:
        return int(round(100 * (self.battery_v - BATTERY_EMPTY_V) / (BATTERY_FULL_V - BATTERY_EMPTY_V)))
