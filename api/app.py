"""``dacm api``: REST for drone operators and the traffic operator (FastAPI).

Routes under ``/v1``; who may call each is in its OpenAPI description (from
:mod:`api.access`). The InterUSS ``flight_planning`` interface is mounted from
:mod:`api.flight_planning`. Handlers only move data: checks live in the store
and in :mod:`services.common.extents`.
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any

from fastapi import FastAPI, HTTPException, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, StreamingResponse
from fastapi.staticfiles import StaticFiles
from prometheus_client import Counter, Histogram, make_asgi_app

from api import flight_planning
from api.access import (
    AdminOnly,
    Anyone,
    OperatorOrAdmin,
    TokenVerifier,
    TrafficOrAdmin,
    document_access,
)
from api.airspace import PolicyRefusal
from api.bridge import BANDS_FRESH_S, Bridge
from api.events import Broadcaster, Event
from api.exact import ExactPool
from api.limits import LARGE_BODY, BodyGuard, header_timeout_protocol
from api.models import (
    AlertAckIn,
    ConflictProblem,
    DroneIn,
    DroneOut,
    DroneSecrets,
    DroneUpdate,
    FlightIn,
    FlightOut,
    FlightPlan,
    FlightState,
    FlightStateIn,
    GeofenceIn,
    GeofenceOut,
    OperatorCreated,
    OperatorGrant,
    OperatorIn,
    OperatorOut,
    Problem,
)
from api.plans import BadBody, prepare, volume_extents
from api.ratelimit import RateLimiter
from api.store import Conflict, NotFound, Operator, Plan, Store, StrategicConflict
from services.common.auth import drone_key
from services.common.config import Settings
from services.common.geodesy import region_of, regions_in_bbox

REQUESTS = Counter("dacm_api_requests_total", "REST requests", ["method", "route", "status"])
LATENCY = Histogram("dacm_api_request_seconds", "REST request latency", ["method", "route"],
                    buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5))
STRATEGIC = Counter("dacm_api_strategic_total", "strategic checks of submitted flights", ["result"])

AUTH = {401: {"model": Problem, "description": "no valid API key"},
        403: {"model": Problem, "description": "the caller's role may not call this"}}
MISSING = {404: {"model": Problem, "description": "no such thing visible to the caller"}}
CONFLICT = {409: {"model": ConflictProblem, "description": "conflict; the ids of what conflicts"}}
EVENT_KINDS = ("alert", "cmd", "cmd_ack", "drone", "flight", "geofence", "flag", "traffic", "protection", "bands")
DEFAULT_KINDS = tuple(k for k in EVENT_KINDS if k not in ("traffic", "protection"))
"""``traffic`` (a frame of every twin of a region each second) only when asked for."""
DASHBOARD = Path(__file__).parent / "dashboard" / "static"


def create_app(settings: Settings, with_bridge: bool = True) -> FastAPI:
    store = Store(settings.api.database(), settings.grid.tile_deg, settings.airspace,
                  settings.security.command_secret)
    if settings.api.exact_workers:
        store.exact = ExactPool(settings.api.exact_workers)
    broadcaster = Broadcaster(settings.api.stream_buffer)
    bridge = Bridge(settings, store, broadcaster)

    @asynccontextmanager
    async def lifespan(_app: FastAPI):
        broadcaster.bind(asyncio.get_running_loop())
        # REST serves at once; zenoh joins when its router answers (health says when).
        starter = threading.Thread(target=bridge.start, daemon=True, name="bridge-start")
        if with_bridge:
            starter.start()
        try:
            yield
        finally:
            if with_bridge:
                await asyncio.to_thread(starter.join, 5.0)
                await asyncio.to_thread(bridge.close)
            if store.exact is not None:
                await asyncio.to_thread(store.exact.close)

    app = FastAPI(title="DACM grid service", version="0.2.0", lifespan=lifespan,
                  responses={400: {"model": Problem, "description": "the body is not JSON"}},
                  description="Drone operators register drones and flights; DACM protects them. "
                              "Authenticate with `Authorization: Bearer <API key>`.")
    app.state.store = store
    app.state.bridge = bridge
    app.state.broadcaster = broadcaster
    app.state.settings = settings
    app.state.fp_verifier = TokenVerifier.from_file(settings.api.fp_public_key, settings.api.fp_audience,
                                                    settings.api.fp_issuer)
    app.state.limiter = RateLimiter(settings.api.rate_per_s, settings.api.rate_burst)
    traffic_queries = threading.BoundedSemaphore(settings.api.traffic_queries)
    app.mount("/metrics", make_asgi_app())
    app.add_middleware(Measure)
    app.add_middleware(BodyGuard, max_bytes=settings.api.max_body_bytes,
                       offload=store.exact.executor if store.exact is not None else None)

    # -- ops ---------------------------------------------------------------------------
    @app.get("/v1/health", tags=["ops"])
    def health() -> dict:
        """Liveness of the api and its store."""
        store.ping()
        return {"status": "ok", "store": store.db.dialect, "zenoh": bridge.session is not None}

    @app.get("/v1/me", response_model=OperatorOut, responses=AUTH, tags=["operators"])
    def me(caller: Anyone) -> Operator:
        """The caller's own identity and role."""
        return caller

    @app.post("/v1/operators", status_code=201, response_model=OperatorCreated, responses=AUTH,
              tags=["operators"])
    def create_operator(body: OperatorIn, _caller: AdminOnly) -> dict:
        """A new operator and its API key (shown once)."""
        op, key = store.create_operator(body.name, body.role, body.regions, body.max_priority)
        return {**vars(op), "api_key": key}

    @app.patch("/v1/operators/{operator_id}", response_model=OperatorOut, responses={**AUTH, **MISSING},
               tags=["operators"])
    def grant_priority(operator_id: str, body: OperatorGrant, _caller: AdminOnly) -> Operator:
        """The highest priority the operator may file at (fair airspace: operators file at
        ``airspace.normal_priority`` unless an admin grants more, as to emergency services)."""
        return _found(lambda: store.grant_priority(operator_id, body.max_priority), "operator", operator_id)

    @app.get("/v1/operators", response_model=list[OperatorOut], responses=AUTH, tags=["operators"])
    def list_operators(_caller: AdminOnly) -> list[Operator]:
        return store.list_operators()

    @app.post("/v1/operators/{operator_id}/key", response_model=OperatorCreated,
              responses={**AUTH, **MISSING}, tags=["operators"])
    def rotate_key(operator_id: str, _caller: AdminOnly) -> dict:
        """A new API key for the operator; the old one stops working at once."""
        try:
            key = store.rotate_key(operator_id)
        except NotFound as exc:
            raise HTTPException(404, f"no operator {operator_id}") from exc
        op = next(o for o in store.list_operators() if o.id == operator_id)
        return {**vars(op), "api_key": key}

    # -- drones ------------------------------------------------------------------------
    @app.post("/v1/drones", status_code=201, response_model=DroneSecrets,
              responses={**AUTH, **MISSING, **CONFLICT}, tags=["drones"])
    def create_drone(body: DroneIn, caller: OperatorOrAdmin) -> dict:
        """Register a drone owned by the caller (admins may name the owner). The answer
        carries the drone's command-authentication and MAVLink signing keys. A transponder the
        grid hears now as a manned aircraft (or faster than the drone can fly) is refused (409)."""
        _check_transponder(bridge, body.transponder, body.max_speed_ms, caller)
        try:
            row = store.create_drone(caller, body.model_dump())
        except NotFound as exc:
            raise HTTPException(404, f"no operator {exc}") from exc
        except Conflict as exc:
            raise HTTPException(409, {"message": str(exc)}) from exc
        bridge.publish_drone(row)
        return _secrets(settings, row)

    @app.get("/v1/drones", response_model=list[DroneOut], responses=AUTH, tags=["drones"])
    def list_drones(caller: Anyone) -> list[dict]:
        """Operators: their own drones; traffic operators and admins: all."""
        return store.list_drones(caller)

    @app.get("/v1/drones/{drone_id}", response_model=DroneOut, responses={**AUTH, **MISSING},
             tags=["drones"])
    def get_drone(drone_id: str, caller: Anyone) -> dict:
        """The owner, traffic operators and admins."""
        return _found(lambda: store.get_drone(drone_id, caller), "drone", drone_id)

    @app.get("/v1/drones/{drone_id}/bands", responses={**AUTH, **MISSING}, tags=["drones"])
    def drone_bands(drone_id: str, caller: Anyone) -> dict:
        """The owner (the pilot of a pilot-controlled drone), traffic operators and admins: the
        drone's guidance bands now, while it is in an alert state (direction, speed and vertical
        speed ranges, each ``none`` (free), ``far``, ``near`` or ``recovery``; see
        ``GuidanceBands``). 404 when the drone is not the caller's or has no current bands."""
        _found(lambda: store.get_drone(drone_id, caller), "drone", drone_id)
        body = bridge.bands.get(drone_id)
        if body is None or time.time() - float(body.get("t", 0.0)) > BANDS_FRESH_S:
            raise HTTPException(404, f"no current guidance bands for drone {drone_id}: it is in no alert state")
        return body

    @app.get("/v1/drones/{drone_id}/keys", response_model=DroneSecrets, responses={**AUTH, **MISSING},
             tags=["drones"])
    def drone_keys(drone_id: str, caller: OperatorOrAdmin) -> dict:
        """The owner and admins: the drone's command and signing keys, for its link agent."""
        row = _found(lambda: store.get_drone(drone_id, caller, secrets_too=True), "drone", drone_id)
        if row["operator_id"] != caller.id and caller.role != "admin":
            raise HTTPException(404, f"no drone {drone_id}")
        return _secrets(settings, row)

    @app.patch("/v1/drones/{drone_id}", response_model=DroneOut,
               responses={**AUTH, **MISSING, **CONFLICT}, tags=["drones"])
    def update_drone(drone_id: str, body: DroneUpdate, caller: OperatorOrAdmin) -> dict:
        """The owner and admins: change the fields given (a new transponder is checked as at
        registration)."""
        if body.transponder is not None:
            _check_transponder(bridge, body.transponder, body.max_speed_ms or 100.0, caller)
        try:
            row = store.update_drone(drone_id, caller, body.model_dump(exclude_unset=True))
        except NotFound as exc:
            raise HTTPException(404, f"no drone {drone_id}") from exc
        except Conflict as exc:
            raise HTTPException(409, {"message": str(exc)}) from exc
        bridge.publish_drone(row)
        return row

    @app.delete("/v1/drones/{drone_id}", status_code=204, responses={**AUTH, **MISSING}, tags=["drones"])
    def delete_drone(drone_id: str, caller: OperatorOrAdmin) -> Response:
        """The owner and admins: the drone and its flights go."""
        flights = _found(lambda: store.delete_drone(drone_id, caller), "drone", drone_id)
        bridge.delete_drone(drone_id, flights)
        return Response(status_code=204)

    # -- flights -----------------------------------------------------------------------
    async def prepared(request: Request, new: bool) -> tuple[str, Plan]:
        """The body validated and made a plan off the event loop: in a thread, or for a large
        body in the exact-test workers (a submission at the limits would otherwise hold the
        interpreter lock every other caller needs: api/plans.py)."""
        body = await request.body()
        limits = settings.airspace.model_dump()
        try:
            if len(body) > LARGE_BODY and store.exact is not None:
                return await asyncio.wrap_future(store.exact.executor.submit(prepare, body, new, limits))
            return await run_in_threadpool(prepare, body, new, limits)
        except BadBody as exc:
            raise RequestValidationError(exc.errors) from None

    @app.post("/v1/flights", status_code=201, response_model=FlightOut, openapi_extra=body_schema(FlightIn),
              responses={**AUTH, **MISSING, **CONFLICT}, tags=["flights"])
    async def create_flight(request: Request, caller: OperatorOrAdmin) -> dict:
        """The drone's owner: submit a flight. Strategic deconfliction runs first: volumes
        that meet an accepted flight of equal or higher priority, or a geofence, get 409
        with their ids (as ASTM F3548). A drone whose transponder the grid hears now as another
        aircraft is refused (409), as at registration."""
        drone_id, plan = await prepared(request, new=True)

        def submit() -> dict:
            drone = _found(lambda: store.get_drone(drone_id, caller), "drone", drone_id)
            _check_transponder(bridge, drone["transponder"], drone["max_speed_ms"], caller)
            return _plan(store, bridge, caller, drone_id, plan, None)

        return await run_in_threadpool(submit)

    @app.get("/v1/flights", response_model=list[FlightOut], responses=AUTH, tags=["flights"])
    def list_flights(caller: Anyone, state: FlightState | None = None, drone: str | None = None,
                     limit: Annotated[int, Query(ge=1, le=10_000)] = 1000,
                     offset: Annotated[int, Query(ge=0)] = 0) -> list[dict]:
        """Operators: their own flights; traffic operators and admins: all."""
        return store.list_flights(caller, state, drone, limit, offset)

    @app.get("/v1/flights/{flight_id}", response_model=FlightOut, responses={**AUTH, **MISSING},
             tags=["flights"])
    def get_flight(flight_id: str, caller: Anyone) -> dict:
        """The owner, traffic operators and admins."""
        return _found(lambda: store.get_flight(flight_id, caller), "flight", flight_id)

    @app.put("/v1/flights/{flight_id}", response_model=FlightOut, openapi_extra=body_schema(FlightPlan),
             responses={**AUTH, **MISSING, **CONFLICT}, tags=["flights"])
    async def replan_flight(flight_id: str, request: Request, caller: OperatorOrAdmin) -> dict:
        """The owner: replace a live flight's route and volumes, checked again."""
        _drone, plan = await prepared(request, new=False)

        def replan() -> dict:
            flight = _found(lambda: store.get_flight(flight_id, caller), "flight", flight_id)
            if flight["operator_id"] != caller.id and caller.role != "admin":
                raise HTTPException(404, f"no flight {flight_id}")
            plan.state = flight["state"]
            return _plan(store, bridge, caller, flight["drone_id"], plan, flight_id)

        return await run_in_threadpool(replan)

    @app.put("/v1/flights/{flight_id}/state", response_model=FlightOut,
             responses={**AUTH, **MISSING, **CONFLICT}, tags=["flights"])
    def set_flight_state(flight_id: str, body: FlightStateIn, caller: OperatorOrAdmin) -> dict:
        """The owner: Accepted -> Activated -> (Nonconforming | Contingent) -> Ended."""
        try:
            row = store.set_flight_state(flight_id, caller, body.state)
        except NotFound as exc:
            raise HTTPException(404, f"no flight {flight_id}") from exc
        except Conflict as exc:
            raise HTTPException(409, {"message": str(exc)}) from exc
        bridge.publish_flight(row)
        return row

    # -- geofences ---------------------------------------------------------------------
    @app.get("/v1/geofences", response_model=list[GeofenceOut], responses=AUTH, tags=["geofences"])
    def list_geofences(_caller: Anyone) -> list[dict]:
        """Every geofence (operators must know where they may not fly)."""
        return store.list_geofences()

    @app.get("/v1/geofences/{fence_id}", response_model=GeofenceOut, responses={**AUTH, **MISSING},
             tags=["geofences"])
    def get_geofence(fence_id: str, _caller: Anyone) -> dict:
        return _found(lambda: store.get_geofence(fence_id), "geofence", fence_id)

    @app.post("/v1/geofences", status_code=201, responses=AUTH, tags=["geofences"])
    def create_geofence(body: GeofenceIn, caller: TrafficOrAdmin) -> dict:
        """A no-fly volume. Live flights it overlaps are listed and their operators notified."""
        try:
            extents = volume_extents(body.volumes, "volumes", time.time())
        except BadBody as exc:
            raise RequestValidationError(exc.errors) from None
        outside = store.regions_of(extents) - set(caller.regions) if caller.role == "traffic" and caller.regions else set()
        if outside:
            raise HTTPException(403, f"the geofence reaches regions {sorted(outside)} outside the caller's")
        row, affected = store.create_geofence(caller, body.name, body.reason, extents,
                                              [v.model_dump(mode="json", exclude_none=True)
                                               for v in body.volumes])
        bridge.publish_geofence(row, extents)
        return {"geofence": GeofenceOut(**row).model_dump(mode="json"), "affected_flights": affected}

    @app.delete("/v1/geofences/{fence_id}", status_code=204, responses={**AUTH, **MISSING},
                tags=["geofences"])
    def delete_geofence(fence_id: str, caller: TrafficOrAdmin) -> Response:
        _found(lambda: store.delete_geofence(fence_id, caller), "geofence", fence_id)
        bridge.delete_geofence(fence_id)
        return Response(status_code=204)

    # -- alerts, commands, audit -------------------------------------------------------
    @app.get("/v1/alerts", responses=AUTH, tags=["events"])
    def list_alerts(caller: Anyone, drone: str | None = None, level: str | None = None,
                    since: float = 0.0, until: float | None = None, unacknowledged: bool = False,
                    limit: Annotated[int, Query(ge=1, le=1000)] = 100) -> list[dict]:
        """Alerts of the caller's drones (all drones for traffic operators and admins), newest first,
        each with its acknowledgement if any."""
        regional = caller.role == "traffic" and caller.regions
        rows = store.audit(["alert"], None if regional else _scope(store, caller),
                           limit if not (level or unacknowledged or regional) else 10_000, since, until, drone)
        acks = store.alert_acks([str(r["body"].get("id", "")) for r in rows])
        out = []
        for r in rows:
            body = r["body"]
            if level and body.get("level") != level:
                continue
            if regional and not caller.oversees([body.get("region", "")]):
                continue
            ack = acks.get(str(body.get("id", "")))
            if unacknowledged and ack:
                continue
            out.append({"seq": r["seq"], **body, "acknowledged": ack})
            if len(out) >= limit:
                break
        return out

    @app.post("/v1/alerts/{alert_id}/ack", responses={**AUTH, **MISSING}, tags=["events"])
    def ack_alert(alert_id: str, body: AlertAckIn, caller: TrafficOrAdmin) -> dict:
        """The traffic operator acknowledges an alert of its regions (the first acknowledgement stands)."""
        alert = store.alert(alert_id)
        if alert is None or not caller.oversees([alert["body"].get("region", "")]):
            raise HTTPException(404, f"no alert {alert_id}")
        return _found(lambda: store.ack_alert(alert_id, caller, body.note), "alert", alert_id)

    @app.get("/v1/commands", responses=AUTH, tags=["events"])
    def list_commands(caller: Anyone, drone: str | None = None, since: float = 0.0,
                      until: float | None = None,
                      limit: Annotated[int, Query(ge=1, le=1000)] = 100) -> list[dict]:
        """Commands sent to the caller's drones, newest first, each with its acknowledgements."""
        scope = _scope(store, caller)
        cmds = store.audit(["cmd"], scope, limit, since, until, drone)
        acks = store.audit(["cmd_ack"], scope, 20 * limit, since, None, drone)
        by_id: dict[str, list[dict]] = {}
        for a in reversed(acks):
            by_id.setdefault(str(a["body"].get("id")), []).append(a["body"])
        out = []
        for c in cmds:
            got = by_id.get(str(c["body"].get("id")), [])
            out.append({"seq": c["seq"], **c["body"], "acks": got,
                        "result": got[-1]["result"] if got else None})
        return out

    @app.get("/v1/audit", responses=AUTH, tags=["events"])
    def audit(_caller: AdminOnly, kind: Annotated[list[str] | None, Query()] = None, since: float = 0.0,
              limit: Annotated[int, Query(ge=1, le=1000)] = 100) -> list[dict]:
        """Admins: the append-only log (alerts, commands, acknowledgements, changes)."""
        kinds = kind or ["alert", "cmd", "cmd_ack", "alert_ack", "change", "flag"]
        return [{"seq": r["seq"], "t": r["t"], "kind": r["kind"], "drone": r["drone"], "body": r["body"]}
                for r in store.audit(kinds, None, limit, since)]

    @app.get("/v1/events", responses=AUTH, tags=["events"],
             response_class=StreamingResponse)
    async def events(caller: Anyone, request: Request,
                     kind: Annotated[list[str] | None, Query()] = None) -> StreamingResponse:
        """Server-sent events, scoped to the caller: alerts, commands, acknowledgements and
        registry changes (drones, flights, geofences) as they happen; with ``kind=traffic``
        (traffic operators and admins) a frame of each region's twins and zones every second, and
        with ``kind=protection`` each region's drones as deconflict judges them now (protected,
        unprotected with the cause, on the ground), every second. ``bands`` (by default): the
        guidance bands of each of the caller's drones in an alert state, at every deconflict
        step (for the pilot of a pilot-controlled drone: which headings, speeds and vertical
        speeds are free; ``GET /v1/drones/{id}/bands`` gives the newest)."""
        kinds = set(kind or DEFAULT_KINDS)
        unknown = kinds - set(EVENT_KINDS)
        if unknown:
            raise invalid(["query", "kind"], f"unknown {sorted(unknown)}; known: {list(EVENT_KINDS)}")
        everything = caller.role == "admin" or (caller.role == "traffic" and not caller.regions)
        regional = caller.role == "traffic" and bool(caller.regions)
        drones = set(_scope(store, caller) or [])

        def wants(event: Event) -> bool:
            if event.kind not in kinds:
                return False
            if event.kind in ("traffic", "protection"):
                return everything or (regional and caller.oversees([event.region]))
            if everything:
                return True
            if regional:
                if event.kind == "alert":
                    return caller.oversees([event.body.get("region", "")])
                if event.kind == "flight":
                    route = event.body.get("route") or []
                    return caller.oversees({region_of(w["lat"], w["lon"], settings.grid.tile_deg) for w in route})
                if event.kind == "flag" and event.region:
                    return caller.oversees([event.region])
                return event.kind in ("drone", "geofence", "flag") or event.drone in drones
            return event.operator in ("", caller.id)

        key = request.state.api_key

        async def still_valid() -> bool:
            try:
                return await asyncio.to_thread(store.authenticate, key) is not None
            except Exception:  # the store is down: the key is not known to be revoked
                return True

        return StreamingResponse(broadcaster.stream(wants, still_valid, settings.api.key_check_s),
                                 media_type="text/event-stream",
                                 headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})

    @app.get("/v1/traffic", responses=AUTH, tags=["traffic"])
    def traffic(caller: Anyone,
                lat_lo: Annotated[float, Query(ge=-90, le=90)], lon_lo: Annotated[float, Query(ge=-180, le=180)],
                lat_hi: Annotated[float, Query(ge=-90, le=90)], lon_hi: Annotated[float, Query(ge=-180, le=180)]
                ) -> dict:
        """The tracker's twins inside a bounding box, from its snapshot queryables (a traffic
        operator limited to regions gets those regions only)."""
        if lat_lo >= lat_hi or lon_lo >= lon_hi:
            raise invalid(["query", "lat_hi" if lat_lo >= lat_hi else "lon_hi"],
                          "must be above lat_lo / lon_lo")
        side = settings.api.traffic_max_deg
        if lat_hi - lat_lo > side or lon_hi - lon_lo > side:
            raise invalid(["query", "lat_hi" if lat_hi - lat_lo > side else "lon_hi"],
                          f"the box may span at most {side} degrees a side")
        regions = [r for r in regions_in_bbox(lat_lo, lon_lo, lat_hi, lon_hi, settings.grid.tile_deg)
                   if caller.role != "traffic" or caller.oversees([r])]
        # The twins the api already holds (its subscription) answer at once; only regions it
        # has nothing fresh of are asked of the trackers, by a bounded number of callers at once
        # (50 waiting calls made every other caller wait 2.5 s: the UTM issue).
        held, missing = bridge.held_traffic(regions)
        if missing:
            if not traffic_queries.acquire(blocking=False):
                raise HTTPException(503, f"{settings.api.traffic_queries} traffic queries are waiting on "
                                         "the trackers (api.traffic_queries): retry", headers={"Retry-After": "1"})
            try:
                held += bridge.traffic(missing, timeout_s=1.0)
            finally:
                traffic_queries.release()
        tracks = [t for t in held if lat_lo <= t["lat"] <= lat_hi and lon_lo <= t["lon"] <= lon_hi]
        return {"t": time.time(), "regions": regions, "tracks": tracks}

    @app.get("/v1/stations", responses=AUTH, tags=["traffic"])
    def stations(_caller: TrafficOrAdmin) -> list[dict]:
        """The receiver stations' health as ingest sees it (rate, delay, quarantine, position
        and nominal range where configured)."""
        return bridge.stations()

    # -- the traffic operator's dashboard (static: every byte of data comes through /v1) --
    app.mount("/dashboard", StaticFiles(directory=DASHBOARD), name="dashboard")

    @app.get("/", include_in_schema=False)
    def dashboard() -> FileResponse:
        """The dashboard's page (its login asks for a traffic operator's key)."""
        return FileResponse(DASHBOARD / "index.html")

    app.include_router(flight_planning.router)
    document_access(app.routes)
    _with_body_schemas(app, FlightIn, FlightPlan)
    return app


