"""GET /references/{id}/thumbnail: a small picture of an indexed reference."""

from typing import Annotated

from fastapi import APIRouter, Query, Response

from app import imaging
from app.api.errors import ApiError
from app.api.routes.common import ERRORS, KeyDep, ServiceDep
from app.api.schemas import ErrorResponse

router = APIRouter()


@router.get(
    "/references/{reference_id}/thumbnail",
    responses={
        **ERRORS,
        200: {"content": {"image/jpeg": {}}},
        409: {"model": ErrorResponse, "description": "the link names an index version no longer served"},
    },
    response_class=Response,
    summary="A small JPEG of an indexed reference image",
)
async def thumbnail(
    reference_id: int,
    service: ServiceDep,
    key: KeyDep,
    version: Annotated[
        int | None, Query(ge=1, description="the index version the id belongs to (the links answers give carry it)")
    ] = None,
) -> Response:
    engine = service.engine
    if version is not None and version != engine.index.version:
        raise ApiError(
            409,
            "index_version_changed",
            f"reference ids of index version {version} no longer apply: the service now serves version "
            f"{engine.index.version}; ask /neighbours or /segment again for current links",
        )
    if engine.index.thumbnails is None:
        raise ApiError(404, "not_found", "this index keeps no thumbnails (built with --no-thumbnails)")
    if not 0 <= reference_id < len(engine.index):
        raise ApiError(404, "not_found", f"no reference {reference_id}; ids run 0..{len(engine.index) - 1}")
    data = imaging.encode_jpeg(engine.index.thumbnail(reference_id))
    return Response(data, media_type="image/jpeg", headers={"Cache-Control": "private, max-age=3600"})
