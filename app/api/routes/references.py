"""GET /references/{id}/thumbnail: a small picture of an indexed reference."""

from fastapi import APIRouter, Response

from app import imaging
from app.api.errors import ApiError
from app.api.routes.common import ERRORS, KeyDep, ServiceDep

router = APIRouter()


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
