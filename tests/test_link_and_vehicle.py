"""The link agent and the simulated vehicle as real processes, MAVLink over UDP."""

from __future__ import annotations

import queue
import signal
import socket
import time
import uuid

import pytest

from services.common.auth import command_seq, drone_key, sign
from services.common.keys import Keys
from services.common.mavlink import connect, mavlink
from services.common.schemas import Command, CommandAck, LinkState, Telemetry, encode
from tests.stack import Stack, free_port
from tests.stack import next_of as stack_next_of

DRONE = "v1"


def command(stack: Stack, _n: int, **kw) -> Command:
    """A signed command stamped now (its seq is its time: auth.command_seq)."""
    now = time.time()
    base = dict(id=uuid.uuid4().hex, drone=DRONE, seq=command_seq(now), t=now, expires=now + 5,
                type="reposition", lat=47.4005, lon=8.5, alt_m=610.0, speed_ms=8.0)
    base.update(kw)
    return sign(Command(**base), drone_key(stack.secret, DRONE))


def next_of(q: queue.Queue, kind, timeout: float = 5.0, where=lambda m: True):
    """Command results skip the interim ``acknowledged``: these tests want the final one."""
    if kind is CommandAck:
        return stack_next_of(q, kind, timeout, lambda m: m.result != "acknowledged" and where(m))
    return stack_next_of(q, kind, timeout, where)


@pytest.fixture
def linked(stack: Stack):
    port = free_port(socket.SOCK_DGRAM)
    stack.start("router", "router")
    stack.start("vehicle", "sim", "vehicle", "--mavlink", f"udpin:127.0.0.1:{port}",
                "--lat", "47.4", "--lon", "8.5", "--alt", "600", "--route", "47.4,8.51,600")
    stack.start("link", "link", "--drone", DRONE, "--mavlink", f"udpout:127.0.0.1:{port}")
    keys = Keys()
    session = stack.session()
    acks, s1 = stack.subscribe(session, keys.cmd_ack(DRONE))
    tel, s2 = stack.subscribe(session, keys.telemetry(DRONE))
    link, s3 = stack.subscribe(session, keys.link(DRONE))
    next_of(link, LinkState, 15.0, where=lambda s: s.connected)
    yield stack, session, acks, tel, link, port
    for s in (s1, s2, s3):
        s.undeclare()


def put(session, cmd: Command) -> None:
    session.put(Keys().cmd(DRONE), encode(cmd))


def test_telemetry_and_link_state(linked) -> None:
    _stack, _session, _acks, tel, link, _port = linked
    t = next_of(tel, Telemetry, 5.0)
    assert (t.lat, t.lon, t.alt_m) == (pytest.approx(47.4), pytest.approx(8.5), pytest.approx(600.0))
    state = next_of(link, LinkState, 3.0)
    assert state.connected and state.autopilot == "arducopter" and state.mode == "STABILIZE"
    assert 0 <= state.heartbeat_age_s < 1.5
    # The stream was asked for (ArduPilot sends nothing until then) at >= 2 Hz.
    first = next_of(tel, Telemetry).t
    for _ in range(4):
        last = next_of(tel, Telemetry).t
    assert (last - first) / 4 < 0.5


def test_reposition_refused_on_the_ground_then_flown_after_takeoff(linked) -> None:
    stack, session, acks, tel, _link, port = linked
    cmd = command(stack, 1)
    put(session, cmd)
    ack = next_of(acks, CommandAck, where=lambda a: a.id == cmd.id)
    # ArduCopter (SITL) refuses a reposition on the ground with MAV_RESULT_FAILED.
    assert ack.result == "failed" and "MAV_RESULT_FAILED" not in ack.detail and "failed" in ack.detail
    # Arm it from a second GCS link, as a pilot would.
    gcs = connect(f"udpout:127.0.0.1:{port}", 254, 190)
    gcs.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
    gcs.wait_heartbeat(timeout=5)
    gcs.mav.command_long_send(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    assert gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=5).result == 0
    # DO_REPOSITION as COMMAND_LONG is unsupported, as on ArduCopter.
    gcs.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_REPOSITION, 0, -1, 1, 0, 0, 47.4, 8.5, 600)
    assert gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=5).result == \
        mavlink.MAV_RESULT_UNSUPPORTED
    # DO_CHANGE_SPEED with speed 0 is DENIED, as on ArduCopter.
    gcs.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_CHANGE_SPEED, 0, 1, 0, -1, 0, 0, 0, 0)
    assert gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=5).result == \
        mavlink.MAV_RESULT_DENIED
    # NAV_TAKEOFF outside GUIDED fails (do_user_takeoff needs a mode with a user takeoff).
    gcs.mav.command_long_send(1, 1, mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 10)
    assert gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=5).result == \
        mavlink.MAV_RESULT_FAILED
    gcs.close()
    up = command(stack, 2, type="takeoff", alt_m=605.0, expires=time.time() + 30)
    put(session, up)
    assert next_of(acks, CommandAck, 30.0, where=lambda a: a.id == up.id).result == "accepted"
    cmd = command(stack, 3)
    put(session, cmd)
    ack = next_of(acks, CommandAck, where=lambda a: a.id == cmd.id)
    assert ack.result == "accepted" and ack.attempts == 2  # DO_REPOSITION, then DO_CHANGE_SPEED
    # It flies there in GUIDED: 55.6 m north and 10 m up.
    t = next_of(tel, Telemetry, 20.0, where=lambda t: abs(t.lat - 47.4005) < 2e-5 and abs(t.alt_m - 610) < 1)
    assert t.mode == "GUIDED" and t.armed


