"""The gate's three tests as one: each null frame's own p-values and the conformal Fisher test over them."""

from __future__ import annotations

import numpy as np
import pytest

from app.core.calibrated import confidence_p_value, p_value
from app.core.checks import CoreInputError
from app.core.combination import fisher_scores, joint_p_value, own_p_values


def test_a_null_frames_own_p_value_is_a_querys_against_the_others() -> None:
    """Each frame's p-value among the others is exactly what the tests give a query against them, ties included."""
    v = np.array([0.3, 0.1, 0.3, 0.7, 0.0, 0.3, 0.9])
    for i in range(v.size):
        others = np.delete(v, i)
        assert own_p_values(v, "upper")[i] == pytest.approx(p_value(float(v[i]), others))
        assert own_p_values(v, "lower")[i] == pytest.approx(confidence_p_value(float(v[i]), others))


def _frames(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) statistics of frames whose three tests are strongly dependent (one shared factor)."""
    shared = rng.normal(size=(n, 1))
    return shared + 0.25 * rng.normal(size=(n, 3))


def _query_and_null_p(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The last frame as the query: its upper-tail p-values against the others, and theirs among themselves."""
    q, ref = x[-1], x[:-1]
    query_p = np.array([p_value(float(q[j]), ref[:, j]) for j in range(3)])
    null_p = np.stack([own_p_values(ref[:, j], "upper") for j in range(3)], axis=1)
    return query_p, null_p


def test_the_joint_test_keeps_its_level_when_the_tests_are_dependent() -> None:
    """A frame exchangeable with the null's is refused at about alpha (here 800 draws of 99 null frames with
    one shared factor), where Fisher's textbook chi-squared null, which assumes independent tests, refuses far
    more of them."""
    rng = np.random.default_rng(0)
    joint = textbook = 0
    trials = 800
    for _ in range(trials):
        query_p, null_p = _query_and_null_p(_frames(rng, 100))
        joint += joint_p_value(query_p, null_p) < 0.05
        textbook += float(fisher_scores(query_p)) > 6.2958  # the chi-squared(6) 0.95 quantile, halved
    assert joint / trials <= 0.05 + 3 * (0.05 * 0.95 / trials) ** 0.5
    assert textbook / trials > 0.08


def test_evidence_spread_over_the_tests_is_refused_where_each_test_alone_passes() -> None:
    """Three p-values each just above Bonferroni's alpha / 3 pass the separate tests and fail the joint one;
    one test at its extreme fails both; an ordinary frame passes both."""
    rng = np.random.default_rng(1)
    null_p = np.stack([own_p_values(rng.uniform(size=400), "upper") for _ in range(3)], axis=1)
    spread = [0.02, 0.02, 0.02]
    assert min(spread) >= 0.05 / 3 and joint_p_value(spread, null_p) < 0.05
    extreme = [1 / 401, 0.6, 0.6]
    assert min(extreme) < 0.05 / 3 and joint_p_value(extreme, null_p) < 0.05
    assert joint_p_value([0.4, 0.3, 0.5], null_p) > 0.05


def test_bad_p_values_are_a_clear_error() -> None:
    with pytest.raises(CoreInputError, match="need the query"):
        joint_p_value([0.5, 0.5], np.full((10, 3), 0.5))
    with pytest.raises(CoreInputError, match=r"\(0, 1\]"):
        fisher_scores(np.array([0.0, 0.5]))
    with pytest.raises(CoreInputError, match="tail"):
        own_p_values(np.arange(3.0), "both")
