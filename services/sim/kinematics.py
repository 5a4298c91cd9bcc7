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
    turn_rate_dps: float = 180.0
    min_speed_ms: float = 0.0
    """Above zero: a fixed wing, which cannot hover and circles where it holds."""
    loiter_radius_m: float = 60.0

    @classmethod
    def fixed_wing(cls) -> VehicleModel:
        return cls(max_speed_ms=25.0, accel_ms2=2.0, climb_ms=4.0, descent_ms=3.0,
                   turn_rate_dps=20.0, min_speed_ms=12.0, loiter_radius_m=60.0)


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
    if model.min_speed_ms > 0:
        # A fixed wing flies on at its cruise; near its target it circles it.
        speed = max(min(speed_ms, model.max_speed_ms), model.min_speed_ms)
        if horiz < model.loiter_radius_m * 1.2 and horiz > 1e-6:
            radial = rel[:2] / horiz
            want_h = np.array([radial[1], -radial[0]]) * speed  # clockwise tangent
            if horiz < model.loiter_radius_m:
                want_h -= radial * speed * 0.5
        else:
            want_h = rel[:2] / max(horiz, 1e-6) * speed
    else:
        speed = min(speed_ms, model.max_speed_ms, math.sqrt(2.0 * model.accel_ms2 * horiz))
        want_h = np.zeros(2) if horiz < 1e-6 else rel[:2] / horiz * speed
    want_u = float(np.clip(rel[2] / max(dt, 0.5), -model.descent_ms, model.climb_ms))
    vel_h = np.array([state.ve, state.vn])
    limit = model.accel_ms2 * dt
    if model.min_speed_ms > 0:
        vel_h = _steer(vel_h, want_h, model, dt)
    else:
        dv = want_h - vel_h
        norm = float(np.linalg.norm(dv))
        if norm > limit:
            dv *= limit / norm
        vel_h = _limit_turn(vel_h, vel_h + dv, model.turn_rate_dps, dt)
    vu = state.vu + float(np.clip(want_u - state.vu, -limit, limit))
    move = np.array([vel_h[0], vel_h[1], vu]) * dt
    if model.min_speed_ms == 0 and horiz > 1e-6 and np.linalg.norm(move[:2]) > horiz and speed < 0.5:
        move[:2] = rel[:2]  # settle on the target
    lat, lon, alt = from_enu(move, state.lat, state.lon, state.alt_m)
    return replace(state, lat=float(lat), lon=float(lon), alt_m=float(alt),
                   ve=float(vel_h[0]), vn=float(vel_h[1]), vu=vu)


def _limit_turn(old: np.ndarray, new: np.ndarray, turn_rate_dps: float, dt: float) -> np.ndarray:
    """The course changes by at most ``turn_rate * dt`` (while moving)."""
    old_speed, new_speed = float(np.linalg.norm(old)), float(np.linalg.norm(new))
    if old_speed <= 1.0 or new_speed <= 1.0:
        return new
    turn = math.atan2(old[0] * new[1] - old[1] * new[0], float(old @ new))
    limit = math.radians(turn_rate_dps) * dt
    if abs(turn) <= limit:
        return new
    a = math.copysign(limit, turn)
    c, s = math.cos(a), math.sin(a)
    return np.array([c * old[0] - s * old[1], s * old[0] + c * old[1]]) / old_speed * new_speed


def _steer(vel: np.ndarray, want: np.ndarray, model: VehicleModel, dt: float) -> np.ndarray:
    """A fixed wing turns its course towards the wanted one at its turn rate, and changes
    speed by its acceleration, never below its minimum speed."""
    speed = float(np.linalg.norm(vel))
    course = math.atan2(vel[0], vel[1]) if speed > 1e-6 else math.atan2(want[0], want[1])
    wanted = math.atan2(want[0], want[1])
    diff = (wanted - course + math.pi) % (2 * math.pi) - math.pi
    step = math.radians(model.turn_rate_dps) * dt
    course += max(-step, min(step, diff))
    target_speed = max(float(np.linalg.norm(want)), model.min_speed_ms)
    speed += max(-model.accel_ms2 * dt, min(model.accel_ms2 * dt, target_speed - speed))
    speed = max(speed, model.min_speed_ms)
    return np.array([math.sin(course), math.cos(course)]) * speed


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
