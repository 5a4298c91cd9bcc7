"""``dacm sim vehicle``: a simulated ArduCopter-like multirotor speaking MAVLink 2.

It answers heartbeats, arming, mode changes, GUIDED reposition (as
COMMAND_INT only, as ArduCopter does), mission jumps and message intervals
with the COMMAND_ACK results a real ArduCopter gives, flies kinematically,
streams GLOBAL_POSITION_INT once asked, and reports itself into the grid as
a drone carrying an EC device would.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
from dataclasses import dataclass, field

from services.common.geodesy import FT, KT
from services.common.logs import log
from services.common.mavlink import COPTER_MODE_NAMES, COPTER_MODES, connect, mavlink
from services.ingest.parse import format_record
from services.sim.kinematics import VehicleModel, VehicleState, step_towards

logger = logging.getLogger("dacm.sim.vehicle")

ACCEPT_RADIUS_M = 2.0


@dataclass
class Autopilot:
    """The vehicle's flight logic, without any I/O (time passed in)."""

    state: VehicleState
    model: VehicleModel
    mission: list[tuple[float, float, float]]
    """Mission items 1..N (item 0 is home, as in ArduPilot)."""
    cruise_ms: float = 10.0
    home: tuple[float, float, float] = (0.0, 0.0, 0.0)
    armed: bool = False
    mode: int = COPTER_MODES["STABILIZE"]
    current: int = 1
    guided_target: tuple[float, float, float] | None = None
    hold_target: tuple[float, float, float] | None = None
    guided_speed: float | None = None
    intervals: dict[int, float] = field(default_factory=dict)
    loop: bool = False

    def __post_init__(self) -> None:
        if self.home == (0.0, 0.0, 0.0):
            self.home = (self.state.lat, self.state.lon, self.state.alt_m)

    def set_mode(self, mode: int) -> int:
        if mode not in COPTER_MODE_NAMES:
            return mavlink.MAV_RESULT_UNSUPPORTED
        if mode == COPTER_MODES["AUTO"] and not self.mission:
            return mavlink.MAV_RESULT_FAILED
        self.mode = mode
        if mode in (COPTER_MODES["LOITER"], COPTER_MODES["BRAKE"]):
            self.hold_target = (self.state.lat, self.state.lon, self.state.alt_m)
        if mode == COPTER_MODES["GUIDED"] and self.guided_target is None:
            self.guided_target = (self.state.lat, self.state.lon, self.state.alt_m)
        return mavlink.MAV_RESULT_ACCEPTED

    def reposition(self, lat: float, lon: float, alt: float, speed: float, change_mode: bool) -> int:
        if not self.armed:
            return mavlink.MAV_RESULT_DENIED
        if self.mode != COPTER_MODES["GUIDED"]:
            if not change_mode:
                return mavlink.MAV_RESULT_DENIED
            self.mode = COPTER_MODES["GUIDED"]
        self.guided_target = (lat, lon, alt)
        self.guided_speed = speed if speed > 0 else None
        return mavlink.MAV_RESULT_ACCEPTED

    def set_current(self, seq: int) -> int:
        if not 1 <= seq <= len(self.mission):
            return mavlink.MAV_RESULT_DENIED
        self.current = seq
        return mavlink.MAV_RESULT_ACCEPTED

    def target(self) -> tuple[tuple[float, float, float] | None, float]:
        if not self.armed:
            return None, 0.0
        if self.mode == COPTER_MODES["AUTO"] and self.mission:
            return self.mission[self.current - 1], self.cruise_ms
        if self.mode == COPTER_MODES["GUIDED"]:
            return self.guided_target, self.guided_speed or self.model.max_speed_ms
        if self.mode == COPTER_MODES["RTL"]:
            return self.home, self.cruise_ms
        return self.hold_target, self.cruise_ms

    def tick(self, dt: float) -> None:
        if self.armed and self.mode == COPTER_MODES["AUTO"] and self.mission:
            wp = self.mission[self.current - 1]
            if self.state.distance_to(*wp) <= ACCEPT_RADIUS_M:
                if self.current < len(self.mission):
                    self.current += 1
                elif self.loop:
                    self.current = 1
        target, speed = self.target()
        if self.armed:
            self.state = step_towards(self.state, target, speed, self.model, dt)


