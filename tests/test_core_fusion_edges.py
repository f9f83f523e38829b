"""The fusion's numerical edges: absent and rare classes, the literal formula's overflow, quiet arithmetic.

Each case is where a slip in a guard shows: a class with no pixels or one, a spread that would be 0/0, a
weight of 1e300. Warnings are errors here: the service logs every RuntimeWarning, so a guard that lets
NumPy warn is a fault a client's operator sees.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator

import numpy as np
import pytest

from app.core import fusion as fu


@pytest.fixture(autouse=True)
def _warnings_are_errors() -> Iterator[None]:
    with warnings.catch_warnings():  # this module's tests only
        warnings.simplefilter("error")
        yield


def _logits(labels: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    x = rng.standard_normal((n, *labels.shape)).astype(np.float32)
    np.put_along_axis(x, labels[None], 10.0 + rng.random((1, *labels.shape)).astype(np.float32), axis=0)
    return x


def test_class_sigma_uses_the_fallback_for_absent_and_rare_classes_and_the_spread_elsewhere() -> None:
    rng = np.random.default_rng(0)
    h, w = 60, 80  # 4800 pixels: a class needs SIGMA_MIN_PIXEL_SHARE of them (4.8) for its own spread
    need = fu.SIGMA_MIN_PIXEL_SHARE * h * w
    assert need > 2  # above the least of two pixels, so the share is what decides here
    labels = np.zeros((h, w), np.int64)
    labels[:, 40:] = 1
    labels[0, : int(need)] = 2  # class 2: four pixels, one short; class 3: one pixel; class 4: none
    labels[5, 5] = 3
    x = _logits(labels, 5, rng)
    fallback = np.array([7.0, 8.0, 9.0, 10.0, 11.0])
    sigma = fu.class_sigma(x, labels, fallback)
    for c in (0, 1):
        own = x[c][labels == c].astype(np.float64)
        assert sigma[c] == pytest.approx(max(own.std(ddof=1), fu.SIGMA_FLOOR), rel=1e-9)
    np.testing.assert_array_equal(sigma[2:], fallback[2:])
    np.testing.assert_array_equal(fu.class_sigma(x, None, fallback), sigma)  # labels computed the same
    np.testing.assert_array_equal(fu.class_sigma(x, labels)[2:], np.full(3, fu.SIGMA_FLOOR))
    # one more pixel and class 2 has its own spread
    labels[0, : int(np.ceil(need))] = 2
    x = _logits(labels, 5, rng)
    own = x[2][labels == 2].astype(np.float64)
    assert fu.class_sigma(x, labels, fallback)[2] == pytest.approx(own.std(ddof=1), rel=1e-9)
    with pytest.raises(Exception, match="sigma_fallback must have shape"):
        fu.class_sigma(x, labels, np.ones(3))


def test_the_literal_formula_stays_finite_where_a_weight_overflows() -> None:
    rng = np.random.default_rng(1)
    q = rng.standard_normal((3, 4, 5)).astype(np.float32) * 20
    s = rng.standard_normal((3, 4, 5)).astype(np.float32) * 20
    mask = np.zeros((4, 5), bool)
    mask[1:3] = True
    omega = np.array([0.0, 1.0, 1e-200])  # tau^2 at its floor of 1e-300: a weight of ~1e300
    out = fu.paper_literal_update(q, s, omega, np.ones(3), np.ones(3), mask)
    assert out.dtype == np.float32 and np.isfinite(out).all()
    big = np.finfo(np.float32).max
    # the overflowing classes are pinned to float32's largest magnitude, with the template's sign
    np.testing.assert_array_equal(out[0][mask], np.sign(s[0][mask]) * big)
    np.testing.assert_array_equal(out[~mask[None].repeat(3, 0)], q[~mask[None].repeat(3, 0)])  # outside: the query
    # class 1 is the ordinary formula: (q/sq^2 + s/tau^2) / (sq^2 + tau^2) with sq = tau = 1
    np.testing.assert_allclose(out[1][mask], ((q[1] + s[1]) / 2)[mask], rtol=1e-6)


def test_gain_and_omega_lie_in_their_ranges_without_warnings() -> None:
    cov_q = np.array([0.5, 0.5, 0.0])
    ck = np.array([0.5, 0.2, 0.3])
    cl = np.array([0.5, 0.3, 0.2])
    omega, gain = fu.omega_and_gain(cov_q, ck, cl, np.ones(3), np.ones(3), 100)
    assert omega.dtype == np.float64 and gain.dtype == np.float64
    assert np.all((gain >= 0) & (gain <= 1)) and np.all(omega > 0)
    g2 = fu.gain_from_omega(omega, np.ones(3), np.ones(3))
    assert np.all((g2 >= 0) & (g2 <= 1))
    # the further the query from its neighbours (the larger omega), the less the query keeps
    g_far = fu.gain_from_omega(omega * 10, np.ones(3), np.ones(3))
    assert np.all(g_far < g2) and np.all(g_far > 0)
    np.testing.assert_array_equal(fu.gain_from_omega(np.ones(3), np.zeros(3), np.ones(3)), np.zeros(3))


def test_the_literal_formula_overflowing_float64_itself_is_pinned_quietly() -> None:
    # a weight of ~1e300 on template logits of 1e10 passes float64's largest number: inf, pinned to float32's
    q = np.zeros((2, 1, 2), np.float32)
    s = np.array([[[1e10, -1e10]], [[0.0, 0.0]]], np.float32)
    out = fu.paper_literal_update(q, s, np.array([0.0, 1.0]), np.ones(2), np.ones(2), np.ones((1, 2), bool))
    big = np.finfo(np.float32).max
    np.testing.assert_array_equal(out[0, 0], [big, -big])
