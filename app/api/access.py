"""Who may call, and how much at once: the API keys, admission to the compute pool, and the body budget.

The service's gatekeeping in one place, apart from what it guards (engine, pool, results cache), so that
each rule is small enough to test on its own. Counts are kept under one lock; nothing here blocks.
"""

from __future__ import annotations

import hashlib
import hmac
import threading
from collections.abc import Callable

from app.api.errors import ApiError

#: What a key may do: ``segment`` (POST /segment and everything that reads answers, references and the index:
#: what every key could do before scopes), ``ingest`` (POST /references and looking proposals up).
SCOPES = ("segment", "ingest")
DEFAULT_SCOPES = frozenset({"segment"})


def parse_key(entry: str) -> tuple[str, frozenset[str]]:
    """``KEY`` (scope segment) or ``KEY:scope[+scope]`` -> (key, scopes). A key holding a colon is read whole
    unless what follows its last colon names scopes only."""
    key, sep, tail = entry.rpartition(":")
    scopes = frozenset(tail.split("+")) if sep else frozenset()
    if sep and key and scopes <= set(SCOPES):
        return key, scopes
    return entry, DEFAULT_SCOPES


class Keys:
    """The configured API keys, kept only as SHA-256 digests and compared in constant time, each with its scopes."""

    def __init__(self, keys: list[str], required: bool = True) -> None:
        self.required = required
        parsed = [parse_key(k) for k in keys]
        self._digests = [(hashlib.sha256(k.encode()).digest(), scopes) for k, scopes in parsed]

    def key_id(self, token: str | None, scope: str = "segment") -> str:
        """The caller's key id (a short hash of the key) if ``token`` is a configured key allowed ``scope``;
        401 for no key or an unknown one, 403 for a key without that scope."""
        if not self.required:
            return "anonymous"
        if not token:
            raise ApiError(
                401,
                "unauthorized",
                "send `Authorization: Bearer <API key>`",
                {"WWW-Authenticate": 'Bearer realm="simplace"'},
            )
        digest = hashlib.sha256(token.encode()).digest()
        found: frozenset[str] | None = None
        for d, scopes in self._digests:  # no early exit: the time does not depend on which key matched
            if hmac.compare_digest(d, digest):
                found = scopes
        if found is None:
            raise ApiError(
                401,
                "unauthorized",
                "the API key is not valid",
                {"WWW-Authenticate": 'Bearer realm="simplace", error="invalid_token"'},
            )
        if scope not in found:
            raise ApiError(
                403,
                "forbidden",
                f"this API key may {' and '.join(sorted(found))}, not {scope}: ask for a key with the {scope} scope "
                f"(SIMPLACE_API_KEYS entries KEY:{scope} or KEY:segment+ingest)",
            )
        return digest.hex()[:16]


class Admission:
    """The bounded compute pool's admission (MAX_CONCURRENCY + MAX_QUEUE) and the body budget
    (MAX_BUFFERED_BYTES). ``refused(reason)`` is told of every refusal, for the metrics."""

    def __init__(
        self,
        slots: int,
        body_budget: int,
        retry_after_s: int,
        refused: Callable[[str], None] = lambda reason: None,
    ) -> None:
        self.slots = slots
        self.body_budget = body_budget
        self.retry_after_s = retry_after_s
        self._refused = refused
        self._lock = threading.Lock()
        self.pending = 0
        self.body_bytes = 0
        self.draining = False

    def _retry(self) -> dict[str, str]:
        return {"Retry-After": str(self.retry_after_s)}

    def _refusal(self) -> ApiError | None:
        """Why a request cannot be admitted now (draining, or every compute and queue slot taken)."""
        if self.draining:
            self._refused("draining")
            return ApiError(503, "draining", "the server is shutting down; retry on another replica", self._retry())
        if self.pending >= self.slots:
            self._refused("overloaded")
            return ApiError(
                429,
                "overloaded",
                f"{self.slots} requests are already in progress; retry after {self.retry_after_s} s",
                self._retry(),
            )
        return None

    def check(self) -> None:
        """Refuse now, before a body is received, what ``admit`` would refuse; takes nothing."""
        with self._lock:
            err = self._refusal()
        if err is not None:
            raise err

    def admit(self) -> None:
        """Take a compute or queue slot (503 while draining, 429 when all are taken)."""
        with self._lock:
            err = self._refusal()
            if err is not None:
                raise err
            self.pending += 1

    def release(self) -> None:
        with self._lock:
            self.pending -= 1

    def hold_body(self) -> BodyHold:
        """A request body's share of the budget, grown by the bytes as they arrive (so a stalled upload
        holds only what it sent) and given back with ``close`` once the request is answered."""
        return BodyHold(self)

    def _take_body_bytes(self, n: int) -> None:
        with self._lock:
            if self.body_bytes + n > self.body_budget:
                self._refused("buffered_bytes")
                raise ApiError(
                    429,
                    "overloaded",
                    f"the bodies being held already take {self.body_bytes} of {self.body_budget} bytes; retry "
                    f"after {self.retry_after_s} s",
                    self._retry(),
                )
            self.body_bytes += n

    def _give_body_bytes(self, n: int) -> None:
        with self._lock:
            self.body_bytes -= n


class BodyHold:
    """A request body's share of the body budget: grows with the bytes received, given back on close."""

    def __init__(self, admission: Admission) -> None:
        self._admission = admission
        self.bytes = 0
        self._open = True

    def grow(self, size: int) -> None:
        """Hold at least ``size`` bytes (an ApiError 429 where the budget has no room)."""
        if size > self.bytes and self._open:
            self._admission._take_body_bytes(size - self.bytes)
            self.bytes = size

    def close(self) -> None:
        if self._open:
            self._open = False
            self._admission._give_body_bytes(self.bytes)
