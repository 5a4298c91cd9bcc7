"""REST request and response bodies; validation errors name the field (422).

The geographic shapes are ASTM F3548's (``Volume4D`` and its parts), shared by
the ``/v1`` routes and the InterUSS ``flight_planning`` interface.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    field_serializer,
    field_validator,
    model_serializer,
    model_validator,
)

from services.common.extents import FOREVER, Extent

IDENT = r"^[A-Za-z0-9_.-]{1,64}$"


class Body(BaseModel):
    """A request body: unknown fields are refused, so a typo is a 422 naming it."""

    model_config = ConfigDict(extra="forbid")


class Shape(BaseModel):
    """An F3548 shape: fields that are not declared are ignored, as F3548 asks, and fields
    without a value are left out of answers (F3548's schemas have no nullable fields: an explicit
    null is not valid there)."""

    model_config = ConfigDict(extra="ignore")

    @model_serializer(mode="wrap")
    def _no_nulls(self, handler):
        out = handler(self)
        return {k: v for k, v in out.items() if v is not None} if isinstance(out, dict) else out


# -- ASTM F3548 geotemporal shapes ---------------------------------------------------
class LatLngPoint(Shape):
    lat: float = Field(ge=-90, le=90)
    lng: float = Field(ge=-180, le=180)


class Radius(Shape):
    value: float = Field(gt=0, le=1_000_000)
    units: Literal["M"] = "M"


class Circle(Shape):
    center: LatLngPoint
    radius: Radius


class Polygon(Shape):
    vertices: list[LatLngPoint] = Field(min_length=3, max_length=1000)


class Altitude(Shape):
    value: float = Field(ge=-8000, le=100_000)
    reference: Literal["W84", "SFC", "Takeoff"] = Field(
        "W84", description="only W84 is supported; SFC and Takeoff are refused naming the field")
    units: Literal["M"] = "M"


class Time(Shape):
    value: datetime = Field(description="RFC 3339 time; the time zone must be given")
    format: Literal["RFC3339"] = "RFC3339"

    @model_validator(mode="after")
    def _zoned(self) -> Time:
        if self.value.tzinfo is None:
            raise ValueError("value: the time zone must be given (for example Z)")
        try:
            utc = self.value.astimezone(UTC)
        except (OverflowError, ValueError):
            raise ValueError("value: out of range") from None
        if not 1970 <= utc.year <= 9999:
            raise ValueError("value: must be between 1970 and 9999 (UTC)")
        self.value = utc  # answered back in Z, as it is stored
        return self

    @field_serializer("value")
    def _in_z(self, value: datetime) -> str:
        return value.astimezone(UTC).isoformat().replace("+00:00", "Z")

    @classmethod
    def of(cls, t: float) -> Time:
        return cls(value=datetime.fromtimestamp(t, UTC))


class Volume3D(Shape):
    outline_circle: Circle | None = None
    outline_polygon: Polygon | None = None
    altitude_lower: Altitude | None = None
    altitude_upper: Altitude | None = None

    @model_validator(mode="after")
    def _one_outline(self) -> Volume3D:
        if (self.outline_circle is None) == (self.outline_polygon is None):
            raise ValueError("exactly one of outline_circle and outline_polygon must be given")
        lo, hi = self.altitude_lower, self.altitude_upper
        if lo is not None and hi is not None and lo.value >= hi.value:
            raise ValueError("altitude_lower must be below altitude_upper")
        return self


class Volume4D(Shape):
    volume: Volume3D
    time_start: Time | None = None
    time_end: Time | None = None

    @model_validator(mode="after")
    def _ordered(self) -> Volume4D:
        if self.time_start and self.time_end and self.time_start.value >= self.time_end.value:
            raise ValueError("time_start must be before time_end")
        return self

    def unsupported(self) -> str | None:
        """The field this service cannot honour, if any (altitudes not W84)."""
        for name in ("altitude_lower", "altitude_upper"):
            alt = getattr(self.volume, name)
            if alt is not None and alt.reference != "W84":
                return f"volume.{name}.reference"
        return None

    def extent(self, now: float) -> Extent:
        v = self.volume
        t0 = self.time_start.value.timestamp() if self.time_start else now
        t1 = self.time_end.value.timestamp() if self.time_end else FOREVER
        lo = v.altitude_lower.value if v.altitude_lower else -8000.0
        hi = v.altitude_upper.value if v.altitude_upper else 100_000.0
        if v.outline_circle is not None:
            c = v.outline_circle
            return Extent(t0=t0, t1=t1, alt_lo=lo, alt_hi=hi, center=(c.center.lat, c.center.lng),
                          radius_m=c.radius.value)
        return Extent(t0=t0, t1=t1, alt_lo=lo, alt_hi=hi,
                      polygon=tuple((p.lat, p.lng) for p in v.outline_polygon.vertices))

    @classmethod
    def of(cls, e: Extent) -> Volume4D:
        outline: dict = {}
        if e.center is not None:
            outline["outline_circle"] = Circle(center=LatLngPoint(lat=e.center[0], lng=e.center[1]),
                                               radius=Radius(value=e.radius_m))
        else:
            outline["outline_polygon"] = Polygon(vertices=[LatLngPoint(lat=a, lng=b) for a, b in e.polygon])
        return cls(volume=Volume3D(**outline, altitude_lower=Altitude(value=e.alt_lo),
                                   altitude_upper=Altitude(value=e.alt_hi)),
                   time_start=Time.of(e.t0), time_end=None if e.t1 >= FOREVER else Time.of(e.t1))


# -- drones --------------------------------------------------------------------------
class DroneFields(Body):
    model: Literal["multirotor", "fixed_wing"] = "multirotor"
    max_speed_ms: float = Field(15.0, gt=0, le=100)
    climb_ms: float = Field(3.0, gt=0, le=30)
    descent_ms: float = Field(2.0, gt=0, le=30)
    diversion_deg: float = Field(60.0, gt=0, le=180, description="largest heading change of a manoeuvre")
    turn_rate_dps: float = Field(90.0, gt=0, le=720, description="turn capability")
    control: Literal["PC", "FA"] = Field("FA", description="pilot-controlled or fully autonomous")
    mission: Literal["ground", "air"] = Field("air", description="ground- or air-based mission")
    mavlink: str = Field("", max_length=200, description="MAVLink connection of the drone's link agent")
    safe_state: Literal["continue", "hold", "rtl"] = Field(
        "hold", description="what the drone does once unprotected for safe_after_s: go on, hold "
                            "position and altitude, or return to launch")
    safe_after_s: float = Field(5.0, ge=1, le=120, description="seconds unprotected before the safe state")


class DroneIn(DroneFields):
    id: str | None = Field(None, pattern=IDENT)
    transponder: str = Field(pattern=r"^[A-Za-z0-9_.:-]{1,24}$",
                             description="EC transponder id the grid hears the drone by")
    signing_key: str | None = Field(None, pattern=r"^[0-9a-fA-F]{64}$",
                                    description="MAVLink 2 signing key (32 bytes hex); one is made if absent")
    operator_id: str | None = Field(None, pattern=IDENT, description="admins only: the owner")


class DroneUpdate(Body):
    """Every field optional: only those given change."""

    model: Literal["multirotor", "fixed_wing"] | None = None
    max_speed_ms: float | None = Field(None, gt=0, le=100)
    climb_ms: float | None = Field(None, gt=0, le=30)
    descent_ms: float | None = Field(None, gt=0, le=30)
    diversion_deg: float | None = Field(None, gt=0, le=180)
    turn_rate_dps: float | None = Field(None, gt=0, le=720)
    control: Literal["PC", "FA"] | None = None
    mission: Literal["ground", "air"] | None = None
    mavlink: str | None = Field(None, max_length=200)
    transponder: str | None = Field(None, pattern=r"^[A-Za-z0-9_.:-]{1,24}$")
    safe_state: Literal["continue", "hold", "rtl"] | None = None
    safe_after_s: float | None = Field(None, ge=1, le=120)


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
    safe_state: str = "hold"
    safe_after_s: float = 5.0
    created: float
    updated: float


class DroneSecrets(DroneOut):
    command_key: str = Field(description="HMAC-SHA256 key the drone's link agent verifies commands with")
    signing_key: str = Field(description="MAVLink 2 signing key of the drone")


# -- flights -------------------------------------------------------------------------
class WaypointIn(Body):
    lat: float = Field(ge=-90, le=90)
    lon: float = Field(ge=-180, le=180)
    alt_m: float = Field(ge=-500, le=20_000, description="altitude, metres W84")


FlightState = Literal["Accepted", "Activated", "Nonconforming", "Contingent", "Ended"]


class FlightPlan(Body):
    route: list[WaypointIn] = Field([], max_length=1000,
                                    description="waypoints the drone flies; DACM returns drones to them")
    volumes: list[Volume4D] = Field([], max_length=200,
                                    description="F3548 Volume4D extents; made from the route when absent")
    speed_ms: float = Field(10.0, gt=0, le=100)
    time_start: Time | None = Field(None, description="start along the route (now when absent)")
    priority: int = Field(0, ge=0, le=100, description="higher may overlap lower, never the reverse")

    @model_validator(mode="after")
    def _somewhere(self) -> FlightPlan:
        if not self.route and not self.volumes:
            raise ValueError("route or volumes: at least one must be given")
        return self


class FlightIn(FlightPlan):
    drone_id: str = Field(pattern=IDENT)
    state: Literal["Accepted", "Activated"] = "Accepted"


class FlightStateIn(Body):
    state: FlightState


class FlightOut(BaseModel):
    id: str
    drone_id: str
    operator_id: str
    state: str
    route: list[WaypointIn]
    volumes: list[Volume4D]
    speed_ms: float
    priority: int
    time_start: float
    time_end: float
    created: float
    updated: float
    regions: list[str] = Field([], description="region tiles the flight's volumes touch")
    overlaps: list[str] = Field([], description="lower-priority flights this one overlaps (they were told)")


# -- geofences -----------------------------------------------------------------------
class GeofenceIn(Body):
    name: str = Field(min_length=1, max_length=200)
    reason: str = Field("", max_length=1000)
    volumes: list[Volume4D] = Field(min_length=1, max_length=200)


class GeofenceOut(BaseModel):
    id: str
    name: str
    reason: str
    volumes: list[Volume4D]
    created_by: str
    created: float
    updated: float


# -- operators, alerts ---------------------------------------------------------------
REGION = r"^[ns][0-9]{2}(p[0-9]+)?[ew][0-9]{3}(p[0-9]+)?$"


RESERVED_NAMES = ("internal:", "flight_planning:")
"""Accounts the api makes itself (conformance monitoring, clear-area, the flight_planning
interface's users, found by name): no operator may be given such a name."""


class OperatorIn(Body):
    name: str = Field(min_length=1, max_length=200)

    @field_validator("name")
    @classmethod
    def _not_reserved(cls, name: str) -> str:
        if name.startswith(RESERVED_NAMES):
            raise ValueError(f"names starting {' or '.join(RESERVED_NAMES)} are the api's own accounts")
        return name

    role: Literal["operator", "traffic", "admin"] = "operator"
    regions: list[Annotated[str, Field(pattern=REGION)]] = Field(
        [], max_length=1000, description="traffic operators: the region tiles they oversee (none: all)")
    max_priority: int | None = Field(None, ge=0, le=100, description=(
        "the highest priority the operator may file at (none: airspace.normal_priority); for "
        "operators such as emergency services"))


class OperatorGrant(Body):
    max_priority: int | None = Field(ge=0, le=100, description="none: back to airspace.normal_priority")


class OperatorOut(BaseModel):
    id: str
    name: str
    role: str
    regions: list[str] = []
    max_priority: int | None = None


class OperatorCreated(OperatorOut):
    api_key: str = Field(description="shown once; stored hashed")


class AlertAckIn(Body):
    note: str = Field("", max_length=1000)


class Problem(BaseModel):
    detail: str | dict | list


class ConflictProblem(BaseModel):
    detail: dict = Field(description="message, and the ids of the conflicting flights and geofences")
