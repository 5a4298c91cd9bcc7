"""A submitted flight as the store's :class:`~api.store.Plan`: its 4D extents (its volumes, or a
corridor along its route), built and checked against the airspace limits. Pure: it runs in the
request's thread for ordinary bodies and in a worker process for large ones (api/exact.py), so a
submission at the limits does not hold the interpreter lock the other callers need."""

from __future__ import annotations

import time

from pydantic import ValidationError

from api.airspace import PolicyRefusal, check_volumes
from api.models import FlightIn, FlightPlan, Volume4D
from api.store import Plan
from services.common.config import AirspaceConfig
from services.common.extents import corridor


class BadBody(ValueError):
    """A body the route refuses 422: ``errors`` shaped like FastAPI's validation errors."""

    def __init__(self, errors: list[dict]) -> None:
        super().__init__(errors[0]["msg"] if errors else "invalid body")
        self.errors = errors

    def __reduce__(self):  # raised in a worker process, it crosses back whole
        return (BadBody, (self.errors,))


def _problem(loc: list, msg: str) -> dict:
    return {"type": "value_error", "loc": loc, "msg": msg, "input": None}


def volume_extents(volumes: list[Volume4D], field: str, now: float) -> list:
    for i, v in enumerate(volumes):
        bad = v.unsupported()
        if bad:
            raise BadBody([_problem(["body", field, i, *bad.split(".")], "only W84 altitudes are supported")])
    return [v.extent(now) for v in volumes]


def plan_of(body: FlightPlan, state: str, origin: str = "v1") -> Plan:
    """The store's plan of a submitted flight: its volumes, or a corridor along its route."""
    now = time.time()
    route = [w.model_dump() for w in body.route]
    if body.volumes:
        extents = volume_extents(body.volumes, "volumes", now)
        volumes = [v.model_dump(mode="json", exclude_none=True) for v in body.volumes]
    else:
        start = body.time_start.value.timestamp() if body.time_start else now
        extents = corridor([(w["lat"], w["lon"], w["alt_m"]) for w in route], body.speed_ms, start)
        volumes = [Volume4D.of(e).model_dump(mode="json", exclude_none=True) for e in extents]
    return Plan(route=route, extents=extents, speed_ms=body.speed_ms, priority=body.priority,
                state=state, origin=origin, volumes=volumes, field="volumes" if body.volumes else "route")


def prepare(body: bytes, new: bool, airspace: dict | None) -> tuple[str, Plan]:
    """(drone id or "", plan) of a POST (``new``) or PUT flight body, validated, with its
    volumes held to the airspace limits (``airspace``: the ``[airspace]`` fields; None: none).
    Raises :class:`BadBody`."""
    model = FlightIn if new else FlightPlan
    try:
        parsed = model.model_validate_json(body)
    except ValidationError as exc:
        raise BadBody([_problem(["body", *e["loc"]], e["msg"]) for e in exc.errors(include_url=False)]) from None
    state = parsed.state if new else "Accepted"
    plan = plan_of(parsed, state)
    if airspace is not None:
        try:
            check_volumes(plan.extents, time.time(), AirspaceConfig(**airspace), plan.field)
        except PolicyRefusal as exc:
            raise BadBody([_problem(list(exc.loc), str(exc))]) from None
        plan.checked = True
    return (parsed.drone_id if new else ""), plan
