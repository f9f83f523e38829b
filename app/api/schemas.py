"""Response shapes of the API (they make the OpenAPI document that clients and the fuzzer read)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

from app.core.geometry import RetrievalFit


class ErrorDetail(BaseModel):
    code: str = Field(description="stable machine name, e.g. unsupported_format, overloaded")
    message: str = Field(description="what was wrong and what to send instead")
    request_id: str | None = None


class ErrorResponse(BaseModel):
    error: ErrorDetail


class ImageSize(BaseModel):
    width: int
    height: int


class MaskRLE(BaseModel):
    encoding: str = Field("coco_rle", description="COCO compressed RLE, column-major, runs start with zeros")
    size: list[int] = Field(description="[height, width]")
    counts: str
    road_fraction: float = Field(description="share of the image's pixels that are road")


class NeighbourOut(BaseModel):
    rank: int
    id: int
    name: str
    place: str
    similarity: float
    in_template: bool = Field(description="among the top-k references averaged into the template")
    road_coverage: float
    thumbnail: str | None = Field(None, description="URL of the reference's thumbnail, where the index keeps one")


class ReferenceDomainOut(BaseModel):
    same: bool = Field(
        description="whether the references speak for this query: its camera geometry (aspect) is theirs, so "
        "the tests that compare its class coverage with the references' hold"
    )
    evidence: str = Field(
        description="'references and network', or 'network only': prior+query then uses the prior only where "
        "the network itself is unsure (the confidence test), never on coverage evidence"
    )
    query_aspect: float = Field(description="the query's width / height")
    reference_aspect: float = Field(description="width / height of the frames the tests were calibrated on")
    calibration: str = Field(
        description="those frames: 'references' (the index's own), or the name of the camera calibration the index "
        "carries (simplace index calibrate)"
    )
    retrieval: RetrievalFit = Field(
        "frame",
        description="what the neighbours were retrieved by: the query's whole-frame descriptor, or (retrieval_fit "
        "'window', a query of another aspect) its descriptor on the part of the references' layout its view holds",
    )
    reasons: list[str] = Field(description="why the references do not speak for the query (empty where they do)")


class SegmentResponse(BaseModel):
    request_id: str
    road_class: str = Field(description="name of the class the mask shows")
    image: ImageSize
    method: str
    k: int
    l: int
    mask: MaskRLE | None = None
    omega: dict[str, float] | None = Field(
        None,
        description="the paper's tempering factor per class, |C_l - C_k| / |C_q - C_l| (large = trust the query); "
        "the paper's methods weigh by it, prior+query reports it and weighs by its tests (evidence)",
    )
    gain: dict[str, float] | None = Field(
        None,
        description="weight of the template per class inside the fused classes' union, in [0, 1]; prior+query "
        "pools whole distributions there, so every class has its one weight (evidence.prior_weight)",
    )
    coverage: dict[str, dict[str, float]] | None = Field(None, description="query / top-k / top-l class coverages")
    neighbours: list[NeighbourOut] | None = None
    timings_ms: dict[str, float]
    model: dict[str, str | None]
    index: dict[str, str | int | None]
    debug_url: str
    evidence: dict[str, float] | None = Field(
        None,
        description="prior+query only: p_value of the query's coverage deviation among the references, "
        "correction_p_value, the share of references whose coverage the prior corrects at least as much as the "
        "query's (the prior is used below alpha), prior_weight (beta), the weight given to the template (its "
        "mean over the union where the weight is per pixel), and confidence_p_value, the share of references "
        "at most as confident as the query (where the confidence test ran)",
    )
    reference_domain: ReferenceDomainOut = Field(
        description="whether the query is like the references (a wide camera is not CamVid's); see evidence"
    )


class NeighboursResponse(BaseModel):
    source: str = Field(description="request or reference")
    index_version: int | None = Field(None, description="the index version the neighbours were found in")
    request_id: str | None = None
    reference_id: int | None = None
    k: int
    l: int
    neighbours: list[NeighbourOut]
    omega: dict[str, float] | None = None
    coverage: dict[str, dict[str, float]] | None = None
    debug_url: str | None = None


class VersionResponse(BaseModel):
    product: str
    version: str
    segmenter: dict[str, object]
    descriptor: dict[str, object]
    index: dict[str, object]
    fusion: dict[str, object] = Field(
        description="prior+query's settings: alpha (the coverage test's level), whether the confidence test runs, "
        "the classes the fusion updates (road first; the index fixes them) and how references are laid onto a "
        "query of another aspect (reference_fit); how many calibration values each test compares a query with "
        "(calibration_values) and whether every test can reach alpha with them (tests_can_fire: with fewer than "
        "1/alpha, 20 at 0.05, none can, and every answer is the network's own); index.calibration names the "
        "frames the tests were calibrated on"
    )
    records: dict[str, object] = Field(
        default_factory=dict,
        description="where this replica keeps recent answers for their links (RECORDS): memory, or the redis store "
        "that every replica shares",
    )


class HealthResponse(BaseModel):
    status: str
    detail: str | None = None


class ProposalResponse(BaseModel):
    """A frame proposed as a reference (POST /references), and what became of it."""

    id: str
    status: Literal["pending", "accepted", "refused"] = Field(
        description="pending until the batch writer (`simplace index ingest`) decides; accepted: it went into "
        "the index (version); refused: the gate's reason"
    )
    url: str = Field(description="where to look the proposal up")
    received: str
    captured_at: str
    place: str | None = None
    lat: float | None = None
    lon: float | None = None
    camera: str | None = None
    width: int
    height: int
    sha256: str
    reason: str | None = Field(
        None,
        description="why refused: unreadable, geometry, sun_down, network_fails, conditions, duplicate (the gate) "
        "or batch_harms (the publish check; docs/INDEXES.md)",
    )
    details: dict[str, object] | None = Field(None, description="what the gate measured")
    version: int | None = Field(None, description="the index version an accepted proposal went into")
