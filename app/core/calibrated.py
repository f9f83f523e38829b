"""The product's Prior+Query: trust the prior only as far as the query looks like a failed segmentation.

The paper weighs query against prior by ``omega = |C_l - C_k| / |C_q - C_l|``, comparing a deviation of
*means* (tiny) with a deviation of *one image* (large), so it hands nearly every pixel to the template,
even where the network is competent. Here the query's deviation is compared with the deviations the
*references themselves* show against their own neighbours, where the same network is known to work:

1. ``t = 1/2 * ||C_q - C_l||_1``: how far the query's class coverage is from its top-l neighbours'.
2. ``p = (1 + #{t_ref >= t}) / (n_ref + 1)``: the share of references (each against its top-l from
   other places) deviating at least as much; a conservative empirical p-value of "the network works".
3. Evidence weight ``beta_p = clip(ln(alpha / p) / ln(alpha (n_ref + 1)), 0, 1)``: zero unless the query
   is unusual at level ``alpha``; one when it deviates more than every reference.
4. Log-linear pooling inside the union of road pixels: ``(1 - beta) log softmax(Q) + beta log softmax(S)``
   (the evidence moves weight from the query to the prior; beta = 1 is the prior alone); the query's
   logits elsewhere.
5. The weight (rule ``"least"``, the default): a query that passes the test (p >= alpha) is left as it is.
   Otherwise ``beta`` is the *least* weight (in eighths) whose fused labels pass the same test:
   the prior is used just as far as needed to make the answer look like a working network's segmentation
   of such a place, and no further. Pixels the query is sure of keep their class at a small weight; a
   collapsed query needs a larger one, which the test finds, whatever the scale of this network's logits.
   Rule ``"evidence"`` uses ``beta_p`` directly (the earlier design, kept for comparison).
6. A query that passes the coverage test can still be a failure that keeps its class proportions (snow
   on a network that puts road in the wrong places). Rule ``"least"`` also compares the query's mean
   confidence (``mean_confidence``) with the references': where the query is less
   confident than every reference, each union pixel gets the prior's weight ``w`` = the query's
   normalised entropy there (``uncertainty_labels``), so the pixels the network is sure of keep their
   class. No constant is fitted: the level is the strictest the references allow, and the weight is the
   network's own uncertainty.
7. The trigger (with ``reference_corrections``, the default): the coverage test alone fires on a working
   network in a drive unlike the references' (the references' deviations only measure how their own
   drives differ; NOTES.md section 8). So the prior is used where it *explains* the query's anomaly: the
   correction ``c = t(labels) - t(labels with the template's in the union)`` (the union of the fusion's
   classes: the road's by default), how far the prior alone brings the coverage towards the
   neighbours', is compared with each reference's own (against its template from other places),
   ``p_c = (1 + #{c_ref >= c}) / (n + 1)``. Where ``p_c < alpha`` the weight is the least eighth whose
   answer passes the coverage test (the first eighth where the query passes it already); elsewhere the
   query is left to step 6. Rule ``"both"`` (a variant) asks the answer to pass the correction test as
   well: the least eighth after which the prior no longer explains the answer's anomaly.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from app.core import checks, kernels
from app.core.checks import CoreInputError
from app.core.fusion import (
    FusionResult,
    Logits,
    QueryLogits,
    ResizedLogits,
    argmax_labels,
    class_sigma,
    coverage,
    dense_logits,
    fusion_inputs,
    logit_columns,
    omega_and_gain,
    query_columns,
    query_dense,
    union_mask,
)
from app.core.methods import SEARCHING_RULES

#: Significance level above which a query is taken as segmented normally (the prior is not used).
DEFAULT_ALPHA = 0.05


def coverage_deviation(coverage_query: NDArray[np.floating], coverage_l: NDArray[np.floating]) -> float:
    """Total-variation distance between two coverage vectors, in [0, 1]."""
    return 0.5 * float(np.abs(np.asarray(coverage_query, np.float64) - np.asarray(coverage_l, np.float64)).sum())


def p_value(deviation: float, reference_deviations: NDArray[np.floating]) -> float:
    """``(1 + #{ref >= deviation}) / (n + 1)``: in (0, 1], never 0 (conservative)."""
    ref = np.asarray(reference_deviations, dtype=np.float64)
    if ref.ndim != 1 or ref.size == 0:
        raise CoreInputError("reference_deviations must be a non-empty 1-D array (the index's calibration)")
    return (1.0 + float(np.count_nonzero(ref >= deviation))) / (ref.size + 1.0)


def can_reach(n_reference: int, alpha: float = DEFAULT_ALPHA) -> bool:
    """Whether a test against ``n_reference`` calibration values can reach ``alpha`` at all: its smallest
    p-value is ``1 / (n + 1)``, so it needs ``alpha (n + 1) > 1`` (20 values at the default 0.05)."""
    return alpha * (n_reference + 1) > 1.0


def prior_weight(p: float, n_reference: int, alpha: float = DEFAULT_ALPHA) -> float:
    """``clip(ln(alpha/p) / ln(alpha (n+1)), 0, 1)``: 0 for p >= alpha, 1 at the smallest possible p."""
    if not 0 < alpha < 1:
        raise CoreInputError(f"alpha must lie in (0, 1), got {alpha}")
    if n_reference < 1:
        raise CoreInputError("need at least one calibration reference")
    if not can_reach(n_reference, alpha):  # too few references to reach significance: never trust the prior
        return 0.0
    return float(np.clip(math.log(alpha / p) / math.log(alpha * (n_reference + 1)), 0.0, 1.0))


def calibrated_evidence(
    coverage_query: NDArray[np.floating],
    coverage_l: NDArray[np.floating],
    reference_deviations: NDArray[np.floating],
    alpha: float = DEFAULT_ALPHA,
) -> tuple[float, float]:
    """(p, beta) for a query: steps 1-3 of the module docstring, from coverages alone (no template needed)."""
    ref = np.asarray(reference_deviations, dtype=np.float64)
    p = p_value(coverage_deviation(coverage_query, coverage_l), ref)
    return p, prior_weight(p, ref.size, alpha)


def prior_correction(
    query_labels: NDArray[np.integer],
    template_labels: NDArray[np.integer],
    union: NDArray[np.bool_],
    coverage_l: NDArray[np.floating],
    n_classes: int,
    query_coverage: NDArray[np.floating] | None = None,
) -> float:
    """``t(query) - t(query with the template's labels in union)``: the prior's pull towards the neighbours.

    Positive where the template's labels bring the coverage closer to the top-l mean (step 7 of the
    module docstring); the references' own values are the index's ``corrections``.
    """
    before, after = corrected_coverages(query_labels, template_labels, union, n_classes, query_coverage)
    return correction_between(before, after, coverage_l)


def corrected_coverages(
    query_labels: NDArray[np.integer],
    template_labels: NDArray[np.integer],
    union: NDArray[np.bool_],
    n_classes: int,
    query_coverage: NDArray[np.floating] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The query's class coverage, and the same with the template's labels inside ``union``.

    ``prior_correction`` compares both with the top-l mean; an index keeps them per reference, so that a
    change of a reference's top-l that leaves its top-k (its template) alone costs no pixel work.
    """
    a_q = np.asarray(query_labels, dtype=np.int64)
    a_s = np.asarray(template_labels, dtype=np.int64)
    n_pix = a_q.size
    if query_coverage is None:
        counts = np.bincount(a_q.reshape(-1), minlength=n_classes)[:n_classes].astype(np.float64)
    else:
        counts = np.asarray(query_coverage, dtype=np.float64) * n_pix
    inside = union.reshape(-1)
    moved = (
        counts
        - np.bincount(a_q.reshape(-1)[inside], minlength=n_classes)[:n_classes]
        + np.bincount(a_s.reshape(-1)[inside], minlength=n_classes)[:n_classes]
    )
    return counts / n_pix, moved / n_pix


def correction_between(
    before: NDArray[np.floating], after: NDArray[np.floating], coverage_l: NDArray[np.floating]
) -> float:
    """``t(before) - t(after)`` against the top-l mean coverage (``prior_correction`` from its two coverages)."""
    return coverage_deviation(before, coverage_l) - coverage_deviation(after, coverage_l)


def correction_explains(p: float, n_reference: int, alpha: float = DEFAULT_ALPHA) -> bool:
    """Whether the prior's correction is significant at ``alpha`` (with enough references to say so)."""
    return prior_weight(p, n_reference, alpha) > 0.0


def log_softmax(x: NDArray[np.floating]) -> NDArray[np.float32]:
    """Numerically stable log-softmax over the class axis of (C, H, W)."""
    a = np.asarray(x, dtype=np.float32)
    m = a.max(axis=0, keepdims=True)
    z = a - m
    return (z - np.log(np.exp(z).sum(axis=0, keepdims=True))).astype(np.float32)


POOLINGS = ("log-linear", "product")


def query_weight(beta: float, pooling: str) -> np.float32:
    """The query's weight beside the prior's ``beta``: ``1 - beta`` (log-linear) or 1 (product)."""
    if pooling not in POOLINGS:
        raise CoreInputError(f"pooling must be one of {POOLINGS}, got {pooling!r}")
    return np.float32(1.0 - beta) if pooling == "log-linear" else np.float32(1.0)


def log_prob_update(
    query_logits: NDArray[np.floating],
    template_logits: NDArray[np.floating],
    beta: float,
    mask: NDArray[np.bool_],
    pooling: str = "log-linear",
) -> NDArray[np.float32]:
    """Fuse in log-probability space inside ``mask``; ``Q`` elsewhere (and everywhere if beta=0).

    ``log-linear``: ``(1 - beta) log softmax(Q) + beta log softmax(S)`` (the evidence moves weight from
    the query to the prior; beta = 1 is the prior alone). ``product``: ``log softmax(Q) + beta log softmax(S)``
    (the query keeps its full weight).
    """
    w_q = query_weight(beta, pooling)
    q = np.asarray(query_logits, dtype=np.float32)
    out = q.copy()
    if beta <= 0.0 or not mask.any():
        return out
    fused = w_q * log_softmax(q) + np.float32(beta) * log_softmax(template_logits)
    np.copyto(out, fused, where=mask[None, :, :])
    return out


def fused_labels(
    query_logits: QueryLogits,
    template_logits: Logits,
    beta: float,
    mask: NDArray[np.bool_],
    pooling: str = "log-linear",
    query_labels: NDArray[np.integer] | None = None,
) -> NDArray[np.int64]:
    """The labels of ``log_prob_update`` without forming it: ``argmax_c w_q Q_c + beta S_c`` inside ``mask``.

    ``log softmax(x)_c = x_c - logsumexp(x)`` and the logsumexp is one number per pixel, the same for
    every class, so it never moves an argmax: the labels need no softmax, and no work outside ``mask``
    (where they are the query's own). Equal to ``argmax(log_prob_update(...))`` up to float rounding
    at exact ties.
    """
    w_q = query_weight(beta, pooling)
    q = query_logits
    base = argmax_labels(query_dense(q)) if query_labels is None else np.asarray(query_labels, dtype=np.int64)
    labels = base.copy()
    if beta <= 0.0:
        return labels
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return labels
    qm = query_columns(q, idx)
    sm = logit_columns(template_logits, idx)
    labels.reshape(-1)[idx] = argmax_labels(w_q * qm + np.float32(beta) * sm)
    return labels


#: The least sufficient weight is the first of ``j / WEIGHT_GRID`` (j = 1 .. WEIGHT_GRID) that passes. It is
#: not refined further: the exact crossing is where the answer only just passes, with the road still
#: mostly the failed query's (NOTES.md, section 4), and one step of the grid leaves a margin.
WEIGHT_GRID = 8
WEIGHT_RULES = ("least", "both", "evidence", "typical", "typical-coverage", "relative", "look")
#: Rule ``"typical"`` (a variant, NOTES.md section 17): the answer's coverage deviation must be no larger than
#: the references' median one (p >= 1/2), not merely not significant (p >= alpha).
TYPICAL_LEVEL = 0.5


def least_sufficient_weight(
    query_logits: QueryLogits,
    template_logits: Logits,
    mask: NDArray[np.bool_],
    coverage_l: NDArray[np.floating],
    reference_deviations: NDArray[np.floating],
    alpha: float = DEFAULT_ALPHA,
    pooling: str = "log-linear",
    query_labels: NDArray[np.integer] | None = None,
    template_labels: NDArray[np.integer] | None = None,
    query_coverage: NDArray[np.floating] | None = None,
    use_prior: bool = False,
    reference_corrections: NDArray[np.floating] | None = None,
    template_deviation: float | None = None,
    level: float | None = None,
) -> tuple[float, NDArray[np.int64]]:
    """The least prior weight whose fused labels pass the coverage test at ``alpha``, and those labels.

    ``level``: the p-value the answer must reach (None: ``alpha``). Above ``alpha`` (rule ``"typical"``) a
    query that passes the test still gets the first weight that reaches the level, and where no weight
    reaches it the weight whose answer comes nearest (the highest p-value, the least such weight).

    Zero when the query passes on its own, unless ``use_prior`` (the correction test fired: the search
    starts at the first step all the same). Otherwise the first weight of the grid ``j / WEIGHT_GRID`` that
    passes (the test need not be monotone in beta: the prior alone can overshoot the neighbours'
    coverage, so the search walks up from zero). Where no weight passes,
    the evidence weight ``beta_p`` (one for a query that deviates more than every reference). The union
    pixels whose label can change are gathered once: each try costs one argmax over them and a bincount.

    With ``reference_corrections`` and ``template_deviation`` (the coverage deviation of the query with
    the template's labels in ``mask``, which no weight changes) an answer must also pass the correction
    test: the prior must no longer explain its anomaly (rule ``"both"`` of ``calibrated_fusion``).
    """
    query_weight(0.0, pooling)  # validates the pooling
    q = query_logits
    n_classes = q.shape[0]
    a_q = argmax_labels(query_dense(q)) if query_labels is None else np.asarray(query_labels, dtype=np.int64)
    ref = np.asarray(reference_deviations, dtype=np.float64)
    cl = np.asarray(coverage_l, dtype=np.float64)
    n_pix = a_q.size
    if query_coverage is None:  # the labels' class counts (from their coverage where the caller has it)
        counts_q = np.bincount(a_q.reshape(-1), minlength=n_classes)[:n_classes]
    else:
        counts_q = np.rint(np.asarray(query_coverage, dtype=np.float64) * n_pix).astype(np.int64)
    beta_p = prior_weight(p_value(coverage_deviation(counts_q / n_pix, cl), ref), ref.size, alpha)
    if (beta_p == 0.0 and not use_prior) or not mask.any():  # it passes, or the prior has nothing to act on
        return 0.0, a_q.copy()
    # Each class's fused score is linear in beta, so a pixel with the same label at beta = 0 and at
    # beta = 1 keeps it for every weight in between: only the others ("hot") are recomputed per try.
    # Only their template logits are needed (a ResizedLogits forms no others).
    if pooling == "log-linear" and template_labels is not None:  # at beta = 1 the answer is the template's
        hot = np.flatnonzero(mask & (a_q != np.asarray(template_labels)))
        if isinstance(template_logits, ResizedLogits) and isinstance(q, np.ndarray):  # both in one pass
            qh, step = template_logits.columns_and_step(q, hot)
        else:  # the same values: a gather of the query's columns (on its device), the template's at them
            qh = query_columns(q, hot)
            step = logit_columns(template_logits, hot) - qh
    else:
        idx = np.flatnonzero(mask)
        s_idx = logit_columns(template_logits, idx)
        q_idx = query_columns(q, idx)
        at_1 = argmax_labels(query_weight(1.0, pooling) * q_idx + s_idx)
        changes = np.flatnonzero(a_q.reshape(-1)[idx] != at_1)
        hot, sh = idx[changes], np.take(s_idx, changes, axis=1)
        qh = np.take(q_idx, changes, axis=1)  # (C, N) in C order, so that each try's argmax streams by class
        # w_q Q + beta S as Q + beta D: one product and one sum per try
        step = sh - qh if pooling == "log-linear" else sh
    rest = counts_q - np.bincount(a_q.reshape(-1)[hot], minlength=n_classes)[:n_classes]
    qh, step = np.ascontiguousarray(qh, dtype=np.float32), np.ascontiguousarray(step, dtype=np.float32)

    corr = None if reference_corrections is None else np.asarray(reference_corrections, dtype=np.float64)
    need = alpha if level is None else level
    seen: list[tuple[float, float]] = []  # (p, beta) of each try, for the nearest answer where none reaches it

    def trial(beta: float) -> tuple[bool, NDArray[np.int64]]:
        """Whether the answer at weight ``beta`` passes, and its labels at the hot pixels."""
        inside = kernels.pooled_argmax(qh, step, np.float32(beta))  # argmax of beta * step + qh, one pass
        cov = (rest + np.bincount(inside, minlength=n_classes)[:n_classes]) / n_pix
        t = coverage_deviation(cov, cl)
        p = p_value(t, ref)
        seen.append((p, beta))
        if p < need:
            return False, inside
        if corr is None or template_deviation is None:
            return True, inside
        # the answer's own correction: the template's labels in the mask give the same coverage whatever beta
        return not correction_explains(p_value(t - template_deviation, corr), corr.size, alpha), inside

    def labels_for(inside: NDArray[np.int64]) -> NDArray[np.int64]:
        out = a_q.copy()
        out.reshape(-1)[hot] = inside
        return out

    for j in range(1, WEIGHT_GRID + 1):
        passes, inside = trial(j / WEIGHT_GRID)
        if passes:
            return j / WEIGHT_GRID, labels_for(inside)
    if level is not None and level > alpha:  # the nearest answer: the highest p-value, at the least weight
        nearest = max(seen, key=lambda pb: (pb[0], -pb[1]))[1]
        return nearest, labels_for(trial(nearest)[1])
    return beta_p, labels_for(trial(beta_p)[1])


#: The confidence statistic reads every 4th row and column: the mean of a smooth map over 1/16 of its
#: pixels, at a small share of the cost of all of them (the query's and the references' alike).
CONFIDENCE_STRIDE = 4


def mean_confidence(logits: NDArray[np.floating], stride: int = 1) -> float:
    """Mean over pixels (every ``stride``-th row and column) of the largest class probability of (C, h, w)."""
    a = np.asarray(logits)[:, ::stride, ::stride].astype(np.float32)
    z = a - a.max(axis=0, keepdims=True)
    return float((1.0 / np.exp(z).sum(axis=0)).mean())  # max softmax = 1 / sum_c exp(x_c - max)


def confidence_p_value(confidence: float, reference_confidences: NDArray[np.floating]) -> float:
    """``(1 + #{ref <= confidence}) / (n + 1)``: the share of references at most as confident (never 0)."""
    ref = np.asarray(reference_confidences, dtype=np.float64)
    if ref.ndim != 1 or ref.size == 0:
        raise CoreInputError("reference_confidences must be a non-empty 1-D array (the index's confidences)")
    return (1.0 + float(np.count_nonzero(ref <= confidence))) / (ref.size + 1.0)


def confidence_fails(p: float, n_reference: int) -> bool:
    """True where the query is less confident than every reference (the smallest p-value there is).

    The strictest level on purpose: a less confident network is often still right (rain, dusk), and the
    network is over-confident on references it was trained on, so a milder level fires on ordinary
    queries (NOTES.md, section 5). The answer for such a query is the per-pixel ``uncertainty_labels``,
    which keeps the pixels the network is sure of.
    """
    return p * (n_reference + 1.0) < 1.5


def normalised_entropy(columns: NDArray[np.floating]) -> NDArray[np.float32]:
    """(N,) entropy of softmax over (C, N) logit columns, divided by ``ln C``: 0 = sure, 1 = uniform."""
    x = np.asarray(columns, dtype=np.float32)
    z = x - x.max(axis=0, keepdims=True)
    e = np.exp(z)
    total = e.sum(axis=0)
    # H = ln sum exp(z) - sum p z
    h = np.log(total) - (e * z).sum(axis=0) / total
    return np.clip(h / np.float32(math.log(x.shape[0])), 0.0, 1.0).astype(np.float32)


def _entropy_at(
    q: QueryLogits, mask: NDArray[np.bool_]
) -> tuple[NDArray[np.intp], NDArray[np.float32], NDArray[np.float32]]:
    """The flat indices of ``mask``, the query's logit columns there and their normalised entropies."""
    idx = np.flatnonzero(mask)
    qm = query_columns(q, idx)
    return idx, qm, normalised_entropy(qm)


def uncertainty_update(
    query_logits: NDArray[np.floating],
    template_logits: NDArray[np.floating],
    mask: NDArray[np.bool_],
    weights: NDArray[np.floating] | None = None,
) -> NDArray[np.float32]:
    """The fused log-probabilities of ``uncertainty_labels`` inside ``mask`` (or of the given (H, W) per-pixel
    ``weights`` there, as ``relative_labels`` returns them); ``Q`` elsewhere."""
    q = np.asarray(query_logits, dtype=np.float32)
    out = q.copy()
    if not mask.any():
        return out
    n_classes = q.shape[0]
    if weights is None:
        idx, qm, w = _entropy_at(q, mask)
    else:
        idx = np.flatnonzero(mask)
        qm, w = query_columns(q, idx), np.asarray(weights, dtype=np.float32).reshape(-1)[idx]
    sm = np.take(np.asarray(template_logits, dtype=np.float32).reshape(n_classes, -1), idx, axis=1)
    fused = (1 - w) * log_softmax(qm[:, :, None])[:, :, 0] + w * log_softmax(sm[:, :, None])[:, :, 0]
    out.reshape(n_classes, -1)[:, idx] = fused
    return out


def _entropy_pooled(
    q: QueryLogits,
    template_logits: Logits,
    mask: NDArray[np.bool_],
    query_labels: NDArray[np.integer] | None,
    relative: bool,
) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
    """``uncertainty_labels`` (``relative`` False) and ``relative_labels`` (True): one pooling, two weights."""
    base = argmax_labels(query_dense(q)) if query_labels is None else np.asarray(query_labels, dtype=np.int64)
    labels = base.copy()
    weights = np.zeros(q.shape[1:], dtype=np.float32)
    if not mask.any():
        return labels, weights
    idx, qm, w = _entropy_at(q, mask)
    scores = logit_columns(template_logits, idx)
    if relative:  # H_q / (H_q + H_s), 0 where both are sure
        total = w + normalised_entropy(scores)
        w = np.divide(w, total, out=np.zeros_like(w), where=total > 0)
    scores -= qm
    scores *= w
    scores += qm  # (1 - w) Q + w S
    labels.reshape(-1)[idx] = argmax_labels(scores)
    weights.reshape(-1)[idx] = w
    return labels, weights


def uncertainty_labels(
    query_logits: QueryLogits,
    template_logits: Logits,
    mask: NDArray[np.bool_],
    query_labels: NDArray[np.integer] | None = None,
) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
    """Per-pixel log-linear pooling with the prior's weight ``w`` = the query's normalised entropy there.

    ``argmax_c (1 - w) log softmax(Q)_c + w log softmax(S)_c`` inside ``mask`` (the query's labels
    elsewhere): a pixel the network is sure of keeps its class, an uncertain one leans on the template.
    The two logsumexps are one number per pixel, so the labels need only ``(1 - w) Q + w S``. Returns the
    labels and the (H, W) weights (0 outside ``mask``).
    """
    return _entropy_pooled(query_logits, template_logits, mask, query_labels, relative=False)


def relative_labels(
    query_logits: QueryLogits,
    template_logits: Logits,
    mask: NDArray[np.bool_],
    query_labels: NDArray[np.integer] | None = None,
) -> tuple[NDArray[np.int64], NDArray[np.float32]]:
    """Rule ``"relative"`` (a candidate, NOTES.md section 18): ``uncertainty_labels`` with the prior's weight
    ``w = H_q / (H_q + H_s)`` at each pixel, the query's normalised entropy over the sum of both maps' (0 where
    both are sure): each source weighted by the other's uncertainty. Returns the labels and the weights."""
    return _entropy_pooled(query_logits, template_logits, mask, query_labels, relative=True)


def calibrated_fusion(
    query_logits: QueryLogits,
    template_logits: Logits,
    coverage_k: NDArray[np.floating] | Sequence[float],
    coverage_l: NDArray[np.floating] | Sequence[float],
    road_class: int | Sequence[int],
    reference_deviations: NDArray[np.floating],
    alpha: float = DEFAULT_ALPHA,
    sigma_fallback: NDArray[np.floating] | Sequence[float] | None = None,
    pooling: str = "log-linear",
    query_labels: NDArray[np.integer] | None = None,
    template_labels: NDArray[np.integer] | None = None,
    query_coverage: NDArray[np.floating] | None = None,
    with_logits: bool = True,
    rule: str = "least",
    reference_confidences: NDArray[np.floating] | None = None,
    query_confidence: float | None = None,
    reference_corrections: NDArray[np.floating] | None = None,
    coverage_evidence: bool = True,
    look_p_value: float | None = None,
) -> FusionResult:
    """The product's Prior+Query (module docstring). Shapes as in ``similar_place_fusion``.

    Args:
        reference_deviations: (n,) coverage deviations of the references against their own top-l
            neighbours from other places (stored in the index at build time).
        alpha: significance level below which the prior is used at all.
        query_labels, template_labels: the argmax of each, where the caller has it already.
        query_coverage: ``coverage(query_labels)``, where the caller has it already.
        with_logits: form the fused logits (two full log-softmaxes) and the class spreads (the paper's
            diagnostics); the labels and omega need neither.
        rule: ``"least"`` (the least weight whose answer passes the coverage test, the default),
            ``"both"`` (with ``reference_corrections``: the least weight whose answer passes the coverage
            test and the correction test, so that the prior no longer explains its anomaly),
            ``"evidence"`` (beta straight from the query's p-value, step 3), ``"typical"`` (a variant: the
            least weight whose answer is as typical as the references' median, ``TYPICAL_LEVEL``) or
            ``"typical-coverage"`` (the same only where the coverage test fails), ``"relative"`` (a
            variant: ``"least"``, and a query it would leave is pooled per pixel by ``relative_labels``),
            ``"look"`` (a variant: ``"least"``, and a query it would leave whose picture is unlike the references'
            at ``alpha``, ``look_p_value``, takes step 6's answer).
        reference_confidences, query_confidence: the references' ``mean_confidence`` values (stored in the
            index) and the query's, with the same stride. With both, rules ``"least"`` and ``"both"`` run the
            confidence test (step 6) on a query the prior is not used for (``query_confidence`` is
            read only then, so a caller that knows the prior is used may leave it out).
        reference_corrections: the references' ``prior_correction`` values (stored in the index). With
            them, rules ``"least"`` and ``"both"`` use the prior where the correction test fires (step 7) instead of
            where the coverage test does.
        look_p_value: rule ``"look"``: the query's picture-structure test against the references' thumbnails
            (``app.core.photometry``; NOTES.md section 19).
        coverage_evidence: False where the references' coverage statistics do not speak for this query
            (another camera geometry): neither the coverage nor the correction test may use the prior, so
            only the confidence test (step 6) can; ``p_value`` is still reported.

    Returns:
        FusionResult whose ``gain`` holds ``beta`` for every class (the prior's weight), ``omega`` the
        paper's tempering factor (for comparison), ``p_value``/``prior_weight`` set, and ``logits`` and
        the spreads None unless ``with_logits``.
    """
    q, s, ck, cl, targets, fallback = fusion_inputs(
        query_logits, template_logits, coverage_k, coverage_l, road_class, sigma_fallback
    )
    n_classes, h, w = q.shape
    ref = np.asarray(reference_deviations, dtype=np.float64)

    if rule not in WEIGHT_RULES:
        raise CoreInputError(f"rule must be one of {WEIGHT_RULES}, got {rule!r}")
    a_q = argmax_labels(query_dense(q)) if query_labels is None else np.asarray(query_labels, dtype=np.int64)
    if template_labels is not None:
        a_s = np.asarray(template_labels, dtype=np.int64)
    else:
        a_s = s.labels() if isinstance(s, ResizedLogits) else argmax_labels(s)
    cov_q = (
        coverage(a_q, n_classes)
        if query_coverage is None
        else checks.coverage_vector(query_coverage, n_classes, "query_coverage")
    )
    p, beta = calibrated_evidence(cov_q, cl, ref, alpha)
    passes = beta == 0.0  # the coverage test
    union = union_mask(a_q, a_s, targets)
    p_conf, pixel_weights, p_corr = None, None, None
    searches = rule in SEARCHING_RULES
    # rule "typical": the answer as typical as the references' median; "typical-coverage": only where the
    # coverage test itself fails (NOTES.md section 17)
    level = TYPICAL_LEVEL if rule == "typical" or (rule == "typical-coverage" and not passes) else None
    if not coverage_evidence:  # the tests' null does not hold for this query: no coverage trigger
        passes, beta, labels = True, 0.0, a_q.copy()
    elif searches:
        if reference_corrections is None:  # the coverage test is the trigger
            beta, labels = least_sufficient_weight(q, s, union, cl, ref, alpha, pooling, a_q, a_s, cov_q,
                                                   level=level)  # fmt: skip
        else:  # step 7: the prior is used where it explains the anomaly
            corr = np.asarray(reference_corrections, dtype=np.float64)
            c = prior_correction(a_q, a_s, union, cl, n_classes, cov_q)
            p_corr = p_value(c, corr)
            passes = not correction_explains(p_corr, corr.size, alpha)
            both = rule == "both"  # the answer must pass the correction test as well
            beta, labels = (
                (0.0, a_q.copy())
                if passes
                else least_sufficient_weight(
                    q,
                    s,
                    union,
                    cl,
                    ref,
                    alpha,
                    pooling,
                    a_q,
                    a_s,
                    cov_q,
                    use_prior=True,
                    reference_corrections=corr if both else None,
                    template_deviation=coverage_deviation(cov_q, cl) - c if both else None,
                    level=level,
                )
            )
    else:  # rule "evidence": beta from the p-value
        labels = fused_labels(q, s, beta, union, pooling, a_q)
    if searches and passes and reference_confidences is not None and query_confidence is not None:
        p_conf = confidence_p_value(query_confidence, reference_confidences)
        looks_degraded = rule == "look" and look_p_value is not None and look_p_value < alpha
        if confidence_fails(p_conf, np.asarray(reference_confidences).size) or looks_degraded:
            labels, pixel_weights = uncertainty_labels(q, s, union, a_q)
            beta = float(pixel_weights[union].mean()) if union.any() else 0.0
        elif rule == "relative":  # where the default leaves the frame: each source by the other's uncertainty
            labels, pixel_weights = relative_labels(q, s, union, a_q)
            beta = float(pixel_weights[union].mean()) if union.any() else 0.0
    q_dense = query_dense(q) if with_logits else None  # the whole map, only for the paper's diagnostics
    if q_dense is None:
        fused = None
    elif pixel_weights is not None:
        fused = uncertainty_update(q_dense, dense_logits(s), union, pixel_weights)
    else:
        fused = log_prob_update(q_dense, dense_logits(s), beta, union, pooling)
    sigma_q = None if q_dense is None else class_sigma(q_dense, a_q, fallback)
    sigma_s = class_sigma(dense_logits(s), a_s, fallback) if with_logits else None
    ones = np.ones(n_classes)
    omega, _ = omega_and_gain(cov_q, ck, cl, ones, ones, h * w)  # omega does not depend on the spreads
    return FusionResult(
        logits=fused,
        labels=labels,
        road_mask=labels == targets[0],
        union=union,
        omega=omega,
        gain=np.full(n_classes, beta, dtype=np.float64),
        sigma_query=sigma_q,
        sigma_template=sigma_s,
        coverage_query=cov_q,
        p_value=p,
        prior_weight=beta,
        confidence_p_value=p_conf,
        pixel_weights=pixel_weights,
        correction_p_value=p_corr,
    )
