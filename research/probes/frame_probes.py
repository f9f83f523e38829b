"""Frame-level checks behind NOTES.md sections 6, 9 and 10, replayed through the engine.

    python -m research.probes.frame_probes --work /tmp/simplace-eval --assets ../shared/assets --probe guard
    python -m research.probes.frame_probes --work /tmp/simplace-eval --assets ../shared/assets --probe agreement
    python -m research.probes.frame_probes --work /tmp/simplace-eval --assets ../shared/assets --probe weights
    python -m research.probes.frame_probes --work /tmp/simplace-eval --assets ../shared/assets --probe decision
    python -m research.probes.frame_probes --work /tmp/simplace-eval --assets ../shared/assets --probe local
    python -m research.probes.frame_probes --work /tmp/simplace-eval --assets ../shared/assets --probe gate
    python -m research.probes.frame_probes --work /tmp/simplace-eval --assets ../shared/assets --probe union
    python -m research.probes.frame_probes --work /tmp/simplace-eval --assets ../shared/assets --probe floor
    python -m research.probes.frame_probes --work /tmp/simplace-eval --assets ../shared/assets --probe errors
    python -m research.probes.frame_probes --work /tmp/simplace-eval --assets ../shared/assets --probe classes

``guard`` (section 9): two guards on step 6 (the confidence test's per-pixel weight on a frame the
correction test leaves): keep its answer only where the answer's coverage p-value is at least the
query's own ("no less normal"), or only where the query's correction p-value is below 0.5 (the prior
pulls the coverage towards the neighbours). It prints, per cell, the frames step 6 acts on, how many
each guard keeps, and the pooled road IoU of the base, the default and the two guarded defaults.

``agreement`` (section 10): among the frames whose correction test fires, the share of the template's
road (top-k, store resolution) that the query also calls road, against the same share for every
reference and its own template from other places. The frames are split by what the variant
``prior+query-both-tests`` did to them against the default (harmed: more than 2 IoU lower, helped:
more than 2 higher; from the ``both-*`` runs' per-frame records), and for each group it prints the
median agreement, the share below every reference and the query's median confidence (mean max-softmax)
on its true road pixels.

``weights`` (section 6): on the frames step 6 acts on, the default's per-pixel prior weight (the query's
normalised entropy ``H_q``) against three others: inverse-entropy weights ``w = H_q / (H_q + H_t)``, with
``H_t`` the template's normalised entropy at the same pixel (each expert counts as much as it is sure);
``H_q`` of the query's logits at the store resolution (the template's own detail); and ``H_q`` averaged
over a window of 1/8 of the image (a regional failure rather than a pixel's); and the entropy of the
decision the fusion is about alone (road against not road: the softmax collapsed to the target classes and
the rest), so that a pixel unsure only among classes that are not road keeps its label. Prints the pooled road IoU
of the base, the default and each alternative per cell (``--cells PROTOCOL/NETWORK/COLUMN,...``).

``decision`` (section 13): step 6 with the road decision's entropy as the per-pixel weight (as in
``weights``), against the default, with the frames each makes worse than the base by more than 5 road IoU.
A column may be any condition on the day queries and may carry a severity: ``frost@1``, ``snow@5``.

``local`` (section 6): the confidence test of step 6 against a local null. The default asks whether the
query is less confident than every reference; the local test asks whether it is less confident than every
one of its own top-l neighbours (l = 20: a p-value of 1/21, the level alpha), the references of the places
most like it. On the frames the correction test leaves, each test's answer is step 6's per-pixel fusion
where it fires and the query's labels where it does not. Prints, per cell, how many frames each test fires
on and the pooled road IoU of the base, the default and the local test (same ``--cells``).

``gate`` (section 10): the variant ``prior+query-both-tests`` only for a query less sure than a typical
reference (its mean confidence below the references' median), the default elsewhere: a network that is as
sure as on the references it was trained on (ESPNet CamVid at 0001TP's dusk) keeps the default's least
weight. Prints, per cell, the frames where the variant's answer differs from the default's, how many of
them the gate lets through, and the pooled road IoU of the base, the default, the variant and the gated
variant (same ``--cells``; default: GATE_CELLS).

``union`` (section 6): step 6's confidence test measured where the fusion acts. The default compares the
query's mean max-softmax over the whole image with every reference's; this test compares its mean over the
road union (its own road or the template's) with each reference's over the union of its own road and its
template's from other places, both at the store resolution. On the frames the correction test leaves, it
prints how many frames the default's test, the union test and both together fire on, and the pooled road
IoU of the base, the default, the union test in place of the default's, and both tests required (same
``--cells``).

``floor`` (section 6): on the frames the correction test fires on, the least weight ``beta`` of step 5
as a floor under step 6's per-pixel weight, ``w = max(beta, H_q)`` inside the road union: a pixel the
network is unsure of leans on the template at least as far as it would in step 6. Prints, per cell, the
frames the correction test fires on and the pooled road IoU of the base, the default and the floored
weight (same ``--cells``).

``errors`` (section 6): what the base network gets wrong about the road, and how much of it the template
could mend. Per cell: the false road and the missed road (each as a share of the true road), the share of
each that the network is sure of (normalised entropy ``H_q`` below 0.1, where step 6 leaves the query's
label), the share the template gets wrong as well and, for the false road, the commonest true (CamVid)
class and its share; among the sure pixels of the road union, how many
the template gets right where the query is wrong, and the reverse (thousands of pixels over the cell); and
the pooled road IoU of the base, the default, the template's labels in the union (the prior alone) and a
per-pixel oracle that takes, in the union, whichever of the two is right (the most any weight could reach
with this template).

``classes`` (section 6): the coverage test of step 2 class by class. Each class's deviation from the top-l
neighbours' mean share, ``|C_q[c] - C_l[c]|``, gets a p-value against the references' deviations for
that class (each against its own neighbours from other places); the test fires where the least p-value,
times the number of classes (Bonferroni), is below alpha. The total variation sums the deviations over
the classes, so one class whose share moves alone is diluted there. Prints, per cell, the share of frames
it fires on, the class that fires most, and the median base road IoU of all frames and of those it fires
on (same ``--cells``).
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from app import imaging
from app.core import fusion as fu
from app.core.calibrated import (
    DEFAULT_ALPHA,
    coverage_deviation,
    log_softmax,
    normalised_entropy,
    p_value,
    uncertainty_labels,
)
from app.engine import Analysis, Engine
from app.evaluation.conditions import apply_condition
from app.evaluation.evaluate import labelled_queries, place_of
from app.models.classes import CAMVID_CLASSES
from index_builder.rows import downsample_logits
from research import variants
from research.common import (
    CELL_SOURCES,
    PooledRoad,
    engine_for,
    labelled_frames,
    pooled_labels,
    road_frames,
    step6_acts,
    union_columns,
)

GUARD_CELLS = [
    ("queries-0006R0", "espnetv2-s2.0-cityscapes", c) for c in ("clean_day", "real_dusk", "snow", "fog", "rain")
]
GUARD_CELLS += [("main", "espnet-camvid", c) for c in ("snow", "rain", "fog")]
GUARD_CELLS += [("main", "espnetv2-s2.0-cityscapes", c) for c in ("snow", "rain")]
AGREEMENT_CELLS = [
    ("both-main", "espnet-camvid", "real_dusk"), ("both-main", "espnet-camvid", "fog"),
    ("both-main", "espnetv2-s2.0-cityscapes", "real_dusk"), ("both-main", "espnetv2-s2.0-cityscapes", "clean_day"),
    ("both-main", "espnetv2-s2.0-cityscapes", "fog"), ("both-main", "espnetv2-s2.0-cityscapes", "night"),
    ("both-main", "espnet-cityscapes", "night"), ("both-0006R0", "espnet-camvid", "real_dusk"),
    ("both-0006R0", "espnet-camvid", "clean_day"), ("both-jpeg", "espnet-cityscapes", "jpeg"),
    ("both-jpeg", "espnetv2-s2.0-cityscapes", "jpeg"),
]  # fmt: skip


WEIGHT_CELLS = [("main", n, c) for n in ("espnet-camvid", "espnetv2-s2.0-cityscapes", "espnet-cityscapes")
                for c in ("clean_day", "real_dusk", "fog", "snow", "rain", "night")]  # fmt: skip
WEIGHT_CELLS += [("queries-0006R0", "espnetv2-s2.0-cityscapes", c) for c in ("clean_day", "real_dusk", "rain")]

GATE_CELLS = [("main", "espnet-camvid", c) for c in ("real_dusk", "fog", "night", "snow", "rain")]
GATE_CELLS += [("main", "espnetv2-s2.0-cityscapes", c) for c in ("real_dusk", "night", "snow", "clean_day", "jpeg")]
GATE_CELLS += [("main", "espnet-cityscapes", c) for c in ("real_dusk", "night", "jpeg")]


def road_agreement(labels: NDArray[np.int64], template: NDArray[np.int64], road: int) -> float:
    """The share of the template's road that ``labels`` also call road."""
    t_road = template == road
    return float(((labels == road) & t_road).sum() / max(int(t_road.sum()), 1))


