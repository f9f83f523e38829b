"""HTTP routes. Thin: parse and check the request, run the engine in the bounded pool, shape the answer."""

import asyncio
import contextlib
import time
from collections.abc import AsyncGenerator, Callable
from importlib import resources
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Depends, Path, Query, Request, Response
from fastapi.responses import HTMLResponse, PlainTextResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from starlette.datastructures import UploadFile
from starlette.formparsers import MultiPartParser
from starlette.requests import ClientDisconnect

from app import imaging
from app.api import rle
from app.api.errors import ApiError, ClientGone
from app.api.schemas import (
    ErrorResponse,
    HealthResponse,
    NeighbourOut,
    NeighboursResponse,
    SegmentResponse,
    VersionResponse,
)
from app.api.service import Record, Service
from app.engine import METHODS, Engine
from app.settings import Settings
from app.store.index import Neighbour

PRODUCT = "simplace"
VERSION = "0.1.0"
IMAGE_TYPES = {"image/png": "PNG", "image/jpeg": "JPEG", "image/jpg": "JPEG", "application/octet-stream": None}
INCLUDE_ALL = ("mask", "omega", "gain", "coverage", "neighbours")
#: The debug view: one self-contained page (no CDN, no build step); its data needs the API key.
DEBUG_PAGE = (resources.files("app.api") / "static" / "debug.html").read_text(encoding="utf-8")
#: The debug page runs its own inline script and loads only this origin's data and pictures (blob: URLs
#: of fetched images); no other site may frame it (clickjacking) or read its referrer.
PAGE_HEADERS = {
    "Content-Security-Policy": "default-src 'none'; script-src 'unsafe-inline'; style-src 'unsafe-inline'; "
    "img-src 'self' blob: data:; connect-src 'self'; form-action 'none'; base-uri 'none'; frame-ancestors 'none'",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
}
L_HELP = "references retrieved; at most the index's size (a larger l is clamped to it: the answer's l is the one used)"
#: Width of the query copy kept for the debug view.
DEBUG_IMAGE_WIDTH = 480


def get_service(request: Request) -> Service:
    return request.app.state.service


ServiceDep = Annotated[Service, Depends(get_service)]


#: Declares the bearer scheme in the OpenAPI document (so that generated clients send the key); the check
#: and its 401 answers stay the service's own.
BEARER = HTTPBearer(auto_error=False, description="an API key: `Authorization: Bearer <key>`")


def require_key(
    service: ServiceDep, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(BEARER)]
) -> str:
    return service.key_id(credentials.credentials.strip() if credentials is not None else None)


KeyDep = Annotated[str, Depends(require_key)]

ERRORS: dict[int | str, dict[str, Any]] = {
    s: {"model": ErrorResponse, "description": d}
    for s, d in {
        400: "corrupt image",
        401: "missing or unknown API key",
        404: "unknown id",
        408: "the body did not arrive within BODY_TIMEOUT_S",
        413: "body or image too large",
        415: "not an accepted image type",
        422: "a parameter is out of range",
        429: "overloaded (the compute queue or the body budget is full): retry after Retry-After seconds",
        503: "not ready or draining",
    }.items()
}


#: Sent with an error answered before the body was read in full: the connection cannot carry another request.
CLOSE = {"Connection": "close"}


async def read_body(request: Request, limit: int, timeout_s: float, hold: Callable[[int], None] | None = None) -> bytes:
    """The body, refused with 413 as soon as it is known to exceed ``limit`` (never read in full first)
    and with 408 when it has not arrived within ``timeout_s``. ``hold(size)`` is told the bytes received
    so far and may refuse them (an ApiError): the rest is then read and dropped, and that error raised."""
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise ApiError(
            413, "body_too_large", f"the body is {declared} bytes; the limit is {limit}: send a smaller image", CLOSE
        )
    chunks: list[bytes] = []
    size = 0
    refused: ApiError | None = None
    try:
        async with asyncio.timeout(timeout_s):
            async for chunk in request.stream():
                size += len(chunk)
                if refused is not None:  # dropping the rest of a refused body
                    if size > limit:
                        break
                    continue
                if size > limit:
                    raise ApiError(
                        413, "body_too_large", f"the body exceeds {limit} bytes: send a smaller image", CLOSE
                    )
                if hold is not None:
                    try:
                        hold(size)
                    except ApiError as e:
                        refused, chunks = e, []
                        continue
                chunks.append(chunk)
    except TimeoutError:
        if refused is not None:
            raise refused from None
        raise ApiError(
            408,
            "body_timeout",
            f"the body did not arrive within {timeout_s:g} s ({size} bytes came): send it at once, or a smaller image",
            CLOSE,
        ) from None
    except ClientDisconnect:
        raise ClientGone() from None
    if refused is not None:
        raise refused
    return b"".join(chunks)