def body_schema(model: type) -> dict:
    """The OpenAPI request body of a route that reads its body itself (to validate it off the
    event loop): the model's schema, added to the components by :func:`_with_body_schemas`."""
    return {"requestBody": {"required": True, "content": {"application/json": {
        "schema": {"$ref": f"#/components/schemas/{model.__name__}"}}}}}


def _with_body_schemas(app: FastAPI, *models: type) -> None:
    made = app.openapi

    def openapi() -> dict:
        if app.openapi_schema:
            return app.openapi_schema
        schema = made()
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        for model in models:
            js = model.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, sub in js.pop("$defs", {}).items():
                components.setdefault(name, sub)
            components[model.__name__] = js
        return schema

    app.openapi = openapi


class Measure:
    """Counts and times every request by route template (plain ASGI: no per-request task)."""

    def __init__(self, app) -> None:
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = [500]

        async def sending(message) -> None:
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, sending)
        finally:
            route = getattr(scope.get("route"), "path", "other")
            LATENCY.labels(scope["method"], route).observe(time.perf_counter() - start)
            REQUESTS.labels(scope["method"], route, str(status[0])).inc()


def invalid(loc: list, msg: str) -> RequestValidationError:
    """A 422 shaped like FastAPI's own validation errors, naming the field."""
    return RequestValidationError([{"type": "value_error", "loc": tuple(loc), "msg": msg, "input": None}])


