"""POST /references: a frame the fleet proposes as a reference; GET /references/proposals/{id}: what became of it.

The request only keeps the frame durably (app/spool.py) and answers 202: the network runs in the batch writer
(`simplace index ingest`), which judges each proposal by the quality gate and adds the accepted ones to the
index as one `index add` under its writer lock."""

import asyncio
import datetime as _dt
import io
from typing import Annotated, Any

from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import JSONResponse
from PIL import Image, UnidentifiedImageError

from app.api.errors import ApiError
from app.api.routes.common import (
    IngestKeyDep,
    Refusal,
    ServiceDep,
    SettingsDep,
    gps_of,
    refusals_extra,
    responses_for,
)
from app.api.routes.segment import BODY
from app.api.schemas import ProposalResponse
from app.api.upload import image_bytes
from app.settings import Settings
from app.spool import Proposal, Spool

router = APIRouter()

REFUSALS = (
    Refusal(422, "invalid_parameter", "neither place nor lat and lon, or lat without lon"),
    Refusal(415, "unsupported_format", "bytes that are not an image of an accepted format"),
    Refusal(422, "too_small", "an image side shorter than MIN_SIDE pixels"),
    Refusal(413, "too_many_pixels", "an image of more than MAX_PIXELS pixels"),
    Refusal(413, "body_too_large", "a body over MAX_BODY_BYTES bytes"),
    Refusal(400, "bad_multipart", "a multipart body that cannot be parsed"),
)
#: The upload's schema is /segment's (the same image types), with these refusals.
PROPOSE_BODY = {**BODY, **refusals_extra(*REFUSALS)}


def spool_of(settings: Settings) -> Spool:
    if settings.ingest_dir is None:
        raise ApiError(503, "ingestion_disabled", "this deployment takes no proposals: set SIMPLACE_INGEST_DIR to "
                       "the spool folder the batch writer (`simplace index ingest`) reads")  # fmt: skip
    return Spool(settings.ingest_dir)


def _out(p: Proposal, verdict: dict[str, Any] | None) -> ProposalResponse:
    v = verdict or {}
    return ProposalResponse(
        id=p.id, status=v.get("status", "pending"), url=f"/references/proposals/{p.id}", received=p.received,
        captured_at=p.captured_at, place=p.place, lat=p.lat, lon=p.lon, camera=p.camera, width=p.width,
        height=p.height, sha256=p.sha256, reason=v.get("reason"), details=v.get("details"), version=v.get("version"),
    )  # fmt: skip


def _header(data: bytes, settings: Settings) -> tuple[str, tuple[int, int]]:
    """The image's format and size from its header alone (the batch writer decodes it in full)."""
    try:
        with Image.open(io.BytesIO(data)) as im:
            fmt, (w, h) = str(im.format), im.size
    except (UnidentifiedImageError, OSError, ValueError):
        raise ApiError(415, "unsupported_format", "the body is not an image; send a PNG or JPEG frame") from None
    if fmt not in settings.format_list:
        raise ApiError(415, "unsupported_format", f"{fmt} is not accepted; send {', '.join(settings.format_list)}")
    if min(h, w) < settings.min_side:
        raise ApiError(422, "too_small", f"image is {w}x{h}; both sides must be at least {settings.min_side} pixels")
    if h * w > settings.max_pixels:
        raise ApiError(413, "too_many_pixels", f"image is {w}x{h}, over {settings.max_pixels} pixels")
    return fmt, (h, w)


@router.post(
    "/references",
    status_code=202,
    response_model=ProposalResponse,
    responses=responses_for(*REFUSALS),
    openapi_extra=PROPOSE_BODY,
    summary="Propose a frame as a reference (the batch writer's quality gate decides; a key with the ingest scope)",
)
async def propose(
    request: Request,
    service: ServiceDep,
    settings: SettingsDep,
    key: IngestKeyDep,
    captured_at: Annotated[_dt.datetime, Query(description="when the frame was taken (ISO 8601)")],
    place: Annotated[str | None, Query(max_length=200, description="the frame's place id")] = None,
    lat: Annotated[float | None, Query(ge=-90, le=90, description="latitude, with lon")] = None,
    lon: Annotated[float | None, Query(ge=-180, le=180, description="longitude, with lat")] = None,
    camera: Annotated[str | None, Query(max_length=100, description="which camera took it")] = None,
) -> JSONResponse:
    gps = gps_of(lat, lon)
    if place is None and gps is None:
        raise ApiError(422, "invalid_parameter", "say where the frame was taken: place, or lat and lon")
    spool = spool_of(settings)
    body = await image_bytes(request, settings)
    fmt, size = _header(body, settings)
    when = captured_at.isoformat()
    p = await asyncio.to_thread(spool.ensure().propose, body, fmt, size, key, when, place, gps, camera)
    service.metrics.proposals.inc()
    out = _out(p, None)
    return JSONResponse(out.model_dump(), status_code=202, headers={"Location": out.url})


@router.get(
    "/references/proposals/{proposal_id}",
    response_model=ProposalResponse,
    responses=responses_for(),
    summary="A proposed reference: pending, accepted (the index version) or refused (why)",
)
async def proposal(
    proposal_id: Annotated[str, Path(max_length=64)], settings: SettingsDep, key: IngestKeyDep
) -> ProposalResponse:
    spool = spool_of(settings)
    p = await asyncio.to_thread(spool.proposal, proposal_id)
    if p is None or p.key_id != key:  # another key's proposal is indistinguishable from an unknown one
        raise ApiError(404, "not_found", f"no proposal {proposal_id!r} for this API key")
    return _out(p, await asyncio.to_thread(spool.verdict, proposal_id))
