"""REST request and response bodies; validation errors name the field (422)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class Body(BaseModel):
    model_config = ConfigDict(extra="forbid")


class DroneIn(Body):
    id: str | None = Field(None, pattern=r"^[A-Za-z0-9_.-]{1,64}$")
    transponder: str = Field(pattern=r"^[A-Za-z0-9_.:-]{1,24}$",
                             description="EC transponder id the grid hears the drone by")
    model: Literal["multirotor", "fixed_wing"] = "multirotor"
    max_speed_ms: float = Field(15.0, gt=0, le=100)
    climb_ms: float = Field(3.0, gt=0, le=30)
    descent_ms: float = Field(2.0, gt=0, le=30)
    diversion_deg: float = Field(60.0, gt=0, le=180)
    turn_rate_dps: float = Field(90.0, gt=0, le=720)
    control: Literal["PC", "FA"] = "FA"
    mission: Literal["ground", "air"] = "air"
    mavlink: str = Field("", max_length=200)


class DroneOut(BaseModel):
    id: str
    operator_id: str
    transponder: str
    model: str
    max_speed_ms: float
    climb_ms: float
    descent_ms: float
    diversion_deg: float
    turn_rate_dps: float
    control: str
    mission: str
    mavlink: str
    created: float
    updated: float


class DroneCreated(DroneOut):
    command_key: str = Field(description="HMAC key for the drone's link agent; shown once")


class WaypointIn(Body):
    lat: float = Field(ge=-90, le=90)
    lon: float = Field(ge=-180, le=180)
    alt_m: float = Field(ge=-500, le=20_000, description="altitude, metres W84")


FlightState = Literal["Accepted", "Activated", "Nonconforming", "Contingent", "Ended"]


class FlightIn(Body):
    drone_id: str = Field(pattern=r"^[A-Za-z0-9_.-]{1,64}$")
    route: list[WaypointIn] = Field(min_length=1, max_length=1000)
    speed_ms: float = Field(10.0, gt=0, le=100)
    state: Literal["Accepted", "Activated"] = "Accepted"


class FlightStateIn(Body):
    state: FlightState


class FlightOut(BaseModel):
    id: str
    drone_id: str
    operator_id: str
    state: str
    route: list[WaypointIn]
    speed_ms: float
    created: float
    updated: float
