"""Where recent /segment answers and their pictures are kept for /neighbours, /requests and /debug.

One replica keeps them in its own memory (``memory``, the last REQUEST_CACHE). Several replicas behind one
Service share them in Redis (``SIMPLACE_RECORDS=redis://host:6379/0``), so that the links an answer carries
work whichever replica a balancer sends them to, and survive a replica's restart:

    simplace:request:<id>   a hash: key_id, created, answer (the JSON in full), pictures (pending | done |
                            failed), and pic:<name> for each picture; it expires RECORD_TTL_S after the answer

Its memory is bounded by the time to live and by the server's own ``maxmemory`` (the deployment files set
``maxmemory`` with ``volatile-ttl`` eviction). A store that is down never fails a /segment: the answer goes
out, the record is counted as lost, and reading it answers 503 ``record_store_unavailable``.
"""

from __future__ import annotations

import asyncio
import hmac
import logging
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit, urlunsplit

from app.api.errors import ApiError
from app.api.schemas import SegmentResponse

log = logging.getLogger("simplace.records")
#: Redis key of one request's record.
KEY_PREFIX = "simplace:request:"
#: How long a reader on another replica waits for the pictures of an answer just given (they are encoded
#: after the answer goes out, in a few tens of milliseconds).
PICTURES_WAIT_S = 5.0
#: After a failed write, how long writes are skipped (counted) before the store is tried again: a store that
#: is down costs a /segment nothing, not a connection timeout each.
RETRY_AFTER_FAILURE_S = 5.0
#: Redis socket timeouts: a store on the same network answers in a millisecond.
CONNECT_TIMEOUT_S = 0.25
IO_TIMEOUT_S = 0.5


@dataclass
class Record:
    """A recent /segment result, kept for /neighbours and /debug; readable only with the same key."""

    request_id: str
    key_id: str
    created: float
    answer: SegmentResponse  # in full, whatever the request's include
    # the query JPEG and the mask PNGs, encoded in the pool once the answer has gone out
    pictures: Future[dict[str, bytes]]


@dataclass
class Recalled:
    """A record as read back: the answer, and a way to read its pictures."""

    answer: SegmentResponse
    _pictures: Callable[[], Any]

    async def images(self) -> dict[str, bytes]:
        return dict(await self._pictures())


def not_found(request_id: str, kept: str) -> ApiError:
    # another key's request is indistinguishable from an unknown one
    return ApiError(404, "not_found", f"no recent request {request_id!r} for this API key ({kept})")


class MemoryRecords:
    """The last ``size`` records, in this process."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._records: OrderedDict[str, Record] = OrderedDict()
        self._lock = threading.Lock()

    def describe(self) -> dict[str, Any]:
        return {"store": "memory", "kept": f"the last {self.size} in this process"}

    async def ping(self) -> bool:
        return True

    async def remember(self, rec: Record) -> None:
        with self._lock:
            self._records[rec.request_id] = rec
            while len(self._records) > self.size:
                self._records.popitem(last=False)

    async def recall(self, request_id: str, key_id: str) -> Recalled:
        with self._lock:
            rec = self._records.get(request_id)
        if rec is None or not hmac.compare_digest(rec.key_id, key_id):
            raise not_found(request_id, f"only the last {self.size} are kept")
        return Recalled(rec.answer, lambda: asyncio.wrap_future(rec.pictures))

    async def close(self) -> None:
        return None


def redacted(url: str) -> str:
    """A Redis URL without its password, for logs and /version."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    host = parts.hostname or ""
    netloc = f"{parts.username or ''}:***@{host}" + (f":{parts.port}" if parts.port else "")
    return urlunsplit((parts.scheme, netloc, parts.path, parts.query, parts.fragment))


