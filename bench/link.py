"""Command round trip through the link agent, against MAVLink alone.

Starts a zenoh router, two simulated ArduCopters and one link agent as
processes on loopback. Publishes signed commands on zenoh and times, per
command, until the agent publishes the autopilot's acknowledgement
(``acknowledged``/``accepted``) and until the effect is confirmed
(``accepted``: the mode in the next 1 Hz heartbeat). The baseline is a
COMMAND_LONG to the second vehicle and its COMMAND_ACK, straight over
pymavlink. Last line: p50 agent acknowledgement / p50 bare MAVLink.

    python bench/link.py [COMMANDS]
"""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.common.auth import command_seq, drone_key, sign  # noqa: E402
from services.common.config import ZenohConfig  # noqa: E402
from services.common.keys import Keys  # noqa: E402
from services.common.mavlink import connect, mavlink  # noqa: E402
from services.common.schemas import Command, CommandAck, decode, encode  # noqa: E402
from services.common.session import open_session  # noqa: E402

SECRET = "bench-secret"
DRONE = "bench"


def port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pct(values: list[float]) -> str:
    a = np.array(values) * 1000
    return f"p50 {np.percentile(a, 50):7.2f} ms, p99 {np.percentile(a, 99):7.2f} ms"


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 100
    endpoint = f"tcp/127.0.0.1:{port()}"
    env = {**os.environ, "DACM_ZENOH__CONNECT": json.dumps([endpoint]),
           "DACM_ROUTER__LISTEN": json.dumps([endpoint]), "DACM_SECURITY__COMMAND_SECRET": SECRET}
    mav, bare = port(socket.SOCK_DGRAM), port(socket.SOCK_DGRAM)
    cli = [sys.executable, "-m", "services.cli"]
    procs = [subprocess.Popen(cli + ["router"], env=env, cwd=ROOT, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)]
    for p in (mav, bare):
        procs.append(subprocess.Popen(cli + ["sim", "vehicle", "--mavlink", f"udpin:127.0.0.1:{p}"],
                                      env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    procs.append(subprocess.Popen(cli + ["link", "--drone", DRONE, "--mavlink", f"udpout:127.0.0.1:{mav}"],
                                  env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    key = drone_key(SECRET, DRONE)
    try:
        with open_session(ZenohConfig(connect=[endpoint])) as session:
            acks: queue.Queue = queue.Queue()
            sub = session.declare_subscriber(
                Keys().cmd_ack(DRONE), lambda s: acks.put_nowait((time.perf_counter(), s.payload.to_bytes())))
            time.sleep(4.0)
            to_ack, to_effect = [], []
            seq = 0
            for i in range(n):
                now = time.time()
                seq = max(seq + 1, command_seq(now))
                cmd = sign(Command(id=uuid.uuid4().hex, drone=DRONE, seq=seq, t=now, expires=now + 30,
                                   type="hold" if i % 2 == 0 else "speed", speed_ms=5.0), key)
                sent = time.perf_counter()
                session.put(Keys().cmd(DRONE), encode(cmd))
                while True:
                    arrived, payload = acks.get(timeout=10)
                    ack = decode(payload, CommandAck)
                    if ack.id != cmd.id:
                        continue
                    if ack.result in ("acknowledged", "accepted") and len(to_ack) < i + 1:
                        to_ack.append(arrived - sent)
                    if ack.result != "acknowledged":
                        if ack.result != "accepted":
                            raise RuntimeError(f"command failed: {ack}")
                        if cmd.type == "hold":
                            to_effect.append(arrived - sent)
                        break
                print(f"\r{i + 1}/{n} commands", end="", file=sys.stderr, flush=True)
            print(file=sys.stderr)
            sub.undeclare()
        gcs = connect(f"udpout:127.0.0.1:{bare}", 254, 190)
        gcs.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        gcs.wait_heartbeat(timeout=5)
        direct = []
        for _i in range(n):
            sent = time.perf_counter()
            gcs.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 5, 0, 0, 0, 0, 0)
            while True:
                msg = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=5)
                if msg is not None and msg.command == mavlink.MAV_CMD_DO_SET_MODE:
                    break
            direct.append(time.perf_counter() - sent)
        gcs.close()
    finally:
        for p in reversed(procs):
            p.send_signal(signal.SIGTERM)
        for p in procs:
            p.wait(timeout=10)
    print(f"commands: {n}")
    print(f"bare MAVLink COMMAND_LONG -> COMMAND_ACK: {pct(direct)}")
    print(f"zenoh command -> agent -> autopilot ack -> zenoh result: {pct(to_ack)}")
    print(f"... -> effect confirmed by the next heartbeat (hold): {pct(to_effect)}")
    print(f"agent ack round trip / bare MAVLink (p50): "
          f"{np.percentile(to_ack, 50) / np.percentile(direct, 50):.1f}x")


if __name__ == "__main__":
    main()
