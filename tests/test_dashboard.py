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


def redraw(page) -> None:
    page.evaluate("window.dacm.draw()")


def check_the_operators_tools(page, drone: str) -> None:
    """Labels, units, the table, follow mode, the address, the keyboard, the protection banner."""
    ARTIFACTS.mkdir(exist_ok=True)
    page.click("#map")  # the page has the keyboard (a click on the map, no track under it)
    page.evaluate(f"window.dacm.select([...window.dacm.S.tracks.values()].find(t => t.drone === '{drone}').id)")
    sel = page.evaluate("window.dacm.S.selected")
    # Labels, decluttered, on and off with L.
    redraw(page)
    assert page.evaluate("window.dacm.S.labelsShown") >= 1
    page.keyboard.press("l")
    redraw(page)
    assert page.evaluate("window.dacm.S.labelsShown") == 0 and not page.is_checked("#opt-labels")
    page.keyboard.press("l")
    # A scale bar always; range rings with R, around the selected track.
    page.keyboard.press("r")
    redraw(page)
    assert page.evaluate("window.dacm.S.scale.label") and page.evaluate("window.dacm.S.ringStep") > 0
    # Layers and zoom buttons (for the mouse; + and - for the keyboard).
    page.uncheck("input.layer[value=stations]")
    assert "stations" not in page.evaluate("[...window.dacm.S.opts.layers]")
    page.check("input.layer[value=stations]")
    scale = page.evaluate("window.dacm.S.view.scale")
    page.click("#zoom-in")
    assert page.evaluate("window.dacm.S.view.scale") > scale
    page.keyboard.press("-")
    assert abs(page.evaluate("window.dacm.S.view.scale") - scale) < 1e-6 * scale
    # Units: U switches to feet and knots everywhere (details, table, legend).
    page.keyboard.press("u")
    assert page.input_value("#units") == "aviation"
    assert " ft" in page.inner_text("#details") and " kt" in page.inner_text("#details")
    wait_js(page, "document.querySelector('#tracks-table tbody').textContent.includes(' ft')", 5, "feet in the table")
    assert "ft" in page.inner_text("#alt-legend")
    page.screenshot(path=str(ARTIFACTS / "dashboard-tools.png"))
    page.keyboard.press("u")
    assert " m" in page.inner_text("#details")
    # The table: sortable by a header (aria-sort says how), a row selects its track.
    page.click("#tracks-table th button[data-sort=speed]")
    assert page.get_attribute("#tracks-table th:nth-child(4)", "aria-sort") == "descending"
    speeds = page.evaluate("[...document.querySelectorAll('#tracks-table tbody tr:not(.sel)')]"
                           ".map(tr => parseFloat(tr.children[3].textContent))")
    assert len(speeds) >= 2 and speeds == sorted(speeds, reverse=True), speeds
    other = page.get_attribute("#tracks-table tbody tr:not(.sel)", "data-id")
    page.click(f"#tracks-table tbody tr[data-id='{other}']")
    assert page.evaluate("window.dacm.S.selected") == other
    assert page.get_attribute(f"#tracks-table tbody tr[data-id='{other}']", "class") == "sel"
    # Keyboard on the table: Enter on a focused row selects it.
    page.focus(f"#tracks-table tbody tr[data-id='{sel}']")
    page.keyboard.press("Enter")
    assert page.evaluate("window.dacm.S.selected") == sel
    # Follow mode: the map's centre goes with the selected track.
    page.keyboard.press("f")
    wait_js(page, "(() => { const S = window.dacm.S, t = S.tracks.get(S.selected);"
                  " const y = 0.5 - Math.log((1 + Math.sin(t.lat * Math.PI / 180)) / (1 - Math.sin(t.lat * Math.PI / 180))) / (4 * Math.PI);"
                  " return Math.abs(S.view.x - (t.lon / 360 + 0.5)) < 1e-6 && Math.abs(S.view.y - y) < 1e-6; })()",
            10, "the view following the selected track")
    page.keyboard.press("f")
    # The address keeps the view, filters and selection: a reload comes back to them.
    wait_js(page, f"location.hash.includes('sel={sel}') && location.hash.includes('rg=1')"
                  " && location.hash.includes('fo=0')", 5, "the selection and the options in the address")
    page.reload()
    page.wait_for_selector("#app:not(.hidden)")
    assert page.evaluate("window.dacm.S.selected") == sel and page.is_checked("#opt-rings")
    page.keyboard.press("r")
    # Every control is reachable and named: a native control, labelled or with text.
    unnamed = page.evaluate("""[...document.querySelectorAll('#app input, #app select, #app button')].filter(el =>
        !(el.labels && el.labels.length) && !el.getAttribute('aria-label') && !el.textContent.trim()).map(el => el.outerHTML)""")
    assert not unnamed, unnamed
    assert page.evaluate("[...document.querySelectorAll('#tracks-table tbody tr')].every(tr => tr.tabIndex === 0)")
    # Deconflict's own judgement reaches the panel every second (kind=protection), not just alerts.
    wait_js(page, f"document.querySelector('#protection').textContent.includes('{drone}  protected (deconflict, now)')",
            10, "deconflict's protection status on the panel")
    # The banner: an unprotected drone cannot be missed (banner, its cause, a sound that can be muted)
    # and goes when it is protected again. The status is handed to the page's stream handler here
    # (checked in the same breath: the real one comes every second); the real unprotected statuses
    # are made by tests/test_adversarial.py.
    said = page.evaluate("""(d) => { const S = window.dacm.S, n = S.alarms;
        window.dacm.handle('protection', {t: Date.now() / 1000, region: 'test', protected: [], on_ground: [],
                                          unprotected: {[d]: 'ingest silent for 1.6 s'}});
        const banner = document.querySelector('#banner');
        return {shown: !banner.classList.contains('hidden'), text: banner.textContent,
                panel: document.querySelector('#protection').textContent, alarms: S.alarms - n}; }""", drone)
    assert said["shown"] and "UNPROTECTED (1)" in said["text"] and "ingest silent" in said["text"], said
    assert "NOT PROTECTED" in said["panel"] and said["alarms"] == 1, said
    page.keyboard.press("m")
    assert page.get_attribute("#mute", "aria-pressed") == "true"
    cleared = page.evaluate("""(d) => { window.dacm.handle('protection', {t: Date.now() / 1000, region: 'test',
        protected: [d], on_ground: [], unprotected: {}});
        return document.querySelector('#banner').classList.contains('hidden'); }""", drone)
    assert cleared
    page.keyboard.press("m")
    check_acting_and_time(page, drone)