class RedisRecords:
    """Records shared by every replica, in Redis (redis-py: its asyncio client on the request path, its
    blocking client in the pool thread that writes the pictures)."""

    def __init__(self, url: str, ttl_s: float, on_error: Callable[[str], None] | None = None) -> None:
        import redis
        import redis.asyncio as aredis

        self.url, self.ttl_s = url, ttl_s
        # Any: redis-py types each command for its sync and async clients at once (an int or an awaitable)
        self._async: Any = aredis.Redis.from_url(
            url, socket_connect_timeout=CONNECT_TIMEOUT_S, socket_timeout=IO_TIMEOUT_S
        )
        self._sync: Any = redis.Redis.from_url(
            url, socket_connect_timeout=CONNECT_TIMEOUT_S, socket_timeout=IO_TIMEOUT_S
        )
        self._errors = (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError, OSError)
        self._on_error = on_error or (lambda op: None)
        self._down_until = 0.0
        # the pictures are written by one thread of this store's: never on the event loop, whenever they finish
        self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="simplace-records")

    def describe(self) -> dict[str, Any]:
        return {"store": "redis", "url": redacted(self.url), "kept": f"{self.ttl_s:g} s after each answer"}

    def _unavailable(self, e: Exception) -> ApiError:
        return ApiError(
            503,
            "record_store_unavailable",
            f"the shared record store ({redacted(self.url)}) cannot be read now ({type(e).__name__}): the answer "
            "was given, its debug record cannot be read; try again shortly",
            {"Retry-After": "5"},
        )

    def _failed(self, op: str, e: Exception) -> None:
        self._down_until = time.monotonic() + RETRY_AFTER_FAILURE_S
        self._on_error(op)
        log.warning("record store unreachable: the record is lost, the answer was given",
                    extra={"store": redacted(self.url), "op": op, "reason": str(e)[:200]})  # fmt: skip

    async def ping(self) -> bool:
        try:
            return bool(await self._async.ping())
        except self._errors:
            return False

    async def remember(self, rec: Record) -> None:
        if time.monotonic() < self._down_until:
            self._on_error("skipped")
            return
        key = KEY_PREFIX + rec.request_id
        fields = {"key_id": rec.key_id, "created": repr(rec.created), "answer": rec.answer.model_dump_json(),
                  "pictures": "pending"}  # fmt: skip
        try:
            async with self._async.pipeline(transaction=True) as pipe:
                await pipe.hset(key, mapping=fields).expire(key, int(self.ttl_s)).execute()
        except self._errors as e:
            self._failed("write", e)
            return
        rec.pictures.add_done_callback(lambda f: self._writer.submit(self._store_pictures, key, f))

    def _store_pictures(self, key: str, done: Future[dict[str, bytes]]) -> None:
        try:
            pics = done.result()
            mapping: dict[str, bytes | str] = {f"pic:{name}": data for name, data in pics.items()}
            mapping["pictures"] = "done"
        except Exception:
            mapping = {"pictures": "failed"}
        try:
            pipe = self._sync.pipeline(transaction=True)
            pipe.hset(key, mapping=mapping).expire(key, int(self.ttl_s))
            pipe.execute()
        except self._errors as e:
            self._failed("pictures", e)

    async def recall(self, request_id: str, key_id: str) -> Recalled:
        key = KEY_PREFIX + request_id
        try:
            owner, answer = await self._async.hmget(key, ["key_id", "answer"])
        except self._errors as e:
            raise self._unavailable(e) from e
        if owner is None or answer is None or not hmac.compare_digest(owner.decode(), key_id):
            raise not_found(request_id, f"records are kept {self.ttl_s:g} s")
        return Recalled(SegmentResponse.model_validate_json(answer), lambda: self._pictures(key, request_id))

    async def _pictures(self, key: str, request_id: str) -> dict[str, bytes]:
        deadline = time.monotonic() + PICTURES_WAIT_S
        while True:
            try:
                state = await self._async.hget(key, "pictures")
                if state == b"done":
                    found = await self._async.hgetall(key)
                    return {k.decode()[4:]: v for k, v in found.items() if k.startswith(b"pic:")}
            except self._errors as e:
                raise self._unavailable(e) from e
            if state is None:
                raise not_found(request_id, "its record has expired")
            if state == b"failed" or time.monotonic() > deadline:
                raise ApiError(503, "pictures_unavailable", f"the pictures of request {request_id} were not "
                               "made (the replica that answered stopped first); its answer is still there")  # fmt: skip
            await asyncio.sleep(0.02)

    async def close(self) -> None:
        self._writer.shutdown(wait=True)  # the pictures of answers already given are written first
        await self._async.aclose()
        self._sync.close()


def open_records(
    store: str, size: int, ttl_s: float, on_error: Callable[[str], None] | None = None
) -> MemoryRecords | RedisRecords:
    """``memory`` or a ``redis://`` / ``rediss://`` URL (SIMPLACE_RECORDS) -> the store."""
    if store == "memory":
        return MemoryRecords(size)
    return RedisRecords(store, ttl_s, on_error)