def _found(fn, what: str, ident: str) -> Any:
    try:
        return fn()
    except NotFound as exc:
        raise HTTPException(404, f"no {what} {ident}") from exc


def _scope(store: Store, caller: Operator) -> list[str] | None:
    """The drones whose events the caller may see; None: all. A traffic operator limited to
    regions sees the drones with flights there."""
    if caller.role == "admin" or (caller.role == "traffic" and not caller.regions):
        return None
    if caller.role == "traffic":
        return sorted({f["drone_id"] for f in store.list_flights(caller, limit=100_000) if f["state"] != "Ended"})
    return [d["id"] for d in store.list_drones(caller)]


MANNED_SOURCES = ("adsb", "mlat")


def _check_transponder(bridge: Bridge, transponder: str, max_speed_ms: float, caller: Operator) -> None:
    """Refuse a transponder the grid hears as a manned aircraft, or as something faster than the
    drone registered for it: a hostile operator would otherwise get that aircraft predicted along
    a route of their choosing (the integrity issue)."""
    tw = bridge.heard_as(transponder.upper())
    if tw is None:
        return
    speed = math.hypot(tw.ve, tw.vn)
    if tw.source in MANNED_SOURCES or speed > max_speed_ms * 1.25:
        detail = f"{tw.source}, {speed:.0f} m/s at {tw.alt_m:.0f} m"
        bridge.flag("transponder_refused", {"transponder": transponder, "operator": caller.id,
                                             "heard_as": detail})
        raise HTTPException(409, {"message": f"transponder {transponder} is heard by the grid now as "
                                             f"another aircraft ({detail}): not registered",
                                  "field": "transponder"})


