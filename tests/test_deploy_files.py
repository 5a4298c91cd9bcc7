"""The files in deploy/ are real: configs load, commands parse, roles are the access control's."""

from __future__ import annotations

import configparser
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from services.cli import build_parser
from services.common.acl import service_roles
from services.common.config import load_settings
from services.common.keys import Keys
from services.common.pki import common_name

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
ROLES = {r.name for r in service_roles(Keys())} | {"router-a", "router-b", "router-c"}


def parses(args: list[str]) -> None:
    build_parser().parse_args(args)


@pytest.mark.parametrize("site", sorted(p.name for p in (DEPLOY / "sites").glob("*.toml")))
def test_site_configs_load_and_use_mutual_tls(site: str) -> None:
    s = load_settings(DEPLOY / "sites" / site, environ={})
    assert s.router.tls.enabled and s.router.access_control and s.router.listen[0].startswith("tls/")
    assert s.zenoh.tls.ca and all(e.startswith("tls/") for e in s.zenoh.connect)


def test_systemd_units_run_dacm_commands_with_role_certificates() -> None:
    units = sorted((DEPLOY / "systemd").glob("*.service"))
    assert len(units) == 6
    for unit in units:
        cp = configparser.ConfigParser(strict=False, interpolation=None)
        cp.optionxform = str
        cp.read_string(unit.read_text())
        exec_start = shlex.split(cp["Service"]["ExecStart"].replace("911%i", "9111").replace("912%i", "9121").replace("%i", "x").replace("$DACM_LINK_MAVLINK", ""))
        assert exec_start[0].endswith("/dacm")
        args = exec_start[1:]
        if args[0] == "link":
            args += ["--mavlink", "udpout:127.0.0.1:14550"]
        parses(args)
        assert cp["Service"]["Restart"] == "always" and cp["Service"]["User"] == "dacm"
        cert = [v for k, v in [line.split("=", 1) for line in unit.read_text().splitlines()
                               if line.startswith("Environment=DACM_ZENOH__TLS__CERT")] if k]
        if args[0] != "router":
            role = Path(cert[0].split("=", 1)[1]).stem.replace("%i", "x")
            assert role in ROLES or role == "link-x", (unit.name, role)


def test_kubernetes_and_compose_commands_parse_and_roles_exist() -> None:
    docs = [d for f in sorted((DEPLOY / "k8s").glob("[0-9]*.yaml")) for d in yaml.safe_load_all(f.read_text())]
    deployments = [d for d in docs if d["kind"] == "Deployment"]
    assert {d["metadata"]["name"] for d in deployments} == {f"dacm-{n}" for n in
                                                            ("router", "ingest", "tracker", "deconflict", "api")}
    tracker = next(d for d in deployments if d["metadata"]["name"] == "dacm-tracker")
    assert tracker["spec"]["replicas"] == 2  # active and standby
    deconflict = next(d for d in deployments if d["metadata"]["name"] == "dacm-deconflict")
    assert deconflict["spec"]["replicas"] == 2  # active and standby, fenced by epochs
    for d in deployments:
        c = d["spec"]["template"]["spec"]["containers"][0]
        parses(c["args"])
        assert c["securityContext"]["runAsNonRoot"] is True
        env = {e["name"]: e["value"] for e in c["env"]}
        if "DACM_ZENOH__TLS__CERT" in env:
            assert Path(env["DACM_ZENOH__TLS__CERT"]).stem in ROLES
    compose = yaml.safe_load((DEPLOY / "compose.yaml").read_text())
    for name, svc in compose["services"].items():
        parses(svc["command"])
        cert = svc.get("environment", {}).get("DACM_ZENOH__TLS__CERT") or svc["environment"].get("DACM_ROUTER__TLS__CERT")
        assert Path(cert).stem in ROLES, (name, cert)


def test_make_certs_script_makes_every_role(tmp_path: Path) -> None:
    env = {**os.environ, "DACM": str(Path(sys.executable).with_name("dacm"))}
    out = subprocess.run(["bash", str(DEPLOY / "tls" / "make-certs.sh"), str(tmp_path), "d1"],
                         capture_output=True, text=True, env=env, timeout=60)
    assert out.returncode == 0, out.stderr
    for role in [*ROLES, "link-d1", "monitor"]:
        assert common_name(tmp_path / f"{role}.pem") == role
        assert (tmp_path / f"{role}.key").stat().st_mode & 0o077 == 0
    assert (tmp_path / "ca.pem").exists()


def test_the_sharded_layout_files_parse_and_shard_every_stage_with_a_standby() -> None:
    """deploy/compose.sharded.yaml and deploy/k8s/sharded: two tracker and two deconflict shards,
    an active and a standby each (two members of every shard), and a second ingest."""
    from services.common.shards import Ownership, parse_shard

    def shards_of(commands: list[list[str]], kind: str) -> dict[str, int]:
        out: dict[str, int] = {}
        for args in commands:
            if args[0] == kind:
                parses(args)
                spec = args[args.index("--shard") + 1]
                parse_shard(spec)
                out[spec] = out.get(spec, 0) + 1
        return out

    compose = yaml.safe_load((DEPLOY / "compose.sharded.yaml").read_text())
    commands = [svc["command"] for svc in compose["services"].values()]
    for kind in ("tracker", "deconflict"):
        assert shards_of(commands, kind) == {"0/2": 2, "1/2": 2}, kind
    assert "ingest-2" in compose["services"]
    for name, svc in compose["services"].items():
        assert Path(svc["environment"]["DACM_ZENOH__TLS__CERT"]).stem in ROLES, name
    overlay = yaml.safe_load((DEPLOY / "k8s" / "sharded" / "kustomization.yaml").read_text())
    assert ".." in overlay["resources"]
    deleted = {yaml.safe_load(p["patch"])["metadata"]["name"] for p in overlay["patches"]}
    assert deleted == {"dacm-tracker", "dacm-deconflict"}
    docs = list(yaml.safe_load_all((DEPLOY / "k8s" / "sharded" / "shards.yaml").read_text()))
    for kind in ("tracker", "deconflict"):
        mine = [d for d in docs if d["spec"]["template"]["spec"]["containers"][0]["args"][0] == kind]
        assert all(d["spec"]["replicas"] == 2 for d in mine)
        assert shards_of([d["spec"]["template"]["spec"]["containers"][0]["args"] for d in mine], kind) == {
            "0/2": 1, "1/2": 1}
    # Every region has exactly one shard of the two.
    for region in ("n47e008", "n46e007", "s01w050"):
        assert sum(Ownership(frozenset(), parse_shard(f"{k}/2")).owns(region) for k in range(2)) == 1
