"""What the fusions report beside their labels, each field against an oracle written from its definition.

Clients read ``omega``, the spreads, the query's coverage and the road mask from ``/segment`` (and the
research tables read them from the core), so each is checked here on its own, not only through the
labels: a slip that leaves the labels alone (a fallback dropped, the pixel count for epsilon) shows
nowhere else.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from app.core import calibrated as ca
from app.core import fusion as fu

ROAD = 0
WIDE = np.linspace(0.1, 0.99, 99)  # a null so wide that any query passes the coverage test


def _scene() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(query, template, C_k, C_l, fallback) over 4 classes: class 3 appears in neither map.

    The query sees road (class 0) on the left third only, the template on the left half: the union differs
    from both maps' road, and every class has a spread but class 3, which needs the fallback.
    """
    rng = np.random.default_rng(7)
    h, w = 10, 12
    q = rng.normal(size=(4, h, w)).astype(np.float32) * 0.3
    q[0, :, :4] += 6.0
    q[1, :, 4:] += 6.0
    q[2, :2, 8:] += 12.0  # a patch of class 2 in the query only
    s = rng.normal(size=(4, h, w)).astype(np.float32) * 0.3
    s[0, :, :6] += 6.0
    s[1, :, 6:] += 6.0
    ck = np.array([0.4, 0.5, 0.1, 0.0])
    cl = np.array([0.45, 0.45, 0.1, 0.0])
    fallback = np.array([11.0, 12.0, 13.0, 14.0])  # far from any own spread, so a fallback shows
    return q, s, ck, cl, fallback


def _omega(cq: np.ndarray, ck: np.ndarray, cl: np.ndarray, n_pixels: int) -> np.ndarray:
    eps = 1.0 / n_pixels
    return (np.abs(cl - ck) + eps) / (np.abs(cq - cl) + eps)


