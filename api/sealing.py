"""Drones' MAVLink signing keys sealed at rest (the UTM issue: the store held them in clear).

AES-256-GCM (NIST SP 800-38D) under a key derived with HKDF-SHA256 (RFC 5869) from the
deployment's ``security.command_secret``; the drone's id is the associated data, so a sealed
key copied onto another drone's row does not open. A stolen database file (a backup, a copy)
gives no drone's signing key without the secret, which is not in it.
"""

from __future__ import annotations

import base64
import os

from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.ciphers.aead import AESGCM
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

PREFIX = "sealed1:"


class Sealer:
    def __init__(self, secret: str) -> None:
        key = HKDF(algorithm=hashes.SHA256(), length=32, salt=b"dacm-store",
                   info=b"drone signing keys at rest").derive(secret.encode())
        self.aead = AESGCM(key)

    def seal(self, drone_id: str, value: str) -> str:
        nonce = os.urandom(12)
        sealed = self.aead.encrypt(nonce, value.encode(), drone_id.encode())
        return PREFIX + base64.urlsafe_b64encode(nonce + sealed).decode()

    def open(self, drone_id: str, stored: str) -> str:
        """The clear value; a value stored before sealing (no prefix) is returned as it is."""
        if not stored.startswith(PREFIX):
            return stored
        raw = base64.urlsafe_b64decode(stored[len(PREFIX):])
        return self.aead.decrypt(raw[:12], raw[12:], drone_id.encode()).decode()


def is_sealed(stored: str) -> bool:
    return stored.startswith(PREFIX)
