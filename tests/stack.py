"""Real processes for tests: a zenoh router and the services, on ephemeral ports."""

from __future__ import annotations

import json
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import zenoh

from services.common.config import ZenohConfig
from services.common.session import open_session, to_queue

ROOT = Path(__file__).resolve().parents[1]


def next_of(q: queue.Queue, kind, timeout: float = 5.0, where=lambda m: True):
    """The next message from a ``to_queue`` queue, decoded as ``kind``, that ``where`` accepts."""
    from services.common.schemas import decode

    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            _k, payload, _ = q.get(timeout=max(0.01, deadline - time.time()))
        except queue.Empty:
            break
        msg = decode(payload, kind)
        if where(msg):
            return msg
    raise AssertionError(f"no matching {kind.__name__} in {timeout} s")


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Stack:
    """Starts ``dacm`` subcommands as separate processes; stops them all at the end."""

    def __init__(self, workdir: Path, secret: str = "test-secret-0123456789") -> None:
        self.workdir = workdir
        self.router_port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.router_port}"
        self.udp_port = free_port(socket.SOCK_DGRAM)
        self.api_port = 0
        """0 until the api says where it listens (it binds port 0: no port picked here can be
        taken by another process before the api binds it)."""
        self.db = workdir / "dacm.sqlite3"
        self.db_url = str(self.db)
        self.secret = secret
        self.procs: dict[str, subprocess.Popen] = {}
        self.env = dict(os.environ)
        self.env.update({
            "DACM_ZENOH__CONNECT": json.dumps([self.endpoint]),
            "DACM_ROUTER__LISTEN": json.dumps([self.endpoint]),
            "DACM_SECURITY__COMMAND_SECRET": secret,
            "DACM_INGEST__UDP_PORT": str(self.udp_port),
            "DACM_API__PORT": str(self.api_port),
            "DACM_API__DB_PATH": str(self.db),
            "PYTHONUNBUFFERED": "1",
            # The tests drive the api far faster than an operator: the rate limit is tested on
            # its own (tests/test_api_abuse.py), with its own limits.
            "DACM_API__RATE_PER_S": "100000",
            "DACM_API__RATE_BURST": "100000",
        })
        self.sessions: list[zenoh.Session] = []

    def use_db(self, db: str) -> None:
        """Point the api and ``dacm admin`` at a sqlite file or a PostgreSQL URL."""
        if db.startswith("postgres"):
            self.env["DACM_API__DB_URL"] = db
        else:
            self.db = Path(db)
            self.env["DACM_API__DB_PATH"] = db
            self.env.pop("DACM_API__DB_URL", None)
        self.db_url = db

    def start(self, name: str, *args: str, env: dict[str, str] | None = None) -> subprocess.Popen:
        log = open(self.workdir / f"{name}.log", "w")  # noqa: SIM115 - closed with the process
        proc = subprocess.Popen([sys.executable, "-m", "services.cli", *args], cwd=ROOT,
                                env={**self.env, **(env or {})}, stdout=log,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        self.procs[name] = proc
        return proc

    def run(self, *args: str) -> str:
        out = subprocess.run([sys.executable, "-m", "services.cli", *args], cwd=ROOT, env=self.env,
                             capture_output=True, text=True, timeout=60, check=True)
        return out.stdout

    def log(self, name: str) -> str:
        return (self.workdir / f"{name}.log").read_text()

    def session(self) -> zenoh.Session:
        s = open_session(ZenohConfig(connect=[self.endpoint]))
        self.sessions.append(s)
        return s

    def subscribe(self, session: zenoh.Session, key: str) -> tuple[queue.Queue, object]:
        q: queue.Queue = queue.Queue()
        return q, session.declare_subscriber(key, to_queue(q))

    def wait_api(self, timeout_s: float = 30.0, name: str = "api") -> None:
        """Until the api answers; learns its port from its ``api listening`` line, and keeps it for
        a restart (clients made before a restart still reach it)."""
        deadline = time.time() + timeout_s
        while not self.api_port and time.time() < deadline:
            found = re.search(r'msg="api listening".* port=(\d+)', self.log(name))
            if found:
                self.api_port = int(found.group(1))
                self.env["DACM_API__PORT"] = found.group(1)
            else:
                time.sleep(0.1)
        while time.time() < deadline:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.api_port}/v1/health", timeout=1):
                    return
            except OSError:
                time.sleep(0.2)
        raise TimeoutError("api did not come up:\n" + self.log("api"))

    def stop(self, name: str, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> int:
        proc = self.procs.pop(name)
        if proc.poll() is None:
            proc.send_signal(sig)
            try:
                proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                raise AssertionError(f"{name} did not stop on {sig}") from None
        return proc.returncode

    def close(self) -> None:
        for s in self.sessions:
            s.close()
        for name in [n for n in self.procs if n != "router"] + (["router"] if "router" in self.procs else []):
            proc = self.procs[name]
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
                try:
                    proc.wait(timeout=8)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
        self.procs.clear()
