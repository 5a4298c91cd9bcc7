"""End-to-end authentication of drone commands.

Each registration of a drone has its own key, derived from the deployment's
master secret with HMAC-SHA256 over the drone id and the registration's random
id, so a leaked drone key exposes one drone only, and a drone id deleted and
registered again (by another operator, say) gets a key the old agent cannot
verify. The tag covers
every field of the command except the tag itself, in the fixed field order of
the schema.
"""

from __future__ import annotations

import hashlib
import hmac

import msgspec

from services.common.schemas import Command, encode


def drone_key(master_secret: str, drone_id: str, registration: str = "") -> bytes:
    if not master_secret:
        raise ValueError("security.command_secret is empty: commands cannot be authenticated")
    return hmac.new(master_secret.encode(),
                    b"dacm-command-key:" + drone_id.encode() + b":" + registration.encode(),
                    hashlib.sha256).digest()


def _body(command: Command) -> bytes:
    return encode(msgspec.structs.replace(command, tag=""))


def sign(command: Command, key: bytes) -> Command:
    tag = hmac.new(key, _body(command), hashlib.sha256).hexdigest()
    return msgspec.structs.replace(command, tag=tag)


def verify(command: Command, key: bytes) -> bool:
    expected = hmac.new(key, _body(command), hashlib.sha256).hexdigest()
    return hmac.compare_digest(expected, command.tag)


SEQ_PER_S = 1_000_000
SEQ_SLACK = SEQ_PER_S
"""A command's ``seq`` is its time ``t`` in microseconds, within a second."""


def command_seq(t: float) -> int:
    """The sequence number of a command stamped ``t`` (epoch seconds)."""
    return int(t * SEQ_PER_S)


def seq_bound_to_time(command: Command) -> bool:
    return abs(command.seq - command.t * SEQ_PER_S) <= SEQ_SLACK