def check_unknown_drones(page, stack: Stack) -> None:
    """A drone-class track with no flight, as deconflict's monitor says it (on the fabric, the
    way deconflict publishes it): listed in the flags panel and ringed on the map."""
    from services.common.keys import Keys
    from services.common.schemas import UnknownDrone, encode

    t = page.evaluate("[...window.dacm.S.tracks.values()].find(t => !t.drone)")
    seen = UnknownDrone(t=time.time(), track=t["id"], region=t["region"], lat=t["lat"], lon=t["lon"],
                        alt_m=t.get("alt_m", 100.0), speed_ms=12.0, source="rid",
                        reason="a drone broadcasting Remote ID with no registered drone or flight")
    session = stack.session()
    session.put(Keys().unknown(t["region"], t["id"]), encode(seen))
    wait_js(page, f"document.querySelector('#flags li[data-track=\"{t['id']}\"]')", 10, "the unknown drone listed")
    assert "unknown drone" in page.inner_text("#flags") and page.inner_text("#flag-count") != "0"
    redraw(page)
    assert page.evaluate("window.dacm.S.unknownShown") >= 1
    page.screenshot(path=str(ARTIFACTS / "dashboard-unknown.png"))


def check_nonconforming(page, stack: Stack, operator_key: str) -> None:
    """A flight made Nonconforming by conformance monitoring's verdict (published on the fabric
    as deconflict's monitor publishes it; the monitor itself: tests/test_conformance_live.py):
    the api applies it, the page hears it and draws the flight as nonconforming."""
    from services.common.keys import Keys
    from services.common.schemas import Conformance, encode

    t = page.evaluate("[...window.dacm.S.tracks.values()][0]")
    http = httpx.Client(base_url=f"http://127.0.0.1:{stack.api_port}",
                        headers={"Authorization": f"Bearer {operator_key}"}, timeout=10)
    r = http.post("/v1/drones", json={"id": "nc-drone", "transponder": "NC0001", "mission": "air", "control": "FA"})
    assert r.status_code == 201, r.text
    r = http.post("/v1/flights", json={"drone_id": "nc-drone", "state": "Activated", "speed_ms": 5,
                                       "route": [{"lat": t["lat"], "lon": t["lon"], "alt_m": 500}]})
    assert r.status_code == 201, r.text
    flight = r.json()["id"]
    verdict = Conformance(t=time.time(), flight=flight, drone="nc-drone", operator=r.json()["operator_id"],
                          state="Nonconforming", previous="Activated", region=t["region"],
                          reason="the drone left its volumes: 120 m outside horizontally",
                          lat=t["lat"], lon=t["lon"], alt_m=500.0)
    stack.session().put(Keys().conformance(t["region"], flight), encode(verdict))
    wait_js(page, f"window.dacm.S.flights.get('{flight}')?.state === 'Nonconforming' && "
                  f"window.dacm.S.flightLog.some(e => e.text.includes('-> Nonconforming'))", 15,
            "the nonconforming flight on the page")
    assert http.get(f"/v1/flights/{flight}").json()["state"] == "Nonconforming"
    redraw(page)
    assert page.evaluate("window.dacm.S.oddShown") >= 1


