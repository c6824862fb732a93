"""Dependencies shared by the routers: the session, and the operator check."""

from __future__ import annotations

from fastapi import Request

from server.session import Session


def get_session(request: Request) -> Session:
    """The one session this server fronts."""
    return request.app.state.session


def require_operator(request: Request) -> None:
    """Guards every mutating route; the app's ``state.authorize`` decides (open by default)."""
    authorize = getattr(request.app.state, "authorize", None)
    if authorize is not None:
        authorize(request)
