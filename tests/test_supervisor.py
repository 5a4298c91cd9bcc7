"""``dacm up``: children supervised and restarted, a clean stop, and the demo's avoidance."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time

import pytest

from tests.stack import ROOT, Stack, free_port


class Up:
    def __init__(self, stack: Stack, *args: str) -> None:
        # ``up`` points its children at its own router (router.listen).
        env = {k: v for k, v in stack.env.items() if k != "DACM_ZENOH__CONNECT"}
        stack.api_port = free_port()  # up's demo, and the tests, are told where its api listens
        env["DACM_API__PORT"] = str(stack.api_port)
        self.lines: list[str] = []
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli", "up", "--metrics-base", "0", *args],
            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            stdin=subprocess.DEVNULL)
        self.reader = threading.Thread(target=self._read, daemon=True)
        self.reader.start()

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)

    def wait_for(self, pattern: str, timeout_s: float) -> re.Match:
        rx = re.compile(pattern)
        deadline = time.time() + timeout_s
        seen = 0
        while time.time() < deadline:
            for line in self.lines[seen:]:
                m = rx.search(line)
                if m:
                    return m
            seen = len(self.lines)
            if self.proc.poll() is not None and seen == len(self.lines):
                break
            time.sleep(0.1)
        raise AssertionError(f"{pattern!r} not seen in {timeout_s} s:\n{''.join(self.lines[-80:])}")

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        code = self.proc.wait(timeout=30)
        self.reader.join(timeout=5)
        return code


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split()[2] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.timeout(120)
def test_up_restarts_a_killed_service_and_stops_cleanly(stack: Stack) -> None:
    up = Up(stack)
    try:
        first = int(up.wait_for(r"started service=tracker pid=(\d+)", 20).group(1))
        up.wait_for(r"tracker \| .*tracker running", 30)
        pids = {m: int(p) for m, p in re.findall(r"started service=(\w+) pid=(\d+)", "".join(up.lines))}
        assert set(pids) == {"router", "ingest", "tracker", "deconflict", "api", "tracker_standby",
                             "deconflict_standby"}  # the resilient layout by default
        os.kill(first, signal.SIGKILL)
        up.wait_for(r"service exited; restarting.*service=tracker", 10)
        second = int(up.wait_for(rf"started service=tracker pid=(?!{first}\b)(\d+)", 10).group(1))
        assert second != first and alive(second)
    finally:
        code = up.stop()
    assert code == 0
    for name, pid in pids.items():
        assert not alive(pid), name
    assert not alive(second)
    up.wait_for(r"msg=stopped restarts=1", 1)


@pytest.mark.timeout(180)
def test_demo_shows_an_avoidance_within_a_minute(stack: Stack) -> None:
    base = free_port(socket.SOCK_DGRAM)
    up = Up(stack, "--demo", "--duration", "120", "--mavlink-base", str(base))
    try:
        started = time.time()
        up.wait_for(r"msg=\"demo started\"", 40)
        up.wait_for(r"msg=alert drone=demo-1-\d+ level_=manoeuvring", 75)
        assert time.time() - started < 90
        up.wait_for(r"type=reposition result=accepted", 10)
        up.wait_for(r"msg=alert drone=demo-1-\d+ level_=clear previous=returning", 60)
        assert not re.search(r"Traceback|service exited", "".join(up.lines)), "".join(up.lines[-60:])
    finally:
        assert up.stop() == 0
