"""``simplace evaluate``: every query through the service's engine, every method scored the same way.

Road IoU is pooled over the query set (intersections and unions summed, void ignored); per-frame road
IoU feeds the paper's Fig. 4b scatter and the share of frames a method makes worse.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app import imaging
from app.core import methods as registry
from app.core.checks import CoreInputError
from app.core.methods import DEFAULT_METHOD, Method
from app.core.metrics import IoUAccumulator, binary_iou
from app.engine import Engine
from app.errors import UserError
from app.evaluation.cameras import query_frame
from app.models.runtime import Execution
from app.models.segmenter import ModelError
from app.progress import Progress

#: A frame counts as "made worse" when its road IoU drops by more than this many points.
WORSE_BY = 5.0


class EvaluationError(UserError):
    code = "evaluation_error"


@dataclass
class Scores:
    """Accumulated scores of one method."""

    n_classes: int
    void: int | None
    road: int
    road_inter: int = 0
    road_union: int = 0
    per_frame: list[float] = field(default_factory=list)
    acc: IoUAccumulator = field(init=False)

    def __post_init__(self) -> None:
        self.acc = IoUAccumulator(self.n_classes, self.void)

    def add(self, pred: NDArray[np.int64], truth: NDArray[np.int64]) -> float:
        valid = (truth >= 0) if self.void is None else (truth >= 0) & (truth != self.void)
        p, t = (pred == self.road) & valid, (truth == self.road) & valid
        self.road_inter += int(np.count_nonzero(p & t))
        self.road_union += int(np.count_nonzero(p | t))
        self.acc.add(pred, truth)
        iou = binary_iou(p, t)
        self.per_frame.append(iou)
        return iou

    @property
    def road_iou(self) -> float:
        return 100.0 * self.road_inter / self.road_union if self.road_union else float("nan")


def scored_truth(truth: NDArray[np.int64], table: NDArray[np.int64], void: int | None) -> NDArray[np.int64]:
    """``truth`` with every label value no class maps to (through ``table``) made void (-1 without one).

    Such values are the ones a dataset leaves out of its scores (Cityscapes' parking, ego vehicle, ...; any
    value past CamVid's void), so a prediction there is neither right nor wrong.
    """
    return np.where(np.isin(truth, table), truth, void if void is not None else -1)


def labelled_queries(
    queries: Path, labels: Path, limit: int | None, label_map: str | None = None
) -> list[tuple[Path, Path]]:
    """Each query image with its label file (``imaging.find_label``), the first ``limit`` of them."""
    files = imaging.list_images(queries)
    if not files:
        raise EvaluationError(f"--queries {queries} holds no images")
    pairs = []
    for f in files[:limit] if limit else files:
        try:
            pairs.append((f, imaging.find_label(labels, f.relative_to(queries).as_posix(), label_map)))
        except imaging.ImageError as e:
            raise EvaluationError(str(e)) from e
    return pairs


def place_of(engine: Engine, name: str, pattern: str | None = None) -> str | None:
    """The query's place id by ``pattern``, or the rule the index used for its references (so its own place is
    excluded)."""
    pattern = pattern or engine.index.manifest.get("build_settings", {}).get("place_pattern")
    if not pattern:
        return None
    m = re.search(pattern, Path(name).stem)
    return m.group(1) if m and m.groups() else Path(name).stem


def _finite(x: float) -> float | None:
    return None if x is None or (isinstance(x, float) and math.isnan(x)) else round(float(x), 3)


def evaluate(
    engine: Engine,
    queries: Path,
    labels: Path,
    out: Path,
    methods: list[str | Method] | None = None,
    condition: str = "none",
    severity: int = 3,
    seed: int = 0,
    k: int = 5,
    l: int = 20,
    label_map: str | None = None,
    limit: int | None = None,
    figures: bool = True,
    progress: bool = True,
    camera: str = "none",
    place_pattern: str | None = None,
) -> dict[str, Any]:
    """Score ``methods`` on the labelled ``queries``; write results.json, results.md and figures to ``out``.

    ``label_map``: the labels' encoding (``Segmenter.label_map``; None: the network's first).
    ``camera``: the queries as another camera would take them (``cameras``), before the condition.
    ``place_pattern``: the queries' place rule (a regex on the file stem, as ``index build --place-pattern``),
    whose references are left out of their retrieval; None: the index's own rule (none for an index whose
    places came from a CSV).
    """
    seg = engine.segmenter
    try:
        label_map, label_values = seg.label_map(label_map)
    except ModelError as e:
        raise EvaluationError(str(e)) from e
    table = np.asarray(label_values, dtype=np.int64)
    n_labels = int(table.max()) + 1
    void = int(table[seg.void_class]) if seg.void_class is not None else None
    road = int(table[seg.road_class])
    n_scored = n_labels - 1 if void == n_labels - 1 else n_labels
    have_gt = engine.index.gt_logits is not None
    try:  # names or values; by default the product's methods (those with GT priors where the index has them)
        values = [registry.get(m) if isinstance(m, str) else m for m in methods or []]
    except CoreInputError as e:
        raise EvaluationError(str(e)) from e
    values = values or [m for m in registry.PRODUCT if have_gt or not m.uses_gt]
    for m in values:
        if m.uses_gt and not have_gt:
            raise EvaluationError(f"method {m.name} needs an index built with --labels and --gt-priors")
    if registry.BASE not in values:
        values = [registry.BASE, *values]
    chosen = [m.name for m in values]
    descriptions = {m.name: m.description for m in values}
    if figures:  # before any frame is run: the figures' library is the eval extra's
        try:
            import matplotlib  # noqa: F401
        except ImportError as e:
            raise EvaluationError(
                "the figures need matplotlib: pip install 'simplace[eval]', or pass --no-figures"
            ) from e
    pairs = labelled_queries(queries, labels, limit, label_map)
    scores = {m: Scores(n_scored, void, road) for m in chosen}
    frames: list[dict[str, Any]] = []
    omegas: list[NDArray[np.float64]] = []
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    bar = Progress(len(pairs), f"evaluating {condition}", enabled=progress)
    for f, lab_path in pairs:
        name = f.relative_to(queries).as_posix()
        img, truth = query_frame(f, lab_path, name, camera, condition, severity, seed)
        truth = scored_truth(truth, table, void)
        a = engine.analyse(img, k, l, place=place_of(engine, name, place_pattern))
        row: dict[str, Any] = {"name": name, "neighbours": [n.id for n in a.neighbours[:k]],
                               "top1_similarity": round(a.neighbours[0].similarity, 4),
                               "same_geometry": engine.reference_domain(a).same}  # fmt: skip
        for name_, value in zip(chosen, values, strict=True):
            r = engine.apply(a, value)
            pred = table[r.labels]
            if void is not None:
                pred = np.where(pred == void, -1, pred)  # a void prediction counts as wrong
            row[name_] = _finite(100.0 * scores[name_].add(pred, truth))
            if name_ == DEFAULT_METHOD and r.omega is not None:
                omegas.append(r.omega[[seg.road_class]])
            if name_ == DEFAULT_METHOD and r.extra:  # why the default did what it did with this frame
                row["evidence"] = {key: round(float(v), 6) for key, v in r.extra.items()}
        for key, v in a.timings_ms.items():
            timings[key] = timings.get(key, 0.0) + v
        frames.append(row)
        bar.update(1)
    bar.close()
    elapsed = time.perf_counter() - t_start
    # the multi-class extension: every class the fusion updates besides road, by its label value
    extra_classes = {engine.index.class_names[c]: int(table[c]) for c in engine.targets[1:]}
    results = _summarise(engine, descriptions, scores, frames, omegas, timings, elapsed, extra_classes,
                         dict(camera=camera, condition=condition, severity=severity, seed=seed, k=k, l=l,
                              label_map=label_map, queries=str(queries), labels=str(labels), n_queries=len(pairs),
                              limit=limit))  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(results, indent=2))
    (out / "results.md").write_text(results_markdown(results))
    if figures:
        from app.evaluation.figures import example_grid, scatter_figure

        scatter_figure(results, out / "scatter.png")
        example_grid(engine, results, pairs, queries, out / "examples.png", condition, severity, seed, k, l,
                     table, void, lambda e, n: place_of(e, n, place_pattern), camera)  # fmt: skip
    return results


def _summarise(engine: Engine, descriptions: dict[str, str], scores: dict[str, Scores], frames: list[dict[str, Any]],
               omegas: list[NDArray[np.float64]], timings: dict[str, float], elapsed: float,
               extra_classes: dict[str, int], settings: dict[str, Any]) -> dict[str, Any]:  # fmt: skip
    base = np.array([np.nan if fr["base"] is None else fr["base"] for fr in frames], dtype=np.float64)
    methods: dict[str, Any] = {}
    for m, description in descriptions.items():
        s = scores[m]
        vals = np.array([np.nan if fr[m] is None else fr[m] for fr in frames], dtype=np.float64)
        delta = vals - base
        ok = ~np.isnan(delta)
        methods[m] = {
            "road_iou": round(s.road_iou, 2),
            "miou": round(100.0 * s.acc.miou(), 2),
            "delta_road_iou": round(s.road_iou - scores["base"].road_iou, 2),
            "frames_worse_by_5": round(float((delta[ok] < -WORSE_BY).mean()) if ok.any() else 0.0, 4),
            "frames_better_by_5": round(float((delta[ok] > WORSE_BY).mean()) if ok.any() else 0.0, 4),
            "mean_frame_road_iou": _finite(float(np.nanmean(vals))) if ok.any() else None,
            "description": description,
        }
        if extra_classes:  # pooled IoU of the other classes the fusion updates (NaN: absent from the set)
            iou = s.acc.iou()
            methods[m]["class_iou"] = {
                name: _finite(100.0 * float(iou[lab])) if lab < iou.size else None
                for name, lab in extra_classes.items()
            }
    ev = [fr["evidence"] for fr in frames if "evidence" in fr]
    if ev and DEFAULT_METHOD in methods:  # how often the default used the prior at all, and after which test
        fused = [e for e in ev if e["prior_weight"] > 0]
        methods[DEFAULT_METHOD]["frames_fused"] = round(len(fused) / len(ev), 4)
        methods[DEFAULT_METHOD]["frames_fused_by_confidence"] = round(
            sum("confidence_p_value" in e for e in fused) / len(ev), 4
        )
    n = max(len(frames), 1)
    return {
        "methods": methods,
        "default_method": DEFAULT_METHOD,
        "fusion_classes": engine.index.fusion_class_names,
        "settings": settings,
        "model": engine.identity(),
        "timing_ms_per_query": {k: round(v / n, 2) for k, v in timings.items()}
        | {"total": round(1e3 * elapsed / n, 1)},
        "omega_road": {"median": _finite(float(np.median(omegas))) if omegas else None},
        "per_frame": frames,
    }


def results_markdown(results: dict[str, Any]) -> str:
    s = results["settings"]
    lines = [
        f"# Evaluation: {s['condition']}"
        + (f" (severity {s['severity']}, seed {s['seed']})" if s["condition"] != "none" else ""),
        "",
        f"Queries: {s['queries']} ({s['n_queries']} frames); k={s['k']}, l={s['l']}; "
        f"segmenter {results['model']['segmenter']['name']}; index {results['model']['index']['path']} "
        f"({results['model']['index']['references']} references, descriptor {results['model']['descriptor']['name']}).",
        "",
    ]
    extra = list(results.get("fusion_classes", [])[1:])
    lines += [
        "| method | road IoU | change | " + "".join(f"{c} IoU | " for c in extra)
        + "mIoU | frames worse by >5 | frames better by >5 |",
        "|---|---|---|" + "---|" * len(extra) + "---|---|---|",
    ]  # fmt: skip
    for m, v in results["methods"].items():
        cells = "".join(f"{_cell(v['class_iou'][c])} | " for c in extra)
        lines.append(f"| {m} | {v['road_iou']:.1f} | {v['delta_road_iou']:+.1f} | {cells}{v['miou']:.1f} | "
                     f"{100 * v['frames_worse_by_5']:.0f}% | {100 * v['frames_better_by_5']:.0f}% |")  # fmt: skip
    default = results["methods"].get(results["default_method"], {})
    fused = (
        f" It used the prior on {100 * default['frames_fused']:.0f}% of the frames "
        f"({100 * default['frames_fused_by_confidence']:.0f}% after the confidence test)."
        if "frames_fused" in default
        else ""
    )
    lines += [
        "",
        f"Default method: `{results['default_method']}`.{fused} IoU in percent, pooled over the set, void ignored."
        + (f" The fusion updates {', '.join(results['fusion_classes'])}." if extra else ""),
        "",
    ]
    return "\n".join(lines)


def _cell(x: float | None) -> str:
    return "-" if x is None else f"{x:.1f}"


def main(args: argparse.Namespace) -> int:
    engine = Engine.from_index(args.index, args.weights_dir, args.threads, execution=Execution.of(args))
    engine.prepare()
    methods = [m.strip() for m in args.methods.split(",")] if args.methods else None
    res = evaluate(engine, args.queries, args.labels, args.out, methods, args.condition, args.severity, args.seed,
                   args.k, args.l, args.label_map, args.limit, not args.no_figures, camera=args.camera,
                   place_pattern=args.place_pattern)  # fmt: skip
    print(results_markdown(res))
    print(f"wrote {args.out}/results.json, results.md" + ("" if args.no_figures else ", scatter.png, examples.png"))
    return 0
