"""``dacm link``: one drone's MAVLink agent.

Verifies each command's tag, expiry and sequence, turns it into MAVLink steps
by the autopilot family's conventions (read from its HEARTBEAT), sends each
until the autopilot's COMMAND_ACK (retransmitting with the confirmation field
counted up, retrying arming while pre-arm checks refuse it), then checks the
effect (the mode in the next HEARTBEAT, the mission item in MISSION_CURRENT,
the autopilot's own target in POSITION_TARGET_GLOBAL_INT or its motion, the
altitude a hold must keep) before it publishes success. It never reports a
success that the autopilot did not acknowledge. A speed it was told stays in
force: it is sent again after every mode change (ArduCopter resets it). The
route is uploaded as a mission without blocking, retried until the autopilot
takes it, and again after every autopilot reboot (its boot clock going back),
after which the drone is put back on what it was doing. It publishes the
drone's telemetry (GLOBAL_POSITION_INT, once the position can be trusted),
the link state twice a second, and alerts when the link is lost or comes back,
the mission fails or lands, or the autopilot reboots; MAVLink 2 signing when a
key is given.
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import select
import socket
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass

from prometheus_client import Counter, Histogram

from services.common.auth import command_seq, drone_key, seq_bound_to_time, verify
from services.common.autopilots import ARDUCOPTER, Autopilot, from_heartbeat
from services.common.config import Settings
from services.common.geodesy import (
    haversine_scalar_m,
    heading_offset_deg,
    initial_bearing_deg,
    region_of,
)
from services.common.keys import Keys
from services.common.logs import log
from services.common.mavlink import RESULT_NAMES, close_quietly, connect, mavlink
from services.common.registry import RegistryView
from services.common.schemas import (
    Alert,
    Command,
    CommandAck,
    DecodeError,
    LinkState,
    Telemetry,
    decode,
    encode,
)
from services.common.session import open_session, to_queue
from services.drone_link.mission import MissionUpload
from services.drone_link.position import PositionCheck
from services.drone_link.translate import Plan, plan_for

logger = logging.getLogger("dacm.link")

RESULTS = Counter("dacm_link_command_results_total", "Command results", ["result"])
TELEMETRY = Counter("dacm_link_telemetry_total", "Telemetry messages published")
REFUSED = Counter("dacm_link_positions_refused_total", "Autopilot positions not published", ["problem"])
SAFE_STATES = Counter("dacm_link_safe_states_total", "Safe states the dead-man's switch carried out", ["state"])
HEARTBEATS = Counter("dacm_link_heartbeats_total", "Deconflict heartbeats, by verdict", ["result"])
ROUND_TRIP = Histogram("dacm_link_command_seconds", "Command receipt to result",
                       buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.0, 5.0))
RECONNECT_S = 1.0
LOOP_S = 0.02
"""Longest sleep of the loop; MAVLink data and commands wake it at once."""
POSITION_STALE_S = 2.0
MOTION = {"reposition", "altitude", "hold", "resume", "return_to_start", "rtl", "takeoff", "land"}
"""Commands that say where the drone goes: a newer one supersedes an older one."""
TARGET_MATCH_M = 5.0
"""The autopilot's target is the commanded one within this (its own rounding, 1e-7 degrees, is
centimetres; a target another sender set is metres to kilometres away)."""
TARGET_SETTLE_S = 0.5
"""The target must still be the commanded one this long after the ack: a reposition replaced
100 ms later by another is not an accepted reposition."""
HOLD_ALT_TOLERANCE_M = 2.0
HOLD_CHECK_S = 1.5
"""A hold is in effect once the drone has kept its altitude (within the tolerance) this long."""
MOTION_MIN_MS = 1.0
"""Without a target message, a reposition shows in motion towards the target (or being there)."""
STREAMS_STALE_S = 2.0
"""Heartbeats but no position for this long: the streams are asked for again (a rebooted
autopilot forgets SET_MESSAGE_INTERVAL)."""
REBOOT_BACK_MS = 1000
"""The boot clock went back by more than this: the autopilot restarted."""
WAIT_LIMIT_S = 90.0
"""A takeoff's climb that has not reached its altitude by then has failed."""


@dataclass
class InFlight:
    cmd: Command
    plan: Plan
    received: float
    index: int = 0
    attempts: int = 0
    """Sends of the current step (its confirmation field counts them)."""
    sends: int = 0
    """Sends of all steps, reported with the result."""
    sent_at: float = 0.0
    """When the current step was last sent, on the monotonic clock (its retry timer)."""
    first_sent: float = 0.0
    """When the first step was first sent, by the wall clock (reported in the ack)."""
    first_sent_mono: float = 0.0
    acked_at: float = 0.0
    """When the autopilot acked the last step, by the wall clock: what came after it (a target,
    a position, a mission item, each stamped so on arrival) is its effect."""
    acked_mono: float = 0.0
    """The same on the monotonic clock: the effect's deadline. A wall clock stepped back after the
    ack makes its effects look older than it, so the check fails at that deadline and says so,
    rather than waiting for as long as the step."""
    wait_until: float = 0.0
    """A wait step's deadline on the monotonic clock (0: the current step is a command)."""


