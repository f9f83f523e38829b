"""POST /segment: the fused road mask of one image, with the evidence behind it."""

import time
from collections.abc import Callable
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Query, Request, Response

from app import imaging
from app.answer import answer_fields
from app.api import rle
from app.api.errors import ApiError
from app.api.records import Record
from app.api.routes.common import (
    K_AND_L,
    K_HELP,
    L_HELP,
    KeyDep,
    Refusal,
    ServiceDep,
    SettingsDep,
    default,
    gps_of,
    k_and_l,
    refusals_extra,
    responses_for,
)
from app.api.schemas import SegmentResponse
from app.api.upload import drain, image_bytes
from app.core.methods import product_names

router = APIRouter()

INCLUDE_ALL = ("mask", "omega", "gain", "coverage", "neighbours")
#: Width of the query copy kept for the debug view.
DEBUG_IMAGE_WIDTH = 480
#: The rules POST /segment refuses a schema-valid request by.
REFUSALS = (
    Refusal(422, "invalid_parameter", "lat without lon, or lon without lat"),
    Refusal(422, "invalid_parameter", "include names a part other than " + ", ".join(INCLUDE_ALL)),
    Refusal(
        422,
        "invalid_parameter",
        "method is not one this deployment offers (the product's, and those of METHOD_MODULES)",
    ),
    K_AND_L,
    Refusal(422, "too_small", f"an image side shorter than MIN_SIDE pixels ({default('min_side')} unless set)"),
    Refusal(413, "too_many_pixels", f"an image of more than MAX_PIXELS pixels ({default('max_pixels')} unless set)"),
    Refusal(
        413, "body_too_large", f"a body of more than MAX_BODY_BYTES bytes ({default('max_body_bytes')} unless set)"
    ),
    Refusal(
        415, "unsupported_format", f"bytes that are not an image of an accepted format (FORMATS: {default('formats')})"
    ),
    Refusal(400, "corrupt", "a truncated or undecodable PNG or JPEG"),
    Refusal(400, "bad_multipart", "a multipart body that cannot be parsed"),
)
#: The raw image bodies the endpoint takes, and the multipart form with a field "image".
BODY = {
    **refusals_extra(*REFUSALS),
    "requestBody": {
        "required": True,
        "description": f"one image ({default('formats')}: FORMATS), each side at least MIN_SIDE "
        f"({default('min_side')}) pixels and at most MAX_PIXELS ({default('max_pixels')}) pixels in all, the body "
        f"at most MAX_BODY_BYTES ({default('max_body_bytes')}) bytes",
        "content": {
            "image/png": {"schema": {"type": "string", "format": "binary"}},
            "image/jpeg": {"schema": {"type": "string", "format": "binary"}},
            # what generated clients send for raw bytes; the image's own format decides
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["image"],
                    "properties": {"image": {"type": "string", "format": "binary"}},
                }
            },
        },
    },
}


def _small_jpeg(img: np.ndarray) -> bytes:
    h, w = img.shape[:2]
    if w > DEBUG_IMAGE_WIDTH:
        from PIL import Image

        nh = max(1, round(h * DEBUG_IMAGE_WIDTH / w))
        img = np.asarray(Image.fromarray(img).resize((DEBUG_IMAGE_WIDTH, nh), Image.Resampling.BILINEAR))
    return imaging.encode_jpeg(img)


