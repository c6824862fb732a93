"""The FastAPI application: one router per resource over the one session.

Safety nets in front of every route: request bodies over :data:`MAX_BODY_BYTES` are
refused with 413 before any parsing (:class:`BodyLimit`), mutating routes and the map
reads pass the operator check (:mod:`server.app.auth`), and every error, whatever its
status (400, 401, 403, 404, 405, 409, 413, 422, 429, 500), is one JSON shape
``{"error": "...", "fields": [{"field", "message"}, ...]}`` (:class:`ErrorBody`; a
malformed JSON body is named by its line and column, not as a field).

The API docs (``/docs``) are Swagger UI from the installed ``swagger-ui-bundle-v2``
package, served under :data:`DOCS_ASSETS`: they open on a robot network without internet.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from swagger_ui_bundle import swagger_ui_path

from server.app.api import (
    routes_export,
    routes_landmarks,
    routes_params,
    routes_recordings,
    routes_session,
)
from server.app.api.deps import require_operator
from server.app.api.limits import DownloadLimiter
from server.app.api.models import ErrorBody, error_response
from server.app.auth import OperatorAuthError, TokenGuard
from server.app.recordings import RecordingManager, RecordingNameError
from server.app.session import Session, SessionError
from server.io.recording import RecordingError

#: Where the Swagger UI assets of /docs are served from (the installed package's folder).
DOCS_ASSETS = "/docs-assets"


def _field_errors(exc: ValidationError | RequestValidationError) -> list[dict[str, str]]:
    """One entry per field at fault; a cross-field error (:func:`server.core.params.
    cross_field`) names each of its fields."""
    out = []
    for e in exc.errors():
        where = [str(p) for p in e["loc"] if p != "body"]
        names = (e.get("ctx") or {}).get("fields") if e["type"] == "cross_field" else None
        for name in names or [None]:
            out.append({"field": ".".join([*where, name] if name else where), "message": e["msg"]})
    return out


def _malformed_json(exc: RequestValidationError) -> str | None:
    """The error for a body that is not JSON ("malformed JSON at line L column C: why",
    from the parser's character offset), else None."""
    for e in exc.errors():
        if e["type"] == "json_invalid":
            doc = exc.body if isinstance(exc.body, str) else ""
            pos = e["loc"][-1] if isinstance(e["loc"][-1], int) else 0
            line = doc.count("\n", 0, pos) + 1
            column = pos - (doc.rfind("\n", 0, pos) + 1) + 1
            why = (e.get("ctx") or {}).get("error", "not JSON")
            return f"malformed JSON at line {line} column {column}: {why}"
    return None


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
    response = error_response(status, error, headers={"Connection": "close"})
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
        docs_url=None,
        redoc_url=None,
        responses={
            code: {"model": ErrorBody, "description": what}
            for code, what in (
                (401, "no operator token"),
                (403, "wrong operator token"),
                (422, "invalid input: each field named"),
                (429, "too many wrong tokens from this client"),
            )
        },
    )
    app.add_middleware(BodyLimit, limit=MAX_BODY_BYTES)
    app.state.session = session
    app.state.guard = guard or TokenGuard(None)
    if app.state.guard.required:
        app.state.authorize = app.state.guard.authorize
    app.state.downloads = DownloadLimiter()  # map and trajectory downloads per client
    app.state.recordings = recordings or RecordingManager(session, Path("recordings"))
    # the map reads need the token too in token mode (status and watching stay open)
    reads = [Depends(require_operator)]
    for module, dependencies in (
        (routes_session, []),
        (routes_params, []),
        (routes_export, reads),
        (routes_recordings, []),
        (routes_landmarks, reads),
    ):
        app.include_router(module.router, dependencies=dependencies)
    _serve_docs(app)

    @app.exception_handler(OperatorAuthError)
    async def _not_operator(_: Request, exc: OperatorAuthError) -> JSONResponse:
        headers = {}
        if exc.status == 401:
            headers["WWW-Authenticate"] = 'Bearer realm="robotino-slam"'
        if exc.retry_after_s is not None:
            headers["Retry-After"] = str(exc.retry_after_s)
        return error_response(exc.status, exc.message, headers=headers)

    @app.exception_handler(SessionError)
    async def _session_error(_: Request, exc: SessionError) -> JSONResponse:
        return error_response(409, str(exc))

    @app.exception_handler(RecordingNameError)
    async def _bad_name(_: Request, exc: RecordingNameError) -> JSONResponse:
        return error_response(422, str(exc), [{"field": "name", "message": str(exc)}])

    @app.exception_handler(RecordingError)
    async def _recording_error(_: Request, exc: RecordingError) -> JSONResponse:
        return error_response(409, str(exc))

    @app.exception_handler(ValidationError)
    async def _invalid_params(_: Request, exc: ValidationError) -> JSONResponse:
        errors = _field_errors(exc)
        names = ", ".join(dict.fromkeys(e["field"] for e in errors))
        return error_response(422, f"invalid value for {names}; nothing was applied", errors)

    @app.exception_handler(RequestValidationError)
    async def _invalid_request(_: Request, exc: RequestValidationError) -> JSONResponse:
        malformed = _malformed_json(exc)
        if malformed is not None:
            return error_response(400, malformed)
        errors = _field_errors(exc)
        names = ", ".join(dict.fromkeys(e["field"] or "body" for e in errors))
        return error_response(422, f"invalid request: {names}", errors)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        what = {404: f"no such path: {request.url.path}"}.get(exc.status_code, str(exc.detail))
        if exc.status_code == 405:
            what = f"{request.method} is not allowed on {request.url.path}"
        return error_response(exc.status_code, what, headers=exc.headers)

    @app.exception_handler(Exception)
    async def _server_error(_: Request, exc: Exception) -> JSONResponse:
        return error_response(500, f"internal error: {type(exc).__name__}: {exc}")

    return app


def _serve_docs(app: FastAPI) -> None:
    """Swagger UI at /docs from the installed package's assets (no CDN)."""
    app.mount(DOCS_ASSETS, StaticFiles(directory=swagger_ui_path), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    async def docs() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{app.title} - API docs",
            swagger_js_url=f"{DOCS_ASSETS}/swagger-ui-bundle.js",
            swagger_css_url=f"{DOCS_ASSETS}/swagger-ui.css",
            swagger_favicon_url=f"{DOCS_ASSETS}/favicon-32x32.png",
            swagger_ui_parameters={"validatorUrl": None},  # no badge from an outside validator
        )