async def drain(request: Request, limit: int, timeout_s: float) -> None:
    """Read and drop an upload that is refused (429, 503), within the body's limits: the client then reads
    the answer instead of a reset connection, and nothing of the body is kept."""
    with contextlib.suppress(TimeoutError, ClientDisconnect, RuntimeError):
        size = 0
        async with asyncio.timeout(timeout_s):
            async for chunk in request.stream():
                size += len(chunk)
                if size > limit:
                    return


async def image_bytes(request: Request, settings: Settings, hold: Callable[[int], None] | None = None) -> bytes:
    ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype not in IMAGE_TYPES and ctype != "multipart/form-data":
        raise ApiError(
            415,
            "unsupported_media_type",
            f"Content-Type {ctype or 'missing'} is not accepted; send the image "
            "as image/png or image/jpeg, or as the multipart/form-data field 'image'",
        )
    body = await read_body(request, settings.max_body_bytes, settings.body_timeout_s, hold)
    if ctype != "multipart/form-data":
        return body

    async def once() -> AsyncGenerator[bytes, None]:
        yield body

    try:
        form = await MultiPartParser(request.headers, once(), max_files=1, max_fields=10).parse()
    except Exception as e:
        raise ApiError(400, "bad_multipart", f"the multipart body could not be parsed: {e}") from e
    field = form.get("image")
    if not isinstance(field, UploadFile):
        raise ApiError(422, "missing_image", "the multipart body needs a file field named 'image'")
    return await field.read()


def _by_name(names: list[str], values: np.ndarray | None) -> dict[str, float] | None:
    if values is None:
        return None
    return {n: round(float(v), 6) for n, v in zip(names, values, strict=True)}


def neighbour_out(engine: Engine, ns: list[Neighbour], k: int, base_url: str) -> list[NeighbourOut]:
    """The neighbours as the API shows them; links start with ``base_url`` ("" for relative paths)."""
    road = engine.road
    thumbs = engine.index.thumbnails is not None
    return [
        NeighbourOut(
            rank=i + 1,
            id=n.id,
            name=n.name,
            place=n.place,
            similarity=round(n.similarity, 6),
            in_template=i < k,
            road_coverage=round(float(engine.index.coverage[n.id, road]), 6),
            thumbnail=f"{base_url}/references/{n.id}/thumbnail" if thumbs else None,
        )
        for i, n in enumerate(ns)
    ]


def _small_jpeg(img: np.ndarray) -> bytes:
    h, w = img.shape[:2]
    if w > DEBUG_IMAGE_WIDTH:
        from PIL import Image

        nh = max(1, round(h * DEBUG_IMAGE_WIDTH / w))
        img = np.asarray(Image.fromarray(img).resize((DEBUG_IMAGE_WIDTH, nh), Image.Resampling.BILINEAR))
    return imaging.encode_jpeg(img)


