"""``dacm sim vehicle``: a simulated autopilot speaking MAVLink 2.

An ArduCopter-, ArduPlane- or PX4-like vehicle (multirotor or fixed-wing
kinematics) that answers heartbeats, arming (refused during a pre-arm time,
as a real one is until it has a position), mode changes, GUIDED reposition
(COMMAND_INT only on ArduPilot, as ArduCopter does), speed changes (0 is
denied), mission uploads with the mission protocol, mission jumps, RTL and
message intervals with the COMMAND_ACK results a real autopilot gives. It
streams nothing until asked (SET_MESSAGE_INTERVAL), signs and checks MAVLink 2
signatures when given a key, and reports itself into the grid as a drone
carrying an EC device would. Stands in for ArduPilot SITL and PX4, which this
machine cannot run; the drone-link issue lists the real ArduCopter facts it
follows.
"""

from __future__ import annotations

import contextlib
import logging
import math
import select
import signal
import threading
import time
from dataclasses import dataclass, field, replace

from services.common.autopilots import ARDUCOPTER, Autopilot
from services.common.geodesy import FT, KT, initial_bearing_deg
from services.common.logs import log
from services.common.mavlink import close_quietly, connect, mavlink
from services.ingest.parse import format_record
from services.sim.kinematics import VehicleModel, VehicleState, step_towards
from services.sim.station import SimulatedStations, StationModel

logger = logging.getLogger("dacm.sim.vehicle")

ACCEPT_RADIUS_M = 2.0
MISSION_RETRY_S = 1.0
BATTERY_FULL_V = 16.8
BATTERY_EMPTY_V = 13.2


@dataclass
class FlightLogic:
    """The vehicle's flight logic, without any I/O (time passed in)."""

    state: VehicleState
    model: VehicleModel
    mission: list[tuple[float, float, float]]
    """Route points; the mission item of point i is ``i + family.mission_offset``."""
    family: Autopilot = ARDUCOPTER
    cruise_ms: float = 10.0
    home: tuple[float, float, float] = (0.0, 0.0, 0.0)
    armed: bool = False
    mode: str = ""
    current: int = 0
    """Index of the route point flown to in the mission mode."""
    guided_target: tuple[float, float, float] | None = None
    hold_target: tuple[float, float, float] | None = None
    guided_speed: float | None = None
    loop: bool = False
    prearm_until: float = 0.0
    battery_v: float = BATTERY_FULL_V

    def __post_init__(self) -> None:
        if self.home == (0.0, 0.0, 0.0):
            self.home = (self.state.lat, self.state.lon, self.state.alt_m)
        if not self.mode:
            self.mode = next(iter(self.family.modes))

    @property
    def here(self) -> tuple[float, float, float]:
        return (self.state.lat, self.state.lon, self.state.alt_m)

    def arm(self, arm: bool, now: float) -> int:
        if arm and now < self.prearm_until:
            return mavlink.MAV_RESULT_FAILED  # "PreArm: Need Position Estimate"
        self.armed = arm
        return mavlink.MAV_RESULT_ACCEPTED

    def set_mode(self, mode: str) -> int:
        if mode not in self.family.modes:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if mode == self.family.mission_mode and not self.mission:
            return mavlink.MAV_RESULT_FAILED
        if mode in (self.family.hold_mode, "BRAKE") and mode != self.mode:
            self.hold_target = self.here
        if mode == self.family.reposition_mode and self.guided_target is None:
            self.guided_target = self.here
        self.mode = mode
        return mavlink.MAV_RESULT_ACCEPTED

    def reposition(self, lat: float, lon: float, alt: float, speed: float, change_mode: bool) -> int:
        if not self.armed:
            return mavlink.MAV_RESULT_DENIED
        target_mode = self.family.reposition_mode
        if self.mode != target_mode:
            if not change_mode:
                return mavlink.MAV_RESULT_DENIED
            self.mode = target_mode
        if target_mode == self.family.hold_mode:
            self.hold_target = (lat, lon, alt)  # PX4: Hold flies to the new point
        self.guided_target = (lat, lon, alt)
        self.guided_speed = speed if speed > 0 else None
        return mavlink.MAV_RESULT_ACCEPTED

    def set_item(self, item: int) -> int:
        index = item - self.family.mission_offset
        if not 0 <= index < len(self.mission):
            return mavlink.MAV_RESULT_DENIED
        self.current = index
        return mavlink.MAV_RESULT_ACCEPTED

    @property
    def mission_item(self) -> int:
        return self.current + self.family.mission_offset

    def target(self) -> tuple[tuple[float, float, float] | None, float]:
        f = self.family
        if not self.armed:
            return None, 0.0
        if self.mode == f.mission_mode and self.mission:
            return self.mission[self.current], self.cruise_ms
        if self.mode == f.reposition_mode and self.mode != f.hold_mode:
            return self.guided_target, self.guided_speed or self.model.max_speed_ms
        if self.mode == f.rtl_mode:
            return self.home, self.cruise_ms
        if self.mode in (f.hold_mode, "BRAKE"):
            return self.hold_target, self.guided_speed or self.cruise_ms
        return self.hold_target or self.here, self.cruise_ms

    def tick(self, dt: float) -> None:
        if self.armed and self.mode == self.family.mission_mode and self.mission:
            wp = self.mission[self.current]
            reached = ACCEPT_RADIUS_M if self.model.min_speed_ms == 0 else self.model.loiter_radius_m
            if self.state.distance_to(*wp) <= reached:
                if self.current < len(self.mission) - 1:
                    self.current += 1
                elif self.loop:
                    self.current = 0
        target, speed = self.target()
        if self.armed:
            self.state = step_towards(self.state, target, speed, self.model, dt)
            self.battery_v = max(BATTERY_EMPTY_V, self.battery_v - 0.0005 * dt)

    def take_off_at_cruise(self) -> None:
        """Be in the air at cruise speed towards the next route point (no acceleration run)."""
        ahead = self.mission[min(1, len(self.mission) - 1)] if self.mission else None
        if ahead is None or self.state.distance_to(*ahead) < 1.0:
            return
        track = math.radians(float(initial_bearing_deg(self.state.lat, self.state.lon, ahead[0], ahead[1])))
        self.state = replace(self.state, ve=self.cruise_ms * math.sin(track), vn=self.cruise_ms * math.cos(track))
        self.current = min(1, len(self.mission) - 1)

    @property
    def battery_pct(self) -> int:
        return int(round(100 * (self.battery_v - BATTERY_EMPTY_V) / (BATTERY_FULL_V - BATTERY_EMPTY_V)))


