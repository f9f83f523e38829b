"""The product's calibrated Prior+Query: its numbers by hand and its properties over random inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from app.core.calibrated import (
    calibrated_fusion,
    can_reach,
    confidence_fails,
    confidence_p_value,
    correction_explains,
    coverage_deviation,
    fused_labels,
    least_sufficient_weight,
    log_prob_update,
    log_softmax,
    mean_confidence,
    normalised_entropy,
    p_value,
    prior_correction,
    prior_weight,
    relative_labels,
    uncertainty_labels,
    uncertainty_update,
)
from app.core.checks import CoreInputError
from app.core.fusion import ResizedLogits, coverage, resize_logits, union_mask

REF = np.linspace(0.1, 0.4, 99)  # 99 calibration deviations


def test_p_value_and_prior_weight_by_hand() -> None:
    assert coverage_deviation(np.array([0.5, 0.5, 0.0]), np.array([0.2, 0.5, 0.3])) == pytest.approx(0.3)
    # deviation 0.45 exceeds all 99 references: p = 1/100, the smallest possible
    assert p_value(0.45, REF) == pytest.approx(0.01)
    assert prior_weight(0.01, 99, alpha=0.05) == pytest.approx(1.0)  # ln(5)/ln(5)
    # deviation 0.1 is reached by all: p = 1
    assert p_value(0.1, REF) == pytest.approx(1.0) and prior_weight(1.0, 99) == 0.0
    # p = 0.025: ln(0.05/0.025) / ln(0.05 * 100) = ln 2 / ln 5
    assert prior_weight(0.025, 99) == pytest.approx(math.log(2) / math.log(5))
    assert prior_weight(0.05, 99) == 0.0  # exactly at alpha: not significant
    assert prior_weight(0.001, 10) == 0.0  # 10 references cannot reach 5 % significance
    # the smallest p is 1/(n+1): 19 values cannot go below 0.05, 20 can; at alpha 0.1 the edge is 9 / 10
    assert [can_reach(n) for n in (1, 19, 20, 99)] == [False, False, True, True]
    assert (can_reach(9, alpha=0.1), can_reach(10, alpha=0.1)) == (False, True)
    assert prior_weight(1 / 21, 20) > 0.0 and prior_weight(1 / 20, 19) == 0.0
    with pytest.raises(CoreInputError, match="alpha"):
        prior_weight(0.1, 99, alpha=1.5)


def test_hand_computed_fusion() -> None:
    # 2 classes, 1x2 pixels; road = 1. Query: pixel 0 unsure (0.1 vs 0), pixel 1 confident class 0.
    q = np.array([[[0.1, 5.0]], [[0.0, 0.0]]], np.float32)
    s = np.array([[[0.0, 0.0]], [[3.0, 3.0]]], np.float32)  # the template says road everywhere
    lq, ls = log_softmax(q), log_softmax(s)
    # C_q = (1, 0), C_l = (0, 1): deviation 1.0 > every reference -> p = 0.01, beta = 1
    prod = calibrated_fusion(q, s, [0.0, 1.0], [0.0, 1.0], 1, REF, pooling="product", rule="evidence")
    assert prod.p_value == pytest.approx(0.01) and prod.prior_weight == pytest.approx(1.0)
    np.testing.assert_allclose(prod.logits, lq + ls, rtol=1e-6)
    # product: pixel 0 flips to road (the query was unsure), pixel 1 keeps the query's confident class 0:
    # 5 + log(1/(1+e^3)) = 1.951 > log(1/(1+e^5)) + log(e^3/(1+e^3)) = -5.05
    assert prod.labels.tolist() == [[1, 0]]
    np.testing.assert_allclose(prod.gain, [1.0, 1.0])
    # log-linear at beta = 1: the prior alone inside the union -> road on both pixels
    lin = calibrated_fusion(q, s, [0.0, 1.0], [0.0, 1.0], 1, REF, rule="evidence")
    np.testing.assert_allclose(lin.logits, ls, rtol=1e-6, atol=1e-6)
    assert lin.labels.tolist() == [[1, 1]]
    # one of 99 references deviates more than 1.0: p = (1 + 1) / 100, beta = ln(0.05/0.02) / ln(5) = 0.569
    ref = np.concatenate([REF[:98], [2.0]])
    half = calibrated_fusion(q, s, [0.0, 1.0], [0.0, 1.0], 1, ref, rule="evidence")
    assert half.p_value == pytest.approx(0.02)
    assert half.prior_weight == pytest.approx(math.log(2.5) / math.log(5))
    beta = half.prior_weight
    np.testing.assert_allclose(half.logits, (1 - beta) * lq + beta * ls, rtol=1e-5, atol=1e-6)


def test_normal_query_is_returned_unchanged() -> None:
    rng = np.random.default_rng(0)
    q = rng.normal(size=(3, 5, 6)).astype(np.float32)
    s = rng.normal(size=(3, 5, 6)).astype(np.float32)
    cov = np.bincount(q.argmax(0).ravel(), minlength=3) / 30
    r = calibrated_fusion(q, s, cov, cov, 0, REF)  # deviation 0: as ordinary as it gets
    assert r.prior_weight == 0.0
    assert np.array_equal(r.logits, q) and np.array_equal(r.labels, q.argmax(0))


@st.composite
def inputs(draw: st.DrawFn) -> dict[str, object]:
    c = draw(st.integers(2, 5))
    h, w = draw(st.integers(1, 8)), draw(st.integers(1, 8))
    el = st.floats(-60, 60, allow_nan=False, width=32)
    q = draw(hnp.arrays(np.float32, (c, h, w), elements=el))
    s = draw(hnp.arrays(np.float32, (c, h, w), elements=el))
    raw = np.array(draw(st.lists(st.floats(0, 1), min_size=c, max_size=c))) + 1e-9
    cl = raw / raw.sum()
    ref = np.sort(np.array(draw(st.lists(st.floats(0, 1), min_size=1, max_size=300))))
    return {"q": q, "s": s, "cl": cl, "ref": ref, "road": draw(st.integers(0, c - 1))}


@settings(max_examples=300, deadline=None)
@given(inputs())
def test_properties(x: dict[str, np.ndarray]) -> None:
    q, s = x["q"], x["s"]
    r = calibrated_fusion(q, s, x["cl"], x["cl"], int(x["road"]), x["ref"])
    assert r.prior_weight is not None and 0.0 <= r.prior_weight <= 1.0
    assert np.isfinite(r.logits).all()
    out = ~r.union
    assert np.array_equal(r.logits[:, out].view(np.uint32), q[:, out].view(np.uint32))  # bit-identical outside
    if r.prior_weight == 0.0:
        assert np.array_equal(r.logits, q)
    # a template equal to the query never changes a label
    same = calibrated_fusion(q, q.copy(), x["cl"], x["cl"], int(x["road"]), x["ref"])
    ties = np.sort(q, axis=0)[-1] == np.sort(q, axis=0)[-2]
    assert np.array_equal(same.labels[~ties], q.argmax(0)[~ties])


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(0, 1), min_size=1, max_size=200), st.floats(0, 1), st.floats(0, 1))
def test_more_deviation_never_means_less_prior(ref: list[float], t1: float, t2: float) -> None:
    r = np.array(ref)
    lo, hi = sorted((t1, t2))
    assert prior_weight(p_value(hi, r), len(r)) >= prior_weight(p_value(lo, r), len(r))


@pytest.mark.parametrize("pooling", ["log-linear", "product"])
def test_beta_limits_of_the_update(pooling: str) -> None:
    rng = np.random.default_rng(1)
    q = rng.normal(size=(4, 3, 3)).astype(np.float32)
    s = rng.normal(size=(4, 3, 3)).astype(np.float32) * 10
    mask = np.ones((3, 3), bool)
    assert np.array_equal(log_prob_update(q, s, 0.0, mask, pooling), q)
    # with beta = 1 a very confident template outvotes a diffuse query
    flat = np.zeros_like(q)
    np.testing.assert_array_equal(log_prob_update(flat, s, 1.0, mask, pooling).argmax(0), s.argmax(0))
    with pytest.raises(CoreInputError, match="pooling"):
        log_prob_update(q, s, 0.5, mask, "mean")


@settings(max_examples=200, deadline=None)
@given(inputs(), st.floats(0, 1), st.sampled_from(["log-linear", "product"]))
def test_labels_without_softmax_equal_the_argmax_of_the_fused_logits(x: dict[str, np.ndarray], beta: float,
                                                                     pooling: str) -> None:  # fmt: skip
    q, s = x["q"], x["s"]
    mask = (q.argmax(0) + s.argmax(0)) % 2 == 0
    full = log_prob_update(q, s, beta, mask, pooling)
    fast = fused_labels(q, s, beta, mask, pooling)
    top2 = np.sort(full, axis=0)[-2:]
    clear = (top2[1] - top2[0]) > 1e-3 * (1 + np.abs(top2[1]))  # away from float-rounding ties
    assert np.array_equal(fast[clear], full.argmax(0)[clear])
    assert np.array_equal(fast[~mask], q.argmax(0)[~mask])  # the query's own labels outside the mask


def test_labels_only_fusion_matches_the_full_one() -> None:
    rng = np.random.default_rng(3)
    q = rng.normal(size=(5, 16, 20)).astype(np.float32) * 3
    s = rng.normal(size=(5, 16, 20)).astype(np.float32) * 3
    cl = np.full(5, 0.2)
    ref = np.full(99, 0.01)  # every query deviates more than the references: beta = 1
    full = calibrated_fusion(q, s, cl, cl, 2, ref, rule="evidence")
    fast = calibrated_fusion(q, s, cl, cl, 2, ref, query_labels=q.argmax(0), template_labels=s.argmax(0),
                             with_logits=False, rule="evidence")  # fmt: skip
    assert fast.logits is None and fast.sigma_query is None and full.logits is not None
    assert full.sigma_query is not None and full.prior_weight == pytest.approx(1.0)
    assert np.array_equal(fast.labels, full.labels) and np.array_equal(fast.union, full.union)
    assert np.array_equal(full.labels, full.logits.argmax(0))
    np.testing.assert_allclose(fast.omega, full.omega)


def test_least_weight_by_hand() -> None:
    # 2 classes, 1x4 pixels, road = 1. The query sees no road; its neighbours' coverage is half road.
    q = np.array([[[2.0, 1.0, 0.5, 3.0]], [[0.0, 0.0, 0.0, 0.0]]], np.float32)
    s = np.array([[[0.0, 0.0, 0.0, 0.0]], [[2.0, 2.0, 2.0, 2.0]]], np.float32)
    cl = np.array([0.5, 0.5])
    ref = np.linspace(0.0, 0.3, 99)  # references deviate at most 0.3 from their neighbours
    mask = union_mask(q.argmax(0), s.argmax(0), [1])  # every pixel (the template says road)
    beta, labels = least_sufficient_weight(q, s, mask, cl, ref)
    # the query alone deviates 0.5 (p = 0.01); pixels flip to road in the order of their margins
    # (0.5, 1.0, 2.0, 3.0 against 2.0): one flip gives deviation 0.25 (p = 0.18 >= 0.05: passes).
    # Pixel 2 flips once 0.5 (1 - b) < 2 b, b > 0.2; the prior alone (all road, deviation 0.5) would fail
    # again: the search walks up the grid of eighths (0.125 fails, 0.25 passes).
    assert labels.tolist() == [[0, 0, 1, 0]]
    assert beta == 0.25
    # a query that passes on its own is left as it is
    b0, l0 = least_sufficient_weight(q, s, mask, np.array([1.0, 0.0]), ref)
    assert b0 == 0.0 and np.array_equal(l0, q.argmax(0))
    # references that never deviate: only all-road passes, first when 3 (1 - b) < 2 b, b > 0.6
    b1, l1 = least_sufficient_weight(q, s, mask, np.array([0.0, 1.0]), np.zeros(99))
    assert b1 == 0.625 and l1.tolist() == [[1, 1, 1, 1]]
    # the template leaves pixel 3 outside the road union, so no weight passes: the evidence weight
    # (p = 0.01, the least possible: beta 1, the prior alone inside the union)
    s3 = s.copy()
    s3[0, 0, 3] = 5.0
    m3 = union_mask(q.argmax(0), s3.argmax(0), [1])
    b2, l2 = least_sufficient_weight(q, s3, m3, np.array([0.0, 1.0]), np.zeros(99))
    assert b2 == 1.0 and l2.tolist() == [[1, 1, 1, 0]]


@settings(max_examples=300, deadline=None)
@given(inputs(), st.sampled_from(["log-linear", "product"]))
def test_least_weight_properties(x: dict[str, np.ndarray], pooling: str) -> None:
    q, s, cl, ref = x["q"], x["s"], x["cl"], x["ref"]
    road = int(x["road"])
    a_q = q.argmax(0)
    mask = union_mask(a_q, s.argmax(0), [road])
    beta, labels = least_sufficient_weight(q, s, mask, cl, ref, pooling=pooling)
    given_labels = least_sufficient_weight(q, s, mask, cl, ref, pooling=pooling, query_labels=a_q,
                                           template_labels=s.argmax(0),
                                           query_coverage=coverage(a_q, len(cl)))  # fmt: skip
    assert given_labels[0] == beta and np.array_equal(given_labels[1], labels)  # the same with them handed in
    assert 0.0 <= beta <= 1.0
    assert np.array_equal(labels[~mask], a_q[~mask])  # the query's own labels outside the union
    n = len(ref)

    def p_of(lab: np.ndarray) -> float:
        return p_value(coverage_deviation(coverage(lab, len(cl)), cl), ref)

    if prior_weight(p_of(a_q), n) == 0.0 or not mask.any():
        assert beta == 0.0 and np.array_equal(labels, a_q)  # untouched when the query passes
        return
    assert beta > 0.0
    w_q = 1.0 - beta if pooling == "log-linear" else 1.0
    top2 = np.sort(w_q * q.astype(np.float64) + beta * s, axis=0)[-2:]
    clear = (top2[1] - top2[0]) > 1e-3 * (1 + np.abs(top2[1]))  # away from float-rounding ties
    assert np.array_equal(labels[clear], fused_labels(q, s, beta, mask, pooling, a_q)[clear])
    grid = [p_of(fused_labels(q, s, j / 8, mask, pooling, a_q)) for j in range(1, 9)]
    if any(g >= 0.05 for g in grid):  # the answer passes the test the query failed...
        assert p_of(labels) >= 0.05
        first = next(j for j, g in enumerate(grid, 1) if g >= 0.05)
        assert beta == first / 8  # ...at the first weight of the grid that passes
    else:  # or no weight passes, and the evidence weight is used
        assert beta == prior_weight(p_of(a_q), n)


def test_calibrated_fusion_rules() -> None:
    rng = np.random.default_rng(5)
    q = rng.normal(size=(3, 10, 12)).astype(np.float32)
    s = rng.normal(size=(3, 10, 12)).astype(np.float32) * 4
    s[1] += 3.0  # the template favours class 1 (road)
    cl = np.array([0.2, 0.6, 0.2])
    ref = np.linspace(0.0, 0.1, 99)
    least = calibrated_fusion(q, s, cl, cl, 1, ref)
    evid = calibrated_fusion(q, s, cl, cl, 1, ref, rule="evidence")
    assert least.p_value == evid.p_value and least.p_value < 0.05
    assert 0.0 < least.prior_weight < evid.prior_weight == 1.0  # the least sufficient weight is smaller
    assert least.logits is not None and np.array_equal(least.labels, least.logits.argmax(0))
    with pytest.raises(CoreInputError, match="rule"):
        calibrated_fusion(q, s, cl, cl, 1, ref, rule="most")


@pytest.mark.parametrize("rule", ["least", "evidence"])
@pytest.mark.parametrize("pooling", ["log-linear", "product"])
def test_a_lazily_resized_template_gives_the_same_answer(rule: str, pooling: str) -> None:
    # The service hands the fusion a ResizedLogits (evaluated at the pixels it needs): every output
    # equals the fusion's with the whole resized map.
    rng = np.random.default_rng(11)
    q = rng.normal(size=(4, 24, 32)).astype(np.float32) * 2
    q[1] -= 2.0  # the query sees little road...
    small = rng.normal(size=(4, 6, 8)).astype(np.float32)
    small[1] += 1.5  # ...its template a lot
    cl = np.array([0.2, 0.5, 0.2, 0.1])
    ref = np.linspace(0.0, 0.3, 99)
    lazy = ResizedLogits(small, (24, 32))
    dense = resize_logits(small, (24, 32))
    for kw in ({}, {"query_labels": q.argmax(0), "template_labels": dense.argmax(0)}):
        a = calibrated_fusion(q, lazy, cl, cl, 1, ref, pooling=pooling, rule=rule, with_logits=False, **kw)
        b = calibrated_fusion(q, dense, cl, cl, 1, ref, pooling=pooling, rule=rule, with_logits=False, **kw)
        assert a.prior_weight == b.prior_weight and a.prior_weight is not None and a.prior_weight > 0
        assert np.array_equal(a.labels, b.labels) and np.array_equal(a.union, b.union)
    full = calibrated_fusion(q, lazy, cl, cl, 1, ref, pooling=pooling, rule=rule)  # diagnostics need the map
    assert full.logits is not None and full.sigma_template is not None
    with pytest.raises(CoreInputError, match="same"):
        calibrated_fusion(q, ResizedLogits(small, (24, 30)), cl, cl, 1, ref)
    bad = small.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(CoreInputError, match="NaN"):
        calibrated_fusion(q, ResizedLogits(bad, (24, 32)), cl, cl, 1, ref)


def test_confidence_statistics_by_hand() -> None:
    # Two classes, logits (ln 3, 0): probabilities (3/4, 1/4); a uniform pixel: (1/2, 1/2).
    x = np.array([[[math.log(3), 0.0]], [[0.0, 0.0]]], np.float32)
    assert mean_confidence(x) == pytest.approx((0.75 + 0.5) / 2)
    h = -(0.75 * math.log(0.75) + 0.25 * math.log(0.25)) / math.log(2)
    np.testing.assert_allclose(normalised_entropy(x.reshape(2, -1)), [h, 1.0], rtol=1e-6)
    assert normalised_entropy(np.array([[80.0], [0.0], [0.0]]))[0] == pytest.approx(0.0, abs=1e-6)
    # several unsure columns at once, each its own entropy (against the definition, one column at a time)
    cols = np.array([[1.0, 0.2, -1.0, 3.0], [0.0, 0.4, 2.0, 3.0], [-2.0, 0.1, 0.5, 0.0]], np.float64)
    p = np.exp(cols) / np.exp(cols).sum(axis=0)
    want = -(p * np.log(p)).sum(axis=0) / math.log(3)
    got = normalised_entropy(cols)
    np.testing.assert_allclose(got, want, rtol=1e-5)
    assert got.dtype == np.float32 and got.shape == (4,)
    ref = np.linspace(0.6, 0.9, 99)
    assert confidence_p_value(0.5, ref) == pytest.approx(0.01)  # below every reference: 1 / (n + 1)
    assert confidence_p_value(0.6, ref) == pytest.approx(0.02)  # ties count as at most as confident
    assert confidence_p_value(0.95, ref) == pytest.approx(1.0)
    assert confidence_fails(0.01, 99) and not confidence_fails(0.02, 99)
    with pytest.raises(CoreInputError, match="confidences"):
        confidence_p_value(0.5, np.zeros(0))


def test_uncertainty_labels_keep_the_sure_pixels() -> None:
    # 3 classes, 1x3 pixels; the template says class 2 everywhere. Pixel 0: the query is sure of class 0;
    # pixel 1: the query is uniform; pixel 2: unsure class 1, outside the mask.
    q = np.array([[[20.0, 0.0, 0.0]], [[0.0, 0.0, 0.4]], [[0.0, 0.0, 0.0]]], np.float32)
    s = np.array([[[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], [[2.0, 2.0, 2.0]]], np.float32)
    mask = np.array([[True, True, False]])
    labels, wmap = uncertainty_labels(q, s, mask)
    assert labels.tolist() == [[0, 2, 1]]
    w = normalised_entropy(q.reshape(3, -1)[:, :2])
    assert w[0] < 1e-6 and w[1] == pytest.approx(1.0)
    np.testing.assert_allclose(wmap, [[w[0], w[1], 0.0]], atol=1e-6)  # the weights: 0 outside the mask
    fused = uncertainty_update(q, s, mask)
    assert np.array_equal(fused[:, 0, 2], q[:, 0, 2])  # outside the mask: the query's logits
    assert np.array_equal(fused.argmax(0), labels)
    np.testing.assert_allclose(fused[:, 0, 1], log_softmax(s)[:, 0, 1], rtol=1e-6)  # w = 1: the prior alone
    empty, w0 = uncertainty_labels(q, s, np.zeros((1, 3), bool))
    assert np.array_equal(empty, q.argmax(0)) and not w0.any()


def test_rule_relative_weighs_each_map_by_the_others_uncertainty_where_the_default_leaves_the_frame() -> None:
    # 3 classes, 1x4 pixels. Pixel 0: the query is sure of class 0, the template unsure (keeps 0); pixel 1: the
    # query uniform, the template sure of 2 (takes 2); pixel 2: both sure and disagree (the surer, the template,
    # decides); pixel 3: outside the mask.
    q = np.array([[[20.0, 0.0, 1.0, 0.0]], [[0.0, 0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0, 0.0]]], np.float32)
    q[0, 0, 2] = 12.0
    s = np.array([[[0.0, 0.0, 0.0, 0.0]], [[0.3, 0.0, 0.0, 0.0]], [[0.0, 20.0, 20.0, 0.0]]], np.float32)
    mask = np.array([[True, True, True, False]])
    labels, wmap = relative_labels(q, s, mask)
    h_q, h_s = normalised_entropy(q.reshape(3, -1)[:, :3]), normalised_entropy(s.reshape(3, -1)[:, :3])
    np.testing.assert_allclose(wmap[0, :3], h_q / (h_q + h_s), rtol=1e-5)
    assert wmap[0, 3] == 0.0 and wmap[0, 0] < 1e-6 and wmap[0, 1] > 1 - 1e-6
    assert labels.tolist() == [[0, 2, 2, 0]]
    # in the fusion: a query the trigger and step 6 leave (as confident as the references) is pooled so
    rng = np.random.default_rng(5)
    qq = rng.normal(size=(3, 12, 16)).astype(np.float32)
    ss = rng.normal(size=(3, 12, 16)).astype(np.float32) * 3
    cov = np.bincount(qq.argmax(0).ravel(), minlength=3) / qq[0].size
    conf = mean_confidence(qq)
    refs = np.linspace(conf - 0.1, conf + 0.1, 50)
    r = calibrated_fusion(qq, ss, cov, cov, 0, REF, reference_confidences=refs, query_confidence=conf,
                          rule="relative")  # fmt: skip
    want, w = relative_labels(qq, ss, r.union)
    assert np.array_equal(r.labels, want) and r.prior_weight == pytest.approx(float(w[r.union].mean()))
    assert r.logits is not None and np.array_equal(r.logits.argmax(0), r.labels)
    least = calibrated_fusion(qq, ss, cov, cov, 0, REF, reference_confidences=refs, query_confidence=conf)
    assert least.prior_weight == 0.0 and np.array_equal(least.labels, qq.argmax(0))  # the default leaves it


def test_rule_look_takes_step_6s_answer_where_the_picture_is_unlike_the_references_and_only_there() -> None:
    rng = np.random.default_rng(5)
    q = rng.normal(size=(3, 12, 16)).astype(np.float32)
    s = rng.normal(size=(3, 12, 16)).astype(np.float32) * 3
    cov = np.bincount(q.argmax(0).ravel(), minlength=3) / q[0].size
    conf = mean_confidence(q)
    refs = np.linspace(conf - 0.1, conf + 0.1, 50)  # as confident as the references: step 6 leaves it
    kw = {"reference_confidences": refs, "query_confidence": conf, "rule": "look"}
    degraded = calibrated_fusion(q, s, cov, cov, 0, REF, look_p_value=0.01, **kw)  # type: ignore[arg-type]
    want, wmap = uncertainty_labels(q, s, degraded.union)
    assert np.array_equal(degraded.labels, want) and not np.array_equal(want, q.argmax(0))
    assert degraded.prior_weight == pytest.approx(float(wmap[degraded.union].mean())) and degraded.prior_weight > 0
    for p_look in (0.05, 0.5, None):  # a picture like the references' (or none measured): left as it is
        left = calibrated_fusion(q, s, cov, cov, 0, REF, look_p_value=p_look, **kw)  # type: ignore[arg-type]
        assert left.prior_weight == 0.0 and np.array_equal(left.labels, q.argmax(0)), p_look
    # the default ignores the picture test
    least = calibrated_fusion(q, s, cov, cov, 0, REF, reference_confidences=refs, query_confidence=conf,
                              look_p_value=0.01)  # fmt: skip
    assert least.prior_weight == 0.0


def test_the_confidence_test_acts_only_on_a_passing_query_less_sure_than_every_reference() -> None:
    rng = np.random.default_rng(5)
    q = rng.normal(size=(3, 12, 16)).astype(np.float32) * 0.3  # an unsure network
    s = rng.normal(size=(3, 12, 16)).astype(np.float32) * 3
    cov = np.bincount(q.argmax(0).ravel(), minlength=3) / q[0].size
    sure = np.linspace(0.9, 0.99, 50)  # every reference far more confident than this query
    conf = mean_confidence(q)
    r = calibrated_fusion(q, s, cov, cov, 0, REF, reference_confidences=sure, query_confidence=conf)
    assert r.p_value == 1.0 and r.confidence_p_value == pytest.approx(1 / 51)
    want, wmap = uncertainty_labels(q, s, r.union)
    mean_w = float(wmap[r.union].mean())
    assert np.array_equal(r.labels, want) and not np.array_equal(r.labels, q.argmax(0))
    assert r.prior_weight == pytest.approx(mean_w) and 0 < mean_w <= 1
    assert r.pixel_weights is not None and np.array_equal(r.pixel_weights, wmap)
    assert r.logits is not None and np.array_equal(r.logits.argmax(0), r.labels)
    # A query as confident as the least confident reference, or the rule "evidence": left as it is.
    for kw in ({"reference_confidences": np.r_[conf, sure], "query_confidence": conf},
               {"reference_confidences": sure, "query_confidence": conf, "rule": "evidence"}):  # fmt: skip
        left = calibrated_fusion(q, s, cov, cov, 0, REF, **kw)  # type: ignore[arg-type]
        assert left.prior_weight == 0.0 and np.array_equal(left.labels, q.argmax(0))
    assert calibrated_fusion(q, s, cov, cov, 0, REF).confidence_p_value is None  # not asked for


def test_the_confidence_test_waits_for_the_coverage_test_to_pass() -> None:
    # A query whose coverage fails the test but has no road for the prior to act on (an empty union):
    # the least weight is 0, yet the confidence test does not run, so its statistic need not be measured.
    rng = np.random.default_rng(6)
    q = rng.normal(size=(3, 12, 16)).astype(np.float32) * 0.3
    q[0] -= 10.0  # no road anywhere in the query
    s = q.copy()  # nor in the template
    cov = np.bincount(q.argmax(0).ravel(), minlength=3) / q[0].size
    far = np.array([0.9, 0.05, 0.05])  # the neighbours are mostly road: the coverage test fails
    r = calibrated_fusion(q, s, far, far, 0, REF, reference_confidences=np.ones(50), query_confidence=0.0)
    assert r.p_value is not None and r.p_value < 0.05 and not r.union.any()
    assert r.prior_weight == 0.0 and r.confidence_p_value is None and r.pixel_weights is None
    assert np.array_equal(r.labels, q.argmax(0)) and not np.allclose(cov, far)


@settings(max_examples=200, deadline=None)
@given(inputs())
def test_uncertainty_path_properties(x: dict[str, np.ndarray]) -> None:
    # References all surer than any query can be: every query that passes the coverage test is fused per
    # pixel. Outside the union the answer is the query's; the mean weight is a weight.
    q, s = x["q"], x["s"]
    r = calibrated_fusion(q, s, x["cl"], x["cl"], int(x["road"]), x["ref"], reference_confidences=np.ones(20),
                          query_confidence=mean_confidence(q))  # fmt: skip
    assert r.prior_weight is not None and 0.0 <= r.prior_weight <= 1.0
    assert np.array_equal(r.labels[~r.union], q.argmax(0)[~r.union])
    assert r.logits is not None and np.isfinite(r.logits).all()
    if r.confidence_p_value is not None:  # the coverage test passed, so the per-pixel path ran
        want, _ = uncertainty_labels(q, s, r.union)
        assert np.array_equal(r.labels, want)


def test_prior_correction_by_hand() -> None:
    # 2 classes, road = 0, 2x2 pixels. The query sees no road; its neighbours are half road.
    a_q = np.ones((2, 2), np.int64)
    a_s = np.array([[0, 1], [0, 1]])  # the template: road on the left
    union = union_mask(a_q, a_s, [0])
    cl = np.array([0.5, 0.5])
    # t(query) = 0.5; with the template's labels in the union the coverage is (0.5, 0.5): t = 0
    assert prior_correction(a_q, a_s, union, cl, 2) == pytest.approx(0.5)
    assert prior_correction(a_q, a_s, union, cl, 2, query_coverage=np.array([0.0, 1.0])) == pytest.approx(0.5)
    # 3 classes: the query deviates in class 1 against class 2, with no road anywhere: nothing to correct
    b_q, b_s = np.ones((2, 2), np.int64), np.full((2, 2), 2)
    assert prior_correction(b_q, b_s, union_mask(b_q, b_s, [0]), np.array([0.0, 0.0, 1.0]), 3) == 0.0
    # the template can also pull the wrong way: road where the neighbours have none
    c_q = np.full((2, 2), 1)
    assert prior_correction(c_q, a_s, union_mask(c_q, a_s, [0]), np.array([0.0, 1.0]), 2) == pytest.approx(-0.5)
    assert correction_explains(0.01, 99) and not correction_explains(0.05, 99)
    assert not correction_explains(0.001, 10)  # 10 references cannot reach 5 % significance


def _collapsed_and_shifted() -> tuple[np.ndarray, ...]:
    """(collapsed, shifted, template, neighbours' coverage): two queries failing the coverage test (road = 0).

    Collapsed: the query sees no road where the template sees half the image as road, so the prior
    explains the deviation. Shifted: its road is right and the deviation lies between two other classes.
    """
    rng = np.random.default_rng(3)
    h, w = 12, 18
    s = rng.normal(size=(3, h, w)).astype(np.float32) * 0.1
    s[0, :, :9] += 8.0  # road on the left half
    s[1, :, 9:] += 8.0
    collapsed = rng.normal(size=(3, h, w)).astype(np.float32) * 0.1
    collapsed[1] += 1.0  # class 1 everywhere, not sure of it
    shifted = s.copy()
    shifted[2, :, 9:] += 16.0  # class 2 where the template has class 1
    cl = np.array([0.5, 0.5, 0.0])
    return collapsed, shifted, s, cl


def test_the_correction_test_uses_the_prior_only_where_it_explains_the_anomaly() -> None:
    collapsed, shifted, s, cl = _collapsed_and_shifted()
    corrections = np.linspace(-0.05, 0.1, 99)  # the references' own corrections: small
    for q in (collapsed, shifted):  # both fail the coverage test: t = 0.5 against references up to 0.4
        cov = np.bincount(q.argmax(0).ravel(), minlength=3) / q[0].size
        assert p_value(coverage_deviation(cov, cl), REF) < 0.05
    fixed = calibrated_fusion(collapsed, s, cl, cl, 0, REF, reference_corrections=corrections)
    assert fixed.correction_p_value == pytest.approx(0.01) and fixed.prior_weight is not None
    assert fixed.prior_weight > 0 and (fixed.labels == 0).mean() > 0.25  # the road is back
    left = calibrated_fusion(shifted, s, cl, cl, 0, REF, reference_corrections=corrections)
    assert left.correction_p_value is not None and left.correction_p_value > 0.5  # its road is the template's
    assert left.prior_weight == 0.0 and np.array_equal(left.labels, shifted.argmax(0))
    # the coverage trigger (no corrections given) would have fused the shifted query
    assert calibrated_fusion(shifted, s, cl, cl, 0, REF).prior_weight > 0  # type: ignore[operator]


def test_a_significant_correction_uses_the_prior_even_where_the_coverage_looks_normal() -> None:
    collapsed, _, s, cl = _collapsed_and_shifted()
    cov = np.bincount(collapsed.argmax(0).ravel(), minlength=3) / collapsed[0].size
    wide = np.linspace(0.1, 0.99, 99)  # a null so wide that the query's coverage passes
    tight = np.linspace(-0.05, 0.1, 99)
    r = calibrated_fusion(collapsed, s, cl, cl, 0, wide, reference_corrections=tight)
    assert r.p_value is not None and r.p_value >= 0.05 and r.correction_p_value == pytest.approx(0.01)
    # the least weight that passes the coverage test, where the query passes already: the grid's first step
    want = fused_labels(collapsed, s, 1 / 8, r.union)
    assert r.prior_weight == pytest.approx(1 / 8) and np.array_equal(r.labels, want)
    assert not np.array_equal(r.labels, collapsed.argmax(0)) and not np.allclose(cov, cl)
    # no corrections in the index's range: the correction test does not fire, the query is left
    same = calibrated_fusion(collapsed, s, cl, cl, 0, wide, reference_corrections=np.full(99, 1.0))
    assert same.prior_weight == 0.0 and np.array_equal(same.labels, collapsed.argmax(0))


def test_rule_both_uses_the_prior_until_it_no_longer_explains_the_anomaly() -> None:
    collapsed, _, s, cl = _collapsed_and_shifted()
    sure = collapsed.copy()
    sure[1] += 3.0  # class 1 everywhere, and sure of it: a confident collapse
    wide = np.linspace(0.1, 0.99, 99)  # a null so wide that the query's coverage passes
    tight = np.linspace(-0.05, 0.1, 99)
    least = calibrated_fusion(sure, s, cl, cl, 0, wide, reference_corrections=tight)
    assert least.prior_weight == pytest.approx(1 / 8) and not (least.labels == 0).any()  # the road stays lost
    both = calibrated_fusion(sure, s, cl, cl, 0, wide, reference_corrections=tight, rule="both")
    assert both.prior_weight == pytest.approx(3 / 8) and (both.labels == 0).mean() > 0.45  # the road is back
    assert np.array_equal(both.labels, fused_labels(sure, s, 3 / 8, both.union))
    # the least such eighth: the answers at 1/8 and 2/8 leave a correction no working reference shows
    a_s = s.argmax(0)
    for beta, explained in ((1 / 8, True), (2 / 8, True), (3 / 8, False)):
        c = prior_correction(fused_labels(sure, s, beta, both.union), a_s, both.union, cl, 3)
        assert correction_explains(p_value(c, tight), tight.size) == explained
    # without the corrections there is no correction test: rule "both" is rule "least" with the coverage trigger
    alone = calibrated_fusion(sure, s, cl, cl, 0, wide, rule="both")
    assert alone.prior_weight == calibrated_fusion(sure, s, cl, cl, 0, wide).prior_weight == 0.0


@settings(max_examples=200, deadline=None)
@given(inputs(), st.lists(st.floats(-1, 1), min_size=1, max_size=60))
def test_correction_trigger_properties(x: dict[str, np.ndarray], corr: list[float]) -> None:
    q, s, cl, ref = x["q"], x["s"], x["cl"], x["ref"]
    road = int(x["road"])
    corrections = np.sort(np.array(corr))
    r = calibrated_fusion(q, s, cl, cl, road, ref, reference_corrections=corrections)
    assert r.prior_weight is not None and 0.0 <= r.prior_weight <= 1.0 and r.correction_p_value is not None
    assert np.array_equal(r.labels[~r.union], q.argmax(0)[~r.union])  # the query's own labels outside
    assert r.logits is not None and np.isfinite(r.logits).all()
    a_q, a_s = q.argmax(0), s.argmax(0)
    c = prior_correction(a_q, a_s, union_mask(a_q, a_s, [road]), cl, len(cl))
    assert r.correction_p_value == pytest.approx(p_value(c, corrections))
    if not correction_explains(r.correction_p_value, corrections.size):  # left as it is (no confidence test)
        assert r.prior_weight == 0.0 and np.array_equal(r.labels, a_q)
    else:  # the least weight of the coverage path, started at the first step
        beta, labels = least_sufficient_weight(q, s, r.union, cl, ref, use_prior=True)
        assert r.prior_weight == beta and np.array_equal(r.labels, labels)


def _random_scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(query, template, C_l, reference deviations): road on the template's left, the query leaning to class 1
    by a random margin, and a null of random width (so the search ends anywhere on its grid, or not at all)."""
    s = rng.normal(size=(3, 9, 11)).astype(np.float32)
    s[0, :, :5] += 3.0
    s[1, :, 5:] += 3.0
    q = rng.normal(size=(3, 9, 11)).astype(np.float32)
    q[1] += rng.uniform(0, 4)
    cl = np.array([5 / 11, 6 / 11, 0.0])
    return q, s, cl, np.sort(rng.uniform(0, rng.uniform(0.05, 0.6), 99))


def _least_weight_oracle(
    q: np.ndarray, s: np.ndarray, mask: np.ndarray, cl: np.ndarray, ref: np.ndarray, pooling: str
) -> tuple[float, np.ndarray, str]:
    """The least-weight rule by its definition: fuse at each eighth in turn and test the whole answer."""
    n = q.shape[0]

    def deviation(lab: np.ndarray) -> float:
        return coverage_deviation(np.bincount(lab.ravel(), minlength=n) / lab.size, cl)

    beta_p = prior_weight(p_value(deviation(q.argmax(0)), ref), ref.size)
    if beta_p == 0.0 or not mask.any():
        return 0.0, q.argmax(0), "passes"
    for j in range(1, 9):
        lab = fused_labels(q, s, j / 8, mask, pooling)
        if p_value(deviation(lab), ref) >= 0.05:
            return j / 8, lab, "grid"
    return beta_p, fused_labels(q, s, beta_p, mask, pooling), "evidence"


def test_the_least_sufficient_weight_is_the_first_eighth_whose_whole_answer_passes() -> None:
    # random scenes and nulls, both poolings, the template dense and lazy, with and without the caller's
    # caches: every way in must give the oracle's weight and labels
    outcomes: set[tuple[str, str, float]] = set()
    for seed in range(40):
        rng = np.random.default_rng(seed)
        q, s, cl, ref = _random_scene(rng)
        a_q, a_s = q.argmax(0), s.argmax(0)
        mask = union_mask(a_q, a_s, (0,))
        lazy = ResizedLogits(s, s.shape[1:])
        for pooling in ("log-linear", "product"):
            want, labels, how = _least_weight_oracle(q, s, mask, cl, ref, pooling)
            outcomes.add((pooling, how, want))
            cached = {"query_labels": a_q, "template_labels": a_s, "query_coverage": coverage(a_q, 3)}
            for template in (s, lazy):
                for kw in ({}, cached):
                    beta, got = least_sufficient_weight(q, template, mask, cl, ref, pooling=pooling, **kw)
                    assert beta == pytest.approx(want), (seed, pooling, kw.keys())
                    np.testing.assert_array_equal(got, labels)
    # the cases reach every kind of answer, the grid's last steps among them
    for pooling in ("log-linear", "product"):
        assert {how for p, how, _ in outcomes if p == pooling} == {"passes", "grid", "evidence"}
    assert any(p == "product" and how == "grid" and w >= 7 / 8 for p, how, w in outcomes)


def test_rule_both_is_the_first_eighth_that_passes_both_tests_by_their_definitions() -> None:
    # the oracle fuses at each eighth and measures the answer's own correction with prior_correction (the
    # template's labels put into the union), at two significance levels
    seen: set[float] = set()
    for seed in range(30):
        rng = np.random.default_rng(100 + seed)
        q, s, cl, ref = _random_scene(rng)
        corr = np.sort(rng.uniform(-0.05, rng.uniform(0.02, 0.3), 99))
        a_q, a_s = q.argmax(0), s.argmax(0)
        union = union_mask(a_q, a_s, (0,))
        for alpha in (0.05, 0.1):
            got = calibrated_fusion(q, s, cl, cl, 0, ref, alpha=alpha, reference_corrections=corr, rule="both")
            if correction_explains(p_value(prior_correction(a_q, a_s, union, cl, 3), corr), corr.size, alpha):
                want, labels = None, None  # the prior explains the query's anomaly: the search runs
                for j in range(1, 9):
                    lab = fused_labels(q, s, j / 8, union)
                    t = coverage_deviation(np.bincount(lab.ravel(), minlength=3) / lab.size, cl)
                    c = prior_correction(lab, a_s, union, cl, 3)
                    if p_value(t, ref) >= alpha and not correction_explains(p_value(c, corr), corr.size, alpha):
                        want, labels = j / 8, lab
                        break
                if want is None:  # no eighth passes both: the evidence weight
                    cov = np.bincount(a_q.ravel(), minlength=3) / a_q.size
                    want = prior_weight(p_value(coverage_deviation(cov, cl), ref), ref.size, alpha)
                    labels = fused_labels(q, s, want, union)
            else:
                want, labels = 0.0, a_q
            seen.add(want)
            assert got.prior_weight == pytest.approx(want), (seed, alpha)
            np.testing.assert_array_equal(got.labels, labels)
    assert len(seen - {0.0, 1.0}) >= 3  # the search lands on several eighths, not only its ends


def test_the_least_weights_grid_ends_at_the_prior_alone() -> None:
    # Product pooling, 3 classes, road = 2, references that never deviate: only road passes. The pixel is
    # the query's class 0; at the prior's full weight (beta = 1) class 1 wins, and road would win only from
    # beta = 1.0625 on. No weight of the grid (at most 1) passes, so the answer is the evidence weight, 1
    # at the least p-value, and class 1: the search never weighs the prior above itself.
    q = np.array([[[1.0]], [[0.32]], [[0.0]]], np.float32)
    s = np.array([[[0.0]], [[1.2]], [[1.5]]], np.float32)
    mask = union_mask(q.argmax(0), s.argmax(0), [2])
    cl = np.array([0.0, 0.0, 1.0])
    beta, labels = least_sufficient_weight(q, s, mask, cl, np.zeros(99), pooling="product")
    assert beta == 1.0 and labels.tolist() == [[1]]


def test_the_correction_test_applies_only_with_both_of_its_inputs() -> None:
    # rule "both" hands the search the references' corrections and the template's deviation together; either
    # one alone is no correction test, so the answer is the coverage test's
    answers: list[tuple[float, float]] = []
    for seed in range(12):
        rng = np.random.default_rng(300 + seed)
        q, s, cl, ref = _random_scene(rng)
        mask = union_mask(q.argmax(0), s.argmax(0), (0,))
        corr = np.sort(rng.uniform(-0.05, 0.05, 99))
        plain = least_sufficient_weight(q, s, mask, cl, ref, use_prior=True)
        for one in ({"reference_corrections": corr}, {"template_deviation": 0.0}):
            beta, labels = least_sufficient_weight(q, s, mask, cl, ref, use_prior=True, **one)  # type: ignore[arg-type]
            assert beta == plain[0] and np.array_equal(labels, plain[1]), (seed, one.keys())
        both = least_sufficient_weight(q, s, mask, cl, ref, use_prior=True, reference_corrections=corr,
                                       template_deviation=0.0)  # fmt: skip
        answers.append((plain[0], both[0]))
    assert any(b != p for p, b in answers)  # with both the test does change answers, so the check can fail


def test_labels_handed_in_as_bytes_give_the_same_int64_answer() -> None:
    # a caller's label maps may come as uint8 (a PNG mask's dtype): every entry point answers as with its own
    # argmax, in int64
    seen: set[str] = set()
    for seed in range(12):
        rng = np.random.default_rng(400 + seed)
        q, s, cl, ref = _random_scene(rng)
        a_q, a_s = q.argmax(0), s.argmax(0)
        mask = union_mask(a_q, a_s, (0,))
        u8 = {"query_labels": a_q.astype(np.uint8), "template_labels": a_s.astype(np.uint8)}
        corr = {"reference_corrections": np.sort(rng.uniform(-0.05, 0.05, 99))}
        for rule, kw in (("least", {}), ("evidence", {}), ("both", corr), ("least", {"coverage_evidence": False})):
            own = calibrated_fusion(q, s, cl, cl, 0, ref, rule=rule, with_logits=False, **kw)  # type: ignore[arg-type]
            given = calibrated_fusion(q, s, cl, cl, 0, ref, rule=rule, with_logits=False, **u8, **kw)  # type: ignore[arg-type]
            assert given.labels.dtype == np.int64 and np.array_equal(given.labels, own.labels)
            assert given.prior_weight == own.prior_weight
            seen.add("passes" if own.prior_weight == 0.0 else "fused")
        beta, labels = least_sufficient_weight(q, s, mask, cl, ref, query_labels=u8["query_labels"])
        want_beta, want = least_sufficient_weight(q, s, mask, cl, ref)
        assert labels.dtype == np.int64 and np.array_equal(labels, want) and beta == want_beta
        for b in (0.0, 0.5):
            got = fused_labels(q, s, b, mask, "log-linear", u8["query_labels"])
            assert got.dtype == np.int64 and np.array_equal(got, fused_labels(q, s, b, mask, "log-linear"))
        got_u, w_u = uncertainty_labels(q, s, mask, u8["query_labels"])
        want_u, w = uncertainty_labels(q, s, mask)
        assert got_u.dtype == np.int64 and np.array_equal(got_u, want_u) and np.array_equal(w_u, w)
    assert seen == {"passes", "fused"}  # both kinds of answer were handed the bytes
