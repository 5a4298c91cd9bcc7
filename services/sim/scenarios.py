"""Scenario files (TOML): drones, intruders, recorded traffic, stations, settings, seed.

A scenario is validated by pydantic (an error names the field, with the
file) and resolved into plain data (:class:`Resolved`) that the fast-time
engine and the live runner both read. Positions are metres east, north and up
of the scenario's ``origin`` (easy to write and to read), turned into WGS84
once here. Generated traffic (rings, random airspace, standard geometries)
comes from ``[[generate]]`` tables, so the library files stay short.
"""

from __future__ import annotations

import math
import random
import tomllib
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from services.common.config import DeconflictConfig
from services.common.geodesy import from_enu

Point = tuple[float, float, float]


class ScenarioError(ValueError):
    """The scenario file is invalid; the message names the file and the field."""


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Origin(Strict):
    lat: float = Field(47.40, ge=-89, le=89)
    lon: float = Field(8.50, ge=-180, le=180)
    alt_m: float = Field(500.0, ge=-500, le=10_000, description="ground level, metres W84")


class DroneSpec(Strict):
    id: str = Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")
    transponder: str = ""
    model: Literal["multirotor", "fixed_wing"] = "multirotor"
    route: list[Point] = Field(min_length=1, description="ENU metres from the origin (up above ground)")
    cruise_ms: float = Field(10.0, gt=0, le=120)
    max_speed_ms: float = Field(15.0, gt=0, le=120)
    climb_ms: float = Field(3.0, gt=0, le=30)
    descent_ms: float = Field(2.0, gt=0, le=30)
    diversion_deg: float = Field(60.0, gt=0, le=180)
    turn_rate_dps: float = Field(90.0, gt=0, le=720)
    control: Literal["PC", "FA"] = "FA"
    mission: Literal["ground", "air"] = "air"
    start_s: float = Field(0.0, ge=0)

    @model_validator(mode="after")
    def _speeds(self) -> DroneSpec:
        if self.cruise_ms > self.max_speed_ms:
            raise ValueError("cruise_ms must not exceed max_speed_ms")
        return self


class IntruderSpec(Strict):
    id: str = Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")
    kind: Literal["manned", "drone", "hovering"] = "manned"
    """manned: heard by ADS-B; drone: a non-cooperative drone (detected, noisier); hovering: a drone standing still."""
    route: list[Point] = Field(min_length=1, description="ENU metres; flown at speed_ms from start_s")
    speed_ms: float = Field(20.0, ge=0, le=350)
    start_s: float = Field(0.0, ge=0)
    callsign: str = ""


class TrafficSpec(Strict):
    file: str = Field("bundled", description="a recording (CSV or CSV.gz), or 'bundled'")
    offset_s: float = Field(0.0, ge=0, description="seconds into the recording at scenario start")
    area: tuple[float, float, float, float] | None = Field(
        None, description="lat_lo, lon_lo, lat_hi, lon_hi; default: the origin's square degree")


class StationSpec(Strict):
    id: str = Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")
    at: Point = (0.0, 0.0, 10.0)
    range_m: float = Field(50_000.0, gt=0)
    drop_rate: float = Field(0.0, ge=0, lt=1)
    latency_s: float = Field(1.0, ge=0, le=30)
    noise_m: float = Field(10.0, ge=0, le=1000)
    rate_hz: float = Field(1.0, gt=0, le=20)


class Generate(Strict):
    kind: Literal["ring", "random", "uniform", "pair"]
    count: int = Field(8, ge=1, le=500, description="ring: drones on the ring")
    radius_m: float = Field(400.0, gt=0, description="ring radius")
    density_per_km2: float = Field(10.0, gt=0, le=200, description="random, uniform: drones per km2")
    side_m: float = Field(1000.0, gt=0, le=50_000, description="random: side of the square area (the 50 km station range covers a 50 km square from its centre)")
    alt_m: float = Field(100.0, ge=0, description="flight level above the origin")
    alt_spread_m: float = Field(0.0, ge=0, description="random: altitudes spread this much")
    speed_ms: float = Field(10.0, gt=0)
    speed_spread_ms: float = Field(0.0, ge=0)
    start_spread_s: float = Field(0.0, ge=0)
    # pair: a standard two-aircraft geometry.
    angle_deg: float = Field(180.0, ge=0, le=360, description="pair: intruder course relative to the drone")
    cpa_s: float = Field(60.0, gt=0, description="pair: time of the undisturbed closest approach")
    intruder_speed_ms: float = Field(15.0, ge=0)
    intruder_kind: Literal["manned", "drone", "hovering", "registered"] = "registered"
    climb_ms: float = Field(0.0, description="pair: the intruder's vertical speed (climbing through)")


