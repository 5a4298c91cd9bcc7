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

from api.store import Operator

ROLES = ("operator", "traffic", "admin")
FP_SCOPES = ("interuss.flight_planning.plan", "interuss.flight_planning.direct_automated_test")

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
        return op

    caller.roles = roles  # type: ignore[attr-defined]
    return caller


Anyone = Annotated[Operator, Depends(allow(*ROLES))]
OperatorOrAdmin = Annotated[Operator, Depends(allow("operator", "admin"))]
TrafficOrAdmin = Annotated[Operator, Depends(allow("traffic", "admin"))]
AdminOnly = Annotated[Operator, Depends(allow("admin"))]


class TokenVerifier:
    """RS256 JWTs as the InterUSS test authority issues them: ``exp`` and ``sub``
    required, ``aud`` checked when configured, one of :data:`FP_SCOPES` required."""

    def __init__(self, public_key_pem: str, audience: str = "") -> None:
        self.key = public_key_pem
        self.audience = audience

    @classmethod
    def from_file(cls, path: str, audience: str = "") -> TokenVerifier | None:
        return cls(Path(path).read_text(), audience) if path else None

    def verify(self, token: str) -> dict:
        import jwt

        try:
            claims = jwt.decode(token, self.key, algorithms=["RS256"],
                                audience=self.audience or None,
                                options={"require": ["exp", "sub"], "verify_aud": bool(self.audience)})
        except jwt.PyJWTError as exc:
            raise _unauthorized(f"invalid access token: {exc}") from exc
        scopes = str(claims.get("scope", "")).split()
        if not set(scopes) & set(FP_SCOPES):
            raise HTTPException(status.HTTP_403_FORBIDDEN,
                                f"token has none of the scopes {', '.join(FP_SCOPES)}")
        return claims


def fp_client(request: Request,
              creds: Annotated[HTTPAuthorizationCredentials | None, Depends(fp_bearer)]) -> dict:
    """The flight_planning caller's verified claims."""
    verifier: TokenVerifier | None = request.app.state.fp_verifier
    if verifier is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "the flight_planning interface is not configured")
    if creds is None:
        raise _unauthorized("missing bearer access token")
    return verifier.verify(creds.credentials)


fp_client.scopes = FP_SCOPES  # type: ignore[attr-defined]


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