def test_forged_expired_and_replayed_commands_are_refused(linked) -> None:
    stack, session, acks, _tel, _link, _port = linked
    forged = Command(**{**{f: getattr(command(stack, 10), f) for f in Command.__struct_fields__},
                        "tag": "00" * 32})
    put(session, forged)
    assert next_of(acks, CommandAck, where=lambda a: a.id == forged.id).result == "bad_tag"
    wrong_key = sign(Command(id="w", drone=DRONE, seq=11, t=time.time(), expires=time.time() + 5,
                             type="hold"), drone_key("another-secret", DRONE))
    put(session, wrong_key)
    assert next_of(acks, CommandAck, where=lambda a: a.id == "w").result == "bad_tag"
    old = command(stack, 12, expires=time.time() - 1)
    put(session, old)
    assert next_of(acks, CommandAck, where=lambda a: a.id == old.id).result == "expired"
    hold = command(stack, 13, type="hold")
    put(session, hold)
    assert next_of(acks, CommandAck, where=lambda a: a.id == hold.id).result == "accepted"
    put(session, hold)  # the same message again: a replay
    replay = next_of(acks, CommandAck, where=lambda a: a.id == hold.id)
    assert replay.result == "replayed"


def test_resume_jumps_into_the_mission(linked) -> None:
    stack, session, acks, _tel, link, _port = linked
    bad = command(stack, 20, type="resume", waypoint=5)
    put(session, bad)
    ack = next_of(acks, CommandAck, where=lambda a: a.id == bad.id)
    assert ack.result == "denied" and "SET_MISSION_CURRENT" in ack.detail
    good = command(stack, 21, type="resume", waypoint=0)
    put(session, good)
    assert next_of(acks, CommandAck, where=lambda a: a.id == good.id).result == "accepted"
    assert next_of(link, LinkState, 3.0, where=lambda s: s.mode == "AUTO").mode == "AUTO"


def test_link_loss_is_reported_and_recovers(linked) -> None:
    stack, session, acks, _tel, link, port = linked
    stack.stop("vehicle", signal.SIGKILL)
    t_kill = time.time()
    down = next_of(link, LinkState, 6.0, where=lambda s: not s.connected)
    assert down.t - t_kill < 3.6  # link timeout 2.5 s + one state period
    cmd = command(stack, 30, type="hold")
    put(session, cmd)
    assert next_of(acks, CommandAck, where=lambda a: a.id == cmd.id).result == "link_down"
    stack.start("vehicle", "sim", "vehicle", "--mavlink", f"udpin:127.0.0.1:{port}",
                "--lat", "47.4", "--lon", "8.5", "--alt", "600")
    assert next_of(link, LinkState, 15.0, where=lambda s: s.connected).connected


def test_no_ack_times_out_after_retries(stack: Stack) -> None:
    """An autopilot that sends heartbeats but never acknowledges: timeout, never success."""
    import threading

    port = free_port(socket.SOCK_DGRAM)
    stack.start("router", "router")
    mute = connect(f"udpin:127.0.0.1:{port}", 1, 1)
    seen: list[int] = []
    done = threading.Event()

    def autopilot() -> None:
        while not done.is_set():
            mute.mav.heartbeat_send(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                    mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 0)
            msg = mute.recv_match(blocking=True, timeout=0.2)
            while msg is not None:
                if msg.get_type() == "COMMAND_LONG" and msg.command == mavlink.MAV_CMD_DO_SET_MODE:
                    seen.append(msg.confirmation)
                msg = mute.recv_match(blocking=False)

    thread = threading.Thread(target=autopilot, daemon=True)
    thread.start()
    stack.start("link", "link", "--drone", DRONE, "--mavlink", f"udpout:127.0.0.1:{port}")
    session = stack.session()
    keys = Keys()
    acks, sub = stack.subscribe(session, keys.cmd_ack(DRONE))
    link, sub2 = stack.subscribe(session, keys.link(DRONE))
    try:
        next_of(link, LinkState, 15.0, where=lambda s: s.connected)
        cmd = command(stack, 40, type="hold")
        put(session, cmd)
        result = next_of(acks, CommandAck, 10.0, where=lambda a: a.id == cmd.id)
    finally:
        done.set()
        thread.join()
        mute.close()
        sub.undeclare()
        sub2.undeclare()
    assert result.result == "timeout" and result.attempts == 4  # first try + 3 retries
    assert seen == [0, 1, 2, 3]  # the confirmation field counts the retransmissions
