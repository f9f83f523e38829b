"""What every resource's routes share: typed dependencies (service, settings, key), the error table, k and l."""

from dataclasses import dataclass
from typing import Annotated, Any

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from app.answer import neighbours_out
from app.api.errors import ApiError
from app.api.schemas import ErrorResponse, NeighbourOut
from app.api.service import Service
from app.engine import Engine
from app.settings import Settings
from app.store.format import Neighbour


def get_service(request: Request) -> Service:
    return request.app.state.service


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


ServiceDep = Annotated[Service, Depends(get_service)]
SettingsDep = Annotated[Settings, Depends(get_settings)]

#: Declares the bearer scheme in the OpenAPI document (so that generated clients send the key); the check
#: and its 401 answers stay the service's own.
BEARER = HTTPBearer(auto_error=False, description="an API key: `Authorization: Bearer <key>`")


def require_key(
    service: ServiceDep, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(BEARER)]
) -> str:
    return service.key_id(credentials.credentials.strip() if credentials is not None else None)


def require_ingest_key(
    service: ServiceDep, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(BEARER)]
) -> str:
    return service.key_id(credentials.credentials.strip() if credentials is not None else None, "ingest")


KeyDep = Annotated[str, Depends(require_key)]
#: A key with the ``ingest`` scope (POST /references).
IngestKeyDep = Annotated[str, Depends(require_ingest_key)]

ERRORS: dict[int | str, dict[str, Any]] = {
    s: {"model": ErrorResponse, "description": d}
    for s, d in {
        400: "corrupt image",
        401: "missing or unknown API key",
        403: "the API key lacks this operation's scope (segment or ingest)",
        404: "unknown id",
        408: "the body did not arrive within BODY_TIMEOUT_S",
        413: "body or image too large",
        415: "not an accepted image type",
        422: "a parameter is out of range",
        429: "overloaded (the compute queue or the body budget is full): retry after Retry-After seconds",
        503: "not ready or draining",
    }.items()
}


@dataclass(frozen=True)
class Refusal:
    """A request this document's schema admits and the service refuses by a rule the schema language cannot
    express (a parameter that depends on another, a limit on an image's pixels): its status, error code and
    rule. Listed in the operation's ``x-refusals`` and in its error responses' descriptions."""

    status: int
    code: str
    rule: str

    def entry(self) -> dict[str, Any]:
        return {"status": self.status, "code": self.code, "rule": self.rule}


def default(setting: str) -> Any:
    """A setting's default, as the document names it (one home: the settings)."""
    return Settings.model_fields[setting].default


#: Refused by k_and_l wherever k and l are taken.
K_AND_L = Refusal(
    422, "invalid_parameter", f"k above K_MAX ({default('k_max')} unless set) or l above L_MAX "
    f"({default('l_max')} unless set), or k not below l once l is clamped to the index's size"
)  # fmt: skip


def responses_for(*refusals: Refusal, extra: dict[int | str, dict[str, Any]] | None = None) -> dict[int | str, Any]:
    """The error table with each refusal's rule added to its status's description."""
    out: dict[int | str, Any] = {s: dict(v) for s, v in ERRORS.items()}
    for r in refusals:
        out[r.status]["description"] += f"; refused by rule: {r.rule} (code {r.code})"
    return {**out, **(extra or {})}


def refusals_extra(*refusals: Refusal) -> dict[str, Any]:
    """The operation's ``x-refusals``: what a client (or a fuzzer) should expect a schema-valid request to get."""
    return {"x-refusals": [r.entry() for r in refusals]}


K_HELP = "references averaged into the template (1..K_MAX, 50 unless set; default K)"
L_HELP = (
    "references retrieved (2..L_MAX, 200 unless set; default L); at most the index's size (a larger l is "
    "clamped to it: the answer's l is the one used)"
)


def gps_of(lat: float | None, lon: float | None) -> tuple[float, float] | None:
    """A request's GPS position: both coordinates, or neither (422 for one alone)."""
    if (lat is None) != (lon is None):
        raise ApiError(422, "invalid_parameter", "send both lat and lon, or neither")
    return None if lat is None or lon is None else (lat, lon)


def k_and_l(settings: Settings, k: int | None, l: int | None, references: int) -> tuple[int, int]:
    """The request's k and l, the settings' where it gives none; l at most the index's size (the answer says
    which l was used). omega compares top-k with top-l, so k < l."""
    kk = k if k is not None else settings.k
    ll = l if l is not None else settings.l
    if kk > settings.k_max or ll > settings.l_max:
        raise ApiError(
            422,
            "invalid_parameter",
            f"k may be at most {settings.k_max}, l at most {settings.l_max} (K_MAX, L_MAX); got k={kk}, l={ll}",
        )
    ll = min(ll, references)
    if not kk < ll:
        raise ApiError(
            422,
            "invalid_parameter",
            f"need k < l, got k={kk}, l={ll} (k in 1..{settings.k_max}, l in 2..{settings.l_max}, "
            f"and l at most the {references} references of the index)",
        )
    return kk, ll


def neighbour_out(engine: Engine, ns: list[Neighbour], k: int, base_url: str) -> list[NeighbourOut]:
    """The neighbours as the API shows them (``app.answer.neighbours_out`` as schema values)."""
    return [NeighbourOut(**n) for n in neighbours_out(engine, ns, k, base_url)]
