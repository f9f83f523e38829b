"""Several conformal tests of one frame as one test, with a null measured rather than assumed.

Bonferroni takes each of ``m`` tests at ``alpha / m``: a frame a little unusual in every test passes them
all. Fisher's score ``-sum log p`` collects evidence spread over the tests, but its textbook null (chi-squared)
assumes the tests independent, and tests of one frame are not (a dark frame is also an unsure one). Here the
score's null is measured instead: each frame of the tests' null gets its own p-values against the *other*
frames (as a query's are against all of them), hence its own score, and the query's score is ranked among
theirs: ``(1 + #{score_ref >= score}) / (n + 1)``. That is a conformal p-value, valid whatever the dependence
between the tests, provided the null's frames carry all of the tests' statistics together (one frame each).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from app.core.calibrated import p_value
from app.core.checks import CoreInputError

TAILS = ("upper", "lower")


def own_p_values(values: NDArray[np.floating], tail: str = "upper") -> NDArray[np.float64]:
    """(n,) each null frame's p-value among the others, as a query's is among all n: ``upper`` (large is
    unusual) ``(1 + #{j != i: v_j >= v_i}) / n``; ``lower`` the same with ``<=``. Ties count, as for a query."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 1 or v.size < 2:
        raise CoreInputError(f"need at least 2 null values in a 1-D array, got shape {v.shape}")
    if tail not in TAILS:
        raise CoreInputError(f"tail must be one of {TAILS}, got {tail!r}")
    s = np.sort(v)
    # itself is among the values >= (or <=) itself: it stands for the query's "+ 1"
    at_least = v.size - np.searchsorted(s, v, side="left") if tail == "upper" else np.searchsorted(s, v, side="right")
    return at_least.astype(np.float64) / v.size


def fisher_scores(p: NDArray[np.floating]) -> NDArray[np.float64]:
    """``-sum log p`` over the last axis (p-values in (0, 1])."""
    a = np.asarray(p, dtype=np.float64)
    if a.size == 0 or not np.all((a > 0) & (a <= 1)):
        raise CoreInputError("p-values must lie in (0, 1]")
    out: NDArray[np.float64] = -np.log(a).sum(axis=-1)
    return out


def joint_p_value(query_p: Sequence[float], null_p: NDArray[np.floating]) -> float:
    """The conformal p-value of the query's Fisher score among the null frames' (``null_p``: (n, m), each
    row one frame's ``m`` p-values against the others, ``own_p_values``)."""
    ref = np.asarray(null_p, dtype=np.float64)
    q = np.asarray(query_p, dtype=np.float64)
    if ref.ndim != 2 or q.shape != (ref.shape[1],):
        raise CoreInputError(f"need the query's {ref.shape[1:]} p-values against (n, m) null p-values, "
                             f"got {q.shape} and {ref.shape}")  # fmt: skip
    return p_value(float(fisher_scores(q)), fisher_scores(ref))
