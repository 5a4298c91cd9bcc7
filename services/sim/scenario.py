"""The head-on encounter used by the demo and the end-to-end test.

A drone flies east along a straight route in AUTO; an intruder flies west at
the same altitude, timed to pass exactly through the drone's position at
``t0 + encounter_s``. Without avoidance their closest approach is ~0 m.
"""

from __future__ import annotations

from dataclasses import dataclass

from services.common.geodesy import destination
from services.sim.intruders import Intruder
from services.sim.kinematics import VehicleModel, VehicleState, fly_route


@dataclass(frozen=True)
class HeadOn:
    start: tuple[float, float, float]
    route: list[tuple[float, float, float]]
    cruise_ms: float
    model: VehicleModel
    intruder: Intruder
    t0: float
    t_cpa: float


def head_on(t0: float, lat: float = 47.40, lon: float = 8.50, alt_m: float = 600.0,
            route_m: float = 1200.0, cruise_ms: float = 10.0, intruder_ms: float = 20.0,
            encounter_s: float = 40.0, intruder_id: str = "4B1A2F",
            model: VehicleModel | None = None) -> HeadOn:
    model = model or VehicleModel()
    end_lat, end_lon = destination(lat, lon, 90.0, route_m)
    route = [(lat, lon, alt_m), (float(end_lat), float(end_lon), alt_m)]
    state = VehicleState(lat, lon, alt_m)
    at = fly_route(state, route, cruise_ms, model, encounter_s)
    intruder = Intruder(intruder_id, at.lat, at.lon, at.alt_m, 270.0, intruder_ms, t0 + encounter_s,
                        callsign="INTRUDR", receiver="ADB")
    return HeadOn((lat, lon, alt_m), route, cruise_ms, model, intruder, t0, t0 + encounter_s)
