"""``dacm link``: one drone's MAVLink agent.

Verifies each command's tag, expiry and sequence, turns it into MAVLink steps,
sends each until the autopilot's COMMAND_ACK (retransmitting with the
confirmation field counted up), and publishes the result, the drone's
telemetry from GLOBAL_POSITION_INT and the link state. It never reports a
success that the autopilot did not acknowledge.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from dataclasses import dataclass

from prometheus_client import Counter

from services.common.auth import drone_key, verify
from services.common.config import Settings
from services.common.keys import Keys
from services.common.logs import log
from services.common.mavlink import COPTER_MODE_NAMES, RESULT_NAMES, connect, mavlink
from services.common.schemas import (
    Command,
    CommandAck,
    DecodeError,
    LinkState,
    Telemetry,
    decode,
    encode,
)
from services.common.session import open_session, to_queue
from services.drone_link.translate import Step, steps_for

logger = logging.getLogger("dacm.link")

RESULTS = Counter("dacm_link_command_results_total", "Command results", ["result"])
TELEMETRY = Counter("dacm_link_telemetry_total", "Telemetry messages published")


@dataclass
class InFlight:
    cmd: Command
    steps: list[Step]
    index: int = 0
    attempts: int = 0
    """Sends of the current step (its confirmation field counts them)."""
    sends: int = 0
    """Sends of all steps, reported with the result."""
    sent_at: float = 0.0


class CommandGate:
    """Authentication, expiry and replay checks of incoming commands (pure)."""

    def __init__(self, drone: str, key: bytes) -> None:
        self.drone = drone
        self.key = key
        self.last_seq = -1

    def check(self, cmd: Command, now: float) -> str | None:
        """None when the command may run, else the refusal."""
        if cmd.drone != self.drone or not verify(cmd, self.key):
            return "bad_tag"
        if now > cmd.expires:
            return "expired"
        if cmd.seq <= self.last_seq:
            return "replayed"
        self.last_seq = cmd.seq
        return None


class LinkAgent:
    def __init__(self, settings: Settings, drone: str, uri: str, key: bytes | None = None) -> None:
        self.settings = settings
        self.cfg = settings.link
        self.drone = drone
        self.uri = uri
        self.keys = Keys(settings.zenoh.prefix)
        self.gate = CommandGate(drone, key or drone_key(settings.security.command_secret, drone))
        self.inbox: queue.Queue = queue.Queue()
        self.pending: deque[Command] = deque()
        self.inflight: InFlight | None = None
        self.target_system = 0
        self.target_component = 0
        self.last_heartbeat = 0.0
        self.mode = ""
        self.armed = False
        self.autopilot = ""
        self.connected = False

    # -- MAVLink side ------------------------------------------------------------------
    def on_mavlink(self, conn, msg, session, now: float) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if msg.type == mavlink.MAV_TYPE_GCS or msg.get_srcSystem() == self.cfg.system_id:
                return
            if not self.target_system:
                self.target_system = msg.get_srcSystem()
            if msg.get_srcSystem() != self.target_system:
                return
            # pymavlink leaves target_component at 0; set it from the heartbeat.
            self.target_component = msg.get_srcComponent()
            self.last_heartbeat = now
            self.mode = COPTER_MODE_NAMES.get(msg.custom_mode, str(msg.custom_mode))
            self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            self.autopilot = {mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: "ardupilot",
                              mavlink.MAV_AUTOPILOT_PX4: "px4"}.get(msg.autopilot, str(msg.autopilot))
            if not self.connected:
                self.connected = True
                log(logger, logging.INFO, "link up", drone=self.drone, autopilot=self.autopilot,
                    system=self.target_system)
                self.request_streams(conn)
        elif kind == "GLOBAL_POSITION_INT" and msg.get_srcSystem() == self.target_system:
            tel = Telemetry(t=now, drone=self.drone, lat=msg.lat / 1e7, lon=msg.lon / 1e7,
                            alt_m=msg.alt / 1000.0, ve=msg.vy / 100.0, vn=msg.vx / 100.0,
                            vu=-msg.vz / 100.0,
                            heading_deg=(msg.hdg / 100.0) if msg.hdg != 65535 else 0.0,
                            relative_alt_m=msg.relative_alt / 1000.0, mode=self.mode, armed=self.armed)
            session.put(self.keys.telemetry(self.drone), encode(tel))
            TELEMETRY.inc()
        elif kind == "COMMAND_ACK" and self.inflight is not None:
            step = self.inflight.steps[self.inflight.index]
            if msg.command != step.command:
                return
            if msg.result == mavlink.MAV_RESULT_IN_PROGRESS:
                self.inflight.sent_at = now
                return
            if msg.result == mavlink.MAV_RESULT_ACCEPTED:
                self.inflight.index += 1
                self.inflight.attempts = 0
                if self.inflight.index >= len(self.inflight.steps):
                    self.finish(session, "accepted", "", now)
                else:
                    self.send_step(conn, now)
                return
            name = RESULT_NAMES.get(msg.result, str(msg.result))
            result = "unsupported" if name == "unsupported" else ("denied" if name in (
                "denied", "temporarily_rejected") else "failed")
            self.finish(session, result, f"{self.mav_name(step.command)}: {name}", now)

    def request_streams(self, conn) -> None:
        interval_us = 1e6 / self.cfg.telemetry_hz
        for msg_id in (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink.MAVLINK_MSG_ID_MISSION_CURRENT):
            conn.mav.command_long_send(self.target_system, self.target_component,
                                       mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                       msg_id, interval_us, 0, 0, 0, 0, 0)

    @staticmethod
    def mav_name(command: int) -> str:
        entry = mavlink.enums["MAV_CMD"].get(command)
        return entry.name if entry else str(command)

    def send_step(self, conn, now: float) -> None:
        fl = self.inflight
        step = fl.steps[fl.index]
        p = step.params
        confirmation = min(fl.attempts, 255)
        if step.as_int:
            conn.mav.command_int_send(self.target_system, self.target_component, step.frame,
                                      step.command, 0, 0, p[0], p[1], p[2], p[3],
                                      int(p[4]), int(p[5]), float(p[6]))
        else:
            conn.mav.command_long_send(self.target_system, self.target_component, step.command,
                                       confirmation, *p)
        fl.attempts += 1
        fl.sends += 1
        fl.sent_at = now

    def finish(self, session, result: str, detail: str, now: float) -> None:
        fl = self.inflight
        self.inflight = None
        self.publish_ack(session, fl.cmd, result, detail, fl.sends, now)

    def publish_ack(self, session, cmd: Command, result: str, detail: str, attempts: int,
                    now: float) -> None:
        ack = CommandAck(t=now, id=cmd.id, drone=self.drone, result=result, detail=detail,
                         attempts=attempts)
        session.put(self.keys.cmd_ack(self.drone), encode(ack))
        RESULTS.labels(result).inc()
        log(logger, logging.INFO if result == "accepted" else logging.WARNING, "command result",
            drone=self.drone, id=cmd.id, type=cmd.type, result=result, detail=detail)

    # -- zenoh side --------------------------------------------------------------------
    def on_command(self, payload: bytes, session, now: float) -> None:
        try:
            cmd = decode(payload, Command)
        except DecodeError as err:
            RESULTS.labels("malformed").inc()
            log(logger, logging.WARNING, "malformed command", error=str(err)[:200])
            return
        refusal = self.gate.check(cmd, now)
        if refusal:
            self.publish_ack(session, cmd, refusal, "refused by the link agent", 0, now)
            return
        self.pending.append(cmd)

    def tick(self, conn, session, now: float) -> None:
        """Start the next command, retransmit or time out the one in flight."""
        self.connected = self.connected and now - self.last_heartbeat <= self.cfg.link_timeout_s
        fl = self.inflight
        if fl is not None and now - fl.sent_at >= self.cfg.ack_timeout_s:
            if not self.connected:
                self.finish(session, "link_down", "no heartbeat from the autopilot", now)
            elif fl.attempts > self.cfg.retries:
                self.finish(session, "timeout",
                            f"no COMMAND_ACK for {self.mav_name(fl.steps[fl.index].command)}", now)
            else:
                self.send_step(conn, now)
        while self.inflight is None and self.pending:
            cmd = self.pending.popleft()
            if now > cmd.expires:
                self.publish_ack(session, cmd, "expired", "expired while queued", 0, now)
                continue
            if not self.connected:
                self.publish_ack(session, cmd, "link_down", "no heartbeat from the autopilot", 0, now)
                continue
            try:
                steps = steps_for(cmd)
            except ValueError as err:
                self.publish_ack(session, cmd, "unsupported", str(err), 0, now)
                continue
            self.inflight = InFlight(cmd, steps)
            self.send_step(conn, now)

    def run(self, stop: threading.Event) -> None:
        conn = connect(self.uri, self.cfg.system_id, self.cfg.component_id)
        with open_session(self.settings.zenoh) as session:
            sub = session.declare_subscriber(self.keys.cmd(self.drone), to_queue(self.inbox))
            token = session.liveliness().declare_token(self.keys.alive("link", self.drone))
            log(logger, logging.INFO, "link agent running", drone=self.drone, mavlink=self.uri)
            next_hb = 0.0
            try:
                while not stop.is_set():
                    now = time.time()
                    if now >= next_hb:
                        conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                                0, 0, mavlink.MAV_STATE_ACTIVE)
                        state = LinkState(t=now, drone=self.drone, connected=self.connected,
                                          heartbeat_age_s=now - self.last_heartbeat if self.last_heartbeat else -1.0,
                                          mode=self.mode, armed=self.armed, autopilot=self.autopilot)
                        session.put(self.keys.link(self.drone), encode(state))
                        next_hb = now + 1.0 / self.cfg.heartbeat_hz
                    msg = conn.recv_match(blocking=True, timeout=0.02)
                    while msg is not None:
                        if msg.get_type() != "BAD_DATA":
                            self.on_mavlink(conn, msg, session, time.time())
                        msg = conn.recv_match(blocking=False)
                    while True:
                        try:
                            _key, payload, _ = self.inbox.get_nowait()
                        except queue.Empty:
                            break
                        self.on_command(payload, session, time.time())
                    self.tick(conn, session, time.time())
            finally:
                token.undeclare()
                sub.undeclare()
                conn.close()


def run(settings: Settings, drone: str, uri: str, stop: threading.Event) -> None:
    LinkAgent(settings, drone, uri).run(stop)
