"""Point-mass kinematics of a multirotor: a pure step function, time passed in."""

from __future__ import annotations

import math
from dataclasses import dataclass

import msgspec
import numpy as np

from services.common.geodesy import from_enu, haversine_scalar_m, to_enu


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


class VehicleState(msgspec.Struct, frozen=True, gc=False):
    """Where a vehicle is and how it moves (immutable; a msgspec struct: fast time makes a
    thousand of them every tick, and a frozen dataclass cost five times as much to make)."""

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
        return math.hypot(haversine_scalar_m(self.lat, self.lon, lat, lon), self.alt_m - alt_m)


MODEL_COLUMNS = ("max_speed", "accel", "climb", "descent", "turn_rate_dps", "min_speed", "loiter_radius")


@dataclass
class Fleet:
    """Many vehicles' states and models as columns, for :func:`step_many` (fast time at scale)."""

    lat: np.ndarray
    lon: np.ndarray
    alt: np.ndarray
    ve: np.ndarray
    vn: np.ndarray
    vu: np.ndarray
    max_speed: np.ndarray
    accel: np.ndarray
    climb: np.ndarray
    descent: np.ndarray
    turn_rate_dps: np.ndarray
    min_speed: np.ndarray
    loiter_radius: np.ndarray

    @classmethod
    def of(cls, states: list[VehicleState], models: list[VehicleModel]) -> Fleet:
        col = np.array([[s.lat, s.lon, s.alt_m, s.ve, s.vn, s.vu] for s in states], dtype=float).reshape(-1, 6)
        mod = np.array([[m.max_speed_ms, m.accel_ms2, m.climb_ms, m.descent_ms, m.turn_rate_dps, m.min_speed_ms,
                         m.loiter_radius_m] for m in models], dtype=float).reshape(-1, 7)
        return cls(*col.T.copy(), *mod.T.copy())

    def state(self, i: int) -> VehicleState:
        return VehicleState(float(self.lat[i]), float(self.lon[i]), float(self.alt[i]), float(self.ve[i]),
                            float(self.vn[i]), float(self.vu[i]))


def step_many(f: Fleet, t_lat: np.ndarray, t_lon: np.ndarray, t_alt: np.ndarray, speed_ms: np.ndarray,
              dt: float) -> None:
    """Advance every vehicle of ``f`` ``dt`` seconds towards its target, in place (vectorised):
    what :func:`step_towards` does for one, element by element. A multirotor flies at most
    ``speed_ms`` and brakes to stop at the target (``v <= sqrt(2 a d)``), its velocity changing
    by at most ``accel * dt`` a step and its course by its turn rate; a fixed wing
    (``min_speed > 0``) flies on at its cruise, steering at its turn rate, and circles a target
    it has come near."""
    if dt <= 0 or not len(f.lat):
        return
    rel = to_enu(t_lat, t_lon, t_alt, f.lat, f.lon, f.alt)
    rx, ry, rz = rel[:, 0], rel[:, 1], rel[:, 2]
    horiz = np.hypot(rx, ry)
    wing = f.min_speed > 0
    safe_h = np.maximum(horiz, 1e-6)
    ux, uy = rx / safe_h, ry / safe_h
    # Multirotor: towards the target, braking.
    m_speed = np.minimum(np.minimum(speed_ms, f.max_speed), np.sqrt(2.0 * f.accel * horiz))
    still = horiz < 1e-6
    want_x = np.where(still, 0.0, ux * m_speed)
    want_y = np.where(still, 0.0, uy * m_speed)
    # Fixed wing: cruise, circling clockwise near the target.
    w_speed = np.maximum(np.minimum(speed_ms, f.max_speed), f.min_speed)
    circle = (horiz < f.loiter_radius * 1.2) & (horiz > 1e-6)
    inside = horiz < f.loiter_radius
    cx = uy * w_speed - np.where(inside, ux * w_speed * 0.5, 0.0)
    cy = -ux * w_speed - np.where(inside, uy * w_speed * 0.5, 0.0)
    want_x = np.where(wing, np.where(circle, cx, ux * w_speed), want_x)
    want_y = np.where(wing, np.where(circle, cy, uy * w_speed), want_y)
    speed = np.where(wing, w_speed, m_speed)
    want_u = np.clip(rz / max(dt, 0.5), -f.descent, f.climb)
    limit = f.accel * dt
    # Multirotor: the velocity change capped at accel * dt, then the turn at the turn rate.
    dvx, dvy = want_x - f.ve, want_y - f.vn
    norm = np.hypot(dvx, dvy)
    scale = np.where(norm > limit, limit / np.maximum(norm, 1e-12), 1.0)
    nx, ny = f.ve + dvx * scale, f.vn + dvy * scale
    old_speed, new_speed = np.hypot(f.ve, f.vn), np.hypot(nx, ny)
    turn = np.arctan2(f.ve * ny - f.vn * nx, f.ve * nx + f.vn * ny)
    lim = np.radians(f.turn_rate_dps) * dt
    capped = (old_speed > 1.0) & (new_speed > 1.0) & (np.abs(turn) > lim)
    a = np.copysign(lim, turn)
    c, sn = np.cos(a), np.sin(a)
    k = new_speed / np.maximum(old_speed, 1e-12)
    mx = np.where(capped, (c * f.ve - sn * f.vn) * k, nx)
    my = np.where(capped, (sn * f.ve + c * f.vn) * k, ny)
    # Fixed wing: course towards the wanted one at the turn rate, speed by the acceleration.
    w_now = np.hypot(f.ve, f.vn)
    course = np.where(w_now > 1e-6, np.arctan2(f.ve, f.vn), np.arctan2(want_x, want_y))
    diff = (np.arctan2(want_x, want_y) - course + np.pi) % (2 * np.pi) - np.pi
    course = course + np.clip(diff, -lim, lim)
    target_speed = np.maximum(np.hypot(want_x, want_y), f.min_speed)
    w_new = np.maximum(w_now + np.clip(target_speed - w_now, -limit, limit), f.min_speed)
    vx = np.where(wing, np.sin(course) * w_new, mx)
    vy = np.where(wing, np.cos(course) * w_new, my)
    vu = f.vu + np.clip(want_u - f.vu, -limit, limit)
    mx_, my_ = vx * dt, vy * dt
    settle = ~wing & (horiz > 1e-6) & (np.hypot(mx_, my_) > horiz) & (speed < 0.5)
    mx_, my_ = np.where(settle, rx, mx_), np.where(settle, ry, my_)
    lat, lon, alt = from_enu(np.stack([mx_, my_, vu * dt], axis=-1), f.lat, f.lon, f.alt)
    f.lat, f.lon, f.alt, f.ve, f.vn, f.vu = lat, lon, alt, vx, vy, vu


def step_towards(state: VehicleState, target: tuple[float, float, float] | None, speed_ms: float,
                 model: VehicleModel, dt: float) -> VehicleState:
    """Advance ``dt`` seconds flying at most ``speed_ms`` towards ``target`` (None: hold):
    :func:`step_many` for one vehicle (one home for the dynamics)."""
    if dt <= 0:
        return state
    if target is None:
        target = (state.lat, state.lon, state.alt_m)
    f = Fleet.of([state], [model])
    step_many(f, np.array([target[0]], dtype=float), np.array([target[1]], dtype=float),
              np.array([target[2]], dtype=float), np.array([speed_ms], dtype=float), dt)
    return f.state(0)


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