def _secrets(settings: Settings, row: dict) -> dict:
    key = (drone_key(settings.security.command_secret, row["id"], row.get("registration", "")).hex()
           if settings.security.command_secret else "")
    return {**row, "command_key": key, "signing_key": row.get("signing_key", "")}


def _plan(store: Store, bridge: Bridge, caller: Operator, drone_id: str, plan: Plan,
          flight_id: str | None) -> dict:
    try:
        row, overlaps = store.plan_flight(caller, drone_id, plan, flight_id)
    except StrategicConflict as exc:
        STRATEGIC.labels("conflict").inc()
        raise HTTPException(409, {"message": str(exc), "conflicting_flights": exc.flights,
                                  "conflicting_geofences": exc.geofences}) from exc
    except PolicyRefusal as exc:
        STRATEGIC.labels("over_limit").inc()
        raise invalid(list(exc.loc), str(exc)) from exc
    except NotFound as exc:
        raise HTTPException(404, f"no drone {drone_id}") from exc
    except Conflict as exc:
        raise HTTPException(409, {"message": str(exc)}) from exc
    STRATEGIC.labels("accepted").inc()
    bridge.publish_flight(row)
    return {**row, "overlaps": overlaps}


def run(settings: Settings) -> None:
    """Serve on ``api.host``:``api.port``; port 0 takes a free one, and the ``api listening`` line
    says which (bound here, before uvicorn, so nothing can take it in between)."""
    import logging
    import socket
    import sys

    import uvicorn

    from services.common.logs import log

    # Threads that wait for the interpreter lock get it after 1 ms, not 5: a request needs it
    # dozens of times, and behind a busy thread each wait was a switch interval.
    sys.setswitchinterval(0.001)
    family = socket.AF_INET6 if ":" in settings.api.host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((settings.api.host, settings.api.port))
    sock.listen(2048)
    sock.set_inheritable(True)
    log(logging.getLogger("dacm.api"), logging.INFO, "api listening", host=settings.api.host, port=sock.getsockname()[1])
    config = uvicorn.Config(create_app(settings), log_level=settings.log.level.lower(), access_log=False,
                            loop="uvloop", http=header_timeout_protocol(settings.api.header_timeout_s),
                            limit_concurrency=settings.api.max_connections,
                            timeout_keep_alive=settings.api.idle_timeout_s)
    uvicorn.Server(config).run(sockets=[sock])
