"""Who may do what: operator (write) and viewer (stream, read) tokens, origin checks.

- With no token configured the service binds to loopback only (settings.effective_host)
  and everyone on this machine is an operator.
- With tokens, every API call and WebSocket needs one: the operator token allows
  everything, the viewer token streaming and reading. A token travels as
  ``Authorization: Bearer T``, an ``X-Andon-Token`` header, or ``?token=T`` in the URL
  (browsers cannot set WebSocket headers). Tokens are compared in constant time.
- Cross-site requests are refused: a request that changes something, and every WebSocket,
  whose ``Origin`` header is present must come from the service's own origin or one listed
  in ``ANDON_CORS_ORIGINS`` (CORS is closed by default). Without this a web page open in
  the operator's browser could edit the lights of a token-less loopback service.
"""

from __future__ import annotations

import hmac
from collections.abc import Mapping
from typing import Literal
from urllib.parse import urlsplit

from fastapi import HTTPException, Request
from starlette.websockets import WebSocket

from andon.server.settings import Settings

Role = Literal["operator", "viewer"]
UNSAFE_METHODS = {"POST", "PUT", "PATCH", "DELETE"}


def _same(a: str, b: str) -> bool:
    return hmac.compare_digest(a.encode(), b.encode())


def token_of(headers: Mapping[str, str], query: Mapping[str, str]) -> str | None:
    """The token a request carries, or None."""
    auth = headers.get("authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip() or None
    return headers.get("x-andon-token") or query.get("token") or None


class Guard:
    """Token and origin checks for one service."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings

    def role_of(self, token: str | None) -> Role | None:
        """The role a token grants (operator for everyone without configured tokens)."""
        s = self.settings
        if not s.auth_enabled:
            return "operator"
        if token is None:
            return None
        if s.operator_token and _same(token, s.operator_token):
            return "operator"
        if s.viewer_token and _same(token, s.viewer_token):
            return "viewer"
        return None

    def allows(self, token: str | None, need: Role) -> bool:
        role = self.role_of(token)
        return role == "operator" or (role == "viewer" and need == "viewer")

    def origin_allowed(self, origin: str | None, host: str | None) -> bool:
        """True for no Origin (not a browser), the service's own origin, or a listed one."""
        if not origin:
            return True
        allowed = self.settings.cors_origins
        if "*" in allowed or origin in allowed:
            return True
        return host is not None and urlsplit(origin).netloc.lower() == host.lower()

    def describe(self) -> str:
        s = self.settings
        if not s.auth_enabled:
            return "none (loopback only)"
        kinds = [k for k, v in (("operator", s.operator_token), ("viewer", s.viewer_token)) if v]
        return "tokens: " + ", ".join(kinds)


def _guard(request: Request | WebSocket) -> Guard:
    guard: Guard = request.app.state.guard
    return guard


def _check(request: Request, need: Role) -> None:
    guard = _guard(request)
    if request.method in UNSAFE_METHODS and not guard.origin_allowed(
        request.headers.get("origin"), request.headers.get("host")
    ):
        raise HTTPException(
            403,
            f"expected a request from this service's origin, got Origin "
            f"{request.headers.get('origin')!r} (cross-site requests are refused)",
        )
    token = token_of(request.headers, request.query_params)
    if not guard.allows(token, need):
        if guard.role_of(token) is None:
            raise HTTPException(
                401,
                "expected a valid token (Authorization: Bearer ..., X-Andon-Token or ?token=), "
                + ("got none" if token is None else "got an unknown one"),
                headers={"WWW-Authenticate": "Bearer"},
            )
        raise HTTPException(403, "expected the operator token, got the viewer token")


def require_viewer(request: Request) -> None:
    """FastAPI dependency: a viewer or operator may read."""
    _check(request, "viewer")


def require_operator(request: Request) -> None:
    """FastAPI dependency: only an operator may change things."""
    _check(request, "operator")


def origin_refusal(websocket: WebSocket) -> str | None:
    """Why a WebSocket's origin is refused (None when allowed)."""
    guard = _guard(websocket)
    origin = websocket.headers.get("origin")
    if not guard.origin_allowed(origin, websocket.headers.get("host")):
        return f"expected a connection from this service's origin, got origin {origin!r}"
    return None


def token_refusal(websocket: WebSocket, need: Role, token: str | None = None) -> str | None:
    """Why a WebSocket's token does not allow `need` (None when it does). `token` given
    overrides the one in the URL or headers."""
    guard = _guard(websocket)
    tok = token or token_of(websocket.headers, websocket.query_params)
    if guard.allows(tok, need):
        return None
    if guard.role_of(tok) is None:
        return "expected a valid token, got " + ("none" if tok is None else "an unknown one")
    return f"expected the {need} token, got the viewer token"