def reference_templates(eng: Engine, k: int = 5) -> Iterator[tuple[NDArray[np.float32], NDArray[np.float32]]]:
    """Each reference's stored logits and the template of its top-k from other places (store resolution)."""
    idx = eng.index
    for i in range(len(idx)):
        nb = idx.search(np.asarray(idx.descriptors[i]), k, exclude_place=str(idx.places[i]))
        own = np.asarray(idx.logits[i], dtype=np.float32)
        yield own, idx.stored_logits(sorted(n.id for n in nb)).astype(np.float32).mean(0)


def reference_agreements(eng: Engine, k: int = 5) -> NDArray[np.float64]:
    """Each reference's road agreement with its template from other places (sorted)."""
    return np.sort([road_agreement(fu.argmax_labels(own), fu.argmax_labels(tmpl), eng.road)
                    for own, tmpl in reference_templates(eng, k)])  # fmt: skip


def cell_of(col: str) -> tuple[str, str, int]:
    """(query folder, condition, severity) of a column of CELL_SOURCES or any condition on the day queries (``@S``)."""
    name, _, sev = col.partition("@")
    folder, cond = CELL_SOURCES.get(name, ("day", name))
    return folder, cond, int(sev or 3)


def cell_frames(eng: Engine, data: Path, col: str) -> Iterator[tuple[Analysis, NDArray[np.bool_], NDArray[np.bool_]]]:
    """A cell's frames (see ``cell_of``): analysis, valid pixels, true road pixels."""
    return road_frames(eng, data, *cell_of(col))


