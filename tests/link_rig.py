"""A simulated autopilot (or any MAVLink peer), the link agent and zenoh subscriptions to what
the agent publishes: the rig of the link tests."""

from __future__ import annotations

import math
import socket
import time
import uuid

from services.common.auth import command_seq, drone_key, sign
from services.common.geodesy import haversine_m
from services.common.keys import Keys
from services.common.schemas import Command, CommandAck, LinkState, Telemetry, encode
from tests.stack import Stack, free_port, next_of

DRONE = "v7"
ROUTE = "47.4,8.5,600;47.4,8.503,600;47.402,8.503,610"


class Rig:
    """A simulated autopilot, the link agent and zenoh subscriptions to what it publishes."""

    def __init__(self, stack: Stack, vehicle: list[str] = (), link: list[str] = (),
                 transport: str = "udp", start_vehicle: bool = True, uri: str | None = None) -> None:
        """``uri``: the link agent connects to this MAVLink peer (ArduPilot SITL) instead."""
        self.stack = stack
        self.seq = 0
        kind = socket.SOCK_DGRAM if transport == "udp" else socket.SOCK_STREAM
        self.port = free_port(kind)
        self.vehicle_uri = (f"udpin:127.0.0.1:{self.port}" if transport == "udp"
                            else f"tcpin:127.0.0.1:{self.port}")
        link_uri = (f"udpout:127.0.0.1:{self.port}" if transport == "udp"
                    else f"tcp:127.0.0.1:{self.port}")
        self.vehicle_args = list(vehicle)
        stack.start("router", "router")
        if start_vehicle and uri is None:
            self.start_vehicle()
        stack.start("link", "link", "--drone", DRONE, "--mavlink", uri or link_uri, *link)
        keys = Keys()
        self.session = stack.session()
        self.acks, s1 = stack.subscribe(self.session, keys.cmd_ack(DRONE))
        self.tel, s2 = stack.subscribe(self.session, keys.telemetry(DRONE))
        self.link, s3 = stack.subscribe(self.session, keys.link(DRONE))
        self.alerts, s4 = stack.subscribe(self.session, keys.alert("*", DRONE))
        self.subs = [s1, s2, s3, s4]
        self.seen_acks: list[CommandAck] = []

    def start_vehicle(self) -> None:
        self.vehicle_started = time.time()
        self.stack.start("vehicle", "sim", "vehicle", "--mavlink", self.vehicle_uri, "--lat", "47.4",
                         "--lon", "8.5", "--alt", "600", "--route", ROUTE, *self.vehicle_args)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()

    def wait_connected(self, timeout: float = 15.0) -> LinkState:
        return next_of(self.link, LinkState, timeout, where=lambda s: s.connected)

    @staticmethod
    def signed(stack: Stack, drone: str, type_: str, key: bytes | None = None, **kw) -> bytes:
        """A command to ``drone`` signed with ``key`` (default: its key from the master secret
        with no registration), encoded."""
        now = time.time()
        cmd = Command(**{"id": uuid.uuid4().hex, "drone": drone, "seq": command_seq(now), "t": now,
                         "expires": now + 60, "type": type_, **kw})
        return encode(sign(cmd, key or drone_key(stack.secret, drone)))

    def send(self, type_: str, key: bytes | None = None, **kw) -> Command:
        now = time.time()
        self.seq = max(self.seq + 1, command_seq(now))  # increasing, and bound to the time
        cmd = Command(**{"id": uuid.uuid4().hex, "drone": DRONE, "seq": self.seq, "t": now,
                         "expires": now + 60, "type": type_, **kw})
        cmd = sign(cmd, key or drone_key(self.stack.secret, DRONE))
        self.session.put(Keys().cmd(DRONE), encode(cmd))
        return cmd

    def result(self, cmd: Command, timeout: float = 10.0, final: bool = True) -> CommandAck:
        """The command's result (by default the final one, past ``acknowledged``).

        Results of other commands seen on the way are kept for their own turn.
        """
        return self.result_of(lambda a: a.id == cmd.id, timeout, final, f"{cmd.type} {cmd.id}")

    def result_of(self, which, timeout: float = 10.0, final: bool = True, name: str = "") -> CommandAck:
        """The first result ``which(ack)`` picks (the agent's own commands have no Command here)."""
        def wanted(a: CommandAck) -> bool:
            return which(a) and (a.result != "acknowledged" or not final)

        deadline = time.time() + timeout
        while True:
            for i, a in enumerate(self.seen_acks):
                if wanted(a):
                    return self.seen_acks.pop(i)
            left = deadline - time.time()
            if left <= 0:
                raise AssertionError(f"no result for {name or 'the command'} in {timeout} s")
            try:
                self.seen_acks.append(next_of(self.acks, CommandAck, left))
            except AssertionError:
                continue

    def telemetry(self, timeout: float = 10.0, where=lambda t: True) -> Telemetry:
        return next_of(self.tel, Telemetry, timeout, where)



def flown_speed(rig: Rig, target: tuple[float, float], seconds: float) -> list[float]:
    """Ground speeds over ``seconds``, from samples more than 40 m from the target (cruising)."""
    speeds = []
    since = time.time()
    deadline = since + seconds
    while time.time() < deadline:
        t = rig.telemetry(5)
        if t.t >= since and float(haversine_m(t.lat, t.lon, *target)) > 40.0:
            speeds.append(math.hypot(t.ve, t.vn))
    return speeds
