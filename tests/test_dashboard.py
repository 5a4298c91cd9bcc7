"""The traffic operator's dashboard in a real headless browser (Debian's chromium through
Playwright) against the whole system running its demo: login, no outside network,
tracks that appear and move, an alert during the head-on encounter, a working filter,
a click for details; a screenshot is kept in test-artifacts/."""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import time
from pathlib import Path
from urllib.parse import urlparse

import httpx
import pytest
from playwright.sync_api import sync_playwright

from tests.stack import ROOT, Stack, free_port
from tests.test_supervisor import Up

ARTIFACTS = ROOT / "test-artifacts"
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"


def wait_js(page, expression: str, timeout_s: float, what: str):
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        value = page.evaluate(expression)
        if value:
            return value
        time.sleep(0.25)
    state = page.evaluate("({alerts: window.dacm.S.alerts.length, commands: window.dacm.S.commands.size,"
                          " stream: window.dacm.S.stream, frames: window.dacm.S.frames})")
    raise AssertionError(f"{what}: not within {timeout_s} s; dashboard state {state}")


@pytest.mark.timeout(240)
def test_dashboard_live_over_the_demo(stack: Stack) -> None:
    assert Path(CHROMIUM).exists(), "chromium is not installed (tests/ensure_browser.sh installs it)"
    up = Up(stack, "--demo", "--duration", "200", "--mavlink-base", str(free_port(socket.SOCK_DGRAM)))
    outside: list[str] = []
    try:
        up.wait_for(r"msg=\"demo started\"", 40)
        key = up.wait_for(r"msg=dashboard .*traffic_operator_key=(\S+)", 5).group(1)
        operator_key = json.loads(stack.run("admin", "create-operator", "not-a-tower"))["api_key"]
        base = f"http://127.0.0.1:{stack.api_port}"
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True,
                                         args=["--no-sandbox", "--disable-gpu"])
            page = browser.new_page(viewport={"width": 1400, "height": 900})

            def guard(route) -> None:
                host = urlparse(route.request.url).hostname
                if host not in ("127.0.0.1", "localhost"):
                    outside.append(route.request.url)
                    route.abort()
                else:
                    route.continue_()

            page.route("**/*", guard)
            errors: list[str] = []
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.on("console", lambda msg: errors.append(msg.text) if msg.type == "error" else None)
            page.goto(base + "/")
            # Failure paths first: a wrong key, then a key that is not a traffic operator's.
            page.fill("#key", "dacm_000000000000_forged")
            page.click("#login-button")
            page.wait_for_function("document.querySelector('#login-error').textContent.includes('401')")
            page.fill("#key", operator_key)
            page.click("#login-button")
            page.wait_for_function("document.querySelector('#login-error').textContent.includes('not a traffic')")
            assert page.is_hidden("#app")
            errors.clear()  # the browser logs the refused /v1/me of the forged key: expected
            page.fill("#key", key)
            page.click("#login-button")
            page.wait_for_selector("#app:not(.hidden)")

            # Tracks appear (the demo's drones, the intruder, replayed manned traffic) and move.
            wait_js(page, "window.dacm.S.tracks.size >= 3", 60, "tracks")
            kinds = page.evaluate("[...new Set([...window.dacm.S.tracks.values()].map(t => t.kind))]")
            assert "registered" in kinds, kinds
            before = page.evaluate("Object.fromEntries([...window.dacm.S.tracks].map(([k, t]) => [k, [t.lat, t.lon]]))")
            time.sleep(3.0)
            after = page.evaluate("Object.fromEntries([...window.dacm.S.tracks].map(([k, t]) => [k, [t.lat, t.lon]]))")
            moved = [k for k in before if k in after and before[k] != after[k]]
            assert moved, "no track moved in 3 s"
            assert page.evaluate("window.dacm.S.frames") >= 2

            # The head-on encounter: an alert for the first demo drone, listed with its level.
            wait_js(page, "[...document.querySelectorAll('#alerts li')].some(li => /demo-1-/.test(li.textContent)"
                          " && /(advisory|manoeuvring)/.test(li.textContent))", 100, "an alert")
            wait_js(page, "document.querySelectorAll('#commands li').length > 0", 60, "a command")
            assert page.inner_text("#conflict-count") != "0"

            # Acknowledge the newest alert from the page: the store has it acknowledged.
            alert_id = page.get_attribute("#alerts li [data-ack]", "data-ack")
            page.click(f"#alerts li [data-ack='{alert_id}']")
            tower = httpx.Client(base_url=base, headers={"Authorization": f"Bearer {key}"}, timeout=10)
            deadline = time.time() + 10
            while time.time() < deadline:
                acked = {a["id"]: a["acknowledged"] for a in tower.get("/v1/alerts", params={"limit": 200}).json()}
                if acked.get(alert_id):
                    break
                time.sleep(0.3)
            assert acked.get(alert_id), f"alert {alert_id} not acknowledged"

            # Replay of the last minutes from the audit history: the timeline plays the alerts back.
            page.click("#replay-button")
            page.wait_for_function("document.querySelector('#replay-time').textContent.startsWith('replay')")
            wait_js(page, "document.querySelector('#replay-time').textContent === 'live'", 30, "the replay's end")

            # Filters: manned traffic off, then only one drone by its id.
            total = page.evaluate("window.dacm.visibleTracks().length")
            manned = page.evaluate("window.dacm.visibleTracks().filter(t => t.kind === 'manned').length")
            page.uncheck("input.kind[value=manned]")
            shown = page.evaluate("window.dacm.visibleTracks()")
            assert all(t["kind"] != "manned" for t in shown) and len(shown) == total - manned
            page.check("input.kind[value=manned]")
            drone = page.evaluate("[...window.dacm.S.tracks.values()].find(t => t.kind === 'registered').drone")
            page.fill("#search", drone)
            shown = page.evaluate("window.dacm.visibleTracks()")
            assert [t["drone"] for t in shown] == [drone]
            page.fill("#search", "")

            # Details on click: the registered drone's own panel.
            page.evaluate(f"window.dacm.select([...window.dacm.S.tracks.values()].find(t => t.drone === '{drone}').id)")
            assert re.search(r"kind\s+registered", page.inner_text("#details"))

            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "dashboard.png"))
            if os.environ.get("DACM_README_SCREENSHOT"):
                page.screenshot(path=os.environ["DACM_README_SCREENSHOT"])
            assert not errors, errors
            browser.close()
        assert not outside, f"the page tried to reach outside: {outside}"
    finally:
        assert up.stop() == 0
