"""Who may publish what on the fabric: zenoh access-control rules made from the key space.

Every process presents a certificate whose common name is its role (see
:mod:`services.common.pki`); the router it connects to matches that name
and lets a message in only when the role may send it. Deny is the default:

- every certificate of the fabric's CA may subscribe, query and watch
  liveliness anywhere under the prefix, and receive what the router
  forwards to it;
- publications, deletions, replies, queryables and liveliness tokens are
  allowed per role, on that role's own keys only: only ``ingest`` publishes
  observations, only ``deconflict`` commands, a station only its own feed
  key, a drone's link agent only its own drone's telemetry, acks and link
  state;
- ``monitor`` (``dacm watch``, dashboards) only reads;
- routers (``router-<site>``) forward anything: each router checks what its
  own clients send, so what arrives from another router was checked there.

Zenoh's rules cannot be templated by name, so the stations and drones are
listed when the rules are made (``dacm acl``); a new drone's link gets its
rule when the config of the router its link connects to is made again.
A rule's key expression must contain the message's key, so every key here
is as wide as the role's keys and no wider.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from services.common.keys import Keys, check_chunk

READ = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
WRITE = ["put", "delete", "reply", "declare_queryable", "liveliness_token"]
ALL = READ + WRITE


@dataclass(frozen=True)
class Role:
    name: str
    """The certificate's common name."""
    writes: tuple[str, ...]
    """Key expressions it may publish, reply on or hold tokens on."""


def service_roles(keys: Keys) -> list[Role]:
    """The fixed services and what each one publishes."""
    p = keys.prefix
    return [
        Role("ingest", (f"{p}/obs/**", keys.ingest_status(), keys.surveillance(), keys.alive("ingest"))),
        Role("tracker", (f"{p}/twin/**", keys.handoff(), keys.sync(), f"{p}/shard/**", keys.tracking(),
                          keys.alive("tracker"))),
        Role("deconflict", (keys.cmd(), keys.heartbeat(), f"{p}/zones/**", keys.bands(), keys.alert(), keys.protection(),
                            keys.conformance(), keys.unknown(), f"{p}/deconflict/**", keys.drone_state(), keys.alive("deconflict"))),
        # The api raises ``unprotected`` for drones that no deconflict judges any more, and answers
        # a restarted deconflict group's query for the drones' last states.
        Role("api", (keys.registry_all(), keys.alert(), keys.drone_state(), keys.alive("api"))),
        Role("monitor", ()),
    ]


def station_role(keys: Keys, station: str) -> Role:
    return Role(f"station-{check_chunk(station)}", (keys.feed(station),))


def link_role(keys: Keys, drone: str) -> Role:
    check_chunk(drone)
    return Role(f"link-{drone}", (keys.telemetry(drone), keys.cmd_ack(drone), keys.link(drone),
                                  keys.alert("*", drone), keys.alive("link", drone)))


def roles(keys: Keys, stations: list[str], drones: list[str]) -> list[Role]:
    return [*service_roles(keys), *(station_role(keys, s) for s in stations),
            *(link_role(keys, d) for d in drones)]


def access_control(keys: Keys, stations: list[str], drones: list[str], routers: list[str]) -> dict:
    """The ``access_control`` section of a router's zenoh config."""
    p = keys.prefix
    rules = [
        {"id": "read", "permission": "allow", "flows": ["ingress"], "messages": READ, "key_exprs": [f"{p}/**"]},
        {"id": "deliver", "permission": "allow", "flows": ["egress"], "messages": ALL, "key_exprs": [f"{p}/**"]},
        {"id": "forward", "permission": "allow", "flows": ["ingress"], "messages": ALL, "key_exprs": [f"{p}/**"]},
    ]
    subjects = [{"id": "fabric", "cert_common_names": [r.name for r in roles(keys, stations, drones)]
                 + [f"router-{s}" for s in routers]},
                {"id": "routers", "cert_common_names": [f"router-{s}" for s in routers]}]
    policies = [{"id": "everyone reads", "rules": ["read", "deliver"], "subjects": ["fabric"]},
                {"id": "routers forward", "rules": ["forward"], "subjects": ["routers"]}]
    for role in roles(keys, stations, drones):
        if not role.writes:
            continue  # read-only (``monitor``: dashboards, ``dacm watch``)
        rules.append({"id": f"write {role.name}", "permission": "allow", "flows": ["ingress"],
                      "messages": WRITE, "key_exprs": list(role.writes)})
        subjects.append({"id": role.name, "cert_common_names": [role.name]})
        policies.append({"id": f"{role.name} writes", "rules": [f"write {role.name}"], "subjects": [role.name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def render(keys: Keys, stations: list[str], drones: list[str], routers: list[str]) -> str:
    """The section as JSON (valid JSON5), for a router config or ``zenohd``."""
    return json.dumps(access_control(keys, stations, drones, routers), indent=2) + "\n"