class MetricsSpec(Strict):
    los_h_m: float = Field(50.0, gt=0, description="loss of separation between drones, horizontal")
    los_v_m: float = Field(15.0, gt=0)
    nmac_h_m: float = Field(152.4, gt=0, description="NMAC with a manned aircraft: 500 ft")
    nmac_v_m: float = Field(30.48, gt=0, description="100 ft")
    drone_nmac_h_m: float = Field(15.0, gt=0, description="NMAC between drones: the emergency distance")
    drone_nmac_v_m: float = Field(10.0, gt=0)


class SensorSpec(Strict):
    telemetry_hz: float = Field(5.0, ge=0, description="registered drones' own telemetry (0: none)")
    telemetry_latency_s: float = Field(0.2, ge=0)
    telemetry_noise_m: float = Field(1.0, ge=0)
    command_latency_s: float = Field(0.3, ge=0, description="deconflict to the autopilot acting")
    noncooperative_noise_m: float = Field(25.0, ge=0)


class ScenarioFile(Strict):
    name: str = Field(min_length=1, max_length=100)
    description: str = ""
    duration_s: float = Field(gt=0, le=7200)
    seed: int = 1
    dt_s: float = Field(0.1, gt=0, le=1)
    origin: Origin = Origin()
    drones: list[DroneSpec] = []
    intruders: list[IntruderSpec] = []
    traffic: list[TrafficSpec] = []
    stations: list[StationSpec] = [StationSpec(id="st-0")]
    generate: list[Generate] = []
    deconflict: dict[str, float] = {}
    sensors: SensorSpec = SensorSpec()
    metrics: MetricsSpec = MetricsSpec()
    reference: dict[str, float] = Field({}, description="figures to compare with (for example the paper's)")

    @model_validator(mode="after")
    def _check(self) -> ScenarioFile:
        DeconflictConfig(**self.deconflict)  # unknown or bad fields fail here, named
        ids = [d.id for d in self.drones] + [i.id for i in self.intruders]
        if len(ids) != len(set(ids)):
            raise ValueError("drone and intruder ids must be unique")
        if not self.drones and not self.generate:
            raise ValueError("drones: a scenario protects at least one drone (or generates some)")
        return self


# -- resolved plain data ---------------------------------------------------------------------
@dataclass(frozen=True)
class Drone:
    id: str
    transponder: str
    model: str
    route: list[Point]
    """WGS84 (lat, lon, alt_m)."""
    cruise_ms: float
    max_speed_ms: float
    climb_ms: float
    descent_ms: float
    diversion_deg: float
    turn_rate_dps: float
    control: str
    mission: str
    start_s: float


@dataclass(frozen=True)
class Intruder:
    id: str
    kind: str
    route: list[Point]
    speed_ms: float
    start_s: float
    callsign: str


@dataclass(frozen=True)
class Station:
    id: str
    at: Point
    range_m: float
    drop_rate: float
    latency_s: float
    noise_m: float
    rate_hz: float


@dataclass
class Resolved:
    name: str
    description: str
    duration_s: float
    seed: int
    dt_s: float
    origin: Point
    drones: list[Drone]
    intruders: list[Intruder]
    traffic: list[TrafficSpec]
    stations: list[Station]
    deconflict: DeconflictConfig
    sensors: SensorSpec
    metrics: MetricsSpec
    reference: dict[str, float] = field(default_factory=dict)
    source: str = ""


def load(path: str | Path) -> Resolved:
    """Read, validate and resolve a scenario file."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ScenarioError(f"{path}: {exc}") from exc
    try:
        spec = ScenarioFile(**data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise ScenarioError(f"{path}: {where}: {first['msg']}") from exc
    out = resolve(spec)
    out.source = str(path)
    return out


def resolve(spec: ScenarioFile, seed: int | None = None) -> Resolved:
    """Plain data in WGS84, generated traffic included; ``seed`` overrides the file's."""
    seed = spec.seed if seed is None else seed
    rng = random.Random(seed)
    o = spec.origin
    drones = [_drone(d, o) for d in spec.drones]
    intruders = [_intruder(i, o) for i in spec.intruders]
    for g in spec.generate:
        more_d, more_i = _generate(g, o, rng, len(drones) + len(intruders))
        drones += more_d
        intruders += more_i
    stations = [Station(s.id, _wgs(o, s.at), s.range_m, s.drop_rate, s.latency_s, s.noise_m, s.rate_hz)
                for s in spec.stations]
    return Resolved(spec.name, spec.description, spec.duration_s, seed, spec.dt_s, (o.lat, o.lon, o.alt_m),
                    drones, intruders, list(spec.traffic), stations, DeconflictConfig(**spec.deconflict),
                    spec.sensors, spec.metrics, dict(spec.reference))


def _wgs(o: Origin, p: Point) -> Point:
    lat, lon, alt = from_enu([p[0], p[1], p[2]], o.lat, o.lon, o.alt_m)
    return float(lat), float(lon), float(alt)


def _drone(d: DroneSpec, o: Origin) -> Drone:
    return Drone(d.id, d.transponder or f"EC{zlib.crc32(d.id.encode()) % 10**6:06d}", d.model, [_wgs(o, p) for p in d.route],
                 d.cruise_ms, d.max_speed_ms, d.climb_ms, d.descent_ms, d.diversion_deg, d.turn_rate_dps,
                 d.control, d.mission, d.start_s)


