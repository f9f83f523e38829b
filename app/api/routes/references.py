"""GET /references/{id}/thumbnail: a small picture of an indexed reference."""

from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query, Response

from app import imaging
from app.api.errors import ApiError
from app.api.routes.common import ERRORS, KeyDep, ServiceDep

router = APIRouter()


@router.get(
    "/references/{reference_id}/thumbnail",
    responses={**ERRORS, 200: {"content": {"image/jpeg": {}}}},
    response_class=Response,
    summary="A small JPEG of an indexed reference image",
    description="`version` pins the id to the index version the link came from: the picture is that version's "
    "reference whichever version this replica serves now, for as long as the version is kept (then 404).",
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
    if version is None or version == engine.index.version:
        if engine.index.thumbnails is None:
            raise ApiError(404, "not_found", "this index keeps no thumbnails (built with --no-thumbnails)")
        thumbs = engine.index.thumbnails
    else:  # a link from before a rollout (or from a replica that moved first): that version's own pictures
        thumbs = await service.run(service.kept_thumbnails, version)
    if not 0 <= reference_id < len(thumbs):
        raise ApiError(404, "not_found", f"no reference {reference_id}; ids run 0..{len(thumbs) - 1}")
    data = imaging.encode_jpeg(np.asarray(thumbs[reference_id]))
    return Response(data, media_type="image/jpeg", headers={"Cache-Control": "private, max-age=3600"})
