"""Dependencies shared by the routers: the session, and the operator (token) check.

Both are ``async``: they do no I/O and never block, so they run on the event loop and an
operator command never queues for a worker thread behind a crowd of readers.
"""

from __future__ import annotations

from fastapi import Request

from server.app.session import Session


async def get_session(request: Request) -> Session:
    """The one session this server fronts."""
    return request.app.state.session


async def require_operator(request: Request) -> None:
    """Guards every mutating route, and the map reads (map, trajectory, landmarks, exports:
    their routers are included with it); the app's ``state.authorize`` decides (open by
    default, see :mod:`server.app.auth`)."""
    authorize = getattr(request.app.state, "authorize", None)
    if authorize is not None:
        authorize(request)
