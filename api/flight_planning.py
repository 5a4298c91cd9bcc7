"""The InterUSS ``flight_planning`` v1 automated-testing interface, on our flights.

So the InterUSS test harness (uss_qualifier) can drive this service as a
virtual user would. Each token subject (``sub``) acts as one operator with one
virtual drone; its flight plans are our flights (``origin = flight_planning``),
planned through the same strategic check as ``/v1/flights``.

Mapping: ``usage_state`` Planned -> Accepted; InUse -> Activated, or
Nonconforming / Contingent when ``uas_state`` says OffNominal / Contingent;
Closed -> Ended. Back: Accepted -> Planned, Activated -> OkToFly,
Nonconforming and Contingent -> OffNominal, Ended -> Closed. Execution style
Hypothetical checks without storing; IfAllowed stores only what passes;
InReality stores what the user reports even where it conflicts (and says so in
the notes). ``clear_area_requests`` ends only flights made through this
interface, never operators' own.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import time
from datetime import UTC, datetime
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, HTTPException, Path, Request
from fastapi.responses import JSONResponse
from pydantic import Field

from api.access import DIRECT, PLAN, fp_client
from api.airspace import PolicyRefusal
from api.models import Problem, Shape, Time, Volume4D
from api.store import Conflict, NotFound, Operator, Plan, Store, StrategicConflict
from services.common.extents import FOREVER

API_NAME = "Flight Planning Automated Testing Interface"
API_VERSION = "v0.6.0"
FLIGHT_PLAN_ID = r"^[0-9a-fA-F]{8}\-[0-9a-fA-F]{4}\-4[0-9a-fA-F]{3}\-[8-b][0-9a-fA-F]{3}\-[0-9a-fA-F]{12}$"

FP_AUTH = {401: {"model": Problem, "description": "no valid access token"},
           403: {"model": Problem, "description": "the token has no flight_planning scope"},
           404: {"model": Problem, "description": "the interface is not configured here (or no such plan)"}}

UsageState = Literal["Planned", "InUse", "Closed"]
UasState = Literal["Nominal", "OffNominal", "Contingent", "NotSpecified"]
PlanningResult = Literal["Completed", "Rejected", "Failed", "NotSupported"]
PlanStatus = Literal["NotPlanned", "Planned", "OkToFly", "OffNominal", "Closed"]


class BasicFlightPlanInformation(Shape):
    usage_state: UsageState
    uas_state: UasState = "NotSpecified"
    """Optional since v0.6.0 (the version answered in /status)."""
    area: list[Volume4D] = Field([], max_length=200)


class OpIntentInformation(Shape):
    priority: int = Field(0, ge=0, le=100)


class FlightPlanBody(Shape):
    basic_information: BasicFlightPlanInformation
    astm_f3548_21: OpIntentInformation | None = None


class UpsertFlightPlanRequest(Shape):
    flight_plan: FlightPlanBody
    execution_style: Literal["Hypothetical", "IfAllowed", "InReality"]
    request_id: str = Field(min_length=1, max_length=200)


class UpsertFlightPlanResponse(Shape):
    planning_result: PlanningResult
    notes: str = ""
    flight_plan_status: PlanStatus
    includes_advisories: Literal["Unknown", "AtLeastOneAdvisoryOrCondition",
                                 "NoAdvisoriesOrConditions"] = "Unknown"


class DeleteFlightPlanResponse(UpsertFlightPlanResponse):
    """The same fields as the upsert's answer, by the interface's definition."""


class ClearAreaRequest(Shape):
    request_id: str = Field(min_length=1, max_length=200)
    extent: Volume4D


class ClearAreaOutcome(Shape):
    success: bool = False
    message: str = ""
    details: dict = {}


class ClearAreaResponse(Shape):
    outcome: ClearAreaOutcome


class StatusResponse(Shape):
    status: Literal["Starting", "Ready"]
    api_name: str = API_NAME
    api_version: str = API_VERSION


class UserNotification(Shape):
    observed_at: Time
    conflicts: Literal["Unknown", "None", "Single", "Multiple"] = "Unknown"


class QueryUserNotificationsResponse(Shape):
    user_notifications: list[UserNotification]


STATE_OF_STATUS = {"Accepted": "Planned", "Activated": "OkToFly", "Nonconforming": "OffNominal",
                   "Contingent": "OffNominal", "Ended": "Closed"}

router = APIRouter(prefix="/flight_planning/v1", tags=["flight_planning"])
CLEAR_AREA_ACCOUNT = "internal:clear-area"
# Scopes per route as the interface's v0.6.0 YAML gives them: the virtual user plans and reads its
# notifications (``plan``); the test director reads the status, clears the area and removes
# plans (``direct_automated_test``). DELETE keeps accepting ``plan`` too: the clients of earlier
# versions close their own plans with it.
Planner = Annotated[dict, Depends(fp_client(PLAN))]
Director = Annotated[dict, Depends(fp_client(DIRECT))]
Closer = Annotated[dict, Depends(fp_client(PLAN, DIRECT))]
PlanId = Annotated[str, Path(pattern=FLIGHT_PLAN_ID, min_length=36, max_length=36)]


def _user(store: Store, claims: dict) -> tuple[Operator, str]:
    """The operator and virtual drone standing for one token subject."""
    sub = str(claims["sub"])
    tag = hashlib.sha256(sub.encode()).hexdigest()[:10]
    operator = store.service_operator(f"flight_planning:{sub}")
    drone_id = f"fp-{tag}"
    try:
        store.get_drone(drone_id)
    except NotFound:
        with contextlib.suppress(Conflict):  # made meanwhile by a concurrent request
            store.create_drone(operator, {"id": drone_id, "transponder": f"FP{tag}", "model": "multirotor",
                                          "max_speed_ms": 15.0, "climb_ms": 3.0, "descent_ms": 2.0,
                                          "diversion_deg": 60.0, "turn_rate_dps": 90.0, "control": "PC",
                                          "mission": "air", "mavlink": ""})
    return operator, drone_id


def _target_state(info: BasicFlightPlanInformation) -> str:
    if info.usage_state == "Planned":
        return "Accepted"
    if info.usage_state == "Closed":
        return "Ended"
    return {"OffNominal": "Nonconforming", "Contingent": "Contingent"}.get(info.uas_state, "Activated")


@router.get("/status", response_model=StatusResponse, responses=FP_AUTH)
def status(_client: Director) -> dict:
    """Readiness of this interface."""
    return {"status": "Ready", "api_name": API_NAME, "api_version": API_VERSION}


@router.put("/flight_plans/{flight_plan_id}", response_model=UpsertFlightPlanResponse,
            responses={**FP_AUTH, 409: {"model": Problem, "description": "request_id reused for another plan"}})
def upsert_flight_plan(flight_plan_id: PlanId, body: UpsertFlightPlanRequest, request: Request,
                       client: Planner) -> dict:
    """A virtual user creates, changes or closes a flight plan."""
    store: Store = request.app.state.store
    saved = store.saved_response(body.request_id)
    if saved is not None:
        if saved["flight_plan_id"] != flight_plan_id:
            raise HTTPException(409, f"request_id {body.request_id} was used for another flight plan")
        return saved["response"]
    operator, drone_id = _user(store, client)
    response = _upsert(store, request, operator, drone_id, flight_plan_id, body)
    if body.execution_style != "Hypothetical":
        store.save_response(body.request_id, flight_plan_id, response)
    return response


def _upsert(store: Store, request: Request, operator: Operator, drone_id: str, flight_plan_id: str,
            body: UpsertFlightPlanRequest) -> dict:
    info = body.flight_plan.basic_information
    try:
        existing = store.get_flight(flight_plan_id)
    except NotFound:
        existing = None
    if existing is not None and existing["operator_id"] != operator.id:
        return _answer("Rejected", "NotPlanned", "the flight plan id belongs to another user")
    current = STATE_OF_STATUS[existing["state"]] if existing else "NotPlanned"
    state = _target_state(info)
    bridge = request.app.state.bridge
    if state == "Ended":
        if existing is None or existing["state"] == "Ended":
            return _answer("Completed", "Closed", "nothing to close")
        if body.execution_style != "Hypothetical":
            row = store.set_flight_state(flight_plan_id, operator, "Ended")
            bridge.publish_flight(row)
        return _answer("Completed", "Closed", "closed")
    for i, volume in enumerate(info.area):
        bad = volume.unsupported()
        if bad:
            return _answer("NotSupported", current, f"area[{i}].{bad}: only W84 altitudes are supported")
    if not info.area:
        return _answer("Rejected", current, "basic_information.area: no volume given")
    now = time.time()
    extents = [v.extent(now) for v in info.area]
    if any(e.t1 >= FOREVER for e in extents):
        return _answer("Rejected", current, "basic_information.area: every volume needs time_end")
    if all(e.t1 < now for e in extents):
        return _answer("Rejected", current, "basic_information.area: the flight has already ended")
    priority = body.flight_plan.astm_f3548_21.priority if body.flight_plan.astm_f3548_21 else 0
    plan = Plan(route=[], extents=extents, speed_ms=10.0, priority=priority, state=state,
                origin="flight_planning", field="area", priority_field="astm_f3548_21.priority",
                volumes=[v.model_dump(mode="json", exclude_none=True) for v in info.area])
    grant = request.app.state.settings.airspace.flight_planning_max_priority
    operator = dataclasses.replace(operator, max_priority=grant)
    try:
        row, overlaps = store.plan_flight(operator, drone_id, plan, flight_plan_id,
                                          hypothetical=body.execution_style == "Hypothetical",
                                          force=body.execution_style == "InReality"
                                          or state in ("Nonconforming", "Contingent"))
    except PolicyRefusal as exc:
        return _answer("Rejected", current, f"{'.'.join(str(p) for p in exc.loc[1:])}: {exc}")
    except StrategicConflict as exc:
        return _answer("Rejected", current, str(exc))
    except Conflict as exc:
        return _answer("Rejected", current, str(exc))
    notes = f"planned; overlaps lower-priority flights {', '.join(overlaps)}" if overlaps else "planned"
    if body.execution_style != "Hypothetical":
        bridge.publish_flight(row)
    # The overlaps are the advisory the user is given (their operators are notified).
    return _answer("Completed", STATE_OF_STATUS[state], notes,
                   "AtLeastOneAdvisoryOrCondition" if overlaps else "NoAdvisoriesOrConditions")


def _answer(result: str, status_: str, notes: str, advisories: str = "Unknown") -> dict:
    return {"planning_result": result, "notes": notes, "flight_plan_status": status_,
            "includes_advisories": advisories}


@router.delete("/flight_plans/{flight_plan_id}", response_model=DeleteFlightPlanResponse,
               responses=FP_AUTH)
def delete_flight_plan(flight_plan_id: PlanId, request: Request, client: Closer) -> dict:
    """The test director removes a flight plan that is no longer needed (a ``plan`` token: only
    its own user's)."""
    store: Store = request.app.state.store
    director = DIRECT in str(client.get("scope", "")).split()
    operator, _drone = _user(store, client)
    try:
        flight = store.get_flight(flight_plan_id)
    except NotFound as exc:
        raise HTTPException(404, f"no flight plan {flight_plan_id}") from exc
    if flight["origin"] != "flight_planning" or (flight["operator_id"] != operator.id and not director):
        raise HTTPException(404, f"no flight plan {flight_plan_id}")
    if flight["state"] != "Ended":
        closer = operator if flight["operator_id"] == operator.id else \
            store.service_operator(CLEAR_AREA_ACCOUNT, role="admin")
        row = store.set_flight_state(flight_plan_id, closer, "Ended")
        request.app.state.bridge.publish_flight(row)
    return _answer("Completed", "Closed", "closed")


@router.post("/clear_area_requests", response_model=ClearAreaResponse, responses=FP_AUTH)
def clear_area(body: ClearAreaRequest, request: Request, _client: Director) -> dict:
    """End every flight made through this interface that meets the extent."""
    store: Store = request.app.state.store
    saved = store.saved_response(f"clear:{body.request_id}")
    if saved is not None:
        return saved["response"]
    bad = body.extent.unsupported()
    if bad:
        return {"outcome": {"success": False, "message": f"extent.{bad}: only W84 altitudes are supported"}}
    # Its own internal account: a token whose subject is "director" maps to another one
    # (flight_planning:director), and names under internal: cannot be given to anyone.
    admin = store.service_operator(CLEAR_AREA_ACCOUNT, role="admin")
    ended = []
    for flight_id in store.flights_meeting(body.extent.extent(time.time()), origin="flight_planning"):
        try:
            row = store.set_flight_state(flight_id, admin, "Ended")
        except (NotFound, Conflict):
            continue
        request.app.state.bridge.publish_flight(row)
        ended.append(flight_id)
    response = {"outcome": {"success": True, "message": f"ended {len(ended)} flight plans",
                            "details": {"flight_plans": ended}}}
    store.save_response(f"clear:{body.request_id}", "", response)
    return response


@router.get("/user_notifications", response_model=QueryUserNotificationsResponse,
            responses={**FP_AUTH, 400: {"model": Problem, "description": "after missing or after > before"}})
def user_notifications(request: Request, client: Planner, after: datetime | None = None,
                       before: datetime | None = None):
    """Notifications the virtual user saw between ``after`` and ``before`` (default now)."""
    if after is None:
        return JSONResponse({"detail": "after: required (RFC 3339 time)"}, status_code=400)
    t_after = _epoch(after)
    t_before = _epoch(before) if before is not None else time.time()
    if t_before < t_after:
        return JSONResponse({"detail": "before: must not be earlier than after"}, status_code=400)
    store: Store = request.app.state.store
    operator, _drone = _user(store, client)
    out = []
    for n in store.notifications(operator, t_after, t_before):
        out.append({"observed_at": {"value": _rfc3339(n["t"]), "format": "RFC3339"},
                    "conflicts": n["body"].get("conflicts", "Unknown")})
    return {"user_notifications": out}


def _epoch(value: datetime) -> float:
    return (value if value.tzinfo else value.replace(tzinfo=UTC)).timestamp()


def _rfc3339(t: float) -> str:
    return datetime.fromtimestamp(t, UTC).isoformat().replace("+00:00", "Z")
