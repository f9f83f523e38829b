"""Health, readiness, metrics and /version: what operators and their probes ask."""

from typing import Any

from fastapi import APIRouter, Response
from fastapi.responses import PlainTextResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from app.api.routes.common import ERRORS, KeyDep, ServiceDep
from app.api.schemas import HealthResponse, VersionResponse
from app.engine import Engine

PRODUCT = "simplace"
VERSION = "0.1.0"

router = APIRouter()


@router.get("/healthz", response_model=HealthResponse, summary="Liveness: the process answers")
async def healthz() -> HealthResponse:
    return HealthResponse(status="ok")


@router.get(
    "/readyz",
    response_model=HealthResponse,
    responses={503: {"model": HealthResponse}},
    summary="Readiness: index loaded, verified and probed; 503 before that and while draining",
)
async def readyz(service: ServiceDep, response: Response) -> HealthResponse:
    if service.draining:
        response.status_code = 503
        return HealthResponse(status="draining", detail="shutting down: finishing in-flight requests")
    if not service.ready:
        response.status_code = 503
        return HealthResponse(status="not_ready", detail=service.ready_reason)
    return HealthResponse(status="ready")


@router.get("/metrics", response_class=PlainTextResponse, summary="Prometheus metrics")
async def metrics(service: ServiceDep) -> Response:
    return Response(generate_latest(service.metrics.registry), media_type=CONTENT_TYPE_LATEST)


@router.get("/version", response_model=VersionResponse, responses=ERRORS, summary="Product, model and index")
async def version(service: ServiceDep, key: KeyDep) -> VersionResponse:
    engine = service.engine
    ident = engine.identity()
    return VersionResponse(
        product=PRODUCT,
        version=VERSION,
        segmenter=ident["segmenter"] | {"runtime": engine.segmenter.runtime_info()},
        descriptor=ident["descriptor"],
        # no filesystem path: where the server keeps its files is none of a client's business
        index={k: v for k, v in ident["index"].items() if k != "path"} | {"manifest": _manifest_summary(engine)},
        fusion={
            "alpha": engine.alpha,
            "confidence_test": engine.confidence_test,
            "classes": engine.index.fusion_class_names,
            "reference_fit": engine.reference_fit,
            "retrieval_fit": engine.retrieval_fit,
            "calibration_values": engine.null_sizes(),
            "tests_can_fire": engine.tests_can_fire,
            "priors_backend": engine.priors,  # where the passes over every pixel run (SIMPLACE_PRIORS_BACKEND)
        },
        records=service.records.describe(),
    )


def _manifest_summary(engine: Engine) -> dict[str, Any]:
    m = engine.index.manifest
    return {k: m.get(k) for k in ("format_version", "created", "counts", "search", "store_resolution", "gt_priors")}
