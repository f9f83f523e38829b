"""GET /requests/{id}[/images/{name}]: a recent answer and its pictures, for the key that asked."""

from typing import Annotated, Literal

from fastapi import APIRouter, Path, Response

from app.api.errors import ApiError
from app.api.routes.common import ERRORS, KeyDep, ServiceDep
from app.api.schemas import SegmentResponse

router = APIRouter()


@router.get(
    "/requests/{request_id}",
    response_model=SegmentResponse,
    responses=ERRORS,
    summary="A recent /segment answer (for the debug view; only with the same key)",
)
async def request_result(
    request_id: Annotated[str, Path(max_length=64)], service: ServiceDep, key: KeyDep
) -> SegmentResponse:
    return (await service.recall(request_id, key)).answer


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
    images = await (await service.recall(request_id, key)).images()
    if name not in images:
        why = "the method weighs no prior" if name == "weight.png" else "the method used no template"
        raise ApiError(404, "not_found", f"request {request_id} has no {name} ({why})")
    media = "image/jpeg" if name.endswith(".jpg") else "image/png"
    return Response(images[name], media_type=media, headers={"Cache-Control": "private, max-age=600"})
