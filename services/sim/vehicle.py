"""``dacm sim vehicle``: a simulated autopilot speaking MAVLink 2.

An ArduCopter-, ArduPlane- or PX4-like vehicle (multirotor or fixed-wing kinematics) whose
flight logic (:mod:`services.sim.autopilot`) answers as the real autopilots do: arming refused
during a pre-arm time, GUIDED takeoff, reposition and AUTO refused on the ground, LOITER that
sinks with no pilot, a speed lost at each mode change, auto-disarm on the ground. This shell
adds the wire: heartbeats, the streams asked for with SET_MESSAGE_INTERVAL (nothing until
asked, as ArduPilot), the mission protocol, MAVLink 2 signing, and a reboot (SIGUSR2: silence,
a new boot clock, the streams and the mission forgotten, lat 0/lon 0 until its position is
back, uploads refused with MAV_MISSION_NO_SPACE while it boots: as SITL did). It reports
itself into the grid as a drone carrying an EC device would. It stands in for ArduPilot SITL
and PX4, which the CI machine cannot run.
"""

from __future__ import annotations

import contextlib
import logging
import math
import select
import signal
import threading
import time
from dataclasses import dataclass, field

from services.common.geodesy import FT, KT
from services.common.logs import log
from services.common.mavlink import close_quietly, connect, mavlink
from services.ingest.parse import format_record
from services.sim.autopilot import FlightLogic
from services.sim.station import SimulatedStations, StationModel

logger = logging.getLogger("dacm.sim.vehicle")

MISSION_RETRY_S = 1.0
NO_FIX_S = 6.0
REBOOT_SILENT_S = 1.5
"""A reboot: no MAVLink at all for this long."""
BOOT_BUSY_S = 2.0
"""After boot, MISSION_COUNT is refused with MAV_MISSION_NO_SPACE this long (SITL: the upload at
link-up was refused, the same upload 2 s later succeeded)."""
REBOOT_NO_FIX_S = 3.0
"""After a reboot, lat 0/lon 0 for this long (the EKF has no position yet)."""


@dataclass
class MissionUpload:
    """The vehicle's side of the mission protocol (MISSION_COUNT, MISSION_REQUEST_INT,
    MISSION_ITEM_INT, MISSION_ACK)."""

    count: int = 0
    items: dict[int, tuple[int, tuple[float, float, float]]] = field(default_factory=dict)
    """seq -> (MAV_CMD, point)."""
    next_seq: int = 0
    asked_at: float = 0.0
    tries: int = 0
    active: bool = False


