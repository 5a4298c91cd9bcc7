"""Build the dashboard's bundled basemap from Natural Earth (via the world-atlas package).

The dashboard must work with no internet: its borders and coastlines are a
file in the repository, ``api/dashboard/static/basemap.json``, made once by

    npm pack world-atlas@2 && tar xzf world-atlas-2.0.2.tgz
    python api/dashboard/make_basemap.py package/countries-50m.json

Natural Earth is in the public domain; world-atlas (ISC) only converts it to
TopoJSON. Every TopoJSON arc is drawn once: shared arcs are land borders,
the others coastlines. Output: ``{"source": ..., "lines": [[lon, lat, lon,
lat, ...], ...]}`` with 3 decimals (about 100 m, below a pixel at the
dashboard's regional zoom).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

OUT = Path(__file__).parent / "static" / "basemap.json"


def decode_arcs(topo: dict) -> list[list[tuple[float, float]]]:
    sx, sy = topo["transform"]["scale"]
    tx, ty = topo["transform"]["translate"]
    out = []
    for arc in topo["arcs"]:
        x = y = 0
        line = []
        for dx, dy in arc:
            x += dx
            y += dy
            line.append((x * sx + tx, y * sy + ty))
        out.append(line)
    return out


def main(path: str) -> int:
    topo = json.loads(Path(path).read_text())
    lines = []
    for line in decode_arcs(topo):
        flat: list[float] = []
        last = None
        for lon, lat in line:
            p = (round(lon, 3), round(lat, 3))
            if p != last:
                flat += p
                last = p
        if len(flat) >= 4:
            lines.append(flat)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps({"source": "Natural Earth 1:50m via world-atlas 2.0.2 (public domain)",
                               "lines": lines}, separators=(",", ":")))
    print(f"{OUT}: {len(lines)} lines, {OUT.stat().st_size / 1e6:.2f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1]))
