"""GET /neighbours: the references a recent request, or an indexed reference, was compared with."""

from typing import Annotated

from fastapi import APIRouter, Query

from app.answer import by_name
from app.api.errors import ApiError
from app.api.routes.common import (
    K_AND_L,
    K_HELP,
    L_HELP,
    KeyDep,
    Refusal,
    ServiceDep,
    SettingsDep,
    k_and_l,
    neighbour_out,
    refusals_extra,
    responses_for,
)
from app.api.schemas import NeighboursResponse
from app.api.service import note_index_version

router = APIRouter()

#: The rules GET /neighbours refuses a schema-valid request by.
REFUSALS = (
    Refusal(422, "invalid_parameter", "neither or both of request_id and reference_id are given: give exactly one"),
    K_AND_L,
)


@router.get(
    "/neighbours",
    response_model=NeighboursResponse,
    responses=responses_for(*REFUSALS),
    openapi_extra=refusals_extra(*REFUSALS),
    summary="The neighbours of a recent request or of an indexed reference",
    description="Give exactly one of `request_id` (a recent POST /segment answer's, for the key that sent it) "
    "or `reference_id` (an indexed reference, 0 .. references - 1).",
)
async def neighbours(
    service: ServiceDep,
    settings: SettingsDep,
    key: KeyDep,
    request_id: Annotated[str | None, Query(max_length=64)] = None,
    reference_id: Annotated[int | None, Query(ge=0)] = None,
    k: Annotated[int | None, Query(ge=1, description=K_HELP)] = None,
    l: Annotated[int | None, Query(ge=2, description=L_HELP)] = None,
) -> NeighboursResponse:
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
        p = (await service.recall(request_id, key)).answer
        version = p.index.get("version")
        note_index_version(version if isinstance(version, int) else None)
        return NeighboursResponse(source="request", request_id=request_id, index_version=p.index.get("version"),
                                  k=p.k, l=p.l, neighbours=p.neighbours or [], omega=p.omega, coverage=p.coverage,
                                  debug_url=p.debug_url)  # fmt: skip
    engine = service.engine
    assert reference_id is not None
    if reference_id >= len(engine.index):
        raise ApiError(404, "not_found", f"no reference {reference_id}; ids run 0..{len(engine.index) - 1}")
    kk, ll = k_and_l(settings, k, l, len(engine.index))
    links = settings.public_url or ""

    def work() -> NeighboursResponse:
        rn = engine.reference_neighbours(reference_id, kk, ll)
        names = engine.index.class_names
        return NeighboursResponse(
            source="reference",
            reference_id=reference_id,
            index_version=engine.index.version,
            k=kk,
            l=ll,
            neighbours=neighbour_out(engine, rn.neighbours, kk, links),
            omega=by_name(names, rn.omega),
            coverage={
                "query": by_name(names, rn.coverage_query) or {},
                "top_k": by_name(names, rn.coverage_k) or {},
                "top_l": by_name(names, rn.coverage_l) or {},
            },
        )

    service.admit()
    try:
        return await service.run(work)
    finally:
        service.release()