def _intruder(i: IntruderSpec, o: Origin) -> Intruder:
    speed = 0.0 if i.kind == "hovering" else i.speed_ms
    return Intruder(i.id, i.kind, [_wgs(o, p) for p in i.route], speed, i.start_s, i.callsign or i.id[:8])


def _transponder(n: int) -> str:
    return f"EC{n:06d}"


START_APART_M = 150.0


def _generate(g: Generate, o: Origin, rng: random.Random, base: int) -> tuple[list[Drone], list[Intruder]]:
    def drone(n: int, route: list[Point], speed: float, start: float = 0.0) -> Drone:
        return Drone(f"g{base + n}", _transponder(base + n), "multirotor", [_wgs(o, p) for p in route],
                     speed, max(15.0, speed * 1.5), 3.0, 2.0, 60.0, 90.0, "FA", "air", start)

    if g.kind == "ring":
        out = []
        for k in range(g.count):
            a = 2 * math.pi * k / g.count
            x, y = g.radius_m * math.sin(a), g.radius_m * math.cos(a)
            out.append(drone(k, [(x, y, g.alt_m), (-x, -y, g.alt_m)], g.speed_ms))
        return out, []
    if g.kind == "random":
        n = max(1, round(g.density_per_km2 * (g.side_m / 1000.0) ** 2))
        half = g.side_m / 2
        out = []
        starts: list[tuple[tuple[float, float], float]] = []
        for k in range(n):
            # No two drones enter at the same place at about the same time: a conflict
            # that exists from the first second is the scenario's, not the method's.
            for _try in range(100):
                a, start = _edge_point(rng, half), rng.uniform(0, g.start_spread_s)
                if all(math.dist(a, p) >= START_APART_M for p, _s in starts):
                    break
            starts.append((a, start))
            b = _edge_point(rng, half)
            while math.dist(a, b) < half:
                b = _edge_point(rng, half)
            alt = g.alt_m + rng.uniform(-g.alt_spread_m, g.alt_spread_m) / 2
            speed = g.speed_ms + rng.uniform(-g.speed_spread_ms, g.speed_spread_ms) / 2
            out.append(drone(k, [(a[0], a[1], alt), (b[0], b[1], alt)], speed, start))
        return out, []
    if g.kind == "uniform":
        # BlueSky's random airspace: every drone in the air at the start, at a uniform position
        # in the square on a uniform heading, flying straight on (out of the square, on).
        n = max(1, round(g.density_per_km2 * (g.side_m / 1000.0) ** 2))
        half = g.side_m / 2
        out = []
        for k in range(n):
            x, y = rng.uniform(-half, half), rng.uniform(-half, half)
            heading = rng.uniform(0.0, 2 * math.pi)
            alt = g.alt_m + rng.uniform(-g.alt_spread_m, g.alt_spread_m) / 2
            speed = g.speed_ms + rng.uniform(-g.speed_spread_ms, g.speed_spread_ms) / 2
            run = 2.0 * g.side_m + speed * 600.0
            out.append(drone(k, [(x, y, alt), (x + run * math.sin(heading), y + run * math.cos(heading), alt)],
                             speed, 0.0))
        return out, []
    # pair: the drone flies north through the origin, reaching it at cpa_s; the intruder
    # crosses the origin at the same time on a course angle_deg from the drone's.
    d_len = g.speed_ms * g.cpa_s
    own = drone(0, [(0.0, -d_len, g.alt_m), (0.0, d_len, g.alt_m)], g.speed_ms)
    course = math.radians(g.angle_deg)
    vx, vy = math.sin(course), math.cos(course)
    i_len = g.intruder_speed_ms * g.cpa_s
    dz = g.climb_ms * g.cpa_s
    start = (-vx * i_len, -vy * i_len, g.alt_m - dz)
    end = (vx * i_len, vy * i_len, g.alt_m + dz)
    if g.intruder_kind == "registered":
        other = drone(1, [start, end], g.intruder_speed_ms)
        other = Drone(**{**other.__dict__, "max_speed_ms": max(other.max_speed_ms, g.intruder_speed_ms)})
        return [own, other], []
    speed = 0.0 if g.intruder_kind == "hovering" else math.hypot(g.intruder_speed_ms, g.climb_ms)
    route = [(0.0, 0.0, g.alt_m)] if g.intruder_kind == "hovering" else [start, end]
    return [own], [Intruder(f"i{base + 1}", g.intruder_kind, [_wgs(o, p) for p in route], speed, 0.0,
                            f"I{base + 1}")]


def _edge_point(rng: random.Random, half: float) -> tuple[float, float]:
    side = rng.randrange(4)
    u = rng.uniform(-half, half)
    return [(u, -half), (u, half), (-half, u), (half, u)][side]