def build_router(settings: Settings) -> APIRouter:
    router = APIRouter()
    formats = settings.format_list

    links = settings.public_url or ""

    def k_and_l(k: int | None, l: int | None, references: int) -> tuple[int, int]:
        """The request's k and l, the settings' where it gives none; l at most the index's size (the answer
        says which l was used). omega compares top-k with top-l, so k < l."""
        kk = k if k is not None else settings.k
        ll = min(l if l is not None else settings.l, references)
        if not kk < ll:
            raise ApiError(
                422,
                "invalid_parameter",
                f"need k < l, got k={kk}, l={ll} (k in 1..{settings.k_max}, l in 2..{settings.l_max}, "
                f"and l at most the {references} references of the index)",
            )
        return kk, ll

    @router.post(
        "/segment",
        response_model=SegmentResponse,
        responses={
            **ERRORS,
            200: {"content": {"image/png": {}}, "description": "the result (JSON, or the mask as PNG)"},
        },
        openapi_extra={
            "requestBody": {
                "required": True,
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
            }
        },
        summary="Segment the road in one image with similar place priors",
    )
    async def segment(
        request: Request,
        service: ServiceDep,
        key: KeyDep,
        k: Annotated[int | None, Query(ge=1, le=settings.k_max, description="references averaged")] = None,
        l: Annotated[int | None, Query(ge=2, le=settings.l_max, description=L_HELP)] = None,
        method: Annotated[
            str | None,
            Query(description="fusion method; default the product's", json_schema_extra={"enum": list(METHODS)}),
        ] = None,
        place: Annotated[str | None, Query(max_length=200, description="the query's place id, excluded")] = None,
        lat: Annotated[float | None, Query(ge=-90, le=90, description="query latitude, for GPS exclusion")] = None,
        lon: Annotated[float | None, Query(ge=-180, le=180, description="query longitude")] = None,
        include: Annotated[str, Query(max_length=200, description="comma list of " + ",".join(INCLUDE_ALL))] = ",".join(
            INCLUDE_ALL
        ),
        format: Annotated[Literal["json", "png"], Query(description="json, or png for the mask alone")] = "json",
    ) -> Any:
        if (lat is None) != (lon is None):
            raise ApiError(422, "invalid_parameter", "send both lat and lon, or neither")
        wanted = {p.strip() for p in include.split(",") if p.strip()}
        unknown = wanted - set(INCLUDE_ALL)
        if unknown:
            raise ApiError(422, "invalid_parameter", f"unknown include {sorted(unknown)}; choose from {INCLUDE_ALL}")
        meth = method or settings.method
        if meth not in METHODS:
            raise ApiError(422, "invalid_parameter", f"unknown method {meth!r}; valid: {', '.join(METHODS)}")
        # The body is received before a compute slot is taken, so a slow upload holds only its bytes
        # (of MAX_BUFFERED_BYTES), for at most BODY_TIMEOUT_S, and never the computations of other clients.
        try:
            engine = service.engine
            kk, ll = k_and_l(k, l, len(engine.index))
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
        try:
            rid = request.state.request_id
            t_start = time.perf_counter()
            gps = (lat, lon) if lat is not None and lon is not None else None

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
                names = engine.index.class_names
                cov = None
                if r.coverage_k is not None:
                    cov = {
                        "query": _by_name(
                            names, r.coverage_query if r.coverage_query is not None else engine.query_coverage(a)
                        ),
                        "top_k": _by_name(names, r.coverage_k),
                        "top_l": _by_name(names, r.coverage_l),
                    }
                payload: dict[str, Any] = {
                    "request_id": rid,
                    "road_class": names[engine.road],
                    "image": {"width": width, "height": height},
                    "method": meth,
                    "k": kk,
                    "l": a.l,
                    "mask": {"encoding": "coco_rle", **mask, "road_fraction": round(float(road.mean()), 6)},
                    "omega": _by_name(names, r.omega),
                    "gain": _by_name(names, r.gain),
                    "coverage": cov,
                    "neighbours": [n.model_dump() for n in neighbour_out(engine, a.neighbours, kk, links)],
                    "model": {
                        "segmenter": engine.segmenter.name,
                        "weights_sha256": engine.segmenter.weights_sha256,
                        "descriptor": engine.descriptor.name,
                    },
                    "index": {
                        "manifest_sha256": engine.index.identity["manifest_sha256"],
                        "references": len(engine.index),
                        "created": engine.index.manifest["created"],
                    },
                    "debug_url": f"{links}/debug/{rid}",
                    "evidence": {k_: round(float(v), 6) for k_, v in r.extra.items()} or None,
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

                return payload, png, pictures, t

            payload, png, pictures, stage_ms = await service.run(work)
        finally:
            service.release()
            held.close()
        stage_ms["total"] = (time.perf_counter() - t_start) * 1e3
        for st, ms in stage_ms.items():
            if st != "total":
                service.metrics.stage.labels(st).observe(ms / 1e3)
        payload["timings_ms"] = {kk_: round(v, 2) for kk_, v in stage_ms.items()}
        request.state.timings = payload["timings_ms"]
        record = Record(rid, key, time.time(), payload, service.later(pictures))
        service.remember(record)
        if format == "png":
            headers = {
                "X-Request-Id": payload["request_id"],
                "X-Method": meth,
                "X-Timing-Total-Ms": f"{stage_ms['total']:.1f}",
            }
            road_name = engine.index.class_names[engine.road]
            if payload["omega"]:
                headers["X-Omega-Road"] = f"{payload['omega'][road_name]:.6g}"
                headers["X-Gain-Road"] = f"{payload['gain'][road_name]:.6g}"
            return Response(png, media_type="image/png", headers=headers)
        for part in INCLUDE_ALL:
            if part not in wanted:
                payload[part] = None
        return payload

    @router.get(
        "/neighbours",
        response_model=NeighboursResponse,
        responses=ERRORS,
        summary="The neighbours of a recent request or of an indexed reference",
    )
    async def neighbours(
        request: Request,
        service: ServiceDep,
        key: KeyDep,
        request_id: Annotated[str | None, Query(max_length=64)] = None,
        reference_id: Annotated[int | None, Query(ge=0)] = None,
        k: Annotated[int | None, Query(ge=1, le=settings.k_max)] = None,
        l: Annotated[int | None, Query(ge=2, le=settings.l_max, description=L_HELP)] = None,
    ) -> Any:
        if (request_id is None) == (reference_id is None):
            # a 422 whether or not an index is loaded yet: the range is only a hint
            n = service.references
            ids = f", 0..{n - 1}" if n is not None else ""
            raise ApiError(
                422,
                "invalid_parameter",
                "give exactly one of request_id (the request_id of a recent POST /segment answer) or "
                f"reference_id (an indexed reference{ids})",
            )
        if request_id is not None:
            rec = service.recall(request_id, key)
            p = rec.payload
            return {
                "source": "request",
                "request_id": request_id,
                "k": p["k"],
                "l": p["l"],
                "neighbours": p["neighbours"],
                "omega": p["omega"],
                "coverage": p["coverage"],
                "debug_url": p["debug_url"],
            }
        engine = service.engine
        assert reference_id is not None
        if reference_id >= len(engine.index):
            raise ApiError(404, "not_found", f"no reference {reference_id}; ids run 0..{len(engine.index) - 1}")
        kk, ll = k_and_l(k, l, len(engine.index))

        def work() -> dict[str, Any]:
            rn = engine.reference_neighbours(reference_id, kk, ll)
            names = engine.index.class_names
            return {
                "source": "reference",
                "reference_id": reference_id,
                "k": kk,
                "l": ll,
                "neighbours": [n.model_dump() for n in neighbour_out(engine, rn.neighbours, kk, links)],
                "omega": _by_name(names, rn.omega),
                "coverage": {
                    "query": _by_name(names, rn.coverage_query),
                    "top_k": _by_name(names, rn.coverage_k),
                    "top_l": _by_name(names, rn.coverage_l),
                },
            }

        service.admit()
        try:
            return await service.run(work)
        finally:
            service.release()

    @router.get(
        "/references/{reference_id}/thumbnail",
        responses={**ERRORS, 200: {"content": {"image/jpeg": {}}}},
        response_class=Response,
        summary="A small JPEG of an indexed reference image",
    )
    async def thumbnail(reference_id: int, service: ServiceDep, key: KeyDep) -> Response:
        engine = service.engine
        if engine.index.thumbnails is None:
            raise ApiError(404, "not_found", "this index keeps no thumbnails (built with --no-thumbnails)")
        if not 0 <= reference_id < len(engine.index):
            raise ApiError(404, "not_found", f"no reference {reference_id}; ids run 0..{len(engine.index) - 1}")
        data = imaging.encode_jpeg(engine.index.thumbnail(reference_id))
        return Response(data, media_type="image/jpeg", headers={"Cache-Control": "private, max-age=3600"})

    @router.get(
        "/requests/{request_id}",
        response_model=SegmentResponse,
        responses=ERRORS,
        summary="A recent /segment answer (for the debug view; only with the same key)",
    )
    async def request_result(request_id: Annotated[str, Path(max_length=64)], service: ServiceDep, key: KeyDep) -> Any:
        return service.recall(request_id, key).payload

    @router.get(
        "/requests/{request_id}/images/{name}",
        responses={**ERRORS, 200: {"content": {"image/png": {}, "image/jpeg": {}}}},
        response_class=Response,
        summary="Pictures of a recent request: query.jpg, fused.png, base.png, template.png, weight.png "
        "(the prior's weight per pixel, white = the prior alone; prior+query methods only)",
    )
    async def request_image(
        request_id: Annotated[str, Path(max_length=64)],
        name: Literal["query.jpg", "fused.png", "base.png", "template.png", "weight.png"],
        service: ServiceDep,
        key: KeyDep,
    ) -> Response:
        images = await service.recall(request_id, key).images()
        if name not in images:
            why = "the method weighs no prior" if name == "weight.png" else "the method used no template"
            raise ApiError(404, "not_found", f"request {request_id} has no {name} ({why})")
        media = "image/jpeg" if name.endswith(".jpg") else "image/png"
        return Response(images[name], media_type=media, headers={"Cache-Control": "private, max-age=600"})

    @router.get("/debug", response_class=HTMLResponse, summary="The debug view (upload an image, see why)")
    async def debug_page() -> HTMLResponse:
        return HTMLResponse(DEBUG_PAGE, headers=PAGE_HEADERS)

    @router.get("/debug/{request_id}", response_class=HTMLResponse, summary="The debug view of a recent request")
    async def debug_request(request_id: Annotated[str, Path(max_length=64)]) -> HTMLResponse:
        return HTMLResponse(DEBUG_PAGE, headers=PAGE_HEADERS)

    @router.get("/healthz", response_model=HealthResponse, summary="Liveness: the process answers")
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @router.get(
        "/readyz",
        response_model=HealthResponse,
        responses={503: {"model": HealthResponse}},
        summary="Readiness: index loaded, verified and probed; 503 before that and while draining",
    )
    async def readyz(service: ServiceDep, response: Response) -> dict[str, str]:
        if service.draining:
            response.status_code = 503
            return {"status": "draining", "detail": "shutting down: finishing in-flight requests"}
        if not service.ready:
            response.status_code = 503
            return {"status": "not_ready", "detail": service.ready_reason}
        return {"status": "ready"}

    @router.get("/metrics", response_class=PlainTextResponse, summary="Prometheus metrics")
    async def metrics(service: ServiceDep) -> Response:
        return Response(generate_latest(service.metrics.registry), media_type=CONTENT_TYPE_LATEST)

    @router.get("/version", response_model=VersionResponse, responses=ERRORS, summary="Product, model and index")
    async def version(service: ServiceDep, key: KeyDep) -> dict[str, Any]:
        engine = service.engine
        ident = engine.identity()
        return {
            "product": PRODUCT,
            "version": VERSION,
            "segmenter": ident["segmenter"],
            "descriptor": ident["descriptor"],
            # no filesystem path: where the server keeps its files is none of a client's business
            "index": {k: v for k, v in ident["index"].items() if k != "path"} | {"manifest": _manifest_summary(engine)},
            "fusion": {
                "alpha": engine.alpha,
                "confidence_test": engine.confidence_test,
                "classes": engine.index.fusion_class_names,
            },
        }

    return router


def _manifest_summary(engine: Engine) -> dict[str, Any]:
    m = engine.index.manifest
    return {k: m.get(k) for k in ("format_version", "created", "counts", "search", "store_resolution", "gt_priors")}