class CommandGate:
    """Authentication, time, expiry and replay checks of incoming commands (pure).

    A command's ``seq`` is its time in microseconds (``auth.command_seq``). One
    stamped ahead of this agent's clock by more than ``max_skew_s``, or whose
    seq is not its time, is refused as ``future`` and not remembered, so a
    validly signed far-future seq (or a forward clock jump on the sender)
    cannot make every later command look replayed. The replay guard starts at
    the agent's own start time: a command captured before a restart is older
    than that and is refused, with no state kept on disk.
    """

    def __init__(self, drone: str, key: bytes, started: float = 0.0, max_skew_s: float = 2.0) -> None:
        self.drone = drone
        self.key = key
        self.max_skew_s = max_skew_s
        floor = command_seq(started) if started else -1
        self.last_seq = {"command": floor, "heartbeat": floor}
        """One guard for heartbeats and one for commands: they come on two keys, and nothing
        orders one key's messages against the other's on the way."""
        self.epoch = 0
        """The newest deconflict epoch seen in an authentic message: an older one is a deposed
        active's (services/deconflict/failover.py), refused as ``fenced``."""

    def check(self, cmd: Command, now: float) -> str | None:
        """None when the command may run, else the refusal."""
        if cmd.drone != self.drone or not verify(cmd, self.key):
            return "bad_tag"
        if not seq_bound_to_time(cmd) or cmd.t > now + self.max_skew_s:
            return "future"
        if cmd.epoch and cmd.epoch < self.epoch:
            return "fenced"
        if cmd.epoch > command_seq(now + self.max_skew_s):
            return "future"  # an epoch is a time too: one far ahead would fence every later active
        if now > cmd.expires:
            return "expired"
        stream = "heartbeat" if cmd.type == "heartbeat" else "command"
        if cmd.seq <= self.last_seq[stream]:
            return "replayed"
        self.last_seq[stream] = cmd.seq
        self.epoch = max(self.epoch, cmd.epoch)
        return None


@dataclass
class DeadMan:
    """The dead-man's switch (pure): deconflict sends a signed heartbeat to each flying drone twice
    a second, saying whether it protects it; when none saying so comes for ``after_s`` while the
    drone flies, the agent puts it in ``safe_state`` itself. Armed by the first heartbeat (each carries the
    registration's safe state and time), so a drone flown with no deconflict at all is not
    stopped by its agent (the api's watchdog reports it unprotected instead). Its ``now`` is
    the monotonic clock (the agent passes ``time.monotonic()``): a wall-clock step must neither
    trip it nor hold it off."""

    safe_state: str = "hold"
    after_s: float = 5.0
    last_beat: float = 0.0
    tripped_at: float = 0.0

    def beat(self, now: float, safe_state: str, after_s: float) -> float:
        """A heartbeat; returns for how long the switch had been tripped (0: it was not)."""
        was = now - self.tripped_at if self.tripped_at else 0.0
        self.last_beat, self.tripped_at = now, 0.0
        self.safe_state, self.after_s = safe_state, after_s if after_s > 0 else self.after_s
        return was

    def due(self, now: float, flying: bool) -> bool:
        """True once, when the switch trips."""
        if not self.last_beat or self.tripped_at or not flying or now - self.last_beat <= self.after_s:
            return False
        self.tripped_at = now
        return True


