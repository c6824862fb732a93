"""The FastAPI application: one router per resource over the one session."""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError

from server.api import (
    routes_export,
    routes_landmarks,
    routes_params,
    routes_recordings,
    routes_session,
)
from server.recording import RecordingError
from server.recordings import RecordingManager, RecordingNameError
from server.session import Session, SessionError


def _field_errors(exc: ValidationError | RequestValidationError) -> list[dict]:
    return [
        {"field": ".".join(str(p) for p in e["loc"] if p != "body"), "message": e["msg"]}
        for e in exc.errors()
    ]


def create_app(session: Session, recordings: RecordingManager | None = None) -> FastAPI:
    """The REST API over ``session`` (OpenAPI docs at /docs); ``recordings`` records it
    (default: a manager on the ``recordings`` folder)."""
    app = FastAPI(
        title="robotino-slam",
        summary="Live 3D mapping for the Festo Robotino: session control, parameters, map.",
    )
    app.state.session = session
    app.state.recordings = recordings or RecordingManager(session, Path("recordings"))
    for module in (
        routes_session,
        routes_params,
        routes_export,
        routes_recordings,
        routes_landmarks,
    ):
        app.include_router(module.router)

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