def check_acting_and_time(page, drone: str) -> None:
    """A drone's timeline, a geofence drawn and published, the airspace in a time window."""
    busy = page.evaluate("window.dacm.S.alerts[0].drone")  # the drone of the encounter: it has a history
    wait_js(page, f"[...window.dacm.S.tracks.values()].some(t => t.drone === '{busy}')", 15, "the drone's track")
    page.evaluate(f"window.dacm.select([...window.dacm.S.tracks.values()].find(t => t.drone === '{busy}').id)")
    page.click("#timeline")
    wait_js(page, "[...document.querySelectorAll('#timeline-list li')].some(li => li.textContent.includes('alert '))"
                  " && [...document.querySelectorAll('#timeline-list li')].some(li => li.textContent.includes('command '))",
            10, "the drone's timeline")
    # A polygon drawn with three clicks on the map, refused with two, published with three.
    page.click("#fence-polygon")
    assert page.get_attribute("#fence-polygon", "aria-pressed") == "true"
    box = page.locator("#map").bounding_box()
    cx, cy = box["x"] + box["width"] * 0.3, box["y"] + box["height"] * 0.3
    page.mouse.click(cx, cy)
    page.mouse.click(cx + 80, cy)
    page.click("#fence-publish")
    assert "three corners" in page.inner_text("#fence-result")
    page.mouse.click(cx + 40, cy + 70)
    page.fill("#fence-name", "Dashboard TFR")
    page.fill("#fence-hi", "800")
    page.click("#fence-publish")
    wait_js(page, "document.querySelector('#fence-result').textContent.startsWith('Published')", 10, "the geofence")
    fences = page.evaluate("""async () => (await (await fetch('/v1/geofences', {headers: {Authorization:
        'Bearer ' + window.dacm.S.key}})).json()).map(g => [g.name, g.volumes[0].volume.outline_polygon.vertices.length,
        g.volumes[0].volume.altitude_upper.value])""")
    assert ["Dashboard TFR", 3, 800] in fences, fences
    page.screenshot(path=str(ARTIFACTS / "dashboard-geofence.png"))
    # Airspace in time: two hours on, with a 10 min window, the one-hour geofence is gone.
    redraw(page)
    now = page.evaluate("window.dacm.S.airShown")
    page.select_option("#air-window", "10")
    page.evaluate("(() => { const r = document.querySelector('#air-at'); r.value = '120';"
                  " r.dispatchEvent(new Event('input')); })()")
    redraw(page)
    later = page.evaluate("window.dacm.S.airShown")
    assert now >= 1 and later < now, (now, later)
    assert "at now + 120 min" in page.inner_text("label[for=air-at]")
    page.evaluate("(() => { const r = document.querySelector('#air-at'); r.value = '0';"
                  " r.dispatchEvent(new Event('input')); })()")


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
            # The conflict on the map: the other track, the predicted closest approach with its time
            # and distance, what the drone was told (the README's picture).
            cpa = wait_js(page, "(window.dacm.draw(), window.dacm.S.cpa.length && window.dacm.S.cpa[0])", 30,
                          "the predicted closest approach drawn")
            assert cpa["text"].startswith("CPA in ") and cpa["horizontal"] >= 0 and cpa["other"], cpa
            # The drone's guidance bands: a compass ring on the map, and in its details.
            wait_js(page, "(window.dacm.draw(), window.dacm.S.bandsShown > 0)", 30, "guidance bands drawn")
            banded = page.evaluate("[...window.dacm.S.bands.keys()][0]")
            page.evaluate(f"window.dacm.select([...window.dacm.S.tracks.values()].find(t => t.drone === '{banded}').id)")
            details = wait_js(page, "(t => /bands .*s ahead/.test(t) && t)(document.querySelector('#details').textContent)",
                              5, "the bands in the drone's details")
            assert re.search(r"heading (free \d|none free)", details), details
            regions = page.evaluate(f"[...new Set(window.dacm.S.bands.get('{banded}').horizontal.map(r => r.region))]")
            assert set(regions) <= {"none", "far", "near", "recovery"} and set(regions) & {"far", "near"}, regions
            page.click(f"#conflicts li[data-drone='{cpa['drone']}']")  # zooms to the conflict
            scale = page.evaluate("window.dacm.S.view.scale")
            assert scale > 1e6, scale  # a few kilometres across, not the whole region
            page.evaluate("window.dacm.draw()")
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "dashboard-conflict.png"))

            if os.environ.get("DACM_README_SCREENSHOT"):
                page.screenshot(path=os.environ["DACM_README_SCREENSHOT"])

            # Acknowledge the newest alert from the page: the store has it acknowledged.
            alert_id = page.get_attribute("#alerts li [data-ack]", "data-ack")
            page.click(f"#alerts li [data-ack='{alert_id}']")  # first a note, then send
            page.fill("#alerts .ack-note", "watched it resolve; called the operator")
            page.click(f"#alerts [data-send='{alert_id}']")
            tower = httpx.Client(base_url=base, headers={"Authorization": f"Bearer {key}"}, timeout=10)
            deadline = time.time() + 10
            while time.time() < deadline:
                acked = {a["id"]: a["acknowledged"] for a in tower.get("/v1/alerts", params={"limit": 200}).json()}
                if acked.get(alert_id):
                    break
                time.sleep(0.3)
            assert acked.get(alert_id), f"alert {alert_id} not acknowledged"
            assert acked[alert_id]["note"] == "watched it resolve; called the operator", acked[alert_id]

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

            check_the_operators_tools(page, drone)
            check_unknown_drones(page, stack)
            check_nonconforming(page, stack, operator_key)

            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "dashboard.png"))
            assert not errors, errors
            browser.close()
        assert not outside, f"the page tried to reach outside: {outside}"
    finally:
        assert up.stop() == 0
