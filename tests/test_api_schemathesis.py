"""schemathesis against the running api's own OpenAPI, over both stores:
no 5xx, no response outside its schema, no undocumented status code."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import jwt

from tests.conftest import Api

CHECKS = "not_a_server_error,response_schema_conformance,status_code_conformance,content_type_conformance"


def _schemathesis(api: Api, header: str, *select: str) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("schemathesis")
    cmd = [str(exe), "run", f"{api.alice.base_url}/openapi.json", "--checks", CHECKS,
           "--header", header, "--max-examples", "10", "--seed", "20261214",
           "--generation-with-security-parameters", "false", "--request-timeout", "10",
           "--exclude-path", "/v1/events", *select]  # the event stream never ends by design
    return subprocess.run(cmd, capture_output=True, text=True, timeout=600)


def test_schemathesis_finds_nothing(api: Api) -> None:
    out = _schemathesis(api, api.admin.headers["Authorization"].join(["Authorization: ", ""]))
    assert out.returncode == 0, out.stdout[-6000:] + out.stderr[-2000:]
    assert " passed" in out.stdout and "generated" in out.stdout
    # The flight_planning interface with a valid token of the test authority.
    token = jwt.encode({"sub": "schemathesis", "aud": "localhost", "iss": "test-authority", "exp": int(time.time()) + 900,
                        "scope": "interuss.flight_planning.plan interuss.flight_planning.direct_automated_test"},
                       api.fp_private_key, algorithm="RS256")
    out = _schemathesis(api, f"Authorization: Bearer {token}", "--include-path-regex", "^/flight_planning/")
    assert out.returncode == 0, out.stdout[-6000:] + out.stderr[-2000:]
    assert " passed" in out.stdout
    # And the api is still up and well after all of it.
    assert api.admin.get("/v1/health").json()["status"] == "ok"
