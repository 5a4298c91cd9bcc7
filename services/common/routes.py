"""Routes as text on command lines: ``lat,lon,alt;lat,lon,alt;...``."""

from __future__ import annotations


def route_arg(route: list[tuple[float, float, float]]) -> str:
    return ";".join(f"{a:.7f},{b:.7f},{c:.2f}" for a, b, c in route)


def parse_route(text: str) -> list[tuple[float, float, float]]:
    out = []
    for part in text.split(";"):
        if part.strip():
            lat, lon, alt = (float(x) for x in part.split(","))
            out.append((lat, lon, alt))
    return out