@router.post(
    "/segment",
    response_model=SegmentResponse,
    responses=responses_for(
        *REFUSALS, extra={200: {"content": {"image/png": {}}, "description": "the result (JSON, or the mask as PNG)"}}
    ),
    openapi_extra=BODY,
    summary="Segment the road in one image with similar place priors",
)
async def segment(
    request: Request,
    service: ServiceDep,
    settings: SettingsDep,
    key: KeyDep,
    k: Annotated[int | None, Query(ge=1, description=K_HELP)] = None,
    l: Annotated[int | None, Query(ge=2, description=L_HELP)] = None,
    method: Annotated[
        str | None,
        Query(description="fusion method; default the product's", json_schema_extra={"enum": list(product_names())}),
    ] = None,
    place: Annotated[str | None, Query(max_length=200, description="the query's place id, excluded")] = None,
    lat: Annotated[float | None, Query(ge=-90, le=90, description="query latitude, for GPS exclusion")] = None,
    lon: Annotated[float | None, Query(ge=-180, le=180, description="query longitude")] = None,
    include: Annotated[str, Query(max_length=200, description="comma list of " + ",".join(INCLUDE_ALL))] = ",".join(
        INCLUDE_ALL
    ),
    format: Annotated[Literal["json", "png"], Query(description="json, or png for the mask alone")] = "json",
) -> Any:
    gps = gps_of(lat, lon)
    wanted = {p.strip() for p in include.split(",") if p.strip()}
    unknown = wanted - set(INCLUDE_ALL)
    if unknown:
        raise ApiError(422, "invalid_parameter", f"unknown include {sorted(unknown)}; choose from {INCLUDE_ALL}")
    meth = method or settings.method
    if meth not in settings.offered_methods:
        raise ApiError(
            422, "invalid_parameter", f"unknown method {meth!r}; valid: {', '.join(settings.offered_methods)}"
        )
    # The body is received before a compute slot is taken, so a slow upload holds only its bytes
    # (of MAX_BUFFERED_BYTES), for at most BODY_TIMEOUT_S, and never the computations of other clients.
    try:
        engine = service.engine
        kk, ll = k_and_l(settings, k, l, len(engine.index))
        service.check_capacity()
        held = service.hold_body()
    except ApiError:
        await drain(request, settings.max_body_bytes, settings.body_timeout_s)
        raise
    try:
        body = await image_bytes(request, settings, held.grow)
        service.admit()
    except BaseException:
        held.close()
        raise
    links = settings.public_url or ""
    formats = settings.format_list
    try:
        rid = request.state.request_id
        t_start = time.perf_counter()

        def work() -> tuple[dict[str, Any], bytes | None, Callable[[], dict[str, bytes]], dict[str, float]]:
            t: dict[str, float] = {}
            t0 = time.perf_counter()
            # an image larger than WORK_PIXELS is analysed shrunk; only its mask comes back at full size
            img, (height, width) = imaging.decode_within(
                body, settings.work_pixels, settings.max_pixels, settings.min_side, formats
            )
            t["decode"] = (time.perf_counter() - t0) * 1e3
            a = engine.analyse(img, kk, ll, place, gps)
            r = engine.apply(a, meth)
            base = r if meth == "base" else engine.apply(a, "base")
            t.update(a.timings_ms)
            t1 = time.perf_counter()
            road = imaging.resize_mask(r.road_mask, height, width)
            png = imaging.mask_png(road) if format == "png" else None
            mask = rle.encode(road)
            t["encode"] = (time.perf_counter() - t1) * 1e3
            fields: dict[str, Any] = {
                "request_id": rid,
                "image": {"width": width, "height": height},
                "mask": {"encoding": "coco_rle", **mask, "road_fraction": round(float(road.mean()), 6)},
                **answer_fields(engine, a, r, meth, kk, links),
                "debug_url": f"{links}/debug/{rid}",
            }

            def pictures() -> dict[str, bytes]:
                """The debug view's pictures: encoded after the answer, off its path."""
                t2 = time.perf_counter()
                images = {
                    "query.jpg": _small_jpeg(img),
                    "fused.png": imaging.mask_png(r.road_mask),
                    "base.png": imaging.mask_png(base.road_mask),
                }
                template_road = r.template_road_mask()
                if template_road is not None:
                    images["template.png"] = imaging.mask_png(template_road)
                weight = r.prior_weight_map()
                if weight is not None:
                    images["weight.png"] = imaging.weight_png(weight)
                service.metrics.stage.labels("pictures").observe(time.perf_counter() - t2)
                return images

            return fields, png, pictures, t

        fields, png, pictures, stage_ms = await service.run(work)
    finally:
        service.release()
        held.close()
    stage_ms["total"] = (time.perf_counter() - t_start) * 1e3
    for st, ms in stage_ms.items():
        if st != "total":
            service.metrics.stage.labels(st).observe(ms / 1e3)
    answer = SegmentResponse(**fields, timings_ms={kk_: round(v, 2) for kk_, v in stage_ms.items()})
    request.state.timings = answer.timings_ms
    await service.remember(Record(rid, key, time.time(), answer, service.later(pictures)))
    if format == "png":
        headers = {"X-Request-Id": rid, "X-Method": meth, "X-Timing-Total-Ms": f"{stage_ms['total']:.1f}"}
        road_name = answer.road_class
        if answer.omega and answer.gain:
            headers["X-Omega-Road"] = f"{answer.omega[road_name]:.6g}"
            headers["X-Gain-Road"] = f"{answer.gain[road_name]:.6g}"
        return Response(png, media_type="image/png", headers=headers)
    return answer.model_copy(update={part: None for part in INCLUDE_ALL if part not in wanted})
