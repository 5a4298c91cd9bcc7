"""Three hosts on one machine: Linux network namespaces joined by veth pairs, real services in each.

Topology (a triangle, so that one cut link leaves a path)::

             a (router, ingest, station feed)
            / \\
    198.19.12/ \\198.19.13
          /     \\
         b ----- c (router, api, link agents, simulated vehicles)
   (router,  198.19.23
    tracker shards, deconflict, watch)

plus a management veth from the test's own namespace to ``c`` (the
operators' network: the REST api, and the "other host" that tries to
forge publications). Routers link ``b -> a``, ``c -> a``, ``c -> b`` over
mutual TLS, with the access-control rules of ``dacm acl``; every service
connects to its own host's router on ``tls/127.0.0.1:7447`` with its role's
certificate. Everything is made and removed by :class:`Hosts` (names carry
a per-run tag, so runs never meet).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from services.common.acl import render
from services.common.keys import Keys
from services.common.pki import make_fabric

ROOT = Path(__file__).resolve().parents[1]
ROUTER_PORT = 7447
UDP_PORT = 30010
API_PORT = 8080
LEASE_MS = 1000
"""Transport lease of every session and router link: a frozen peer is dropped within it."""

LINKS = {("a", "b"): ("198.19.12.1", "198.19.12.2"),
         ("a", "c"): ("198.19.13.1", "198.19.13.2"),
         ("b", "c"): ("198.19.23.1", "198.19.23.2")}


def longest_gap(times: list[float], start: float, end: float) -> float:
    """The longest time within [start, end] between two of ``times`` (the window's ends count):
    how long a drone went without a ``protected`` status."""
    inside = [start] + [t for t in times if start <= t <= end] + [end]
    return max(b - a for a, b in zip(inside, inside[1:], strict=False))


def available() -> str | None:
    """Why network namespaces cannot be used here, or None when they can."""
    if sys.platform != "linux":
        return "network namespaces need Linux"
    if shutil.which("ip") is None:
        return "iproute2's ip is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"dacmprobe{os.getpid()}"
    ok = subprocess.run(["ip", "netns", "add", probe], capture_output=True).returncode == 0
    if ok:
        subprocess.run(["ip", "netns", "del", probe], capture_output=True)
        return None
    return "ip netns add is not permitted here"


def sh(*cmd: str) -> None:
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: {out.stderr.strip()}")


class Hosts:
    """The three hosts, their certificates and access control, and the processes on them."""

    def __init__(self, workdir: Path, drones: list[str], secret: str = "mesh-secret-0123456789") -> None:
        self.tag = f"{os.getpid() % 100000:05d}"
        self.workdir = workdir
        self.drones = drones
        self.secret = secret
        self.ns = {h: f"dacm{self.tag}{h}" for h in "abc"}
        self.mgmt_root, self.mgmt_c = f"198.18.{int(self.tag) % 250}.1", f"198.18.{int(self.tag) % 250}.2"
        self.procs: dict[str, subprocess.Popen] = {}
        self.certs = workdir / "certs"
        self.acl = workdir / "acl.json5"
        self.keys = Keys()

    # -- network ------------------------------------------------------------------------
    def veth(self, a: str, b: str) -> str:
        """The interface name of host ``a``'s end of its link to ``b``."""
        return f"d{self.tag}{a}{b}"

    def address(self, host: str, towards: str) -> str:
        pair = tuple(sorted((host, towards)))
        first, second = LINKS[pair]  # type: ignore[index]
        return first if host == pair[0] else second

    def up(self) -> None:
        for ns in self.ns.values():
            sh("ip", "netns", "add", ns)
            sh("ip", "-n", ns, "link", "set", "lo", "up")
        for (a, b), (ip_a, ip_b) in LINKS.items():
            sh("ip", "link", "add", self.veth(a, b), "netns", self.ns[a], "type", "veth",
               "peer", "name", self.veth(b, a), "netns", self.ns[b])
            sh("ip", "-n", self.ns[a], "addr", "add", f"{ip_a}/24", "dev", self.veth(a, b))
            sh("ip", "-n", self.ns[b], "addr", "add", f"{ip_b}/24", "dev", self.veth(b, a))
            sh("ip", "-n", self.ns[a], "link", "set", self.veth(a, b), "up")
            sh("ip", "-n", self.ns[b], "link", "set", self.veth(b, a), "up")
        root_if, c_if = f"d{self.tag}mr", f"d{self.tag}mc"
        sh("ip", "link", "add", root_if, "type", "veth", "peer", "name", c_if, "netns", self.ns["c"])
        sh("ip", "addr", "add", f"{self.mgmt_root}/30", "dev", root_if)
        sh("ip", "link", "set", root_if, "up")
        sh("ip", "-n", self.ns["c"], "addr", "add", f"{self.mgmt_c}/30", "dev", c_if)
        sh("ip", "-n", self.ns["c"], "link", "set", c_if, "up")
        self._root_if = root_if

    def set_link(self, a: str, b: str, up: bool) -> None:
        """``ip link set ... down`` (or up) on both ends of the link between two hosts."""
        state = "up" if up else "down"
        sh("ip", "-n", self.ns[a], "link", "set", self.veth(a, b), state)
        sh("ip", "-n", self.ns[b], "link", "set", self.veth(b, a), state)

    # -- security -------------------------------------------------------------------------
    def roles(self) -> list[str]:
        return ["ingest", "tracker", "deconflict", "api", "monitor", *(f"link-{d}" for d in self.drones)]

    def make_security(self) -> None:
        routers = {h: ["127.0.0.1", *(self.address(h, o) for o in "abc" if o != h)] for h in "abc"}
        routers["c"].append(self.mgmt_c)
        make_fabric(self.certs, routers, self.roles())
        self.acl.write_text(render(self.keys, [], self.drones, list("abc")))

    def tls_env(self, section: str, role: str) -> dict[str, str]:
        return {f"DACM_{section}__TLS__CA": str(self.certs / "ca.pem"),
                f"DACM_{section}__TLS__CERT": str(self.certs / f"{role}.pem"),
                f"DACM_{section}__TLS__KEY": str(self.certs / f"{role}.key")}

    # -- processes --------------------------------------------------------------------------
    def env(self, role: str, extra: dict[str, str] | None = None) -> dict[str, str]:
        env = dict(os.environ)
        env.update({
            "DACM_ZENOH__CONNECT": json.dumps([f"tls/127.0.0.1:{ROUTER_PORT}"]),
            "DACM_ZENOH__LEASE_MS": str(LEASE_MS),
            "DACM_SECURITY__COMMAND_SECRET": self.secret,
            "DACM_API__DB_PATH": str(self.workdir / "dacm.sqlite3"),
            "PYTHONUNBUFFERED": "1",
            **self.tls_env("ZENOH", role),
        })
        env.update(extra or {})
        return env

    def start(self, host: str, name: str, role: str, *args: str, env: dict[str, str] | None = None
              ) -> subprocess.Popen:
        """``dacm ARGS`` inside ``host``'s namespace (``ip netns exec`` execs it: the pid is the service's)."""
        log = open(self.workdir / f"{name}.log", "w")  # noqa: SIM115 - closed with the process
        proc = subprocess.Popen(["ip", "netns", "exec", self.ns[host], sys.executable, "-m", "services.cli", *args],
                                cwd=ROOT, env=self.env(role, env), stdout=log, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL)
        self.procs[name] = proc
        return proc

    def start_router(self, host: str, acl: Path | None = None) -> subprocess.Popen:
        """``acl``: access-control rules other than the fabric's (a bad rule pushed to it)."""
        peers = [f"tls/{self.address(o, host)}:{ROUTER_PORT}" for o in "abc" if o < host]
        env = {"DACM_ROUTER__LISTEN": json.dumps([f"tls/0.0.0.0:{ROUTER_PORT}"]),
               "DACM_ROUTER__CONNECT": json.dumps(peers),
               "DACM_ROUTER__ACCESS_CONTROL": str(acl or self.acl),
               "DACM_ROUTER__LEASE_MS": str(LEASE_MS),
               **self.tls_env("ROUTER", f"router-{host}")}
        return self.start(host, f"router-{host}", f"router-{host}", "router", env=env)

    def run(self, host: str, role: str, *args: str) -> str:
        out = subprocess.run(["ip", "netns", "exec", self.ns[host], sys.executable, "-m", "services.cli", *args],
                             cwd=ROOT, env=self.env(role), capture_output=True, text=True, timeout=60, check=True)
        return out.stdout

    def log(self, name: str) -> str:
        return (self.workdir / f"{name}.log").read_text()

    def wait_log(self, name: str, text: str, timeout_s: float = 20.0) -> None:
        deadline = time.time() + timeout_s
        while time.time() < deadline:
            if text in self.log(name):
                return
            if self.procs[name].poll() is not None:
                break
            time.sleep(0.1)
        raise AssertionError(f"{name}: no {text!r} in {timeout_s} s:\n{self.log(name)[-3000:]}")

    def send(self, name: str, sig: int) -> None:
        self.procs[name].send_signal(sig)

    def stop(self, name: str, sig: int = signal.SIGTERM) -> None:
        proc = self.procs.pop(name)
        if proc.poll() is None:
            proc.send_signal(sig)
            try:
                proc.wait(timeout=8)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    def close(self) -> None:
        for name in list(self.procs):
            proc = self.procs[name]
            if proc.poll() is None:
                proc.send_signal(signal.SIGCONT)
        for name in [n for n in self.procs if not n.startswith("router")] + \
                [n for n in self.procs if n.startswith("router")]:
            self.stop(name)
        for ns in self.ns.values():
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        if getattr(self, "_root_if", None):
            subprocess.run(["ip", "link", "del", self._root_if], capture_output=True)
