"""One query's answer as the service and the CLI give it: method, omega, gain, coverage, evidence, neighbours,
reference domain, model and index. No HTTP here: ``POST /segment`` adds its request id, mask and links,
``simplace segment --index`` writes it as one JSON line per frame."""

from __future__ import annotations

from typing import Any

import numpy as np

from app.engine import Analysis, Engine, MethodResult
from app.store.format import Neighbour


def by_name(names: list[str], values: np.ndarray | None) -> dict[str, float] | None:
    """A per-class vector as the answer shows it, by class name."""
    if values is None:
        return None
    return {n: round(float(v), 6) for n, v in zip(names, values, strict=True)}


def neighbours_out(engine: Engine, ns: list[Neighbour], k: int, base_url: str = "") -> list[dict[str, Any]]:
    """The neighbours as the answer shows them; links start with ``base_url`` ("" for relative paths)."""
    road = engine.road
    thumbs = engine.index.thumbnails is not None
    # ids name this version's references: the link says which, so that it never shows another version's
    pinned = "" if engine.index.version is None else f"?version={engine.index.version}"
    return [
        {
            "rank": i + 1,
            "id": n.id,
            "name": n.name,
            "place": n.place,
            "similarity": round(n.similarity, 6),
            "in_template": i < k,
            "road_coverage": round(float(engine.index.coverage[n.id, road]), 6),
            "thumbnail": f"{base_url}/references/{n.id}/thumbnail{pinned}" if thumbs else None,
        }
        for i, n in enumerate(ns)
    ]


def answer_fields(
    engine: Engine, a: Analysis, r: MethodResult, method: str, k: int, base_url: str = ""
) -> dict[str, Any]:
    """Everything an answer says of one query but its mask and request: what the service's JSON holds."""
    names = engine.index.class_names
    cov = None
    if r.coverage_k is not None:
        query = r.coverage_query if r.coverage_query is not None else engine.query_coverage(a)
        cov = {
            "query": by_name(names, query),
            "top_k": by_name(names, r.coverage_k),
            "top_l": by_name(names, r.coverage_l),
        }
    return {
        "road_class": names[engine.road],
        "method": method,
        "k": k,
        "l": a.l,
        "omega": by_name(names, r.omega),
        "gain": by_name(names, r.gain),
        "coverage": cov,
        "neighbours": neighbours_out(engine, a.neighbours, k, base_url),
        "model": {
            "segmenter": engine.segmenter.name,
            "weights_sha256": engine.segmenter.weights_sha256,
            "descriptor": engine.descriptor.name,
        },
        "index": {
            "version": engine.index.version,
            "manifest_sha256": engine.index.identity["manifest_sha256"],
            "references": len(engine.index),
            "created": engine.index.manifest["created"],
        },
        "evidence": {key: round(float(v), 6) for key, v in r.extra.items()} or None,
        "reference_domain": engine.reference_domain(a).to_dict(),
    }