class VehicleSim:
    """The I/O shell: MAVLink on one side, grid-feed datagrams on the other."""

    def __init__(self, uri: str, autopilot: Autopilot, system_id: int = 1,
                 feed: tuple[str, int] | None = None, transponder: str = "",
                 start_at: float | None = None, rate_hz: float = 20.0) -> None:
        self.uri = uri
        self.ap = autopilot
        self.system_id = system_id
        self.feed = feed
        self.transponder = transponder
        self.start_at = start_at
        self.rate_hz = rate_hz
        self.boot = time.monotonic()
        self.last_sent: dict[int, float] = {}

    def handle(self, conn, msg) -> None:
        kind = msg.get_type()
        if kind == "COMMAND_LONG" and msg.target_system in (0, self.system_id):
            self.ack(conn, msg.command, self.command_long(msg))
        elif kind == "COMMAND_INT" and msg.target_system in (0, self.system_id):
            self.ack(conn, msg.command, self.command_int(msg))
        elif kind == "SET_MODE" and msg.target_system in (0, self.system_id):
            self.ap.set_mode(int(msg.custom_mode))

    def command_long(self, msg) -> int:
        cmd = msg.command
        ap = self.ap
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            ap.armed = msg.param1 >= 0.5
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd == mavlink.MAV_CMD_DO_SET_MODE:
            return ap.set_mode(int(msg.param2))
        if cmd == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            return ap.set_current(int(msg.param1))
        if cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            interval_us = msg.param2
            if interval_us < 0:
                ap.intervals.pop(int(msg.param1), None)
            else:
                ap.intervals[int(msg.param1)] = (interval_us or 100_000) / 1e6
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            if msg.param2 <= 0:
                return mavlink.MAV_RESULT_DENIED
            ap.cruise_ms = min(msg.param2, ap.model.max_speed_ms)
            return mavlink.MAV_RESULT_ACCEPTED
        if cmd == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return ap.set_mode(COPTER_MODES["RTL"])
        return mavlink.MAV_RESULT_UNSUPPORTED  # DO_REPOSITION as COMMAND_LONG included

    def command_int(self, msg) -> int:
        if msg.command != mavlink.MAV_CMD_DO_REPOSITION:
            return mavlink.MAV_RESULT_UNSUPPORTED
        lat, lon = msg.x / 1e7, msg.y / 1e7
        alt = msg.z
        if msg.frame in (mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            alt += self.ap.home[2]
        elif msg.frame not in (mavlink.MAV_FRAME_GLOBAL, mavlink.MAV_FRAME_GLOBAL_INT):
            return mavlink.MAV_RESULT_DENIED
        if not (-90 <= lat <= 90 and -180 <= lon <= 180) or (msg.x == 0 and msg.y == 0):
            return mavlink.MAV_RESULT_DENIED
        change_mode = int(msg.param2) & mavlink.MAV_DO_REPOSITION_FLAGS_CHANGE_MODE
        return self.ap.reposition(lat, lon, alt, msg.param1, bool(change_mode))

    @staticmethod
    def ack(conn, command: int, result: int) -> None:
        conn.mav.command_ack_send(command, result)

    def heartbeat(self, conn) -> None:
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.ap.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        conn.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                base, self.ap.mode,
                                mavlink.MAV_STATE_ACTIVE if self.ap.armed else mavlink.MAV_STATE_STANDBY)

    def position(self, conn) -> None:
        s = self.ap.state
        conn.mav.global_position_int_send(
            int((time.monotonic() - self.boot) * 1000) & 0xFFFFFFFF,
            int(round(s.lat * 1e7)), int(round(s.lon * 1e7)), int(round(s.alt_m * 1000)),
            int(round((s.alt_m - self.ap.home[2]) * 1000)),
            int(round(s.vn * 100)), int(round(s.ve * 100)), int(round(-s.vu * 100)),
            int(round(s.heading_deg * 100)) % 36000)

    def report_to_grid(self, sock: socket.socket, now: float) -> None:
        s = self.ap.state
        line = format_record(now, self.transponder, "PAW", s.lat, s.lon, s.alt_m / FT,
                             s.heading_deg, math.hypot(s.ve, s.vn) / KT, self.transponder[:8],
                             s.vu / FT * 60.0)
        sock.sendto(line.encode(), self.feed)

    def run(self, stop: threading.Event) -> None:
        conn = connect(self.uri, self.system_id, 1)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM) if self.feed else None
        log(logger, logging.INFO, "vehicle running", mavlink=self.uri, system_id=self.system_id,
            transponder=self.transponder, feed=str(self.feed))
        period = 1.0 / self.rate_hz
        last = time.time()
        next_hb = next_feed = last
        try:
            while not stop.is_set():
                while True:
                    msg = conn.recv_match(blocking=False)
                    if msg is None:
                        break
                    if msg.get_type() != "BAD_DATA":
                        self.handle(conn, msg)
                now = time.time()
                if self.start_at is not None and now >= self.start_at:
                    self.ap.armed = True
                    self.ap.set_mode(COPTER_MODES["AUTO"])
                    self.start_at = None
                self.ap.tick(now - last)
                last = now
                if now >= next_hb:
                    self.heartbeat(conn)
                    next_hb = now + 1.0
                for msg_id, interval in list(self.ap.intervals.items()):
                    if now - self.last_sent.get(msg_id, 0.0) >= interval:
                        self.last_sent[msg_id] = now
                        if msg_id == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
                            self.position(conn)
                        elif msg_id == mavlink.MAVLINK_MSG_ID_MISSION_CURRENT:
                            conn.mav.mission_current_send(self.ap.current)
                if sock is not None and now >= next_feed:
                    self.report_to_grid(sock, now)
                    next_feed = now + 1.0
                stop.wait(max(0.0, period - (time.time() - now)))
        finally:
            conn.close()
            if sock:
                sock.close()
