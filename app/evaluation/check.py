"""The publish check of an ingested batch: the default on labelled frames of the fleet's own camera, with the
version that serves now and with the batch staged, under each condition of the check. A batch is published only
where no condition falls by more than the tolerance; otherwise the batch references that the worse-off frames
retrieved are refused and the rest staged again, for a few rounds, and a batch still harming is held unpublished.

The gate judges each frame alone, by statistics; a frame inside every test's range can still make a poor
reference for some queries (the dusk and saturated frames that took night 10 below the default before ingestion
on the ingestion protocol: benchmarks/accuracy/TABLE.md, "The two gates on fresh proposals"). The check measures
what the gate can only infer: the answers themselves. Its frames must not be proposed as references: a frame
checked against its own copy measures nothing.

Blame is by retrieval: a batch reference is refused where the frames that retrieved it (its top-k neighbours,
those the template averages) lost, on average, more than the tolerance under a harmed condition. A reference no
worse-off frame retrieved is not touched.

The index builder stages and publishes (``index_builder.ingest``); this module only measures and decides, so the
builder takes a check without importing the evaluation (``index_builder.ingest.Check``).
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.core.methods import DEFAULT_METHOD
from app.defaults import (
    DEFAULT_CHECK_CONDITIONS,
    DEFAULT_CHECK_ROUNDS,
    DEFAULT_CHECK_SEVERITY,
    DEFAULT_CHECK_TOLERANCE,
)
from app.engine import DEFAULT_K, DEFAULT_L, Engine
from app.errors import UserError
from app.evaluation.conditions import ConditionError, require
from app.evaluation.evaluate import EvaluationError, evaluate, labelled_queries
from app.store.reader import ReferenceIndex


class CheckError(UserError):
    code = "check_error"


@dataclass(frozen=True)
class PublishCheck:
    """Labelled frames of the fleet's camera (``queries``, ``labels`` as ``simplace evaluate`` reads them) that
    no batch may make the default worse on by more than ``tolerance`` road IoU, under any of ``conditions`` at
    ``severity``. ``place_pattern``: the frames' place rule (a regex on the file stem), whose references are left
    out of their retrieval as a query's own place is; ``rounds``: how often a harming batch is staged again
    without the references blamed, before it is held."""

    queries: Path
    labels: Path
    label_map: str | None = None
    conditions: tuple[str, ...] = DEFAULT_CHECK_CONDITIONS
    severity: int = DEFAULT_CHECK_SEVERITY
    tolerance: float = DEFAULT_CHECK_TOLERANCE
    rounds: int = DEFAULT_CHECK_ROUNDS
    place_pattern: str | None = None
    k: int = DEFAULT_K
    l: int = DEFAULT_L

    def validate(self) -> None:
        """Refuse a check that could not run, before any batch is staged."""
        if self.rounds < 1:
            raise CheckError(f"--check-rounds must be at least 1, got {self.rounds}")
        if not self.conditions:
            raise CheckError("--check-conditions names no condition")
        for c in self.conditions:  # an unknown name, or fog without its library, fails here
            try:
                require(c, self.severity)
            except ConditionError as e:
                raise CheckError(f"--check-conditions: {e}") from e
        try:
            labelled_queries(self.queries, self.labels, None, None)
        except EvaluationError as e:
            raise CheckError(f"--check-queries: {e}") from e

    def measure(self, version: Path, cache: Path, weights_dir: Path | None = None, threads: int | None = None,
                progress: bool = True) -> Figures:  # fmt: skip
        """The default's figures with the index version folder ``version`` (``figures``)."""
        return figures(self, version, cache, weights_dir, threads, progress)

    def harmed(self, before: Figures, after: Figures) -> dict[str, dict[str, float]]:
        return harmed(before, after, self.tolerance)

    def blamed(self, before: Figures, after: Figures, conditions: Sequence[str],
               candidates: set[str]) -> dict[str, dict[str, Any]]:  # fmt: skip
        return blamed(before, after, conditions, candidates, self.tolerance)

    def key(self) -> str:
        """What the figures depend on besides the index: the settings and the frames (names, sizes, times)."""
        frames = [(p.relative_to(self.queries).as_posix(), p.stat().st_size, p.stat().st_mtime_ns)
                  for p in sorted(self.queries.rglob("*")) if p.is_file()]  # fmt: skip
        labels = [(p.relative_to(self.labels).as_posix(), p.stat().st_size, p.stat().st_mtime_ns)
                  for p in sorted(self.labels.rglob("*")) if p.is_file()]  # fmt: skip
        what = {**asdict(self), "queries": str(self.queries), "labels": str(self.labels), "frames": frames,
                "label_files": labels, "method": DEFAULT_METHOD}  # fmt: skip
        return hashlib.sha256(json.dumps(what, sort_keys=True, default=str).encode()).hexdigest()[:16]


