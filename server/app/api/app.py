"""The FastAPI application: one router per resource over the one session.

Safety nets in front of every route: request bodies over :data:`MAX_BODY_BYTES` are
refused with 413 before any parsing (:class:`BodyLimit`), mutating routes pass the
operator check (:mod:`server.app.auth`), and every error is a JSON ``{"error": ...}``.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.app.api import (
    routes_export,
    routes_landmarks,
    routes_params,
    routes_recordings,
    routes_session,
)
from server.app.api.limits import DownloadLimiter
from server.app.auth import OperatorAuthError, TokenGuard
from server.app.recordings import RecordingManager, RecordingNameError
from server.app.session import Session, SessionError
from server.io.recording import RecordingError


def _field_errors(exc: ValidationError | RequestValidationError) -> list[dict]:
    return [
        {"field": ".".join(str(p) for p in e["loc"] if p != "body"), "message": e["msg"]}
        for e in exc.errors()
    ]


#: The largest request body accepted [bytes]; every valid body is far below (< 4 KB).
MAX_BODY_BYTES = 64 * 1024


class BodyLimit:
    """ASGI middleware: a request body over ``limit`` bytes gets 413 before the route runs.

    A declared ``Content-Length`` over the limit is refused at once; a chunked body is read
    up to the limit and refused as soon as it exceeds it (never buffered past it).
    """

    def __init__(self, app: ASGIApp, limit: int = MAX_BODY_BYTES) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None:
            try:
                too_big = int(declared) > self.limit
            except ValueError:
                await _reject(send, 400, "Content-Length is not a number")
                return
            if too_big:
                await self._too_big(send)
                return
        messages: list[Message] = []
        size = 0
        while True:
            message = await receive()
            messages.append(message)
            if message["type"] != "http.request":
                break
            size += len(message.get("body", b""))
            if size > self.limit:
                await self._too_big(send)
                return
            if not message.get("more_body", False):
                break

        async def replay() -> Message:
            return messages.pop(0) if messages else await receive()

        await self.app(scope, replay, send)

    async def _too_big(self, send: Send) -> None:
        await _reject(send, 413, f"request body over {self.limit} bytes: refused")


async def _reject(send: Send, status: int, error: str) -> None:
    response = JSONResponse({"error": error}, status_code=status, headers={"Connection": "close"})
    await send({"type": "http.response.start", "status": status, "headers": response.raw_headers})
    await send({"type": "http.response.body", "body": response.body})


def create_app(
    session: Session,
    recordings: RecordingManager | None = None,
    guard: TokenGuard | None = None,
) -> FastAPI:
    """The REST API over ``session`` (OpenAPI docs at /docs); ``recordings`` records it
    (default: a manager on the ``recordings`` folder); ``guard`` (default: open) decides
    who may call the mutating routes, see :mod:`server.app.auth`."""
    app = FastAPI(
        title="robotino-slam",
        summary="Live 3D mapping for the Festo Robotino: session control, parameters, map.",
    )
    app.add_middleware(BodyLimit, limit=MAX_BODY_BYTES)
    app.state.session = session
    app.state.guard = guard or TokenGuard(None)
    if app.state.guard.required:
        app.state.authorize = app.state.guard.authorize
    app.state.downloads = DownloadLimiter()  # map and trajectory downloads per client
    app.state.recordings = recordings or RecordingManager(session, Path("recordings"))
    for module in (
        routes_session,
        routes_params,
        routes_export,
        routes_recordings,
        routes_landmarks,
    ):
        app.include_router(module.router)

    @app.exception_handler(OperatorAuthError)
    async def _not_operator(_: Request, exc: OperatorAuthError) -> JSONResponse:
        headers = {"WWW-Authenticate": 'Bearer realm="robotino-slam"'} if exc.status == 401 else {}
        return JSONResponse({"error": exc.message}, status_code=exc.status, headers=headers)

    @app.exception_handler(SessionError)
    async def _session_error(_: Request, exc: SessionError) -> JSONResponse:
        return JSONResponse({"error": str(exc)}, status_code=409)

    @app.exception_handler(RecordingNameError)
    async def _bad_name(_: Request, exc: RecordingNameError) -> JSONResponse:
        return JSONResponse({"error": str(exc)}, status_code=422)

    @app.exception_handler(RecordingError)
    async def _recording_error(_: Request, exc: RecordingError) -> JSONResponse:
        return JSONResponse({"error": str(exc)}, status_code=409)

    @app.exception_handler(ValidationError)
    async def _invalid_params(_: Request, exc: ValidationError) -> JSONResponse:
        errors = _field_errors(exc)
        names = ", ".join(e["field"] for e in errors)
        return JSONResponse(
            {"error": f"invalid value for {names}; nothing was applied", "fields": errors},
            status_code=422,
        )

    @app.exception_handler(RequestValidationError)
    async def _invalid_request(_: Request, exc: RequestValidationError) -> JSONResponse:
        errors = _field_errors(exc)
        names = ", ".join(e["field"] or "body" for e in errors)
        return JSONResponse(
            {"error": f"invalid request: {names}", "fields": errors}, status_code=422
        )

    return app
