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
    coverage_deviation,
    fused_labels,
    log_prob_update,
    log_softmax,
    p_value,
    prior_weight,
)
from app.core.checks import CoreInputError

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
    with pytest.raises(CoreInputError, match="alpha"):
        prior_weight(0.1, 99, alpha=1.5)


def test_hand_computed_fusion() -> None:
    # 2 classes, 1x2 pixels; road = 1. Query: pixel 0 unsure (0.1 vs 0), pixel 1 confident class 0.
    q = np.array([[[0.1, 5.0]], [[0.0, 0.0]]], np.float32)
    s = np.array([[[0.0, 0.0]], [[3.0, 3.0]]], np.float32)  # the template says road everywhere
    lq, ls = log_softmax(q), log_softmax(s)
    # C_q = (1, 0), C_l = (0, 1): deviation 1.0 > every reference -> p = 0.01, beta = 1
    prod = calibrated_fusion(q, s, [0.0, 1.0], [0.0, 1.0], 1, REF, pooling="product")
    assert prod.p_value == pytest.approx(0.01) and prod.prior_weight == pytest.approx(1.0)
    np.testing.assert_allclose(prod.logits, lq + ls, rtol=1e-6)
    # product: pixel 0 flips to road (the query was unsure), pixel 1 keeps the query's confident class 0:
    # 5 + log(1/(1+e^3)) = 1.951 > log(1/(1+e^5)) + log(e^3/(1+e^3)) = -5.05
    assert prod.labels.tolist() == [[1, 0]]
    np.testing.assert_allclose(prod.gain, [1.0, 1.0])
    # log-linear at beta = 1: the prior alone inside the union -> road on both pixels
    lin = calibrated_fusion(q, s, [0.0, 1.0], [0.0, 1.0], 1, REF)
    np.testing.assert_allclose(lin.logits, ls, rtol=1e-6, atol=1e-6)
    assert lin.labels.tolist() == [[1, 1]]
    # one of 99 references deviates more than 1.0: p = (1 + 1) / 100, beta = ln(0.05/0.02) / ln(5) = 0.569
    ref = np.concatenate([REF[:98], [2.0]])
    half = calibrated_fusion(q, s, [0.0, 1.0], [0.0, 1.0], 1, ref)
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
    full = calibrated_fusion(q, s, cl, cl, 2, ref)
    fast = calibrated_fusion(q, s, cl, cl, 2, ref, query_labels=q.argmax(0), template_labels=s.argmax(0),
                             with_logits=False)  # fmt: skip
    assert fast.logits is None and full.logits is not None and full.prior_weight == pytest.approx(1.0)
    assert np.array_equal(fast.labels, full.labels) and np.array_equal(fast.union, full.union)
    assert np.array_equal(full.labels, full.logits.argmax(0))
    np.testing.assert_allclose(fast.omega, full.omega)
