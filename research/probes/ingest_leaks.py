"""What the frames under conditions that pass the ingestion gate do to the queries under those conditions
(benchmarks/accuracy/TABLE.md, "The third gate"): for an ingestion protocol's work folder, the kind of every
ingested reference (recovered from its bytes: the protocol's proposals are made again, deterministically),
the share of each condition's queries' top k that are ingested frames of a condition, and the default's
cells with those frames removed (a further version of a copy of the ingested index: only clear frames).

    python -m research.probes.ingest_leaks --assets ../shared/assets --work /tmp/simplace-ingest-gate3

Everything through the product's public interfaces and the protocol's own functions.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
from pathlib import Path
from typing import Any

from app.engine import Engine
from app.evaluation.cameras import query_frame
from app.spool import Spool
from app.store.reader import ReferenceIndex
from benchmarks.accuracy.ingest_protocol import CAMERA, COLUMNS, DRIVES, cells, proposals
from index_builder.grow import remove_references


def kinds_of(work: Path, index: ReferenceIndex) -> dict[str, str]:
    """Reference name -> the kind of frame it was proposed as (clear, or its condition)."""
    by_hash = {hashlib.sha256(body).hexdigest(): kind for d in DRIVES for kind, _, body in proposals(work / "data", d)}
    spool = Spool(work / "spool")
    out = {}
    for r in index.references:
        p = spool.proposal(Path(r.name).stem)
        out[r.name] = by_hash.get(p.sha256, "unknown") if p is not None else "not ingested"
    return out


def top_k_shares(work: Path, index_path: Path, kinds: dict[str, str], weights: Path) -> dict[str, Any]:
    """Per column, the share of the queries' top-k neighbours that were ingested under a condition."""
    eng = Engine.from_index(index_path, weights, verify=False)
    queries = sorted((work / "queries").iterdir())
    res: dict[str, Any] = {}
    for col, cond in COLUMNS:
        counts: dict[str, int] = {}
        total = 0
        for f in queries:
            img = query_frame(f, work / "queries_labels" / f.name, f.name, CAMERA, cond, 3, 0)[0]
            for n in eng.analyse(img).top_k:
                kind = kinds[eng.index.references[n.id].name]
                counts[kind] = counts.get(kind, 0) + 1
                total += 1
        res[col] = {"top_k": total, "by_kind": dict(sorted(counts.items())),
                    "condition_share": round(1 - counts.get("clear", 0) / total, 3)}  # fmt: skip
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--assets", type=Path, required=True)
    ap.add_argument("--work", type=Path, required=True, help="an ingestion protocol's --work")
    args = ap.parse_args()
    weights, work = args.assets / "weights", args.work
    ingested = ReferenceIndex(work / "ingested")
    kinds = kinds_of(work, ingested)
    mix: dict[str, int] = {}
    for k in kinds.values():
        mix[k] = mix.get(k, 0) + 1
    result: dict[str, Any] = {"references": dict(sorted(mix.items())),
                              "ingested": top_k_shares(work, work / "ingested", kinds, weights)}  # fmt: skip
    print(json.dumps(result, indent=2), flush=True)
    clear_only = work / "ingested-clear-only"
    shutil.rmtree(clear_only, ignore_errors=True)
    shutil.copytree(work / "ingested", clear_only)
    remove_references(clear_only, references=[n for n, k in kinds.items() if k != "clear"], progress=False)
    result["clear_only"] = {"references": len(ReferenceIndex(clear_only)),
                            "cells": cells(clear_only, work / "data", work, weights)}  # fmt: skip
    (work / "ingest-leaks.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result["clear_only"], indent=2))


if __name__ == "__main__":
    main()