def _sigma(x: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """Each class's spread over its own pixels, the fallback where it has fewer than the share needed."""
    lab = x.argmax(0)
    out = fallback.copy()
    for c in range(x.shape[0]):
        own = x[c][lab == c].astype(np.float64)
        if own.size >= max(2, fu.SIGMA_MIN_PIXEL_SHARE * lab.size):
            out[c] = max(own.std(ddof=1), fu.SIGMA_FLOOR)
    return out


@pytest.mark.parametrize("rule", ["least", "evidence"])
def test_the_calibrated_fusion_reports_its_diagnostics_by_their_definitions(rule: str) -> None:
    q, s, ck, cl, fallback = _scene()
    h, w = q.shape[1:]
    r = ca.calibrated_fusion(q, s, ck, cl, ROAD, WIDE, sigma_fallback=fallback, rule=rule)
    cq = np.bincount(q.argmax(0).ravel(), minlength=4) / (h * w)
    np.testing.assert_allclose(r.coverage_query, cq, rtol=0, atol=1e-15)
    np.testing.assert_allclose(r.omega, _omega(cq, ck, cl, h * w), rtol=1e-12)
    assert r.sigma_query is not None and r.sigma_template is not None
    np.testing.assert_allclose(r.sigma_query, _sigma(q, fallback), rtol=1e-9)
    np.testing.assert_allclose(r.sigma_template, _sigma(s, fallback), rtol=1e-9)
    assert r.sigma_query[3] == 14.0 and r.sigma_template[2] == 13.0  # the classes each map lacks
    np.testing.assert_array_equal(r.road_mask, r.labels == ROAD)
    assert r.road_mask.any() and not r.road_mask.all()
    np.testing.assert_array_equal(r.union, (q.argmax(0) == ROAD) | (s.argmax(0) == ROAD))
    np.testing.assert_array_equal(r.gain, np.full(4, r.prior_weight))
    # without the logits the spreads are not formed at all (they cost two passes over the map)
    lean = ca.calibrated_fusion(q, s, ck, cl, ROAD, WIDE, sigma_fallback=fallback, rule=rule, with_logits=False)
    assert lean.logits is None and lean.sigma_query is None and lean.sigma_template is None
    np.testing.assert_array_equal(lean.labels, r.labels)
    np.testing.assert_array_equal(lean.omega, r.omega)


def test_the_evidence_rule_reads_the_alpha_it_is_given() -> None:
    q, s, ck, cl, _ = _scene()
    cq = np.bincount(q.argmax(0).ravel(), minlength=4) / q[0].size
    t = ca.coverage_deviation(cq, cl)
    ref = np.concatenate([np.full(70, t / 2), np.full(29, 1.0)])  # p = 30/100: significant at 0.5, not at 0.05
    assert ca.p_value(t, ref) == pytest.approx(0.3)
    assert ca.calibrated_fusion(q, s, ck, cl, ROAD, ref, rule="evidence").prior_weight == 0.0
    loose = ca.calibrated_fusion(q, s, ck, cl, ROAD, ref, alpha=0.5, rule="evidence")
    assert loose.prior_weight == pytest.approx(math.log(0.5 / 0.3) / math.log(0.5 * 100))


def test_a_less_confident_query_without_road_anywhere_keeps_a_zero_weight() -> None:
    # the confidence test fires, but neither map has road: the per-pixel weights have nowhere to act
    q, s, ck, _, _ = _scene()
    q[0] -= 20.0
    s[0] -= 20.0
    cq = np.bincount(q.argmax(0).ravel(), minlength=4) / q[0].size
    conf = ca.mean_confidence(q)
    r = ca.calibrated_fusion(
        q, s, ck, cq, ROAD, WIDE, reference_confidences=np.full(20, conf + 0.1), query_confidence=conf
    )
    assert r.confidence_p_value == pytest.approx(1 / 21) and r.pixel_weights is not None
    assert not r.union.any() and r.prior_weight == 0.0
    np.testing.assert_array_equal(r.labels, q.argmax(0))


def test_the_paper_fusion_reports_its_spreads_and_union_by_their_definitions() -> None:
    q, s, ck, cl, fallback = _scene()
    r = fu.similar_place_fusion(q, s, ck, cl, ROAD, sigma_fallback=fallback)
    np.testing.assert_allclose(r.sigma_query, _sigma(q, fallback), rtol=1e-9)
    np.testing.assert_allclose(r.sigma_template, _sigma(s, fallback), rtol=1e-9)
    # the query's road (left third) is inside the template's (left half): the union is the template's road
    # here, so add query-only road to tell the two apart
    q2 = q.copy()
    q2[0, -1, -1] += 50.0
    u = fu.similar_place_fusion(q2, s, ck, cl, ROAD, sigma_fallback=fallback).union
    np.testing.assert_array_equal(u, (q2.argmax(0) == ROAD) | (s.argmax(0) == ROAD))
    assert u[-1, -1] and s.argmax(0)[-1, -1] != ROAD


def test_log_softmax_is_a_log_distribution_in_float32() -> None:
    x = np.random.default_rng(1).normal(size=(5, 3, 4)) * 10  # float64 in
    out = ca.log_softmax(x)
    assert out.dtype == np.float32 and out.shape == x.shape
    np.testing.assert_allclose(np.exp(out.astype(np.float64)).sum(axis=0), 1.0, rtol=1e-5)
    np.testing.assert_allclose(out - out[:1], (x - x[:1]).astype(np.float32), atol=1e-4)  # a shift per pixel


def test_normalised_entropy_per_column_even_where_columns_lie_far_apart() -> None:
    # a column's shift cannot matter: one at 0 and one at -300 (exp(-300) underflows float32) agree
    col = np.array([[2.0], [1.0], [0.5]], np.float32)
    both = np.concatenate([col, col - 300.0], axis=1)
    h = ca.normalised_entropy(both)
    assert np.isfinite(h).all() and h[0] == pytest.approx(h[1], abs=1e-6)
    p = np.exp(col[:, 0].astype(np.float64))
    p /= p.sum()
    assert h[0] == pytest.approx(-(p * np.log(p)).sum() / math.log(3), rel=1e-5)
    assert ca.normalised_entropy(np.zeros((3, 2), np.float32)).tolist() == [1.0, 1.0]  # uniform: exactly 1
    sure = ca.normalised_entropy(np.array([[80.0], [0.0], [0.0]], np.float32))
    assert sure.dtype == np.float32 and 0.0 <= sure[0] < 1e-6


def test_an_overflowing_tempered_spread_gives_zero_gain_quietly() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        g = fu.gain_from_omega(np.array([1e200, 1.0]), np.array([1.0, 1.0]), np.array([1.0, 1.0]))
    np.testing.assert_array_equal(g, [0.0, 0.5])


def test_uncertainty_weights_are_float32_and_zero_outside_the_mask() -> None:
    q, s, _, _, _ = _scene()
    mask = np.zeros(q.shape[1:], bool)
    mask[:, :3] = True
    labels, weights = ca.uncertainty_labels(q, s, mask)
    assert weights.dtype == np.float32 and weights.shape == mask.shape
    assert (weights[~mask] == 0).all() and (weights[mask] > 0).all()
    np.testing.assert_array_equal(weights[mask], ca.normalised_entropy(q[:, mask]))
    np.testing.assert_array_equal(labels[~mask], q.argmax(0)[~mask])
