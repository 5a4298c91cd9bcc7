"""Who may call what: bearer API keys with roles, and RS256 JWTs for flight_planning.

Every route depends on :func:`allow` with the roles that may call it; the
roles are kept on the dependency so the route table can be checked (and is,
in ``tests/test_api_access.py``) and printed in the OpenAPI description.
A caller without a valid key gets 401; a valid caller of the wrong role 403;
an operator asking for another operator's drone or flight 404, never its data.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.routing import APIRoute
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from api.ratelimit import LIMITED, retry_after
from api.store import Operator

ROLES = ("operator", "traffic", "admin")
PLAN = "interuss.flight_planning.plan"
DIRECT = "interuss.flight_planning.direct_automated_test"
FP_SCOPES = (PLAN, DIRECT)

bearer = HTTPBearer(auto_error=False, description="API key from `dacm admin create-operator`")
fp_bearer = HTTPBearer(auto_error=False, scheme_name="Authority",
                       description="RS256 JWT from the test authority (flight_planning only)")


def _unauthorized(detail: str) -> HTTPException:
    return HTTPException(status.HTTP_401_UNAUTHORIZED, detail, headers={"WWW-Authenticate": "Bearer"})


def allow(*roles: str) -> Callable[..., Operator]:
    """A dependency admitting callers with a valid API key of one of ``roles``."""
    assert roles and set(roles) <= set(ROLES), roles

    def caller(request: Request,
               creds: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]) -> Operator:
        if creds is None:
            raise _unauthorized("missing bearer API key")
        op = request.app.state.store.authenticate(creds.credentials)
        if op is None:
            raise _unauthorized("invalid API key")
        if op.role not in roles:
            raise HTTPException(status.HTTP_403_FORBIDDEN,
                                f"role {op.role!r} may not call this; allowed: {', '.join(roles)}")
        limiter = getattr(request.app.state, "limiter", None)
        wait = limiter.take(op.id) if limiter is not None else 0.0
        if wait:
            LIMITED.labels(op.role).inc()
            raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS,
                                f"over this operator's rate (api.rate_per_s {limiter.rate:g}, burst "
                                f"api.rate_burst {limiter.burst:g}): retry after {wait:.2f} s",
                                headers={"Retry-After": retry_after(wait)})
        request.state.api_key = creds.credentials
        return op

    caller.roles = roles  # type: ignore[attr-defined]
    return caller


Anyone = Annotated[Operator, Depends(allow(*ROLES))]
OperatorOrAdmin = Annotated[Operator, Depends(allow("operator", "admin"))]
TrafficOrAdmin = Annotated[Operator, Depends(allow("traffic", "admin"))]
AdminOnly = Annotated[Operator, Depends(allow("admin"))]


class TokenVerifier:
    """RS256 JWTs as the InterUSS test authority issues them (flight_planning v0.6.0, security
    scheme ``Authority``): ``exp``, ``sub``, ``aud`` and ``iss`` required, the audience this
    api's host name (``api.fp_audience``) and the issuer the one it trusts (``api.fp_issuer``):
    with no audience configured any audience was accepted, and the issuer was not checked."""

    def __init__(self, public_key_pem: str, audience: str, issuer: str) -> None:
        if not audience or not issuer:
            raise ValueError("api.fp_audience and api.fp_issuer must be set with api.fp_public_key")
        self.key, self.audience, self.issuer = public_key_pem, audience, issuer

    @classmethod
    def from_file(cls, path: str, audience: str, issuer: str) -> TokenVerifier | None:
        return cls(Path(path).read_text(), audience, issuer) if path else None

    def verify(self, token: str, scopes: tuple[str, ...] = FP_SCOPES) -> dict:
        import jwt

        try:
            claims = jwt.decode(token, self.key, algorithms=["RS256"], audience=self.audience,
                                issuer=self.issuer, options={"require": ["exp", "sub", "aud", "iss"]})
        except jwt.PyJWTError as exc:
            raise _unauthorized(f"invalid access token: {exc}") from exc
        granted = str(claims.get("scope", "")).split()
        if not set(granted) & set(scopes):
            raise HTTPException(status.HTTP_403_FORBIDDEN,
                                f"this route needs one of the scopes {', '.join(scopes)}")
        return claims


def fp_client(*scopes: str) -> Callable[..., dict]:
    """A dependency admitting flight_planning callers whose token has one of ``scopes``."""
    assert scopes and set(scopes) <= set(FP_SCOPES), scopes

    def client(request: Request,
               creds: Annotated[HTTPAuthorizationCredentials | None, Depends(fp_bearer)]) -> dict:
        verifier: TokenVerifier | None = request.app.state.fp_verifier
        if verifier is None:
            raise HTTPException(status.HTTP_404_NOT_FOUND, "the flight_planning interface is not configured")
        if creds is None:
            raise _unauthorized("missing bearer access token")
        return verifier.verify(creds.credentials, scopes)

    client.scopes = scopes  # type: ignore[attr-defined]
    return client


def route_access(route: APIRoute) -> tuple[str, ...] | None:
    """The roles (or flight_planning scopes) a route admits; None for a public route."""
    stack = list(route.dependant.dependencies)
    while stack:
        dep = stack.pop()
        roles = getattr(dep.call, "roles", None) or getattr(dep.call, "scopes", None)
        if roles:
            return tuple(roles)
        stack.extend(dep.dependencies)
    return None


def document_access(routes: list) -> None:
    """Prefix every route's OpenAPI description with who may call it."""
    for route in routes:
        if isinstance(route, APIRoute):
            who = route_access(route)
            text = f"**Who may call:** {', '.join(who) if who else 'anyone'}."
            route.description = f"{text}\n\n{route.description or ''}".strip()
