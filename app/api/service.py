"""What the service holds while it runs: the engine (swappable), the bounded pool, the recent-results cache.

Built once in the lifespan and reached through typed dependencies; no globals.
"""

from __future__ import annotations

import asyncio
import contextvars
import logging
import os
import secrets
import threading
from collections import OrderedDict
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from numpy.typing import NDArray
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, ProcessCollector
from prometheus_client.core import CounterMetricFamily

from app.api.access import Admission, BodyHold, Keys
from app.api.errors import ApiError
from app.api.records import Recalled, Record, open_records
from app.engine import Engine
from app.settings import Settings
from app.spool import Spool
from app.store.format import StoreError, is_versioned, resolve_index
from app.store.locks import write_lease
from app.store.reader import version_thumbnails

log = logging.getLogger("simplace.service")
#: Per request (set by the middleware): what the answer was computed with, for its X-Simplace-Index-Version.
ANSWER_INFO: contextvars.ContextVar[dict[str, Any] | None] = contextvars.ContextVar("answer_info", default=None)
T = TypeVar("T")

#: Other index versions whose thumbnails are kept open for links pinned to them (a rollout needs one or two).
KEPT_VERSIONS_OPEN = 4
STAGE_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
EngineFactory = Callable[[Path], Engine]


class Metrics:
    """Prometheus series of one service instance (its own registry, so several apps can coexist)."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        ProcessCollector(registry=self.registry)  # resident memory, CPU time, open files of this worker
        self.requests = Counter(
            "simplace_requests", "Requests by endpoint and status", ["endpoint", "status"], registry=self.registry
        )
        self.latency = Histogram(
            "simplace_request_seconds",
            "Request latency by endpoint",
            ["endpoint"],
            buckets=STAGE_BUCKETS,
            registry=self.registry,
        )
        self.stage = Histogram(
            "simplace_stage_seconds",
            "Time per /segment stage",
            ["stage"],
            buckets=STAGE_BUCKETS,
            registry=self.registry,
        )
        self.in_flight = Gauge("simplace_in_flight", "Requests admitted and not yet answered", registry=self.registry)
        self.rejections = Counter(
            "simplace_rejections", "Requests refused before any work", ["reason"], registry=self.registry
        )
        self.reloads = Counter("simplace_index_reloads", "Index reload attempts", ["outcome"], registry=self.registry)
        self.proposals = Counter(
            "simplace_reference_proposals",
            "Frames proposed as references and kept (POST /references)",
            registry=self.registry,
        )
        self.record_errors = Counter(
            "simplace_record_store_errors",
            "Request records the shared store did not take (write, pictures) or that were skipped while it was down",
            ["op"],
            registry=self.registry,
        )


class VerdictCounts:
    """The batch writer's verdicts on proposed references, by outcome and reason, read from the spool's counts
    at each scrape (whichever process decided them: `simplace index ingest` runs apart from the service)."""

    def __init__(self, spool: Spool) -> None:
        self.spool = spool

    def collect(self) -> Iterator[CounterMetricFamily]:
        counts = self.spool.counts()
        m = CounterMetricFamily("simplace_ingest_verdicts", "Proposed references decided by the quality gate",
                                labels=["outcome", "reason"])  # fmt: skip
        m.add_metric(["accepted", ""], counts.get("accepted", 0))
        for reason, n in counts.get("refused", {}).items():
            m.add_metric(["refused", reason], n)
        yield m


def note_index_version(version: int | None) -> None:
    """Name the index version an answer came from (its X-Simplace-Index-Version), where not already named."""
    info = ANSWER_INFO.get()
    if info is not None and version is not None:
        info.setdefault("index_version", version)


class Service:
    def __init__(self, settings: Settings, engine_factory: EngineFactory) -> None:
        self.settings = settings
        self.engine_factory = engine_factory
        self.metrics = Metrics()
        if settings.ingest_dir is not None:
            self.metrics.registry.register(VerdictCounts(Spool(settings.ingest_dir)))
        self._engine: Engine | None = None
        self._engine_lock = threading.Lock()
        self._reload_lock = threading.Lock()
        self._reloading = False
        self._reload_again = False
        self.index_path: Path | None = settings.index
        self.index_real: str | None = None
        self._lease_path: Path | None = None
        self.pool = ThreadPoolExecutor(max_workers=settings.max_concurrency, thread_name_prefix="simplace-work")
        self.admission = Admission(
            settings.max_concurrency + settings.max_queue,
            settings.max_buffered_bytes,
            settings.retry_after_s,
            lambda reason: self.metrics.rejections.labels(reason).inc(),
        )
        self._kept: OrderedDict[int, NDArray[np.uint8]] = OrderedDict()  # other versions' thumbnails, by number
        self._kept_lock = threading.Lock()
        self.records = open_records(settings.records, settings.request_cache, settings.record_ttl_s,
                                    lambda op: self.metrics.record_errors.labels(op).inc())  # fmt: skip
        self.ready = False
        self.ready_reason = "starting: the index is not loaded yet"
        self.keys = Keys(settings.api_key_list(), required=settings.auth == "on")

    # ------------------------------------------------------------------ engine
    @property
    def engine(self) -> Engine:
        eng = self._engine
        if eng is None:
            raise ApiError(503, "not_ready", self.ready_reason, {"Retry-After": str(self.settings.retry_after_s)})
        note_index_version(eng.index.version)  # the first engine a request takes is the one its answer comes from
        return eng

    @property
    def references(self) -> int | None:
        """How many references the loaded index holds (None before one is loaded)."""
        eng = self._engine
        return None if eng is None else len(eng.index)

    def load(self, path: Path) -> Engine:
        """Load, verify and probe an engine for ``path`` (does not swap it in)."""
        eng = self.engine_factory(path)
        eng.prepare()  # the network's runtime readied for the frames expected (an ONNX export, the first time)
        h, w = (eng.expected_sizes() or [(64, 96)])[0]
        probe = np.zeros((h, w, 3), np.uint8)
        probe[h // 2 :] = 100
        eng.query(
            probe,
            method=self.settings.method,
            k=min(self.settings.k, len(eng.index) - 1),
            l=min(self.settings.l, len(eng.index)),
        )  # a warm-up that also proves the index answers
        return eng

    def start(self) -> None:
        if self.index_path is None:
            self.ready_reason = "no index configured: start with --index DIR or SIMPLACE_INDEX"
            return
        eng = self.load(self.index_path)
        with self._engine_lock:
            self._engine = eng
            self.index_real = os.path.realpath(eng.index.path)
        self._lease(eng)
        self.ready = True
        self.ready_reason = "ready"
        log.info(
            "index loaded",
            extra={"index": str(self.index_path), "version": eng.index.version, "references": len(eng.index)},
        )

    def reload(self) -> bool:
        """Load the configured index path anew beside the old engine; swap only if it verifies and answers.

        One load at a time: a reload asked for while one runs is coalesced into a single further load
        (so five SIGHUPs cost two loads at most, never five engines at once). Returns whether this call
        swapped an engine in (False for a coalesced call).
        """
        with self._reload_lock:
            if self._reloading:
                self._reload_again = True
                self.metrics.reloads.labels("coalesced").inc()
                return False
            self._reloading = True
        while True:
            try:
                swapped = self._reload_once()
            except BaseException:
                with self._reload_lock:
                    self._reloading = self._reload_again = False
                raise
            with self._reload_lock:  # decided under the lock, so a request arriving now is never lost
                if not self._reload_again:
                    self._reloading = False
                    return swapped
                self._reload_again = False

    def _reload_once(self) -> bool:
        if self.index_path is None:
            return False
        try:
            eng = self.load(self.index_path)
        except Exception as e:  # a bad new index must never take the service down
            self.metrics.reloads.labels("refused").inc()
            log.error(
                "new index refused; the old one keeps serving",
                extra={"index": str(self.index_path), "reason": str(e)[:500]},
            )
            return False
        with self._engine_lock:
            self._engine = eng
            self.index_real = os.path.realpath(eng.index.path)
        self._lease(eng)
        self.ready = True
        self.ready_reason = "ready"
        self.metrics.reloads.labels("swapped").inc()
        log.info(
            "index swapped",
            extra={"index": str(self.index_path), "version": eng.index.version, "references": len(eng.index)},
        )
        return True

    def _real_path(self) -> str | None:
        """The folder the index path names now: a version folder for a versioned index (its CURRENT followed)."""
        if self.index_path is None:
            return None
        try:
            return os.path.realpath(resolve_index(self.index_path))
        except Exception:  # a CURRENT being replaced or unreadable: the next poll sees it
            return self.index_real

    def _lease(self, eng: Engine) -> None:
        """Tell the index which version this process serves, so that pruning keeps it."""
        if self.index_path is None or eng.index.version is None or not is_versioned(self.index_path):
            return
        try:
            self._lease_path = write_lease(self.index_path, eng.index.version)
        except OSError as e:  # a read-only index volume: nothing prunes it from here either
            log.warning("could not record the version served", extra={"reason": str(e)})

    def drop_lease(self) -> None:
        if self._lease_path is not None:
            self._lease_path.unlink(missing_ok=True)

    def index_changed(self) -> bool:
        """Whether the index path now names another folder (a new CURRENT, or a moved link)."""
        if self.index_path is None or self.index_real is None:
            return False
        return self._real_path() != self.index_real

    # ------------------------------------------------------------------ auth
    def key_id(self, token: str | None, scope: str = "segment") -> str:
        """The caller's key id if the token is a configured key allowed ``scope`` (app.api.access.Keys)."""
        return self.keys.key_id(token, scope)

    # ------------------------------------------------------------------ admission and the pool
    @property
    def draining(self) -> bool:
        return self.admission.draining

    @draining.setter
    def draining(self, value: bool) -> None:
        self.admission.draining = value

    def check_capacity(self) -> None:
        """Refuse now, before a body is received, what ``admit`` would refuse; takes nothing."""
        self.admission.check()

    def admit(self) -> None:
        self.admission.admit()
        self.metrics.in_flight.inc()

    def release(self) -> None:
        self.admission.release()
        self.metrics.in_flight.dec()

    def hold_body(self) -> BodyHold:
        """A request body's share of MAX_BUFFERED_BYTES (app.api.access.Admission.hold_body)."""
        return self.admission.hold_body()

    @property
    def pending(self) -> int:
        return self.admission.pending

    async def run(self, fn: Callable[..., T], *args: Any) -> T:
        loop = asyncio.get_running_loop()
        return await loop.run_in_executor(self.pool, fn, *args)

    def later(self, fn: Callable[[], T]) -> Future[T]:
        """Work that no answer waits for (the debug pictures): queued in the same pool, behind the work
        already admitted, so it never takes more cores than the computations may."""
        try:
            return self.pool.submit(fn)
        except RuntimeError:  # the pool has shut down under a request that was still answering
            gone: Future[T] = Future()
            gone.set_exception(ApiError(503, "shutting_down", "the service stopped before this work was done"))
            return gone

    # ------------------------------------------------------------------ recent results
    @staticmethod
    def new_request_id() -> str:
        return secrets.token_urlsafe(16)  # 128 random bits: ids cannot be guessed

    def kept_thumbnails(self, version: int) -> NDArray[np.uint8]:
        """Another version's thumbnails (``version_thumbnails``), a few versions kept open; 404 where the
        version is no longer kept."""
        with self._kept_lock:
            thumbs = self._kept.get(version)
        if thumbs is not None:
            return thumbs
        if self.index_path is None:
            raise ApiError(404, "not_found", f"version {version} of the index is not served here")
        try:
            thumbs = version_thumbnails(self.index_path, version)
        except StoreError as e:
            raise ApiError(404, "not_found", f"{e}; ask /neighbours or /segment again for current links") from e
        with self._kept_lock:
            self._kept[version] = thumbs
            while len(self._kept) > KEPT_VERSIONS_OPEN:
                self._kept.popitem(last=False)
        return thumbs

    async def remember(self, rec: Record) -> None:
        """Keep an answer for its links (never fails: a store that is down loses the record, not the answer)."""
        await self.records.remember(rec)

    async def recall(self, request_id: str, key_id: str) -> Recalled:
        return await self.records.recall(request_id, key_id)

    def shutdown(self) -> None:
        self.pool.shutdown(wait=True, cancel_futures=False)
        self.drop_lease()
