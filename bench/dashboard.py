"""Dashboard rendering at 5,000 tracks a second, in Debian's chromium, against batched drawing.

Starts the real api (a temporary sqlite store, no zenoh router needed for the
page), signs in as a traffic operator in headless chromium, then feeds the
page's own stream handler one traffic frame of N tracks every second (each
track moving) and times the frame's handling and each redraw (``draw()``: a
canvas path per track, trail and ring); in the same run the same picture
batched into one Path2D per colour and style (``draw(false)``), the textbook
way to draw many shapes, which chromium's software rasteriser turns out to
draw slower. The page is zoomed out so that every track is on screen. Prints
p50/p99 of both, and the ratio on its last line.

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


def main() -> int:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 5000
    frames = int(sys.argv[2]) if len(sys.argv) > 2 else 20
    chromium = shutil.which("chromium") or "/usr/bin/chromium"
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
            rng = np.random.default_rng(1)
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=chromium, headless=True, args=["--no-sandbox"])
                page = browser.new_page(viewport={"width": 1600, "height": 1000})
                page.goto(f"http://127.0.0.1:{port}/")
                page.fill("#key", key)
                page.click("#login-button")
                page.wait_for_selector("#app:not(.hidden)")
                page.evaluate("() => { window.dacm.S.userMoved = true; window.dacm.S.view = {x: 0.5236, y: 0.3490, scale: 60000}; }")
                ours, naive, handled = [], [], []
                for k in range(frames):
                    f = frame(n, k, rng)
                    handled.append(page.evaluate(
                        "(f) => { const t = performance.now(); window.dacm.handle('traffic', f);"
                        " return performance.now() - t; }", f))
                    ours.append(page.evaluate("() => { window.dacm.draw(); return window.dacm.S.drawMs; }"))
                    naive.append(page.evaluate("() => { window.dacm.draw(false); return window.dacm.S.drawMs; }"))
                    print(f"\rframe {k + 1}/{frames}", end="", file=sys.stderr, flush=True)
                print(file=sys.stderr)
                browser.close()
        finally:
            api.terminate()
            api.wait(timeout=10)
    o, v, h = np.array(ours[2:]), np.array(naive[2:]), np.array(handled[2:])
    print(f"{n} tracks: frame handled in p50 {np.median(h):.1f} ms, p99 {np.percentile(h, 99):.1f} ms")
    print(f"{n} tracks: draw p50 {np.median(o):.1f} ms, p99 {np.percentile(o, 99):.1f} ms; "
          f"batched draw p50 {np.median(v):.1f} ms, p99 {np.percentile(v, 99):.1f} ms")
    print(f"dashboard: {n} tracks handled and drawn in {np.median(o) + np.median(h):.1f} ms a second (p50), "
          f"draw {np.median(v) / np.median(o):.1f}x faster than batched Path2D")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