@dataclass
class Figures:
    """The default's answers on the check's frames with one version: pooled road IoU per condition, each frame's
    road IoU (None: no road in its label) and the names of its top-k references."""

    road_iou: dict[str, float]
    frames: dict[str, dict[str, float | None]] = field(default_factory=dict)
    neighbours: dict[str, dict[str, list[str]]] = field(default_factory=dict)


def figures(check: PublishCheck, version: Path, cache: Path, weights_dir: Path | None = None,
            threads: int | None = None, progress: bool = True) -> Figures:  # fmt: skip
    """The check's figures with the index version folder ``version``, kept under ``cache`` by the version's
    manifest and the check's key (a version's figures are measured once: after a publish they are the next
    batch's "before")."""
    sha = ReferenceIndex(version, verify=False).identity["manifest_sha256"]
    kept = cache / check.key() / f"{sha[:16]}.json"
    if kept.is_file():
        try:
            return Figures(**json.loads(kept.read_text()))
        except (json.JSONDecodeError, TypeError):
            pass  # a torn write: measured again
    eng = Engine.from_index(version, weights_dir, threads)
    names = [r.name for r in eng.index.references]
    out = Figures({})
    work = kept.with_suffix(".runs")
    for c in check.conditions:
        r = evaluate(eng, check.queries, check.labels, work / c.replace("+", "_"), methods=[DEFAULT_METHOD],
                     condition=c, severity=check.severity, k=check.k, l=check.l, label_map=check.label_map,
                     figures=False, progress=progress, place_pattern=check.place_pattern)  # fmt: skip
        out.road_iou[c] = float(r["methods"][DEFAULT_METHOD]["road_iou"])
        out.frames[c] = {row["name"]: row[DEFAULT_METHOD] for row in r["per_frame"]}
        out.neighbours[c] = {row["name"]: [names[i] for i in row["neighbours"]] for row in r["per_frame"]}
    shutil.rmtree(work, ignore_errors=True)
    kept.parent.mkdir(parents=True, exist_ok=True)
    tmp = kept.with_suffix(".tmp")
    tmp.write_text(json.dumps(asdict(out)))
    tmp.replace(kept)
    return out


def harmed(before: Figures, after: Figures, tolerance: float) -> dict[str, dict[str, float]]:
    """The conditions under which ``after`` falls more than ``tolerance`` below ``before`` (pooled road IoU)."""
    return {c: {"before": before.road_iou[c], "after": v} for c, v in after.road_iou.items()
            if v < before.road_iou[c] - tolerance}  # fmt: skip


def blamed(before: Figures, after: Figures, conditions: Sequence[str], candidates: set[str],
           tolerance: float) -> dict[str, dict[str, Any]]:  # fmt: skip
    """The ``candidates`` (batch references) whose retrievers lost on average more than ``tolerance`` road IoU
    under one of ``conditions``: each with the condition where its retrievers lost most, their mean change and
    how many they were."""
    out: dict[str, dict[str, Any]] = {}
    for c in conditions:
        changes: dict[str, list[float]] = {}
        for name, refs in after.neighbours[c].items():
            a, b = after.frames[c].get(name), before.frames[c].get(name)
            if a is None or b is None:
                continue
            for ref in set(refs) & candidates:
                changes.setdefault(ref, []).append(a - b)
        for ref, d in changes.items():
            mean = float(np.mean(d))
            if mean < -tolerance and (ref not in out or mean < out[ref]["mean_change"]):
                out[ref] = {"condition": c, "mean_change": round(mean, 2), "retrieved_by": len(d)}
    return out


def check_of(args: Any) -> PublishCheck | None:
    """The publish check `index ingest`'s command line asks for (None: none)."""
    if args.check_queries is None and args.check_labels is None:
        return None
    if args.check_queries is None or args.check_labels is None:
        raise CheckError("the publish check needs both --check-queries and --check-labels")
    conditions = tuple(c.strip() for c in args.check_conditions.split(",") if c.strip())
    return PublishCheck(args.check_queries, args.check_labels, args.check_label_map, conditions, args.check_severity,
                        args.check_tolerance, args.check_rounds, args.check_place_pattern)  # fmt: skip
