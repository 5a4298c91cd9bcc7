"""``dacm up``: the router and every service as child processes, supervised.

Each child is its own OS process talking only through the router. A child
that dies is logged and restarted with a growing back-off; SIGINT or SIGTERM
stops every child (SIGTERM, then SIGKILL after a grace period). Output lines
are prefixed with the service's name.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
import urllib.request
from dataclasses import dataclass, field

from services.common.config import Settings
from services.common.logs import log, setup_logging

logger = logging.getLogger("dacm.up")

GRACE_S = 5.0
MAX_BACKOFF_S = 10.0


@dataclass
class Child:
    name: str
    argv: list[str]
    env: dict[str, str]
    proc: subprocess.Popen | None = None
    restarts: int = 0
    started: float = 0.0
    backoff: float = 0.5
    reader: threading.Thread | None = field(default=None, repr=False)


def dacm(*args: str) -> list[str]:
    return [sys.executable, "-m", "services.cli", *args]


class Supervisor:
    def __init__(self, out=None) -> None:
        self.children: list[Child] = []
        self.stopping = threading.Event()
        self.out = out or sys.stdout
        self.lock = threading.Lock()
        self.width = 10

    def add(self, name: str, argv: list[str], env: dict[str, str]) -> Child:
        child = Child(name, argv, env)
        self.children.append(child)
        self.width = max(self.width, len(name))
        self._start(child)
        return child

    def _start(self, child: Child) -> None:
        child.proc = subprocess.Popen(child.argv, env=child.env, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                      text=True, bufsize=1, start_new_session=True)
        child.started = time.time()
        child.reader = threading.Thread(target=self._pump, args=(child, child.proc), daemon=True)
        child.reader.start()
        log(logger, logging.INFO, "started", service=child.name, pid=child.proc.pid)

    def _pump(self, child: Child, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            with self.lock:
                self.out.write(f"{child.name:>{self.width}} | {line}")
                self.out.flush()

    def watch_once(self) -> None:
        """Restart children that exited while we are not stopping."""
        for child in self.children:
            proc = child.proc
            if proc is None or proc.poll() is None or self.stopping.is_set():
                continue
            uptime = time.time() - child.started
            child.backoff = 0.5 if uptime > 30 else min(child.backoff * 2, MAX_BACKOFF_S)
            log(logger, logging.WARNING, "service exited; restarting", service=child.name,
                code=proc.returncode, uptime_s=round(uptime, 1), backoff_s=child.backoff)
            child.restarts += 1
            child.proc = None
            threading.Timer(child.backoff, self._restart, args=(child,)).start()

    def _restart(self, child: Child) -> None:
        if not self.stopping.is_set() and child.proc is None:
            self._start(child)

    def stop_all(self) -> None:
        """SIGTERM every service, then (once they are gone) the router they talk through."""
        self.stopping.set()
        services = [c for c in self.children if c.name != "router"]
        routers = [c for c in self.children if c.name == "router"]
        for group in (services, routers):
            for child in group:
                if child.proc and child.proc.poll() is None:
                    child.proc.send_signal(signal.SIGTERM)
            deadline = time.time() + GRACE_S
            for child in group:
                if child.proc is None:
                    continue
                try:
                    child.proc.wait(timeout=max(0.1, deadline - time.time()))
                except subprocess.TimeoutExpired:
                    log(logger, logging.WARNING, "did not stop; killing", service=child.name)
                    os.killpg(child.proc.pid, signal.SIGKILL)
                    child.proc.wait()
        for child in self.children:
            if child.reader:
                child.reader.join(timeout=1)


def wait_http(url: str, timeout_s: float = 30.0) -> None:
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        try:
            with urllib.request.urlopen(url, timeout=1) as resp:
                if resp.status == 200:
                    return
        except OSError:
            time.sleep(0.2)
    raise TimeoutError(f"{url} did not answer in {timeout_s} s")


def rest(method: str, url: str, key: str, body: dict | None = None) -> dict:
    data = json.dumps(body).encode() if body is not None else None
    req = urllib.request.Request(url, data=data, method=method, headers={
        "Authorization": f"Bearer {key}", "Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as resp:
        return json.loads(resp.read() or b"{}")


def run_up(settings: Settings, args: argparse.Namespace) -> int:
    setup_logging(settings.log.level, settings.log.as_json)
    env = dict(os.environ)
    env["DACM_ZENOH__CONNECT"] = json.dumps(settings.zenoh.connect
                                            if getattr(args, "connect", None) else settings.router.listen)
    if not settings.security.command_secret:
        env["DACM_SECURITY__COMMAND_SECRET"] = secrets.token_hex(32)
        log(logger, logging.INFO, "generated a command secret for this run")
    env["PYTHONUNBUFFERED"] = "1"
    if args.demo and "DACM_INGEST__STATIONS" not in env and not args.config:
        # The demo's one station, amid its replayed traffic (Switzerland); the dashboard draws
        # its coverage. The range must reach all of that traffic, or ingest would quarantine it.
        # Its datagrams are authenticated with a key made for this run (datagram_auth).
        env["DACM_INGEST__STATIONS"] = json.dumps([{"id": "local", "source": "127.0.0.1", "lat": 46.8,
                                                     "lon": 8.2, "range_m": 250_000,
                                                     "key": secrets.token_hex(32)}])
    common = ["--config", args.config] if args.config else []
    sup = Supervisor()
    stop = threading.Event()

    def on_signal(_signum, _frame) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    def metrics(i: int) -> list[str]:
        return ["--metrics-port", str(args.metrics_base + i)] if args.metrics_base else []

    try:
        sup.add("router", dacm("router", *common), env)
        sup.add("ingest", dacm("ingest", *common, *metrics(1)), env)
        sup.add("tracker", dacm("tracker", *common, *metrics(2)), env)
        sup.add("deconflict", dacm("deconflict", *common, *metrics(3)), env)
        if not getattr(args, "single", False):
            # The resilient layout: a hot standby for each stage that commands or tracks, so a
            # crash of either is taken over in well under a second (tests/test_deconflict_failover.py,
            # tests/test_tracker_shards.py), and the demo exercises it on one machine.
            sup.add("tracker_standby", dacm("tracker", *common, *metrics(6)), env)
            sup.add("deconflict_standby", dacm("deconflict", *common, *metrics(7)), env)
        sup.add("api", dacm("api", *common), env)
        api_url = f"http://{settings.api.host}:{settings.api.port}"
        if args.demo:
            wait_http(f"{api_url}/v1/health")
            from services.demo import start_demo

            start_demo(sup, settings, env, api_url, common, args.mavlink_base)
        log(logger, logging.INFO, "system up", api=api_url, demo=bool(args.demo))
        deadline = time.time() + args.duration if args.duration else None
        while not stop.is_set():
            if deadline and time.time() >= deadline:
                break
            sup.watch_once()
            stop.wait(0.5)
    finally:
        log(logger, logging.INFO, "stopping all services")
        sup.stop_all()
        log(logger, logging.INFO, "stopped", restarts=sum(c.restarts for c in sup.children))
    return 0
