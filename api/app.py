"""``dacm api``: REST for operators (FastAPI), sqlite behind it, the registry on zenoh."""

from __future__ import annotations

from contextlib import asynccontextmanager
from typing import Annotated

from fastapi import Depends, FastAPI, HTTPException, Query, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from prometheus_client import Counter, make_asgi_app

from api.bridge import Bridge
from api.models import (
    DroneCreated,
    DroneIn,
    DroneOut,
    FlightIn,
    FlightOut,
    FlightStateIn,
)
from api.store import Conflict, NotFound, Operator, Store
from services.common.auth import drone_key
from services.common.config import Settings

FLIGHT_TRANSITIONS: dict[str, set[str]] = {
    "Accepted": {"Activated", "Ended"},
    "Activated": {"Nonconforming", "Contingent", "Ended"},
    "Nonconforming": {"Activated", "Contingent", "Ended"},
    "Contingent": {"Ended"},
    "Ended": set(),
}

bearer = HTTPBearer(auto_error=False)
REQUESTS = Counter("dacm_api_requests_total", "REST requests", ["method", "status"])


def current_operator(request: Request,
                     creds: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]
                     ) -> Operator:
    """The caller, from a bearer API key; 401 without a valid one."""
    if creds is None or creds.scheme.lower() != "bearer":
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing bearer API key",
                            headers={"WWW-Authenticate": "Bearer"})
    op = request.app.state.store.authenticate(creds.credentials)
    if op is None:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "invalid API key",
                            headers={"WWW-Authenticate": "Bearer"})
    return op


Caller = Annotated[Operator, Depends(current_operator)]


def create_app(settings: Settings, with_bridge: bool = True) -> FastAPI:
    store = Store(settings.api.db_path)
    bridge = Bridge(settings, store)

    @asynccontextmanager
    async def lifespan(_app: FastAPI):
        if with_bridge:
            bridge.start()
        try:
            yield
        finally:
            if with_bridge:
                bridge.close()

    app = FastAPI(title="DACM grid service", version="0.1.0", lifespan=lifespan,
                  description="Drone operators register drones and flights; DACM protects them.")
    app.state.store = store
    app.state.bridge = bridge
    app.mount("/metrics", make_asgi_app())

    @app.middleware("http")
    async def count_requests(request: Request, call_next):
        response = await call_next(request)
        REQUESTS.labels(request.method, str(response.status_code)).inc()
        return response

    @app.get("/v1/health", tags=["ops"])
    def health() -> dict:
        """Anyone: liveness of the api and its store."""
        store.conn().execute("SELECT 1")
        return {"status": "ok", "zenoh": bridge.session is not None}

    @app.post("/v1/drones", status_code=201, response_model=DroneCreated, tags=["drones"])
    def create_drone(body: DroneIn, caller: Caller) -> dict:
        """Operators and admins: register a drone owned by the caller."""
        if caller.role == "traffic":
            raise HTTPException(403, "traffic operators do not own drones")
        try:
            row = store.create_drone(caller, body.model_dump())
        except Conflict as exc:
            raise HTTPException(409, str(exc)) from exc
        bridge.publish_drone(row)
        return {**row, "command_key": _command_key(settings, row["id"])}

    @app.get("/v1/drones", response_model=list[DroneOut], tags=["drones"])
    def list_drones(caller: Caller) -> list[dict]:
        """Operators: their own drones; traffic operators and admins: all."""
        return store.list_drones(caller)

    @app.get("/v1/drones/{drone_id}", response_model=DroneOut, tags=["drones"])
    def get_drone(drone_id: str, caller: Caller) -> dict:
        """The owner, traffic operators and admins."""
        try:
            return store.get_drone(drone_id, caller)
        except NotFound as exc:
            raise HTTPException(404, f"no drone {drone_id}") from exc

    @app.delete("/v1/drones/{drone_id}", status_code=204, tags=["drones"])
    def delete_drone(drone_id: str, caller: Caller) -> None:
        """The owner and admins."""
        try:
            store.delete_drone(drone_id, caller)
        except NotFound as exc:
            raise HTTPException(404, f"no drone {drone_id}") from exc
        bridge.delete_drone(drone_id)

    @app.post("/v1/flights", status_code=201, response_model=FlightOut, tags=["flights"])
    def create_flight(body: FlightIn, caller: Caller) -> dict:
        """The drone's owner: submit a flight along route waypoints."""
        try:
            row = store.create_flight(caller, body.drone_id, [w.model_dump() for w in body.route],
                                      body.speed_ms, body.state)
        except NotFound as exc:
            raise HTTPException(404, f"no drone {body.drone_id}") from exc
        bridge.publish_flight(row)
        return row

    @app.get("/v1/flights", response_model=list[FlightOut], tags=["flights"])
    def list_flights(caller: Caller) -> list[dict]:
        """Operators: their own flights; traffic operators and admins: all."""
        return store.list_flights(caller)

    @app.get("/v1/flights/{flight_id}", response_model=FlightOut, tags=["flights"])
    def get_flight(flight_id: str, caller: Caller) -> dict:
        try:
            return store.get_flight(flight_id, caller)
        except NotFound as exc:
            raise HTTPException(404, f"no flight {flight_id}") from exc

    @app.put("/v1/flights/{flight_id}/state", response_model=FlightOut, tags=["flights"])
    def set_flight_state(flight_id: str, body: FlightStateIn, caller: Caller) -> dict:
        """The owner: Accepted -> Activated -> (Nonconforming | Contingent) -> Ended."""
        try:
            row = store.set_flight_state(flight_id, caller, body.state, FLIGHT_TRANSITIONS)
        except NotFound as exc:
            raise HTTPException(404, f"no flight {flight_id}") from exc
        except Conflict as exc:
            raise HTTPException(409, str(exc)) from exc
        bridge.publish_flight(row)
        return row

    @app.get("/v1/alerts", tags=["events"])
    def list_alerts(caller: Caller, limit: Annotated[int, Query(ge=1, le=1000)] = 100) -> list[dict]:
        """Alerts of the caller's drones (all drones for traffic operators and admins)."""
        return _events(store, caller, "alert", limit)

    @app.get("/v1/commands", tags=["events"])
    def list_commands(caller: Caller, limit: Annotated[int, Query(ge=1, le=1000)] = 100) -> list[dict]:
        """Commands sent to the caller's drones, and their results."""
        return _events(store, caller, "cmd", limit) + _events(store, caller, "cmd_ack", limit)

    return app


def _events(store: Store, caller: Operator, kind: str, limit: int) -> list[dict]:
    drones = None if caller.role in ("traffic", "admin") else [d["id"] for d in store.list_drones(caller)]
    return [{"seq": r["seq"], "t": r["t"], "kind": r["kind"], **r["body"]}
            for r in store.audit(kind, drones, limit)]


def _command_key(settings: Settings, drone_id: str) -> str:
    if not settings.security.command_secret:
        return ""
    return drone_key(settings.security.command_secret, drone_id).hex()


def run(settings: Settings) -> None:
    import uvicorn

    uvicorn.run(create_app(settings), host=settings.api.host, port=settings.api.port,
                log_level=settings.log.level.lower(), access_log=False)