class LinkAgent:
    def __init__(self, settings: Settings, drone: str, uri: str, key: bytes | None = None,
                 signing_key: bytes | None = None,
                 route: list[tuple[float, float, float]] | None = None) -> None:
        self.settings = settings
        self.cfg = settings.link
        self.drone = drone
        self.uri = uri
        self.keys = Keys(settings.zenoh.prefix)
        self.fixed_key = key is not None
        self.registration = ""
        self.gate = CommandGate(drone, key or drone_key(settings.security.command_secret, drone),
                                started=time.time(), max_skew_s=self.cfg.max_clock_skew_s)
        self.deadman = DeadMan(self.cfg.safe_state, self.cfg.safe_after_s)
        self.position = PositionCheck(self.cfg.max_speed_ms)
        self.signing_key = signing_key
        self.inbox: queue.Queue = queue.Queue()
        self.pending: deque[tuple[Command, float]] = deque()
        self.inflight: InFlight | None = None
        self.verifying: list[InFlight] = []
        self.family: Autopilot = ARDUCOPTER
        self.target_system = 0
        self.target_component = 0
        self.last_heartbeat = 0.0
        self.heartbeat_mono = 0.0
        """When it came on the monotonic clock. Durations here (the dead-man's switch, the
        heartbeat's and the position's ages, the implied speed of a jump) are measured on
        ``time.monotonic()``, which an NTP step or a clock set by hand leaves alone; the wall
        clock only stamps what others compare (telemetry, link state, command expiry); the
        loop's heartbeats and link states, command retries and waits, stream requests and route
        upload retries are timed on the monotonic clock too. With the
        wall clock, a step 2 s ahead tripped the switch and said the autopilot lost, and a step
        back would have held the switch off for as long as the step."""
        self.here_mono = 0.0
        self.mode = ""
        self.armed = False
        self.mission_item = -1
        self.mission_item_t = 0.0
        self.battery_v = 0.0
        self.battery_pct = -1.0
        self.here: Telemetry | None = None
        self.landed_state: int | None = None
        self.active_safe_state = ""
        """The safe state carried out, until another motion command moves the drone."""
        self.heartbeat_t = 0.0
        self.connected = False
        self.ever_connected = False
        self.mission = MissionUpload(route, ARDUCOPTER) if route else None
        self.mission_alerted = ""
        self.boot_ms = -1
        self.reboots = 0
        self.restore: Command | None = None
        """What the drone was doing when its autopilot rebooted, sent again once the mission is back."""
        self.snapshots: deque[tuple[float, str, int, tuple[float, float, float] | None, bool]] = deque(maxlen=120)
        """(t, mode, mission item, our target, flying) at each heartbeat: what the drone did
        before a reboot, which the first heartbeats after it no longer show."""
        self.position_mono = 0.0
        """When the autopilot's last position came, on the monotonic clock."""
        self.position_said = ""
        self.streams_asked = 0.0
        """When the streams were last asked for, on the monotonic clock."""
        self.target_seen: tuple[float, float, float, float] | None = None
        """(t, lat, lon, alt) of the autopilot's last POSITION_TARGET_GLOBAL_INT."""
        self.last_target: tuple[float, float, float] | None = None
        """The last target a reposition of ours set (accepted)."""
        self.speed_ms = 0.0
        """The speed in force (0: the autopilot's own), sent again after each mode change."""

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
            self.heartbeat_mono = time.monotonic()
            self.family = from_heartbeat(msg.autopilot, msg.type)
            previous = self.mode
            self.mode = self.family.mode_name(msg.custom_mode)
            self.armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            if not self.connected:
                self.connected = True
                log(logger, logging.INFO, "link up", drone=self.drone, autopilot=self.family.name,
                    system=self.target_system)
                if self.ever_connected:
                    self.link_alert(session, "link_restored", "link_lost", now)
                self.ever_connected = True
                self.request_streams(conn)
                if self.mission is not None:
                    self.mission.family = self.family
                    self.mission.restart(time.monotonic())
            elif previous and previous != self.mode:
                self.keep_speed(session, now)
            self.snapshots.append((now, self.mode, self.mission_item, self.last_target, self.flying()))
            mono = time.monotonic()
            if mono - self.position_mono > STREAMS_STALE_S and mono - self.streams_asked > STREAMS_STALE_S:
                self.request_streams(conn)
            self.check_effects(session, now)
        elif msg.get_srcSystem() != self.target_system:
            return
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"):
            if self.mission is not None:
                ended = self.mission.on_message(conn, msg, self.target_system, self.target_component,
                                                time.monotonic())
                self.mission_ended(session, ended, now)
        elif kind == "SYSTEM_TIME":
            self.check_boot(conn, session, int(msg.time_boot_ms), now)
        elif kind == "POSITION_TARGET_GLOBAL_INT":
            self.target_seen = (now, msg.lat_int / 1e7, msg.lon_int / 1e7, float(msg.alt))
            self.check_effects(session, now)
        elif kind == "EXTENDED_SYS_STATE":
            self.landed_state = int(msg.landed_state) or None  # 0: undefined
        elif kind == "GPS_RAW_INT":
            self.position.fix_type = int(msg.fix_type)
        elif kind == "EKF_STATUS_REPORT":
            self.position.ekf_flags = int(msg.flags)
        elif kind == "GLOBAL_POSITION_INT":
            self.position_mono = time.monotonic()
            self.check_boot(conn, session, int(msg.time_boot_ms), now)
            if not self.position.check(time.monotonic(), msg.lat, msg.lon, msg.alt, msg.vx, msg.vy, msg.vz):
                REFUSED.labels(self.position.problem.split(":")[0][:40]).inc()
                if self.position.problem != self.position_said:
                    self.position_said = self.position.problem
                    log(logger, logging.WARNING, "autopilot position refused", drone=self.drone,
                        problem=self.position.problem)
                return  # never published: the twin and deconflict see no position, not a wrong one
            if self.position_said:
                log(logger, logging.INFO, "autopilot position usable again", drone=self.drone)
                self.position_said = ""
            tel = Telemetry(t=now, drone=self.drone, lat=msg.lat / 1e7, lon=msg.lon / 1e7,
                            alt_m=msg.alt / 1000.0, ve=msg.vy / 100.0, vn=msg.vx / 100.0,
                            vu=-msg.vz / 100.0,
                            heading_deg=(msg.hdg / 100.0) if msg.hdg != 65535 else 0.0,
                            relative_alt_m=msg.relative_alt / 1000.0, mode=self.mode,
                            armed=self.armed, battery_v=self.battery_v,
                            battery_pct=self.battery_pct, mission_item=self.mission_item)
            self.here = tel
            self.here_mono = time.monotonic()
            session.put(self.keys.telemetry(self.drone), encode(tel))
            TELEMETRY.inc()
        elif kind == "SYS_STATUS":
            self.battery_v = msg.voltage_battery / 1000.0 if msg.voltage_battery != 65535 else 0.0
            self.battery_pct = float(msg.battery_remaining)
        elif kind == "MISSION_CURRENT":
            self.mission_item = int(msg.seq)
            self.mission_item_t = now
            self.check_effects(session, now)
        elif kind == "COMMAND_ACK" and self.inflight is not None:
            self.on_ack(conn, msg, session, now)

    def on_ack(self, conn, msg, session, now: float) -> None:
        fl = self.inflight
        step = fl.plan.steps[fl.index]
        if msg.command != step.command or fl.wait_until:
            return
        if msg.result == mavlink.MAV_RESULT_IN_PROGRESS:
            fl.sent_at = time.monotonic()
            return
        if msg.result == mavlink.MAV_RESULT_ACCEPTED:
            self.advance(conn, session, now)
            return
        name = RESULT_NAMES.get(msg.result, str(msg.result))
        if step.retry_rejected and name in ("temporarily_rejected", "failed") and \
                time.monotonic() - fl.first_sent_mono < self.cfg.arm_window_s:
            fl.sent_at = time.monotonic() - self.cfg.ack_timeout_s + self.cfg.arm_retry_s  # resend after a pause
            fl.attempts = 0
            return
        result = "unsupported" if name == "unsupported" else (
            "denied" if name in ("denied", "temporarily_rejected") else "failed")
        self.inflight = None
        self.publish_ack(session, fl, result, f"{self.mav_name(step.command)}: {name}", now)

    def advance(self, conn, session, now: float) -> None:
        """The current step is done: the next one, or the effect check."""
        fl = self.inflight
        fl.index += 1
        fl.attempts = 0
        fl.wait_until = 0.0
        if fl.index < len(fl.plan.steps):
            self.send_step(conn, now)
            return
        fl.acked_at, fl.acked_mono = now, time.monotonic()
        self.inflight = None
        plan = fl.plan
        if plan.speed_ms is not None:
            self.speed_ms = plan.speed_ms
        if plan.expect_target is not None:
            self.last_target = plan.expect_target
        elif fl.cmd.type in MOTION:
            self.last_target = None
        if all(v is None for v in (plan.expect_mode, plan.expect_item, plan.expect_armed,
                                   plan.expect_target, plan.expect_alt_m)):
            self.publish_ack(session, fl, "accepted", "", now)
        else:
            self.publish_ack(session, fl, "acknowledged", "autopilot acked; checking the effect",
                             now, final=False)
            self.verifying.append(fl)

    def target_problem(self, fl: InFlight, now: float) -> str | None:
        """'' when the autopilot goes where the plan said, None while it cannot be told yet, else
        what it does instead: its own target where it sends one, else its motion."""
        lat, lon, alt = fl.plan.expect_target
        seen = self.target_seen
        if seen is not None and seen[0] > fl.acked_at + 0.1:
            off = haversine_scalar_m(seen[1], seen[2], lat, lon)
            if off > TARGET_MATCH_M:
                return f"the autopilot's target is {off:.0f} m from the commanded one"
            return "" if time.monotonic() - fl.acked_mono >= TARGET_SETTLE_S else None
        here = self.here
        if seen is not None or here is None or here.t <= fl.acked_at + TARGET_SETTLE_S:
            return None
        dist = haversine_scalar_m(here.lat, here.lon, lat, lon)
        if dist <= TARGET_MATCH_M:
            return ""
        speed = math.hypot(here.ve, here.vn)
        if speed < MOTION_MIN_MS:
            return None
        bearing = initial_bearing_deg(here.lat, here.lon, lat, lon)
        off = abs(float(heading_offset_deg(math.degrees(math.atan2(here.ve, here.vn)), float(bearing))))
        return "" if off < 60 else f"moving {off:.0f} degrees away from the commanded target"

    def alt_problem(self, fl: InFlight, now: float) -> str | None:
        """'' once the drone has kept the hold's altitude for HOLD_CHECK_S, None until then."""
        here = self.here
        if here is None or here.t <= fl.acked_at:
            return None
        lost = fl.plan.expect_alt_m - here.alt_m
        if lost > HOLD_ALT_TOLERANCE_M:
            return f"losing altitude in the hold: {lost:.1f} m below {fl.plan.expect_alt_m:.1f} m"
        return "" if here.t - fl.acked_at >= HOLD_CHECK_S else None

    def check_effects(self, session, now: float) -> None:
        """Resolve acknowledged commands whose effect the autopilot shows (or fails to)."""
        still = []
        for fl in self.verifying:
            plan = fl.plan
            seen = self.last_heartbeat > fl.acked_at
            mode_ok = plan.expect_mode is None or self.mode == plan.expect_mode
            armed_ok = plan.expect_armed is None or self.armed == plan.expect_armed
            # The item, or the one after it: a route point reached within the check (a
            # takeoff's first point right above) has moved the mission on.
            item_ok = plan.expect_item is None or (
                self.mission_item in (plan.expect_item, plan.expect_item + 1) and self.mission_item_t > fl.acked_at)
            problems = [plan_problem for plan_problem in (
                self.target_problem(fl, now) if plan.expect_target is not None else "",
                self.alt_problem(fl, now) if plan.expect_alt_m is not None else "")]
            wrong = [p for p in problems if p]
            if wrong:
                self.publish_ack(session, fl, "failed", f"acknowledged, but not in effect: {'; '.join(wrong)}",
                                 now)
            elif seen and mode_ok and armed_ok and item_ok and all(p == "" for p in problems):
                self.publish_ack(session, fl, "accepted", "", now)
            elif time.monotonic() - fl.acked_mono > self.cfg.effect_timeout_s:
                wanted = ", ".join(f"{k}={v}" for k, v in (("mode", plan.expect_mode),
                                                           ("mission_item", plan.expect_item),
                                                           ("armed", plan.expect_armed)) if v is not None)
                if plan.expect_target is not None and problems[0] is None:
                    wanted += ", and its target or motion towards the commanded point"
                if plan.expect_alt_m is not None and problems[1] is None:
                    wanted += f", and altitude kept at {plan.expect_alt_m:.1f} m"
                self.publish_ack(session, fl, "failed",
                                 f"acknowledged, but not in effect: wanted {wanted.lstrip(', ')}, autopilot "
                                 f"shows mode={self.mode} mission_item={self.mission_item} armed={self.armed}", now)
            else:
                still.append(fl)
        self.verifying = still

    def request_streams(self, conn) -> None:
        """ArduPilot streams nothing on a new link, nor after a reboot, until asked."""
        self.streams_asked = time.monotonic()
        fast = 1e6 / self.cfg.telemetry_hz
        for msg_id, interval in ((mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, fast),
                                 (mavlink.MAVLINK_MSG_ID_MISSION_CURRENT, fast),
                                 (mavlink.MAVLINK_MSG_ID_POSITION_TARGET_GLOBAL_INT, fast),
                                 (mavlink.MAVLINK_MSG_ID_SYS_STATUS, 1e6),
                                 (mavlink.MAVLINK_MSG_ID_SYSTEM_TIME, 1e6),
                                 (mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, 1e6),
                                 (mavlink.MAVLINK_MSG_ID_EKF_STATUS_REPORT, 1e6),
                                 (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 1e6)):
            conn.mav.command_long_send(self.target_system, self.target_component,
                                       mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                       msg_id, interval, 0, 0, 0, 0, 0)

    def check_boot(self, conn, session, boot_ms: int, now: float) -> None:
        """The autopilot's boot clock going back is a reboot: streams asked for again, the
        mission uploaded again, what the drone was doing remembered to be restored."""
        back = self.boot_ms - boot_ms
        self.boot_ms = boot_ms
        if back <= REBOOT_BACK_MS:
            return
        self.reboots += 1
        self.restore = self.what_it_was_doing(now, now - boot_ms / 1000.0)
        self.request_streams(conn)
        if self.mission is not None:
            self.mission.restart(time.monotonic())  # what it did is restored once the mission is back
        elif self.restore is not None:
            cmd, self.restore = self.restore, None
            self.enqueue_motion(session, cmd, now)
        self.link_alert(session, "rebooted", "link_restored", now,
                        f"the autopilot rebooted (boot clock {boot_ms} ms, {back / 1000:.0f} s back); "
                        f"streams and mission again" + (f", then {self.restore.type}" if self.restore else ""))

    def what_it_was_doing(self, now: float, rebooted_at: float) -> Command | None:
        """The motion to restore after a reboot (at ``rebooted_at``, from its boot clock): its
        mission at the item it flew, or the target it was sent to, as the last heartbeat before
        the reboot showed them."""
        before = [snap for snap in self.snapshots if snap[0] < rebooted_at - 0.2]
        if not before or not self.flying():
            return None
        _t, mode, item, target, flying = before[-1]
        if not flying:
            return None
        base = dict(id=f"restore-{uuid.uuid4().hex[:12]}", drone=self.drone, seq=0, t=now, expires=now + 60.0,
                    reason="restored after an autopilot reboot", speed_ms=self.speed_ms)
        if mode == self.family.mission_mode and item >= self.family.mission_offset:
            return Command(type="resume", waypoint=item - self.family.mission_offset, **base)
        if mode == self.family.reposition_mode and target is not None:
            lat, lon, alt = target
            return Command(type="reposition", lat=lat, lon=lon, alt_m=alt, **base)
        return None

    def mission_ended(self, session, ended: str | None, now: float) -> None:
        """An upload attempt's end: alert on the first failure and when it finally lands; once
        it is there after a reboot, the drone is put back on what it was doing."""
        if ended is None or self.mission is None:
            return
        if ended == "ok":
            log(logger, logging.INFO, "mission uploaded", drone=self.drone, points=len(self.mission.route),
                attempts=self.mission.attempts)
            if self.mission_alerted:
                self.link_alert(session, "mission_ok", "mission_failed", now,
                                f"route uploaded after {self.mission.attempts} attempts")
                self.mission_alerted = ""
            if self.restore is not None:
                cmd, self.restore = self.restore, None
                self.enqueue_motion(session, cmd, now)
            return
        log(logger, logging.WARNING, "mission upload failed; retrying", drone=self.drone,
            error=self.mission.detail, attempt=self.mission.attempts)
        if not self.mission_alerted:
            self.mission_alerted = self.mission.detail
            self.link_alert(session, "mission_failed", "clear", now,
                            f"route upload failed ({self.mission.detail}); retrying, and until it lands "
                            f"a return to the route is flown by repositions")

    def keep_speed(self, session, now: float) -> None:
        """A mode change drops a DO_CHANGE_SPEED on ArduCopter: send the speed in force again."""
        if self.speed_ms <= 0 or self.mode not in self.family.speed_modes or self.inflight is not None or \
                any(c.type in MOTION or c.type == "speed" for c, _ in self.pending):
            return
        cmd = Command(id=f"speed-{uuid.uuid4().hex[:12]}", drone=self.drone, seq=0, t=now, expires=now + 10.0,
                      type="speed", speed_ms=self.speed_ms, reason=f"speed kept after the change to {self.mode}")
        self.pending.append((cmd, now))

    def current_target(self, now: float) -> tuple[float, float, float] | None:
        """Where the autopilot is going now: its own recent target, else the last one of ours
        while it is in the guided mode, else its mission's current route point."""
        seen = self.target_seen
        if seen is not None and now - seen[0] <= POSITION_STALE_S:
            return seen[1], seen[2], seen[3]
        if self.mode == self.family.reposition_mode and self.last_target is not None:
            return self.last_target
        index = self.mission_item - self.family.mission_offset
        if self.mode == self.family.mission_mode and self.mission and 0 <= index < len(self.mission.route):
            return self.mission.route[index]
        return None

    @staticmethod
    def mav_name(command: int) -> str:
        entry = mavlink.enums["MAV_CMD"].get(command)
        return entry.name if entry else str(command)

    def send_step(self, conn, now: float) -> None:
        fl = self.inflight
        step = fl.plan.steps[fl.index]
        mono = time.monotonic()
        if step.wait_alt_m is not None:  # nothing to send: tick() waits for the altitude
            fl.wait_until = mono + WAIT_LIMIT_S
            fl.sent_at = mono
            return
        p = step.params
        confirmation = min(fl.attempts, 255)
        if step.as_int:
            conn.mav.command_int_send(self.target_system, self.target_component, step.frame,
                                      step.command, 0, 0, p[0], p[1], p[2], p[3],
                                      int(p[4]), int(p[5]), float(p[6]))
        else:
            conn.mav.command_long_send(self.target_system, self.target_component, step.command,
                                       confirmation, *p)
        if not fl.sends:
            fl.first_sent, fl.first_sent_mono = now, mono
        fl.attempts += 1
        fl.sends += 1
        fl.sent_at = mono

    def publish_ack(self, session, fl: InFlight | Command, result: str, detail: str, now: float,
                    final: bool = True) -> None:
        cmd = fl.cmd if isinstance(fl, InFlight) else fl
        attempts = fl.sends if isinstance(fl, InFlight) else 0
        sent_t = fl.first_sent if isinstance(fl, InFlight) and fl.sends else 0.0
        ack = CommandAck(t=now, id=cmd.id, drone=self.drone, result=result, detail=detail,
                         attempts=attempts, sent_t=sent_t)
        session.put(self.keys.cmd_ack(self.drone), encode(ack))
        RESULTS.labels(result).inc()
        if isinstance(fl, InFlight) and final:
            ROUND_TRIP.observe(now - fl.received)
        log(logger, logging.INFO if result == "accepted" else logging.WARNING, "command result",
            drone=self.drone, id=cmd.id, type=cmd.type, result=result, detail=detail)

    def link_alert(self, session, level: str, previous: str, now: float, reason: str = "") -> None:
        region = region_of(self.here.lat, self.here.lon, self.settings.grid.tile_deg) if self.here else "unknown"
        age = self.heartbeat_age()
        alert = Alert(t=now, id=uuid.uuid4().hex, drone=self.drone, region=region, level=level,
                      previous=previous, reason=reason or f"MAVLink heartbeat age {age:.1f} s")
        session.put(self.keys.alert(region, self.drone), encode(alert))
        log(logger, logging.WARNING if level == "link_lost" else logging.INFO, "alert",
            drone=self.drone, level=level, reason=alert.reason)

    # -- zenoh side --------------------------------------------------------------------
    def on_command(self, payload: bytes, session, now: float) -> None:
        try:
            cmd = decode(payload, Command)
        except DecodeError as err:
            RESULTS.labels("malformed").inc()
            log(logger, logging.WARNING, "malformed command", error=str(err)[:200])
            return
        refusal = self.gate.check(cmd, now)
        if cmd.type == "heartbeat":
            if refusal:
                HEARTBEATS.labels(refusal).inc()  # not acked: twice a second would flood
                return
            HEARTBEATS.labels("accepted" if cmd.protected else "unprotected").inc()
            self.heartbeat_t = cmd.t  # echoed in the link state: the command path works
            if not cmd.protected:  # deconflict is there but cannot protect: the switch runs on
                self.deadman.safe_state, self.deadman.after_s = cmd.safe_state, cmd.safe_after_s
                return
            tripped = self.deadman.beat(time.monotonic(), cmd.safe_state, cmd.safe_after_s)
            if tripped:
                log(logger, logging.INFO, "deconflict protects again", drone=self.drone,
                    after_s=round(tripped, 1), safe_state=self.active_safe_state)
            return
        if refusal:
            self.publish_ack(session, cmd, refusal, "refused by the link agent", now)
            return
        self.enqueue_motion(session, cmd, now)

    def enqueue_motion(self, session, cmd: Command, now: float) -> None:
        if cmd.type in MOTION and not cmd.id.startswith("deadman-"):
            self.active_safe_state = ""
        if cmd.type in MOTION and not cmd.id.startswith("restore-"):
            self.restore = None  # told something newer than what it did before a reboot
        if cmd.type in MOTION:
            # A newer motion command supersedes queued ones, and confirms that older
            # acknowledged ones are past (their effect is no longer expected).
            kept = deque()
            for old, received in self.pending:
                if old.type in MOTION:
                    self.publish_ack(session, old, "superseded", f"superseded by {cmd.id}", now)
                else:
                    kept.append((old, received))
            self.pending = kept
            self.supersede_verifying(session, cmd, now)
        self.pending.append((cmd, now))

    def supersede_verifying(self, session, cmd: Command, now: float) -> None:
        """Acknowledged motion commands whose effect is still being checked are past once a newer
        one is here (or is sent: it changes the autopilot's target, which their check watches)."""
        for fl in [f for f in self.verifying if f.cmd.type in MOTION]:
            self.verifying.remove(fl)
            self.publish_ack(session, fl, "accepted",
                             f"acknowledged; superseded by {cmd.id} before its effect was seen", now)

    def flying(self) -> bool:
        """Armed and in the air: EXTENDED_SYS_STATE's landed state where the autopilot sends it
        (ArduPilot and PX4 do), else above home or moving. Armed with neither known (no landed
        state, no usable position yet) counts as flying: "on the ground" would take the drone out
        of the protection judgement (deconflict lists it ``on_ground``) when nothing says it is."""
        if not self.armed:
            return False
        if self.landed_state is not None:
            return self.landed_state in (mavlink.MAV_LANDED_STATE_IN_AIR, mavlink.MAV_LANDED_STATE_TAKEOFF,
                                         mavlink.MAV_LANDED_STATE_LANDING)
        if self.here is None:
            return True
        return self.here.relative_alt_m > 1.0 or math.hypot(self.here.ve, self.here.vn) > 1.0

    def check_deadman(self, session, now: float) -> None:
        """No deconflict heartbeat for too long while flying: the safe state, by the agent itself."""
        flying = self.flying()
        mono = time.monotonic()
        if not self.deadman.due(mono, flying):
            return
        state, silent = self.deadman.safe_state, mono - self.deadman.last_beat
        said = f"no deconflict heartbeat for {silent:.1f} s"
        if state == "continue":
            self.link_alert(session, "safe_state", "unprotected", now,
                            f"{said}: safe state 'continue', the drone flies on unprotected")
            return
        SAFE_STATES.labels(state).inc()
        cmd = Command(id=f"deadman-{uuid.uuid4().hex[:12]}", drone=self.drone, seq=0, t=now,
                      expires=now + 30.0, type=state, reason=f"dead-man's switch: {said}")
        self.link_alert(session, "safe_state", "unprotected", now,
                        f"{said}: the link agent puts the drone in its safe state ({state})")
        self.active_safe_state = state
        self.enqueue_motion(session, cmd, now)

    def tick(self, conn, session, now: float) -> None:
        """Start the next command, retransmit or time out the one in flight, link state."""
        self.check_deadman(session, now)
        was = self.connected
        self.connected = self.connected and time.monotonic() - self.heartbeat_mono <= self.cfg.link_timeout_s
        if was and not self.connected:
            log(logger, logging.WARNING, "link lost", drone=self.drone)
            self.link_alert(session, "link_lost", "link_restored", now)
        self.check_effects(session, now)
        mono = time.monotonic()
        if self.mission is not None and conn is not None and self.connected:
            self.mission_ended(session, self.mission.tick(mono), now)
            if self.mission.due(mono):
                self.mission.family = self.family
                self.mission.start(conn, self.target_system, self.target_component, mono)
        fl = self.inflight
        if fl is not None and fl.wait_until:
            target = fl.plan.steps[fl.index].wait_alt_m
            if self.here is not None and self.here.alt_m >= target:
                self.advance(conn, session, now)
            elif mono > fl.wait_until or (not self.armed and self.heartbeat_mono > fl.sent_at):
                self.inflight = None
                self.publish_ack(session, fl, "failed",
                                 f"climbing to {target:.1f} m: at {self.here.alt_m if self.here else float('nan'):.1f} m "
                                 f"{'disarmed' if not self.armed else f'after {WAIT_LIMIT_S:.0f} s'}", now)
        elif fl is not None and mono - fl.sent_at >= self.cfg.ack_timeout_s:
            if not self.connected or conn is None:
                self.inflight = None
                self.publish_ack(session, fl, "link_down", "no heartbeat from the autopilot", now)
            elif fl.attempts > self.cfg.retries:
                self.inflight = None
                self.publish_ack(session, fl, "timeout",
                                 f"no COMMAND_ACK for {self.mav_name(fl.plan.steps[fl.index].command)}", now)
            else:
                self.send_step(conn, now)
        while self.inflight is None and self.pending:
            cmd, received = self.pending.popleft()
            if now > cmd.expires:
                self.publish_ack(session, cmd, "expired", "expired while queued", now)
                continue
            if not self.connected or conn is None:
                self.publish_ack(session, cmd, "link_down", "no heartbeat from the autopilot", now)
                continue
            try:
                plan = plan_for(cmd, self.family, self.here, self.flying(), self.current_target(now))
            except ValueError as err:
                self.publish_ack(session, cmd, "unsupported", str(err), now)
                continue
            if cmd.type in MOTION:
                self.supersede_verifying(session, cmd, now)
            self.inflight = InFlight(cmd, plan, received)
            self.send_step(conn, now)

    def open_mavlink(self):
        conn = connect(self.uri, self.cfg.system_id, self.cfg.component_id)
        if self.signing_key:
            conn.setup_signing(self.signing_key, sign_outgoing=True,
                               allow_unsigned_callback=lambda _mav, msg_id:
                               msg_id == mavlink.MAVLINK_MSG_ID_RADIO_STATUS)
        return conn

    def run(self, stop: threading.Event) -> None:
        conn = None
        next_connect = 0.0
        with open_session(self.settings.zenoh) as session:
            wake_r, wake_w = socket.socketpair()
            wake_r.setblocking(False)
            wake_w.setblocking(False)
            enqueue = to_queue(self.inbox)

            def on_sample(sample) -> None:
                enqueue(sample)
                with contextlib.suppress(BlockingIOError):
                    wake_w.send(b"!")  # wake the loop: commands go out at once

            sub = session.declare_subscriber(self.keys.cmd(self.drone), on_sample)
            beats = session.declare_subscriber(self.keys.heartbeat(self.drone), on_sample)
            registry = None
            if not self.fixed_key:  # the key is derived from the registration: follow it
                registry = RegistryView(self.keys)
                registry.start(session)
                self.follow_registration(registry)
            token = session.liveliness().declare_token(self.keys.alive("link", self.drone))
            log(logger, logging.INFO, "link agent running", drone=self.drone, mavlink=self.uri,
                signing=bool(self.signing_key))
            next_hb = next_state = 0.0
            try:
                while not stop.is_set():
                    # Stamps by the wall clock, timers on the monotonic one (``heartbeat_mono``):
                    # with the wall clock, a clock stepped back an hour (NTP, or set by hand)
                    # stopped the heartbeats to the autopilot and the link states for that hour,
                    # and froze every command retry, stream request and route upload retry.
                    now, mono = time.time(), time.monotonic()
                    if conn is None and mono >= next_connect:
                        try:
                            conn = self.open_mavlink()
                        except OSError as err:
                            next_connect = mono + RECONNECT_S
                            log(logger, logging.WARNING, "MAVLink connection failed; retrying",
                                drone=self.drone, error=str(err))
                    if registry is not None and registry.poll():
                        self.follow_registration(registry)
                    try:
                        if mono >= next_hb:
                            if conn is not None:
                                conn.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                                        0, 0, mavlink.MAV_STATE_ACTIVE)
                            next_hb = mono + 1.0 / self.cfg.heartbeat_hz
                        if mono >= next_state:
                            self.publish_state(session, now)
                            next_state = mono + 1.0 / self.cfg.state_hz
                        fds = [wake_r] + ([conn.fd] if conn is not None and conn.fd is not None
                                          and conn.fd >= 0 else [])
                        select.select(fds, [], [], LOOP_S)
                        with contextlib.suppress(BlockingIOError):
                            wake_r.recv(4096)
                        if conn is not None:
                            msg = conn.recv_match(blocking=False)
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
                    except OSError as err:
                        log(logger, logging.WARNING, "MAVLink connection lost; reconnecting",
                            drone=self.drone, error=str(err))
                        if conn is not None:
                            close_quietly(conn)
                        conn = None
                        next_connect = time.monotonic() + RECONNECT_S
            finally:
                token.undeclare()
                sub.undeclare()
                beats.undeclare()
                if registry is not None:
                    registry.close()
                wake_r.close()
                wake_w.close()
                if conn is not None:
                    close_quietly(conn)

    def follow_registration(self, registry: RegistryView) -> None:
        """The command key of the drone's current registration (master secret, id, registration)."""
        info = registry.drones.get(self.drone)
        registration = info.registration if info is not None else ""
        if registration != self.registration:
            self.registration = registration
            self.gate.key = drone_key(self.settings.security.command_secret, self.drone, registration)
            log(logger, logging.INFO, "command key follows the registration", drone=self.drone,
                registration=registration[:8])

    def heartbeat_age(self) -> float:
        """Seconds since the autopilot's last heartbeat (-1: none yet), on the monotonic clock."""
        return time.monotonic() - self.heartbeat_mono if self.last_heartbeat else -1.0

    def publish_state(self, session, now: float) -> None:
        fresh = self.here is not None and time.monotonic() - self.here_mono <= POSITION_STALE_S
        state = LinkState(t=now, drone=self.drone, connected=self.connected,
                          heartbeat_age_s=self.heartbeat_age(),
                          mode=self.mode, armed=self.armed,
                          autopilot=self.family.name if self.ever_connected else "",
                          position_ok=fresh and not self.position.problem,
                          position_problem=self.position.problem or ("" if fresh else "no position for a while"),
                          heartbeat_t=self.heartbeat_t, safe_state=self.active_safe_state,
                          airborne=self.flying(),
                          mission=self.mission.status if self.mission is not None else "",
                          mission_detail=self.mission.detail if self.mission is not None else "",
                          reboots=self.reboots, speed_ms=self.speed_ms)
        session.put(self.keys.link(self.drone), encode(state))
