"""The HTTP/1.1 protocol ``simplace serve`` runs: uvicorn's h11 implementation with the limits it lacks.

uvicorn bounds a request head's size only with h11 (``h11_max_incomplete_event_size``; its httptools
protocol has no limit at all), closes idle kept-alive connections, and has no deadline for a head that
arrives slowly nor a cap on open connections. This subclass adds those two and answers each refusal
in the API's error format:

- a connection must deliver a whole request head within ``HEADER_TIMEOUT_S`` of opening, or of its
  previous answer, while no request of it is being served; otherwise it is closed (408 where part of a
  head came);
- a head larger than ``MAX_HEADER_BYTES`` gets 431 and the connection is closed;
- beyond ``MAX_CONNECTIONS`` open connections a new one gets 503 and is closed.

A body's deadline is the application's (``BODY_TIMEOUT_S``, 408), since only it knows when it reads one.
The limits are read from the ``SIMPLACE_*`` settings, in each worker process.
"""

from __future__ import annotations

import asyncio
import json
from typing import Any, ClassVar

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from app.settings import Settings

#: h11's own bound on an incomplete head when uvicorn passes none.
H11_DEFAULT_HEAD_BYTES = 16 * 1024
#: The uvicorn ``http`` setting that selects this protocol.
PROTOCOL = "app.api.protocol:GuardedH11Protocol"


def raw_response(status: int, reason: str, code: str, message: str, extra: dict[str, str] | None = None) -> bytes:
    """A whole HTTP/1.1 answer in the API's error format that closes the connection (written past h11,
    for refusals made before or instead of a request)."""
    body = json.dumps({"error": {"code": code, "message": message, "request_id": None}}).encode()
    headers = {
        "content-type": "application/json",
        "content-length": str(len(body)),
        "connection": "close",
        **(extra or {}),
    }
    head = f"HTTP/1.1 {status} {reason}\r\n" + "".join(f"{k}: {v}\r\n" for k, v in headers.items()) + "\r\n"
    return head.encode("latin-1") + body


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a head deadline, a connection cap and the API's answers to refusals."""

    _settings: ClassVar[Settings | None] = None

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._head_timer: asyncio.TimerHandle | None = None
        s = self.settings()
        self.header_timeout_s = s.header_timeout_s
        self.max_connections = s.max_connections
        self.retry_after_s = s.retry_after_s

    @classmethod
    def settings(cls) -> Settings:
        if cls._settings is None:
            cls._settings = Settings()
        return cls._settings

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        if len(self.connections) > self.max_connections:
            transport.write(
                raw_response(
                    503,
                    "Service Unavailable",
                    "too_many_connections",
                    f"the server holds {self.max_connections} connections already; retry on a kept-alive one",
                    {"retry-after": str(self.retry_after_s)},
                )
            )
            transport.close()
            return
        self._arm_head_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm_head_timer()
        super().connection_lost(exc)

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if not self.transport.is_closing():
            self._arm_head_timer()  # the next head gets the whole deadline

    def send_400_response(self, msg: str) -> None:
        # h11 refused the bytes: a head that outgrew its limit is a 431, anything else malformed a 400
        limit = self.config.h11_max_incomplete_event_size or H11_DEFAULT_HEAD_BYTES
        if len(self.conn.trailing_data[0]) > limit:
            out = raw_response(
                431,
                "Request Header Fields Too Large",
                "headers_too_large",
                f"the request line and headers exceed {limit} bytes: send fewer or shorter headers",
            )
        else:
            out = raw_response(400, "Bad Request", "bad_request", "the request is not valid HTTP/1.1")
        self.transport.write(out)
        self.transport.close()

    def _arm_head_timer(self) -> None:
        self._disarm_head_timer()
        self._head_timer = self.loop.call_later(self.header_timeout_s, self._head_timeout)

    def _disarm_head_timer(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_timeout(self) -> None:
        self._head_timer = None
        if self.transport.is_closing():
            return
        if self.cycle is not None and not self.cycle.response_complete:
            return  # a request is being served: its body deadline is the application's
        if self.conn.their_state is h11.IDLE and self.conn.trailing_data[0]:
            self.transport.write(
                raw_response(
                    408,
                    "Request Timeout",
                    "header_timeout",
                    f"the request headers did not arrive within {self.header_timeout_s:g} s",
                )
            )
        self.transport.close()
