from __future__ import annotations

import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from tests.stack import Stack

ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"
POSTGRES = os.environ.get("DACM_TEST_POSTGRES", "postgresql://postgres@127.0.0.1:5432/test")
"""The PostgreSQL server the api tests also run against (``make test`` starts it if it is down)."""


@pytest.fixture
def stack(tmp_path, request):
    s = Stack(tmp_path)
    try:
        yield s
    finally:
        s.close()
        failed = getattr(request.node, "rep_call", None)
        if failed is not None and failed.failed:
            dest = ARTIFACTS / request.node.name
            shutil.copytree(tmp_path, dest, dirs_exist_ok=True)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    rep = outcome.get_result()
    setattr(item, f"rep_{rep.when}", rep)


@pytest.fixture(params=["sqlite", "postgres"])
def db(request, tmp_path):
    """A fresh store location for each backend: a sqlite file, or a PostgreSQL schema of its own."""
    if request.param == "sqlite":
        yield str(tmp_path / "store.sqlite3")
        return
    import psycopg

    schema = f"t_{uuid.uuid4().hex[:12]}"
    try:
        admin = psycopg.connect(POSTGRES, autocommit=True, connect_timeout=5)
    except psycopg.OperationalError as exc:
        pytest.fail(f"PostgreSQL at {POSTGRES} is not reachable ({exc}); `make test` starts it")
    admin.execute(f"CREATE SCHEMA {schema}")
    try:
        yield f"{POSTGRES}?options=-csearch_path%3D{schema}"
    finally:
        admin.execute(f"DROP SCHEMA {schema} CASCADE")
        admin.close()


@dataclass
class Api:
    stack: Stack
    alice: httpx.Client
    bob: httpx.Client
    traffic: httpx.Client
    admin: httpx.Client
    ids: dict[str, str]
    fp_private_key: str = ""
    """PEM of the RS256 key the api trusts for flight_planning tokens (audience ``localhost``)."""

    def client(self, key: str | None) -> httpx.Client:
        return client(self.stack, key)


def client(stack: Stack, key: str | None) -> httpx.Client:
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    return httpx.Client(base_url=f"http://127.0.0.1:{stack.api_port}", headers=headers, timeout=10)


@pytest.fixture
def api(stack: Stack, db: str):
    """A router and an api process over ``db``, with operators alice and bob, a traffic
    operator and an admin."""
    stack.use_db(db)
    private_pem = _fp_keys(stack)
    stack.start("router", "router")
    stack.start("api", "api")
    stack.wait_api()
    # Straight into the same store (a `dacm admin` process each would cost a second apiece;
    # the command itself is tested where it matters).
    from api.store import Store

    store = Store(db)
    made = {}
    for name, role in (("alice", "operator"), ("bob", "operator"), ("tower", "traffic"), ("root", "admin")):
        op, key = store.create_operator(name, role)
        made[name] = {"operator_id": op.id, "api_key": key}
    clients = [client(stack, made[n]["api_key"]) for n in ("alice", "bob", "tower", "root")]
    yield Api(stack, *clients, ids={n: m["operator_id"] for n, m in made.items()}, fp_private_key=private_pem)
    for c in clients:
        c.close()


def _fp_keys(stack: Stack) -> str:
    """An RS256 key pair for the flight_planning interface: the api gets the public half."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import rsa

    key = rsa.generate_private_key(public_exponent=65537, key_size=2048)
    public = stack.workdir / "fp_public.pem"
    public.write_bytes(key.public_key().public_bytes(serialization.Encoding.PEM,
                                                     serialization.PublicFormat.SubjectPublicKeyInfo))
    stack.env["DACM_API__FP_PUBLIC_KEY"] = str(public)
    stack.env["DACM_API__FP_AUDIENCE"] = "localhost"
    stack.env["DACM_API__FP_ISSUER"] = "test-authority"
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption()).decode()
