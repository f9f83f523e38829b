"""One error taxonomy: every failure a client sees is ``{"error": {"code", "message", "request_id"}}``.

Statuses are decided here and nowhere else.
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from app.errors import UserError

log = logging.getLogger("simplace.api")


class ApiError(UserError):
    """An error with an HTTP status, raised by the web layer itself."""

    def __init__(self, status: int, code: str, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.headers = headers or {}


#: nginx's status for a request whose client went away before the answer (no HTTP client ever sees it).
CLIENT_CLOSED = 499


class ClientGone(ApiError):
    """The client hung up before its request was read: its doing, logged and counted as such."""

    def __init__(self) -> None:
        super().__init__(CLIENT_CLOSED, "client_closed", "the client closed the connection before the body was sent")


#: Statuses of the lower layers' error codes (anything not listed is a 400).
STATUS_BY_CODE: dict[str, int] = {
    "unsupported_format": 415,
    "too_many_pixels": 413,
    "too_small": 422,
    "corrupt": 400,
    "engine_error": 422,
    "invalid_array": 422,
    "index_error": 503,
    "model_error": 503,
    "weights_error": 503,
}


def error_body(code: str, message: str, request_id: str | None) -> dict[str, Any]:
    return {"error": {"code": code, "message": message, "request_id": request_id}}


def _rid(request: Request) -> str | None:
    return getattr(request.state, "request_id", None)


def install(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def _api(request: Request, exc: ApiError) -> JSONResponse:
        return JSONResponse(error_body(exc.code, str(exc), _rid(request)), exc.status, headers=exc.headers)

    @app.exception_handler(UserError)
    async def _user(request: Request, exc: UserError) -> JSONResponse:
        code = getattr(exc, "code", "bad_request")
        return JSONResponse(error_body(code, str(exc), _rid(request)), STATUS_BY_CODE.get(code, 400))

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        parts = []
        for e in exc.errors():
            where = ".".join(str(x) for x in e.get("loc", ()) if x not in ("query", "body"))
            parts.append(f"{where}: {e.get('msg')}")
        return JSONResponse(error_body("invalid_parameter", "; ".join(parts), _rid(request)), 422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        msg = str(exc.detail) if exc.detail else code
        if exc.status_code == 404 and msg == "Not Found":
            msg = f"no such endpoint: {request.url.path}; see /openapi.json for the API"
        return JSONResponse(
            error_body(code, msg, _rid(request)), exc.status_code, headers=getattr(exc, "headers", None)
        )

    @app.exception_handler(Exception)
    async def _bug(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error", extra={"request_id": _rid(request)})
        return JSONResponse(
            error_body("internal_error", "the server failed on this request; it was logged", _rid(request)), 500
        )
