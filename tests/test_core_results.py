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


def test_normalised_entropy_never_exceeds_one_where_float32_rounding_would() -> None:
    # near-uniform columns: the float32 formula rounds up to 1.0000001 for some; the clip holds them at 1
    rng = np.random.default_rng(0)
    x = (rng.normal(size=(1, 20000)) * 50 + rng.normal(size=(19, 20000)) * 1e-4).astype(np.float32)
    z = x - x.max(axis=0, keepdims=True)
    e = np.exp(z)
    raw = (np.log(e.sum(0)) - (e * z).sum(0) / e.sum(0)) / np.float32(math.log(19))
    assert raw.max() > 1.0  # the case the clip exists for
    h = ca.normalised_entropy(x)
    assert h.max() == 1.0 and h.min() > 0.99


def test_the_confidence_test_fires_only_at_the_least_p_value_there_is() -> None:
    for n in (1, 3, 99):
        ref = np.linspace(0.5, 0.9, n)
        least = ca.confidence_p_value(0.1, ref)  # below every reference
        assert least == pytest.approx(1 / (n + 1)) and ca.confidence_fails(least, n)
        second = ca.confidence_p_value(0.5, ref)  # at most as confident as one reference
        assert second == pytest.approx(2 / (n + 1)) and not ca.confidence_fails(second, n)


def test_the_log_probability_update_defaults_to_log_linear_pooling() -> None:
    q, s, _, _, _ = _scene()
    mask = np.ones(q.shape[1:], bool)
    np.testing.assert_array_equal(
        ca.log_prob_update(q, s, 0.5, mask), ca.log_prob_update(q, s, 0.5, mask, "log-linear")
    )
    want = 0.5 * ca.log_softmax(q) + np.float32(0.5) * ca.log_softmax(s)
    np.testing.assert_allclose(ca.log_prob_update(q, s, 0.5, mask), want, atol=1e-6)


def test_the_bayes_update_is_float32_arithmetic_as_written() -> None:
    # x* = Q + g (S - Q) in float32 (a float64 gain is cast first): the same bits as NumPy's float32 formula
    q, s, _, _, _ = _scene()
    g = np.array([0.3, 0.7, 1 / 3, 0.9])  # float64, as omega_and_gain gives
    mask = np.zeros(q.shape[1:], bool)
    mask[2:7] = True
    g32 = g.astype(np.float32)[:, None, None]
    want = np.where(mask, q + g32 * (s - q), q)
    out = fu.bayes_update(q, s, g, mask)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, want)


def test_the_resize_is_two_float32_linear_passes_in_a_fixed_order() -> None:
    # width then height, each x[lo] + frac (x[hi] - x[lo]) with frac in float32: bit for bit
    x = np.random.default_rng(2).normal(size=(3, 5, 7)).astype(np.float32) * 10
    h_out, w_out = 11, 16

    def taps(n_out: int, n_in: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        src = np.clip((np.arange(n_out) + 0.5) * (n_in / n_out) - 0.5, 0, n_in - 1)
        lo = np.floor(src).astype(np.int64)
        return lo, np.minimum(lo + 1, n_in - 1), (src - lo).astype(np.float32)

    lo, hi, f = taps(w_out, 7)
    wide = x[:, :, lo] + f * (x[:, :, hi] - x[:, :, lo])
    lo, hi, f = taps(h_out, 5)
    want = wide[:, lo, :] + f[:, None] * (wide[:, hi, :] - wide[:, lo, :])
    r = fu.ResizedLogits(x, (h_out, w_out))
    np.testing.assert_array_equal(r.dense(), want)
    idx = np.array([0, 17, 100, h_out * w_out - 1])
    np.testing.assert_array_equal(fu.ResizedLogits(x, (h_out, w_out)).at(idx), want.reshape(3, -1)[:, idx])
