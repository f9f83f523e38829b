"""Every limit and default of the service, named, documented, read from ``SIMPLACE_*`` and validated at start-up."""

from __future__ import annotations

import importlib
from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from app.core import methods
from app.core.calibrated import DEFAULT_ALPHA
from app.core.geometry import DEFAULT_FIT, DEFAULT_RETRIEVAL_FIT, Fit, RetrievalFit
from app.core.methods import DEFAULT_EXCLUSION_RADIUS_M, DEFAULT_K, DEFAULT_L, DEFAULT_METHOD
from app.execution import (
    DEFAULT_BATCH_MAX,
    DEFAULT_BATCH_WAIT_MS,
    DEFAULT_DEVICE,
    DEFAULT_PRECISION,
    DEFAULT_PRIORS,
    DEFAULT_RUNTIME,
    BatchMax,
    Precision,
    PriorsBackend,
    RuntimeName,
)
from app.imaging import MAX_PIXELS, WORK_PIXELS


class Settings(BaseSettings):
    """Service settings. Each field is also the environment variable ``SIMPLACE_<NAME>``."""

    model_config = SettingsConfigDict(env_prefix="SIMPLACE_", extra="ignore", frozen=True)

    # what is served
    index: Path | None = Field(None, description="index folder to serve (built by `simplace index build`)")
    weights_dir: Path | None = Field(None, description="local folder of weight files, checked before any download")
    verify_index: bool = Field(True, description="recompute every index checksum before serving it")

    # network
    host: str = Field("127.0.0.1", description="address to listen on (0.0.0.0 inside a container)")
    port: int = Field(8000, ge=1, le=65535, description="port to listen on")
    workers: int = Field(1, ge=1, le=64, description="uvicorn worker processes (they share the memory-mapped index)")

    # security
    auth: Literal["on", "off"] = Field("on", description="require `Authorization: Bearer KEY`; off only explicitly")
    api_keys: str = Field("", description="comma-separated API keys", repr=False)
    api_keys_file: Path | None = Field(None, description="file with one API key per line")

    # request limits
    max_body_bytes: int = Field(20_000_000, ge=1024, description="largest accepted upload (413 beyond)")
    max_pixels: int = Field(
        MAX_PIXELS, ge=1, description="largest decoded image (decompression bombs are refused; REPORT.md: peak memory)"
    )
    work_pixels: int = Field(
        WORK_PIXELS,
        ge=4096,
        description="largest image worked on at its own size; a larger one is analysed shrunk to this many pixels "
        "and only its mask is scaled back (bounds each request's memory)",
    )
    min_side: int = Field(16, ge=1, description="smallest accepted image side in pixels")
    formats: str = Field("PNG,JPEG", description="accepted image formats (415 otherwise)")
    k: int = Field(DEFAULT_K, ge=1, description="default number of references averaged into the template")
    l: int = Field(DEFAULT_L, ge=2, description="default number of references retrieved for coverage statistics")
    k_max: int = Field(50, ge=1, description="largest k a request may ask for")
    l_max: int = Field(200, ge=2, description="largest l a request may ask for")
    method: str = Field(DEFAULT_METHOD, description="default fusion method")
    method_modules: str = Field(
        "",
        description="comma-separated Python modules whose METHODS (app.core.methods.Method values) the API offers "
        "besides the product's, e.g. research.variants (the ablations; importable from the repository root)",
    )
    exclusion_radius_m: float = Field(DEFAULT_EXCLUSION_RADIUS_M, ge=0, description="GPS exclusion radius")
    alpha: float = Field(
        DEFAULT_ALPHA,
        gt=0,
        lt=1,
        description="significance level below which prior+query uses "
        "the prior at all (a query deviating less than this share of references is left as is)",
    )
    confidence_test: bool = Field(
        True,
        description="prior+query also fuses, per pixel by the network's own uncertainty, a query that passes the "
        "coverage test but is less confident than every reference",
    )
    reference_fit: Fit = Field(
        DEFAULT_FIT,
        description="how a reference is laid onto a query of another aspect: crop (its centred window of the "
        "query's aspect) or stretch (resized whole)",
    )
    retrieval_fit: RetrievalFit = Field(
        DEFAULT_RETRIEVAL_FIT,
        description="what a query of another aspect is retrieved by (with reference_fit crop): frame (its whole "
        "frame's descriptor) or window (its descriptor on the cells of the references' layout its view holds)",
    )

    # connections (the server's own limits: app/api/protocol.py)
    body_timeout_s: float = Field(30.0, gt=0, description="longest time to receive a request body (408 beyond)")
    header_timeout_s: float = Field(10.0, gt=0, description="longest time to receive a request's headers (closed)")
    max_header_bytes: int = Field(16384, ge=1024, description="largest request head: request line and headers (431)")
    keep_alive_s: int = Field(5, ge=1, description="an idle kept-alive connection is closed after this many seconds")
    max_connections: int = Field(
        512, ge=8, description="open connections per worker; a new one beyond it gets 503 and is closed"
    )
    max_buffered_bytes: int = Field(
        160_000_000,
        ge=1024,
        description="bytes of request bodies held at once, received or arriving (a stalled upload holds what it "
        "sent); an upload that would exceed it gets 429, and the rest of it is read and dropped, not kept",
    )
    public_url: str | None = Field(
        None,
        description="absolute base URL for links in answers (e.g. https://simplace.example.com); "
        "unset: links are relative paths (the Host header is never echoed)",
    )
    docs: bool = Field(True, description="serve the interactive API docs at /docs and /redoc (the schema is public)")

    # where and how the network runs (app/models/runtime.py)
    device: str = Field(
        DEFAULT_DEVICE, description="auto | cpu | cuda | cuda:N: where the network runs (auto: a GPU if present)"
    )
    runtime: RuntimeName = Field(
        DEFAULT_RUNTIME,
        description="auto | eager | openvino | onnx | compile: what runs the built-in networks (auto: OpenVINO on the "
        "CPU, measured the fastest with the same labels, and eager PyTorch on a GPU)",
    )
    precision: Precision = Field(
        DEFAULT_PRECISION,
        description="fp32 | fp16 (fp16 runs eagerly; several times slower on the CPU: a way to measure its effect)",
    )
    priors_backend: PriorsBackend = Field(
        DEFAULT_PRIORS,
        description="auto | numpy | torch: where the priors' passes over every pixel run (auto: torch on the "
        "network's GPU, its logits never copied whole; NumPy on the CPU, measured faster there); the answers agree",
    )
    export_dir: Path | None = Field(
        None,
        description="where ONNX exports are cached, keyed by network, weights sha256 and input shape "
        "(unset: $SIMPLACE_EXPORT_DIR or ~/.cache/simplace/exports)",
    )
    batch_max: BatchMax = Field(
        DEFAULT_BATCH_MAX,
        description="dynamic batching: at most this many concurrent requests of one image size run as one forward "
        "(auto: 8 on a GPU, 1 = off on the CPU, where a batch measured slower per image)",
    )
    batch_wait_ms: float = Field(
        DEFAULT_BATCH_WAIT_MS, ge=0, le=1000, description="how long the first request of a batch waits for others"
    )

    # capacity
    max_concurrency: int = Field(2, ge=1, description="requests computed at once (a bounded thread pool)")
    max_queue: int = Field(4, ge=0, description="requests waiting for the pool; beyond it 429 with Retry-After")
    retry_after_s: int = Field(1, ge=1, description="Retry-After sent with 429")
    torch_threads: int = Field(1, ge=1, description="intra-op threads per computation (x max_concurrency = cores)")
    faiss_threads: int = Field(1, ge=1, description="FAISS OpenMP threads")
    search_effort: int = Field(
        0,
        ge=0,
        description="HNSW efSearch / IVF nprobe of an approximate index (0: as built: efSearch 512, "
        "2048 beyond 3e5 references; nprobe 128); trades search time for fidelity (RESULTS.md, scale)",
    )
    request_cache: int = Field(256, ge=1, description="recent /segment results kept for /neighbours and /debug")
    records: str = Field(
        "memory",
        description="where recent answers are kept for /neighbours, /requests and /debug: memory (this process, "
        "the last REQUEST_CACHE), or a redis:// URL that several replicas share (their links then work on any)",
    )
    record_ttl_s: float = Field(900.0, gt=0, description="how long a shared record (RECORDS=redis://) is kept")
    ingest_dir: Path | None = Field(
        None,
        description="the spool folder POST /references keeps proposed frames in until `simplace index ingest` "
        "decides (unset: the service takes no proposals)",
    )
    index_watch_s: float = Field(
        0.0, ge=0, description="poll the index path for a new index every N s (0: SIGHUP only)"
    )

    # logging
    log_level: Literal["debug", "info", "warning", "error"] = Field("info", description="log level")
    drain_timeout_s: float = Field(25.0, ge=0, description="longest wait for in-flight requests on SIGTERM")

    @field_validator("records")
    @classmethod
    def _records(cls, v: str) -> str:
        v = v.strip()
        if v != "memory" and not v.startswith(("redis://", "rediss://", "unix://")):
            raise ValueError(f"records must be memory or a redis://host:port/db URL, got {v!r}")
        return v

    @field_validator("batch_max")
    @classmethod
    def _batch_max(cls, v: BatchMax) -> BatchMax:
        if v != "auto" and v < 1:
            raise ValueError(f"batch_max must be 'auto' or at least 1 (1 = no batching), got {v}")
        return v

    @field_validator("public_url")
    @classmethod
    def _public_url(cls, v: str | None) -> str | None:
        if v is None or not v.strip():
            return None
        v = v.strip().rstrip("/")
        if not v.startswith(("http://", "https://")):
            raise ValueError(f"public_url must start with http:// or https://, got {v!r}")
        return v

    @field_validator("formats")
    @classmethod
    def _formats(cls, v: str) -> str:
        items = [f.strip().upper() for f in v.split(",") if f.strip()]
        if not items:
            raise ValueError("at least one image format must be accepted, e.g. PNG,JPEG")
        return ",".join("JPEG" if f == "JPG" else f for f in items)

    @model_validator(mode="after")
    def _consistent(self) -> Settings:
        offered = self.offered_methods
        if self.method not in offered:
            raise ValueError(f"unknown method {self.method!r}; valid: {', '.join(offered)}")
        if not 1 <= self.k < self.l:
            raise ValueError(f"need 1 <= k < l, got k={self.k}, l={self.l}")
        if self.max_buffered_bytes < self.max_body_bytes:
            raise ValueError(
                f"max_buffered_bytes={self.max_buffered_bytes} must hold at least one body of "
                f"max_body_bytes={self.max_body_bytes}"
            )
        if self.k > self.k_max or self.l > self.l_max:
            raise ValueError(f"defaults k={self.k}, l={self.l} exceed k_max={self.k_max}, l_max={self.l_max}")
        if self.auth == "on" and not self.api_key_list():
            raise ValueError(
                "authentication is on but no API key is configured: set SIMPLACE_API_KEYS or SIMPLACE_API_KEYS_FILE, "
                "or SIMPLACE_AUTH=off to serve without keys"
            )
        return self

    @property
    def offered_methods(self) -> tuple[str, ...]:
        """The methods the API offers: the product's, and those of ``method_modules``."""
        return offered_methods(self.method_modules)

    @property
    def format_list(self) -> tuple[str, ...]:
        return tuple(self.formats.split(","))

    def api_key_list(self) -> list[str]:
        """The configured API keys (file and variable together); never logged."""
        keys = [k.strip() for k in self.api_keys.split(",") if k.strip()]
        if self.api_keys_file is not None:
            try:
                text = self.api_keys_file.read_text()
            except OSError as e:
                raise ValueError(f"SIMPLACE_API_KEYS_FILE {self.api_keys_file} is unreadable: {e.strerror}") from e
            keys += [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
        return keys


@lru_cache
def offered_methods(modules: str) -> tuple[str, ...]:
    """The product's method names, then each listed module's ``METHODS`` (registered so the engine knows them)."""
    names = list(methods.product_names())
    for mod in (m.strip() for m in modules.split(",") if m.strip()):
        try:
            found = importlib.import_module(mod).METHODS
        except (ImportError, AttributeError) as e:
            raise ValueError(
                f"method module {mod!r} could not be loaded ({e}): name an importable module that defines METHODS"
            ) from e
        names += [methods.register(m).name for m in found if m.name not in names]
    return tuple(names)
