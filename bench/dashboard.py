"""Dashboard rendering at 5,000 tracks a second, in Debian's chromium: this page with its labels
and its table on, against the page as it was before them (TODAY, read from this repository's
history and served in its place), in the same run.

Starts the real api (a temporary sqlite store, no zenoh router needed for the
page), signs in as a traffic operator in headless chromium, then feeds the
page's own stream handler one traffic frame of N tracks every second (each
track moving) and times the frame's handling (with this page, the track table's
update) and each redraw (``draw()``; with this page the decluttered labels, the
scale bar and the range rings too). The page is zoomed out so that every track
is on screen. Prints p50/p99 of both pages, and on its last line this page's
frame cost (handling and redraw) and its ratio to TODAY's; both must stay within
the frame interval (1 s).

    python bench/dashboard.py [TRACKS] [FRAMES]
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from playwright.sync_api import sync_playwright  # noqa: E402

from services.supervisor import wait_http  # noqa: E402
from tests.stack import free_port  # noqa: E402


def frame(n: int, k: int, rng: np.random.Generator) -> dict:
    lat = 47.0 + (np.arange(n) % 100) / 100 + k * 1e-4
    lon = 8.0 + (np.arange(n) // 100) / 50 + k * 1e-4
    rows = [[f"T{i}", float(lat[i]), float(lon[i]), float(100 + (i * 37) % 9000), 10.0, 10.0, 0.0,
             ("manned", "drone", "registered")[i % 3], f"d{i}" if i % 3 == 2 else "", f"C{i}", 25.0, 50.0,
             False, 3.0] for i in range(n)]
    fields = ["id", "lat", "lon", "alt_m", "ve", "vn", "vu", "kind", "drone", "callsign", "ictd_m", "pctd_m",
              "coasting", "sigma_h_m"]
    return {"t": time.time(), "region": "n47e008", "fields": fields, "tracks": rows, "zones": []}


TODAY = "4da3121"
"""The last commit before the labels, the table and the banner."""


def old_page(name: str) -> bytes | None:
    try:
        return subprocess.run(["git", "show", f"{TODAY}:api/dashboard/static/{name}"], cwd=ROOT,
                              capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None


def measure(browser, base: str, key: str, n: int, frames: int, old: dict[str, bytes] | None) -> dict:
    page = browser.new_page(viewport={"width": 1600, "height": 1000})
    if old:  # TODAY's page served in place of this one
        types = {"index.html": "text/html", "app.js": "text/javascript", "style.css": "text/css"}
        def serve(body: bytes, kind: str):
            return lambda route: route.fulfill(body=body, content_type=kind)

        for name, body in old.items():
            url = base + "/" if name == "index.html" else f"{base}/dashboard/{name}"
            page.route(url, serve(body, types[name]))
    page.goto(base + "/")
    page.fill("#key", key)
    page.click("#login-button")
    page.wait_for_selector("#app:not(.hidden)")
    page.evaluate("() => { window.dacm.S.userMoved = true; window.dacm.S.view = {x: 0.5236, y: 0.3490, scale: 60000}; }")
    rng = np.random.default_rng(1)
    drawn, handled, labels = [], [], []
    for k in range(frames):
        f = frame(n, k, rng)
        handled.append(page.evaluate(
            "(f) => { window.dacm.S.tableAt = 0; const t = performance.now(); window.dacm.handle('traffic', f);"
            " return performance.now() - t; }", f))
        drawn.append(page.evaluate("() => { window.dacm.draw(); return window.dacm.S.drawMs; }"))
        labels.append(page.evaluate("window.dacm.S.labelsShown || 0"))
        print(f"\r{'TODAY' if old else 'this page'}: frame {k + 1}/{frames}", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    rows = page.evaluate("document.querySelectorAll('#tracks-table tbody tr').length")
    page.close()
    return {"draw": np.array(drawn[2:]), "handle": np.array(handled[2:]), "labels": int(np.median(labels)),
            "rows": rows}


def main() -> int:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 5000
    frames = int(sys.argv[2]) if len(sys.argv) > 2 else 20
    chromium = shutil.which("chromium") or "/usr/bin/chromium"
    old = {name: old_page(name) for name in ("index.html", "app.js", "style.css")}
    with tempfile.TemporaryDirectory() as tmp:
        db = str(Path(tmp) / "bench.sqlite3")
        port = free_port()
        env = {**os.environ, "DACM_API__DB_PATH": db, "DACM_API__PORT": str(port),
               "DACM_ZENOH__CONNECT": json.dumps([f"tcp/127.0.0.1:{free_port()}"]),
               "DACM_SECURITY__COMMAND_SECRET": "bench-secret-0123456789"}
        key = json.loads(subprocess.run([sys.executable, "-m", "services.cli", "admin", "create-operator", "bench",
                                         "--role", "traffic"], env=env, cwd=ROOT, capture_output=True, text=True,
                                        check=True).stdout)["api_key"]
        api = subprocess.Popen([sys.executable, "-m", "services.cli", "api"], env=env, cwd=ROOT,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            wait_http(f"http://127.0.0.1:{port}/v1/health")
            base = f"http://127.0.0.1:{port}"
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=chromium, headless=True, args=["--no-sandbox"])
                ours = measure(browser, base, key, n, frames, None)
                today = measure(browser, base, key, n, frames, old) if all(old.values()) else None
                browser.close()
        finally:
            api.terminate()
            api.wait(timeout=10)
    for name, r in (("this page", ours), ("TODAY", today)):
        if r is None:
            continue
        print(f"{name}: {n} tracks, frame handled p50 {np.median(r['handle']):.1f} ms, p99 "
              f"{np.percentile(r['handle'], 99):.1f} ms; draw p50 {np.median(r['draw']):.1f} ms, p99 "
              f"{np.percentile(r['draw'], 99):.1f} ms" + (f"; {r['labels']} labels placed, {r['rows']} table rows"
                                                         if name == "this page" else ""))
    cost = float(np.median(ours["draw"]) + np.median(ours["handle"]))
    worst = float(np.percentile(ours["draw"], 99) + np.percentile(ours["handle"], 99))
    ratio = cost / float(np.median(today["draw"]) + np.median(today["handle"])) if today else float("nan")
    print(f"dashboard: {n} tracks with labels and the table handled and drawn in {cost:.1f} ms a frame (p50; "
          f"p99 {worst:.1f} ms, {'within' if worst < 1000 else 'OVER'} the 1 s frame interval), "
          f"{ratio:.2f}x TODAY's page")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
