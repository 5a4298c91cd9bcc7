"""Point-mass kinematics of a multirotor: a pure step function, time passed in."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from services.common.geodesy import from_enu, haversine_m, to_enu


@dataclass(frozen=True)
class VehicleModel:
    max_speed_ms: float = 15.0
    accel_ms2: float = 4.0
    climb_ms: float = 3.0
    descent_ms: float = 2.0


@dataclass(frozen=True)
class VehicleState:
    lat: float
    lon: float
    alt_m: float
    ve: float = 0.0
    vn: float = 0.0
    vu: float = 0.0

    @property
    def heading_deg(self) -> float:
        return math.degrees(math.atan2(self.ve, self.vn)) % 360.0

    def distance_to(self, lat: float, lon: float, alt_m: float) -> float:
        return float(math.hypot(haversine_m(self.lat, self.lon, lat, lon), self.alt_m - alt_m))


def step_towards(state: VehicleState, target: tuple[float, float, float] | None, speed_ms: float,
                 model: VehicleModel, dt: float) -> VehicleState:
    """Advance ``dt`` seconds flying at most ``speed_ms`` towards ``target`` (None: hold).

    The vehicle brakes so as to stop at the target (``v <= sqrt(2 a d)``), and
    its velocity changes by at most ``accel * dt`` a step.
    """
    if dt <= 0:
        return state
    if target is None:
        target = (state.lat, state.lon, state.alt_m)
    rel = to_enu(target[0], target[1], target[2], state.lat, state.lon, state.alt_m)
    horiz = math.hypot(rel[0], rel[1])
    speed = min(speed_ms, model.max_speed_ms, math.sqrt(2.0 * model.accel_ms2 * horiz))
    want_h = np.zeros(2) if horiz < 1e-6 else rel[:2] / horiz * speed
    want_u = float(np.clip(rel[2] / max(dt, 0.5), -model.descent_ms, model.climb_ms))
    vel_h = np.array([state.ve, state.vn])
    dv = want_h - vel_h
    limit = model.accel_ms2 * dt
    norm = float(np.linalg.norm(dv))
    if norm > limit:
        dv *= limit / norm
    vel_h = vel_h + dv
    vu = state.vu + float(np.clip(want_u - state.vu, -limit, limit))
    move = np.array([vel_h[0], vel_h[1], vu]) * dt
    if horiz > 1e-6 and np.linalg.norm(move[:2]) > horiz and speed < 0.5:
        move[:2] = rel[:2]  # settle on the target
    lat, lon, alt = from_enu(move, state.lat, state.lon, state.alt_m)
    return replace(state, lat=float(lat), lon=float(lon), alt_m=float(alt),
                   ve=float(vel_h[0]), vn=float(vel_h[1]), vu=vu)


def fly_route(start: VehicleState, route: list[tuple[float, float, float]], speed_ms: float,
              model: VehicleModel, duration_s: float, dt: float = 0.05,
              accept_radius_m: float = 2.0) -> VehicleState:
    """Where a vehicle flying ``route`` in AUTO is after ``duration_s`` (fast-time)."""
    state, index = start, 0
    for _ in range(int(round(duration_s / dt))):
        if index < len(route) and state.distance_to(*route[index]) <= accept_radius_m:
            index += 1
        target = route[index] if index < len(route) else route[-1]
        state = step_towards(state, target, speed_ms, model, dt)
    return state