class VehicleSim:
    """The I/O shell: MAVLink on one side, grid-feed datagrams on the other."""

    def __init__(self, uri: str, logic: FlightLogic, system_id: int = 1,
                 feed: tuple[str, int] | list[tuple[str, int]] | None = None, transponder: str = "",
                 start_at: float | None = None, rate_hz: float = 20.0,
                 signing_key: bytes | None = None, stations: list[StationModel] | None = None,
                 truth_log: str | None = None, airborne: bool = False,
                 sealed_as: tuple[str, bytes] | None = None, feed_until: float | None = None) -> None:
        self.uri = uri
        self.sealed_as = sealed_as
        self.feed_until = feed_until
        """Epoch after which its EC reports no longer reach the grid (a station over it gone deaf,
        or its transponder off): the feed's station keeps its keep-alives."""
        self.no_fix_until = 0.0
        """SIGUSR1: report lat 0, lon 0 for NO_FIX_S (a position lost)."""
        self.reboot_requested = False
        """SIGUSR2: reboot (a watchdog reset in flight)."""
        self.silent_until = 0.0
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
        """In the air from the start, at cruise along the first leg (as fast-time scenarios start)."""
        if airborne:
            self.ap.in_air()

    # -- commands ------------------------------------------------------------------------
    def handle(self, conn, msg, now: float) -> None:
        kind = msg.get_type()
        target = getattr(msg, "target_system", 0)
        if target not in (0, self.system_id):
            return
        if kind == "COMMAND_LONG":
            self.ack(conn, msg.command, self.command_long(msg, now))
        elif kind == "COMMAND_INT":
            p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
            self.ack(conn, msg.command, self.ap.command(msg.command, p, now, as_int=True, frame=msg.frame))
        elif kind == "SET_MODE":
            self.ap.set_mode(self.ap.family.mode_name(int(msg.custom_mode)))
        elif kind == "MISSION_COUNT":
            if time.monotonic() - self.boot < BOOT_BUSY_S:
                conn.mav.mission_ack_send(255, 0, mavlink.MAV_MISSION_NO_SPACE)
                return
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
            self.upload.items[msg.seq] = (int(msg.command), (msg.x / scale, msg.y / scale, alt))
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
        home = 1 if self.ap.family.name != "px4" and items else 0
        takeoff = len(items) > home and items[home][0] == mavlink.MAV_CMD_NAV_TAKEOFF
        self.ap.mission = [point for _cmd, point in items[home + int(takeoff):]]
        self.ap.mission_takeoff = takeoff
        self.ap.current = 0
        self.upload.active = False
        conn.mav.mission_ack_send(255, 0, mavlink.MAV_MISSION_ACCEPTED)

    def command_long(self, msg, now: float) -> int:
        if msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            if msg.param2 < 0:
                self.intervals.pop(int(msg.param1), None)
            else:
                self.intervals[int(msg.param1)] = (msg.param2 or 100_000) / 1e6
            return mavlink.MAV_RESULT_ACCEPTED
        if msg.command == mavlink.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN:
            # ArduPilot refuses a commanded reboot while armed (GCS_Common handle_preflight_reboot).
            if self.ap.armed:
                return mavlink.MAV_RESULT_FAILED
            self.reboot_requested = True
            return mavlink.MAV_RESULT_ACCEPTED
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        # ArduCopter's mav_frame_for_command_long: a NAV_TAKEOFF as COMMAND_LONG is relative to home.
        frame = mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT if msg.command == mavlink.MAV_CMD_NAV_TAKEOFF \
            else mavlink.MAV_FRAME_GLOBAL_INT
        return self.ap.command(msg.command, p, now, as_int=False, frame=frame)

    def reboot(self, now: float) -> None:
        """Restart: silent for REBOOT_SILENT_S, a new boot clock, the streams and the mission
        gone (as SITL started with wiped storage; a real ArduPilot keeps its mission, and the
        agent uploads it again either way), no position for REBOOT_NO_FIX_S. Armed and in the
        air it goes on holding where it is (ArduPilot restores its arming after a watchdog
        reset in flight; this simulator holds rather than falls, so the agent's recovery shows)."""
        self.reboot_requested = False
        ap = self.ap
        self.silent_until = now + REBOOT_SILENT_S
        self.boot = time.monotonic() + REBOOT_SILENT_S
        self.intervals.clear()
        self.upload = MissionUpload()
        ap.mission, ap.mission_takeoff, ap.current = [], False, 0
        ap.speed_ms = None
        hold = "BRAKE" if "BRAKE" in ap.family.modes else ap.family.hold_mode
        ap.set_mode(hold if ap.armed and not ap.landed else next(iter(ap.family.modes)))
        self.no_fix_until = now + REBOOT_SILENT_S + REBOOT_NO_FIX_S
        log(logger, logging.WARNING, "vehicle rebooting", mode=ap.mode, armed=ap.armed)

    @staticmethod
    def ack(conn, command: int, result: int) -> None:
        conn.mav.command_ack_send(command, result)

    # -- streams -------------------------------------------------------------------------
    def boot_ms(self) -> int:
        return max(0, int((time.monotonic() - self.boot) * 1000)) & 0xFFFFFFFF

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
            conn.mav.global_position_int_send(self.boot_ms(), 0, 0, 0, 0, 0, 0, 0, 65535)
        elif msg_id == mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            conn.mav.global_position_int_send(
                self.boot_ms(), int(round(s.lat * 1e7)), int(round(s.lon * 1e7)), int(round(s.alt_m * 1000)),
                int(round((s.alt_m - self.ap.home[2]) * 1000)),
                int(round(s.vn * 100)), int(round(s.ve * 100)), int(round(-s.vu * 100)),
                int(round(s.heading_deg * 100)) % 36000)
        elif msg_id == mavlink.MAVLINK_MSG_ID_MISSION_CURRENT:
            conn.mav.mission_current_send(self.ap.mission_item)
        elif msg_id == mavlink.MAVLINK_MSG_ID_SYS_STATUS:
            conn.mav.sys_status_send(0, 0, 0, 500, int(self.ap.battery_v * 1000), -1,
                                     self.ap.battery_pct, 0, 0, 0, 0, 0, 0)
        elif msg_id == mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            conn.mav.extended_sys_state_send(0, self.ap.landed_state())
        elif msg_id == mavlink.MAVLINK_MSG_ID_SYSTEM_TIME:
            conn.mav.system_time_send(int(time.time() * 1e6), self.boot_ms())
        elif msg_id == mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT:
            target = self.ap.position_target()
            if target is not None:
                lat, lon, alt = target
                conn.mav.position_target_global_int_send(
                    self.boot_ms(), mavlink.MAV_FRAME_GLOBAL_INT, 0xFF8, int(round(lat * 1e7)),
                    int(round(lon * 1e7)), alt, 0, 0, 0, 0, 0, 0, 0, 0)

    def report_to_grid(self, stations: SimulatedStations, now: float) -> None:
        s = self.ap.state

        def record(lat: float, lon: float) -> bytes:
            return format_record(now, self.transponder, "PAW", lat, lon, s.alt_m / FT, s.heading_deg,
                                 math.hypot(s.ve, s.vn) / KT, self.transponder[:8], s.vu / FT * 60.0).encode()

        stations.report(s.lat, s.lon, record, now)

    def launch(self) -> None:
        """``--start-at``: a pilot's launch, done at once: armed, in the air at the start point,
        the mission running (the route starts at the start altitude)."""
        self.ap.armed = True
        self.ap.in_air()
        self.ap.mission_takeoff = True
        self.ap.set_mode(self.ap.family.mission_mode)
        if self.airborne:
            self.ap.take_off_at_cruise()

    def say(self, conn) -> None:
        while self.ap.messages:
            text = self.ap.messages.pop(0)
            conn.mav.statustext_send(mavlink.MAV_SEVERITY_INFO, text.encode()[:50])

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
            signal.signal(signal.SIGUSR2, lambda *_: setattr(self, "reboot_requested", True))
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
                if self.reboot_requested:
                    self.reboot(now)
                silent = now < self.silent_until
                while True:
                    msg = conn.recv_match(blocking=False)
                    if msg is None:
                        break
                    if msg.get_type() != "BAD_DATA" and not silent:
                        self.handle(conn, msg, now)
                if not silent and self.upload.active and now - self.upload.asked_at > MISSION_RETRY_S:
                    if self.upload.tries >= 5:
                        self.upload.active = False
                        conn.mav.mission_ack_send(255, 0, mavlink.MAV_MISSION_OPERATION_CANCELLED)
                    else:
                        self.request_item(conn, now)
                if self.start_at is not None and now >= self.start_at:
                    self.start_at = None
                    self.launch()
                self.ap.tick(now - last, now)
                last = now
                if not silent:
                    self.say(conn)
                    if now >= next_hb:
                        self.heartbeat(conn)
                        next_hb = now + 1.0
                    for msg_id, interval in list(self.intervals.items()):
                        if now - self.last_sent.get(msg_id, 0.0) >= interval:
                            self.last_sent[msg_id] = now
                            self.stream(conn, msg_id)
                if station is not None:
                    if now >= next_feed:
                        if self.feed_until is None or now <= self.feed_until:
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