@dataclass
class MissionUpload:
    """The vehicle's side of the mission protocol (MISSION_COUNT, MISSION_REQUEST_INT,
    MISSION_ITEM_INT, MISSION_ACK)."""

    count: int = 0
    items: dict[int, tuple[float, float, float]] = field(default_factory=dict)
    next_seq: int = 0
    asked_at: float = 0.0
    tries: int = 0
    active: bool = False


NO_FIX_S = 6.0


class VehicleSim:
    """The I/O shell: MAVLink on one side, grid-feed datagrams on the other."""

    def __init__(self, uri: str, logic: FlightLogic, system_id: int = 1,
                 feed: tuple[str, int] | None = None, transponder: str = "",
                 start_at: float | None = None, rate_hz: float = 20.0,
                 signing_key: bytes | None = None, stations: list[StationModel] | None = None,
                 truth_log: str | None = None, airborne: bool = False,
                 sealed_as: tuple[str, bytes] | None = None) -> None:
        self.uri = uri
        self.sealed_as = sealed_as
        self.no_fix_until = 0.0
        """SIGUSR1: report lat 0, lon 0 for NO_FIX_S (a position lost, as in a reboot)."""
        self.ap = logic
        self.system_id = system_id
        self.feed = feed
        self.transponder = transponder
        self.start_at = start_at
        self.rate_hz = rate_hz
        self.signing_key = signing_key
        self.boot = time.monotonic()
        self.last_sent: dict[int, float] = {}
        self.intervals: dict[int, float] = {}
        self.upload = MissionUpload()
        self.unsigned_rejected = 0
        self.stations = stations or [StationModel()]
        self.truth_log = truth_log
        self.airborne = airborne
        """Take off already at cruise along the first leg (as fast-time scenarios start)."""

    # -- commands ------------------------------------------------------------------------
    def handle(self, conn, msg, now: float) -> None:
        kind = msg.get_type()
        target = getattr(msg, "target_system", 0)
        if target not in (0, self.system_id):
            return
        if kind == "COMMAND_LONG":
            self.ack(conn, msg.command, self.command_long(msg, now))
        elif kind == "COMMAND_INT":
            self.ack(conn, msg.command, self.command_int(msg))
        elif kind == "SET_MODE":
            self.ap.set_mode(self.ap.family.mode_name(int(msg.custom_mode)))
        elif kind == "MISSION_COUNT":
            self.upload = MissionUpload(count=int(msg.count), active=True)
            if msg.count == 0:
                self.finish_upload(conn)
            else:
                self.request_item(conn, now)
        elif (kind in ("MISSION_ITEM_INT", "MISSION_ITEM") and self.upload.active
              and msg.seq == self.upload.next_seq):
            scale = 1e7 if kind == "MISSION_ITEM_INT" else 1.0
            relative = msg.frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                     mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT)
            alt = msg.z + (self.ap.home[2] if relative else 0.0)
            self.upload.items[msg.seq] = (msg.x / scale, msg.y / scale, alt)
            self.upload.next_seq += 1
            self.upload.tries = 0
            if self.upload.next_seq >= self.upload.count:
                self.finish_upload(conn)
            else:
                self.request_item(conn, now)

    def request_item(self, conn, now: float) -> None:
        conn.mav.mission_request_int_send(255, 0, self.upload.next_seq)
        self.upload.asked_at = now
        self.upload.tries += 1

    def finish_upload(self, conn) -> None:
        items = [self.upload.items[i] for i in sorted(self.upload.items)]
        offset = self.ap.family.mission_offset
        self.ap.mission = items[offset:] if len(items) > offset else []
        self.ap.current = 0
        self.upload.active = False
        conn.mav.mission_ack_send(255, 0, mavlink.MAV_MISSION_ACCEPTED)

    def command_long(self, msg, now: float) -> int:
        cmd = msg.command
        ap = self.ap
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            return ap.arm(msg.param1 >= 0.5, now)
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            return ap.set_mode(ap.family.mode_name(ap.family.mode_from_params(msg.param2, msg.param3)))
        if cmd == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            return ap.set_item(int(msg.param1))
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            if msg.param2 < 0:
                self.intervals.pop(int(msg.param1), None)
            else:
                self.intervals[int(msg.param1)] = (msg.param2 or 100_000) / 1e6
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            if msg.param2 <= 0:
                return mavlink.MAV_RESULT_DENIED
            ap.cruise_ms = min(msg.param2, ap.model.max_speed_ms)
            ap.guided_speed = ap.cruise_ms
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return ap.set_mode(ap.family.rtl_mode) if ap.armed else mavlink.MAV_RESULT_DENIED
        if cmd == mavlink.MAV_CMD_DO_REPOSITION and ap.family.reposition_as_long:
            return self.reposition(msg.param5, msg.param6, msg.param7, msg.param1, msg.param2)
        return mavlink.MAV_RESULT_UNSUPPORTED  # ArduPilot: DO_REPOSITION as COMMAND_LONG too

    def command_int(self, msg) -> int:
        if msg.command != mavlink.MAV_CMD_DO_REPOSITION:
            return mavlink.MAV_RESULT_UNSUPPORTED
        alt = msg.z
        if msg.frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            alt += self.ap.home[2]
        elif msg.frame not in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT):
            return mavlink.MAV_RESULT_DENIED
        if msg.x == 0 and msg.y == 0:
            return mavlink.MAV_RESULT_DENIED
        return self.reposition(msg.x / 1e7, msg.y / 1e7, alt, msg.param1, msg.param2)

    def reposition(self, lat: float, lon: float, alt: float, speed: float, flags: float) -> int:
        if not (-90 <= lat <= 90 and -180 <= lon <= 180) or not math.isfinite(alt):
            return mavlink.MAV_RESULT_DENIED
        change_mode = bool(int(flags) & mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE)
        return self.ap.reposition(lat, lon, alt, speed, change_mode)

    @staticmethod
    def ack(conn, command: int, result: int) -> None:
        conn.mav.command_ack_send(command, result)

    # -- streams -------------------------------------------------------------------------
    def heartbeat(self, conn) -> None:
        ap = self.ap
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if ap.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        kind = mavlink.MAV_TYPE_FIXED_WING if ap.model.min_speed_ms > 0 else mavlink.MAV_TYPE_QUADROTOR
        autopilot = mavlink.MAV_AUTOPILOT_PX4 if ap.family.name == "px4" else mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        conn.mav.heartbeat_send(kind, autopilot, base, ap.family.modes[ap.mode],
                                mavlink.MAV_STATE_ACTIVE if ap.armed else mavlink.MAV_STATE_STANDBY)

    def stream(self, conn, msg_id: int) -> None:
        s = self.ap.state
        if msg_id == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT and time.time() < self.no_fix_until:
            # As a rebooting ArduCopter does before its EKF has a position: lat 0, lon 0.
            conn.mav.global_position_int_send(int((time.monotonic() - self.boot) * 1000) & 0xFFFFFFFF,
                                              0, 0, 0, 0, 0, 0, 0, 65535)
        elif msg_id == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            conn.mav.global_position_int_send(
                int((time.monotonic() - self.boot) * 1000) & 0xFFFFFFFF,
                int(round(s.lat * 1e7)), int(round(s.lon * 1e7)), int(round(s.alt_m * 1000)),
                int(round((s.alt_m - self.ap.home[2]) * 1000)),
                int(round(s.vn * 100)), int(round(s.ve * 100)), int(round(-s.vu * 100)),
                int(round(s.heading_deg * 100)) % 36000)
        elif msg_id == mavlink.MAVLINK_MSG_ID_MISSION_CURRENT:
            conn.mav.mission_current_send(self.ap.mission_item)
        elif msg_id == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            conn.mav.sys_status_send(0, 0, 0, 500, int(self.ap.battery_v * 1000), -1,
                                     self.ap.battery_pct, 0, 0, 0, 0, 0, 0)

    def report_to_grid(self, stations: SimulatedStations, now: float) -> None:
        s = self.ap.state

        def record(lat: float, lon: float) -> bytes:
            return format_record(now, self.transponder, "PAW", lat, lon, s.alt_m / FT, s.heading_deg,
                                 math.hypot(s.ve, s.vn) / KT, self.transponder[:8], s.vu / FT * 60.0).encode()

        stations.report(s.lat, s.lon, record, now)

    def run(self, stop: threading.Event) -> None:
        conn = connect(self.uri, self.system_id, 1)
        if self.signing_key:
            def unsigned(_mav, msg_id: int) -> bool:
                # A signing autopilot accepts no unsigned message (but the radio's status).
                if msg_id != mavlink.MAVLINK_MSG_ID_RADIO_STATUS:
                    self.unsigned_rejected += 1
                    return False
                return True

            conn.setup_signing(self.signing_key, sign_outgoing=True, allow_unsigned_callback=unsigned)
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGUSR1, lambda *_: setattr(self, "no_fix_until", time.time() + NO_FIX_S))
        station = SimulatedStations(self.feed, self.stations, sealed_as=self.sealed_as) if self.feed else None
        truth = open(self.truth_log, "a", buffering=1) if self.truth_log else None  # noqa: SIM115
        next_truth = 0.0
        log(logger, logging.INFO, "vehicle running", mavlink=self.uri, system_id=self.system_id,
            family=self.ap.family.name, fixed_wing=self.ap.model.min_speed_ms > 0,
            transponder=self.transponder, signing=bool(self.signing_key))
        period = 1.0 / self.rate_hz
        last = time.time()
        next_hb = next_feed = last
        try:
            while not stop.is_set():
                now = time.time()
                while True:
                    msg = conn.recv_match(blocking=False)
                    if msg is None:
                        break
                    if msg.get_type() != "BAD_DATA":
                        self.handle(conn, msg, now)
                if self.upload.active and now - self.upload.asked_at > MISSION_RETRY_S:
                    if self.upload.tries >= 5:
                        self.upload.active = False
                        conn.mav.mission_ack_send(255, 0, mavlink.MAV_MISSION_OPERATION_CANCELLED)
                    else:
                        self.request_item(conn, now)
                if self.start_at is not None and now >= self.start_at:
                    self.ap.armed = True
                    self.ap.set_mode(self.ap.family.mission_mode)
                    self.start_at = None
                    if self.airborne:
                        self.ap.take_off_at_cruise()
                self.ap.tick(now - last)
                last = now
                if now >= next_hb:
                    self.heartbeat(conn)
                    next_hb = now + 1.0
                for msg_id, interval in list(self.intervals.items()):
                    if now - self.last_sent.get(msg_id, 0.0) >= interval:
                        self.last_sent[msg_id] = now
                        self.stream(conn, msg_id)
                if station is not None:
                    if now >= next_feed:
                        self.report_to_grid(station, now)
                        next_feed = now + 1.0
                    station.flush(now)
                if truth is not None and now >= next_truth:
                    st = self.ap.state
                    truth.write(f"{now:.3f},{st.lat:.8f},{st.lon:.8f},{st.alt_m:.3f}\n")
                    next_truth = now + 0.1
                # Sleep until the next step, or until a message arrives (answer at once).
                remaining = max(0.0, period - (time.time() - now))
                fd = getattr(conn, "fd", None)
                if fd is not None and fd >= 0:
                    with contextlib.suppress(OSError, ValueError):
                        select.select([fd], [], [], remaining)
                else:
                    stop.wait(remaining)
        finally:
            close_quietly(conn)
            if station:
                station.close()
            if truth:
                truth.close()