def guard(work: Path, assets: Path, cells: Sequence[tuple[str, ...]]) -> None:
    print("| protocol | network | column | step 6 acts on | kept: no less normal | kept: pull | base | default "
          "| guarded: no less normal | guarded: pull |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for protocol, net, col in cells:
        eng, data = engine_for(work, assets, net, protocol)
        score = PooledRoad(4, eng.road)
        acts = kept = pulled = 0
        for a, valid, t_road in cell_frames(eng, data, col):
            r, base = eng.apply(a, "prior+query"), eng.query_labels(a)
            ev, guarded, by_pull = r.extra, r.labels, r.labels
            if step6_acts(ev):
                acts += 1
                _, cl = eng.neighbour_coverages(a, False)
                p0, p1 = (p_value(coverage_deviation(fu.coverage(x, eng.n_classes), cl), eng.index.calibration)
                          for x in (base, r.labels))  # fmt: skip
                if p1 < p0:
                    guarded = base
                else:
                    kept += 1
                if ev["correction_p_value"] < 0.5:
                    pulled += 1
                else:
                    by_pull = base
            score.add((base, r.labels, guarded, by_pull), valid, t_road)
        print(f"| {protocol} | {net} | {col} | {acts} | {kept} | {pulled} | "
              + score.cells() + " |", flush=True)  # fmt: skip


def box_mean(x: NDArray[np.float32], size: tuple[int, int]) -> NDArray[np.float32]:
    """(H, W) mean over a centred window of ``size`` (the window shrinks at the edges)."""
    import torch
    import torch.nn.functional as F

    t = torch.from_numpy(np.ascontiguousarray(x))[None, None]
    kh, kw = (s | 1 for s in size)  # odd, so the window is centred
    return F.avg_pool2d(t, (kh, kw), stride=1, padding=(kh // 2, kw // 2), count_include_pad=False)[0, 0].numpy()


WEIGHT_RULES = (
    "H_q / (H_q + H_t)",
    "H_q at the store resolution",
    "H_q over a window of 1/8 the image",
    "H of the road decision",
)


def decision_entropy(columns: NDArray[np.float32], targets: Sequence[int]) -> NDArray[np.float32]:
    """(N,) entropy of the fused decision alone: softmax collapsed to each target class and "the rest",
    divided by ``ln(len(targets) + 1)`` (for road alone, the binary entropy of road against not road)."""
    t = np.exp(log_softmax(columns))[list(targets)]
    parts = np.concatenate([t, np.clip(1 - t.sum(axis=0, keepdims=True), 0, 1)])
    h = -(parts * np.log(np.maximum(parts, 1e-12))).sum(axis=0)
    return np.clip(h / np.log(len(targets) + 1), 0, 1).astype(np.float32)


def weights(work: Path, assets: Path, cells: Sequence[tuple[str, ...]]) -> None:
    print(
        "| protocol | network | column | step 6 acts on | base | default (w = H_q) | " + " | ".join(WEIGHT_RULES) + " |"
    )
    print("|---|---|---|---|---|---|" + "---|" * len(WEIGHT_RULES))
    for protocol, net, col in cells:
        eng, data = engine_for(work, assets, net, protocol)
        hw = tuple(eng.index.manifest["store_resolution"])
        n = 2 + len(WEIGHT_RULES)
        score = PooledRoad(n, eng.road)
        acts = 0
        for a, valid, t_road in cell_frames(eng, data, col):
            r, base = eng.apply(a, "prior+query"), eng.query_labels(a)
            answers = [base, r.labels] + [r.labels] * len(WEIGHT_RULES)
            if step6_acts(r.extra):
                acts += 1
                q = a.query_logits
                c, h, w_ = q.shape
                idx, qm, sm = union_columns(eng, a, base)
                hq, ht = normalised_entropy(qm), normalised_entropy(sm)
                small = downsample_logits(q[None], hw)[0].astype(np.float32)
                h_small = normalised_entropy(small.reshape(c, -1)).reshape(hw)
                yi = np.minimum(np.arange(h) * hw[0] // h, hw[0] - 1)
                xi = np.minimum(np.arange(w_) * hw[1] // w_, hw[1] - 1)
                h_full = normalised_entropy(q.reshape(c, -1)).reshape(h, w_)
                for j, w in enumerate((hq / np.maximum(hq + ht, 1e-6), h_small[yi][:, xi].reshape(-1)[idx],
                                       box_mean(h_full, (h // 8, w_ // 8)).reshape(-1)[idx],
                                       decision_entropy(qm, eng.targets))):  # fmt: skip
                    answers[2 + j] = pooled_labels(base, idx, qm, sm, w)
            score.add(answers, valid, t_road)
        print(f"| {protocol} | {net} | {col} | {acts} | " + score.cells() + " |", flush=True)


def decision(work: Path, assets: Path, cells: Sequence[tuple[str, ...]]) -> None:
    print("| protocol | network | column | step 6 acts on | base | default (w = H_q) | w = H of the road decision "
          "| worse by >5: default, decision |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for protocol, net, col in cells:
        eng, data = engine_for(work, assets, net, protocol)
        score = PooledRoad(3, eng.road)
        acts, worse = 0, np.zeros(2, dtype=int)
        for a, valid, t_road in cell_frames(eng, data, col):
            r, base = eng.apply(a, "prior+query"), eng.query_labels(a)
            by_decision = r.labels
            if step6_acts(r.extra):
                acts += 1
                idx, qm, sm = union_columns(eng, a, base)
                by_decision = pooled_labels(base, idx, qm, sm, decision_entropy(qm, eng.targets))
            iou = score.add((base, r.labels, by_decision), valid, t_road)
            worse += iou[1:] < iou[0] - 5
        print(f"| {protocol} | {net} | {col} | {acts} | " + score.cells() + f" | {worse[0]}, {worse[1]} |", flush=True)


def local(work: Path, assets: Path, cells: Sequence[tuple[str, ...]]) -> None:
    print("| protocol | network | column | left by the correction test | fires: every reference | fires: every "
          "neighbour | base | default | local test |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for protocol, net, col in cells:
        eng, data = engine_for(work, assets, net, protocol)
        score = PooledRoad(3, eng.road)
        left = fires_global = fires_local = 0
        for a, valid, t_road in cell_frames(eng, data, col):
            r, base = eng.apply(a, "prior+query"), eng.query_labels(a)
            by_local = r.labels
            if r.extra.get("correction_p_value", 1.0) >= DEFAULT_ALPHA:
                left += 1
                fires_global += step6_acts(r.extra)
                if eng.query_confidence(a) < eng.index.confidence[[n.id for n in a.neighbours]].min():
                    fires_local += 1
                    inside = fu.union_mask(base, eng.template_labels(a, False), eng.targets)
                    by_local = uncertainty_labels(a.query_logits, eng.template(a, False), inside, base)[0]
                else:
                    by_local = base
            score.add((base, r.labels, by_local), valid, t_road)
        print(f"| {protocol} | {net} | {col} | {left} | {fires_global} | {fires_local} | "
              + score.cells() + " |", flush=True)  # fmt: skip


def gate(work: Path, assets: Path, cells: Sequence[tuple[str, ...]]) -> None:
    print("| protocol | network | column | variant differs | gate lets through | base | default | variant "
          "| gated variant |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    for protocol, net, col in cells:
        eng, data = engine_for(work, assets, net, protocol)
        typical = float(np.median(eng.index.confidence))
        score = PooledRoad(4, eng.road)
        differs = through = 0
        for a, valid, t_road in cell_frames(eng, data, col):
            base, default = eng.query_labels(a), eng.apply(a, "prior+query").labels
            variant = eng.apply(a, variants.BOTH_TESTS).labels
            gated = default
            if not np.array_equal(variant, default):
                differs += 1
                if eng.query_confidence(a) < typical:
                    through += 1
                    gated = variant
            score.add((base, default, variant, gated), valid, t_road)
        print(f"| {protocol} | {net} | {col} | {differs} | {through} | " + score.cells() + " |",
              flush=True)  # fmt: skip


def union_confidence(logits: NDArray[np.float32], template: NDArray[np.float32], road: int) -> float:
    """Mean max-softmax of ``logits`` over the union of its road and the template's (one resolution)."""
    inside = (fu.argmax_labels(logits) == road) | (fu.argmax_labels(template) == road)
    conf = np.exp(log_softmax(logits).max(0))
    return float(conf[inside].mean()) if inside.any() else float(conf.mean())


def reference_union_confidences(eng: Engine, k: int = 5) -> NDArray[np.float64]:
    """Each reference's union confidence against its template from other places (sorted)."""
    return np.sort([union_confidence(own, tmpl, eng.road) for own, tmpl in reference_templates(eng, k)])


def union(work: Path, assets: Path, cells: Sequence[tuple[str, ...]]) -> None:
    print("| protocol | network | column | left by the correction test | fires: image | fires: union | fires: both "
          "| base | default | union test | both tests |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    nulls: dict[tuple[str, str], NDArray[np.float64]] = {}
    for protocol, net, col in cells:
        eng, data = engine_for(work, assets, net, protocol)
        ref = nulls.setdefault((net, protocol), reference_union_confidences(eng))
        hw = tuple(eng.index.manifest["store_resolution"])
        score = PooledRoad(4, eng.road)
        left = fires_image = fires_union = fires_both = 0
        for a, valid, t_road in cell_frames(eng, data, col):
            r, base = eng.apply(a, "prior+query"), eng.query_labels(a)
            by_union = by_both = r.labels
            if r.extra.get("correction_p_value", 1.0) >= DEFAULT_ALPHA:
                left += 1
                image = eng.query_confidence(a) < eng.index.confidence.min()
                small = downsample_logits(a.query_logits[None], hw)[0].astype(np.float32)
                tmpl = eng.index.stored_logits(sorted(m.id for m in a.top_k)).astype(np.float32).mean(0)
                in_union = union_confidence(small, tmpl, eng.road) < ref[0]
                fires_image, fires_union, fires_both = (fires_image + image, fires_union + in_union,
                                                        fires_both + (image and in_union))  # fmt: skip
                by_union = by_both = base
                if in_union:  # step 6's answer, built only where a test asks for it
                    inside = fu.union_mask(base, eng.template_labels(a, False), eng.targets)
                    by_union = uncertainty_labels(a.query_logits, eng.template(a, False), inside, base)[0]
                    by_both = by_union if image else base
            score.add((base, r.labels, by_union, by_both), valid, t_road)
        print(f"| {protocol} | {net} | {col} | {left} | {fires_image} | {fires_union} | {fires_both} | "
              + score.cells() + " |", flush=True)  # fmt: skip


def floor(work: Path, assets: Path, cells: Sequence[tuple[str, ...]]) -> None:
    print("| protocol | network | column | correction test fires | base | default | w = max(beta, H_q) |")
    print("|---|---|---|---|---|---|---|")
    for protocol, net, col in cells:
        eng, data = engine_for(work, assets, net, protocol)
        score = PooledRoad(3, eng.road)
        fires = 0
        for a, valid, t_road in cell_frames(eng, data, col):
            r, base = eng.apply(a, "prior+query"), eng.query_labels(a)
            floored = r.labels
            beta = r.extra.get("prior_weight", 0.0)
            if r.extra.get("correction_p_value", 1.0) < DEFAULT_ALPHA and beta > 0:
                fires += 1
                idx, qm, sm = union_columns(eng, a, base)
                floored = pooled_labels(base, idx, qm, sm, np.maximum(beta, normalised_entropy(qm)))
            score.add((base, r.labels, floored), valid, t_road)
        print(f"| {protocol} | {net} | {col} | {fires} | " + score.cells() + " |", flush=True)


SURE = 0.1  # normalised entropy below which step 6 moves a pixel by at most a tenth of the way


def errors(work: Path, assets: Path, cells: Sequence[tuple[str, ...]]) -> None:
    print(
        "| protocol | network | column | false road: of true road, sure, template too, commonest true class "
        "| missed road: of true road, sure, template too "
        "| sure, in the union: template right, query right (k px) | base | default | prior alone | oracle |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for protocol, net, col in cells:
        eng, data = engine_for(work, assets, net, protocol)
        score = PooledRoad(4, eng.road)
        n = np.zeros(9)  # true road, false road: all, sure, template too; missed: the same; sure: t right, q right
        false_truth = np.zeros(len(CAMVID_CLASSES))  # the CamVid label under the false road
        for a, truth, valid, t_road in labelled_frames(eng, data, *cell_of(col)):
            base = eng.query_labels(a)
            idx, _, sm = union_columns(eng, a, base)
            tl = fu.argmax_labels(sm)  # the template's labels in the union
            road_in = t_road.reshape(-1)[idx]
            v = valid.reshape(-1)[idx]
            q_ok = ((base.reshape(-1)[idx] == eng.road) == road_in) & v
            t_ok = ((tl == eng.road) == road_in) & v
            q = a.query_logits
            sure_all = normalised_entropy(q.reshape(q.shape[0], -1)) < SURE
            sure = sure_all[idx]
            q_road = (base == eng.road) & valid
            false, missed = (q_road & ~t_road).reshape(-1), (~q_road & t_road).reshape(-1)
            in_false, in_missed = false[idx], missed[idx]  # every false road pixel lies in the union
            n += [t_road.sum(), false.sum(), (false & sure_all).sum(), (in_false & ~t_ok).sum(), missed.sum(),
                  (missed & sure_all).sum(), missed.sum() - (in_missed & t_ok).sum(),
                  (sure & t_ok & ~q_ok).sum(), (sure & q_ok & ~t_ok).sum()]  # fmt: skip
            false_truth += np.bincount(truth.reshape(-1)[false], minlength=len(CAMVID_CLASSES))
            prior, oracle = base.copy(), base.copy()
            prior.reshape(-1)[idx] = tl
            mend = ~q_ok & t_ok
            oracle.reshape(-1)[idx[mend]] = tl[mend]
            score.add((base, eng.apply(a, "prior+query").labels, prior, oracle), valid, t_road)
        f, m = n[1], n[4]
        top = int(np.argmax(false_truth))
        print(f"| {protocol} | {net} | {col} | {f / n[0]:.0%}, {n[2] / max(f, 1):.0%}, {n[3] / max(f, 1):.0%}, "
              f"{CAMVID_CLASSES[top]} {false_truth[top] / max(f, 1):.0%} | "
              f"{m / n[0]:.0%}, {n[5] / max(m, 1):.0%}, {n[6] / max(m, 1):.0%} | {n[7] / 1e3:.0f}, {n[8] / 1e3:.0f} | "
              + score.cells() + " |", flush=True)  # fmt: skip


def reference_class_deviations(eng: Engine, l: int = 20) -> NDArray[np.float64]:
    """(N, C) each reference's |coverage - its top-l neighbours' mean coverage| (other places)."""
    idx = eng.index
    dev = np.zeros(idx.coverage.shape)
    for i in range(len(idx)):
        nb = idx.search(np.asarray(idx.descriptors[i]), l, exclude_place=str(idx.places[i]))
        dev[i] = np.abs(idx.coverage[i] - idx.coverage[[m.id for m in nb]].mean(0))
    return dev


def classes(work: Path, assets: Path, cells: Sequence[tuple[str, ...]]) -> None:
    print(
        "| protocol | network | column | frames | fires | fires most on (class, share) | median base IoU: all, fired |"
    )
    print("|---|---|---|---|---|---|---|")
    nulls: dict[tuple[str, str], NDArray[np.float64]] = {}
    for protocol, net, col in cells:
        eng, data = engine_for(work, assets, net, protocol)
        ref = nulls.setdefault((net, protocol), reference_class_deviations(eng))
        names = eng.segmenter.class_names
        score = PooledRoad(1, eng.road)
        fired, most, ious = [], np.zeros(eng.n_classes), []
        for a, valid, t_road in cell_frames(eng, data, col):
            _, cl = eng.neighbour_coverages(a, False)
            dev = np.abs(eng.query_coverage(a) - cl)
            p = np.array([p_value(dev[c], ref[:, c]) for c in range(eng.n_classes)])
            fires = p.min() * eng.n_classes < DEFAULT_ALPHA
            fired.append(fires)
            most[np.argmin(p)] += fires
            ious.append(score.add((eng.query_labels(a),), valid, t_road)[0])
        f, iou = np.array(fired), np.array(ious)
        top = int(np.argmax(most))
        fired_iou = f"{np.median(iou[f]):.1f}" if f.any() else "-"
        share = most[top] / max(int(f.sum()), 1)
        print(f"| {protocol} | {net} | {col} | {len(f)} | {f.mean():.0%} | {names[top]}, {share:.0%} "
              f"| {np.median(iou):.1f}, {fired_iou} |", flush=True)  # fmt: skip


def group_cell(group: list[tuple[float, float]], ref: NDArray[np.float64]) -> str:
    """n, median agreement, share below every reference, median confidence on the true road."""
    if not group:
        return "0"
    x, c = np.array(group).T
    return f"{len(group)}, {np.median(x):.2f}, {np.mean(x < ref[0]):.0%}, {np.nanmedian(c):.2f}"


def agreement(work: Path, assets: Path, cells: Sequence[tuple[str, ...]]) -> None:
    print("| run | network | column | references: median (5 %) | harmed: n, median, below every ref, confidence "
          "| helped: the same | the rest: the same |")  # fmt: skip
    print("|---|---|---|---|---|---|---|")
    nulls: dict[tuple[str, str], NDArray[np.float64]] = {}
    for tag, net, col in cells:
        protocol = "queries-0006R0" if tag == "both-0006R0" else "main"
        eng, data = engine_for(work, assets, net, protocol)
        ref = nulls.setdefault((net, protocol), reference_agreements(eng))
        table = np.asarray(eng.segmenter.label_maps["camvid"])
        records = json.loads((work / f"eval-{tag}/{net}/{col}/results.json").read_text())["per_frame"]
        by_name = {r["name"]: r for r in records}
        hw = tuple(eng.index.manifest["store_resolution"])
        folder, cond = CELL_SOURCES[col]
        groups: dict[str, list[tuple[float, float]]] = {"harmed": [], "helped": [], "rest": []}
        for f, lab in labelled_queries(data / folder, data / f"{folder}_labels", None):
            name = f.relative_to(data / folder).as_posix()
            rec = by_name[name]
            if rec["evidence"].get("correction_p_value", 1.0) >= DEFAULT_ALPHA:
                continue
            a = eng.analyse(apply_condition(imaging.decode(f), cond, 3, 0, name), 5, 20, place=place_of(eng, name))
            small = fu.argmax_labels(downsample_logits(a.query_logits[None], hw)[0].astype(np.float32))
            tmpl = fu.argmax_labels(eng.index.stored_logits([m.id for m in a.top_k]).astype(np.float32).mean(0))
            t_road = imaging.load_label(lab) == table[eng.road]
            conf = float(np.exp(log_softmax(a.query_logits).max(0))[t_road].mean()) if t_road.any() else float("nan")
            change = rec["prior+query-both-tests"] - rec["prior+query"]
            group = "harmed" if change < -2 else "helped" if change > 2 else "rest"
            groups[group].append((road_agreement(small, tmpl, eng.road), conf))

        print(f"| {tag} | {net} | {col} | {np.median(ref):.2f} ({np.quantile(ref, 0.05):.2f}) | "
              + " | ".join(group_cell(groups[k], ref) for k in ("harmed", "helped", "rest")) + " |",
              flush=True)  # fmt: skip


def main() -> None:
    cell_probes = {
        "weights": weights,
        "decision": decision,
        "local": local,
        "gate": gate,
        "union": union,
        "floor": floor,
        "errors": errors,
        "classes": classes,
    }
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/simplace-eval"))
    ap.add_argument("--assets", type=Path, required=True)
    ap.add_argument("--probe", choices=("guard", "agreement", *cell_probes), required=True)
    ap.add_argument(
        "--cells",
        default=None,
        help="PROTOCOL/NETWORK/COLUMN[@SEVERITY],... (agreement: TAG/NETWORK/COLUMN; default: the cells NOTES cites)",
    )
    args = ap.parse_args()
    defaults = {"guard": GUARD_CELLS, "agreement": AGREEMENT_CELLS, "gate": GATE_CELLS}
    cells: Sequence[tuple[str, ...]] = (
        [tuple(c.split("/")) for c in args.cells.split(",")] if args.cells else defaults.get(args.probe, WEIGHT_CELLS)
    )
    probe = cell_probes.get(args.probe) or (guard if args.probe == "guard" else agreement)
    probe(args.work, args.assets, cells)


if __name__ == "__main__":
    main()
