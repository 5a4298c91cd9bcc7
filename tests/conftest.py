from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tests.stack import Stack

ARTIFACTS = Path(__file__).resolve().parents[1] / "test-artifacts"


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
