"""The compiled loops equal the NumPy expressions they replace, bit for bit, ties included."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from app.core import kernels
from app.core.checks import CoreInputError, logits_chw
from app.core.fusion import ResizedLogits, _lerp, _taps, argmax_labels

FEW = st.sampled_from([-1.5, -0.25, 0.0, 0.5, 2.0])  # few values: many exact ties


@settings(max_examples=80, deadline=None)
@given(hnp.arrays(np.float32, st.tuples(st.integers(1, 7), st.integers(0, 40)), elements=FEW))
def test_argmax_rows_equals_numpy(x: np.ndarray) -> None:
    got = kernels.argmax_rows(x)
    assert got.dtype == np.int64
    np.testing.assert_array_equal(got, x.argmax(axis=0))


def test_argmax_labels_of_every_dtype_and_layout() -> None:
    rng = np.random.default_rng(3)
    x = np.round(rng.normal(size=(5, 9, 11)), 1).astype(np.float32)  # rounded: ties
    want = x.argmax(axis=0)
    for y in (x, x.astype(np.float64), x.astype(np.float16), np.asfortranarray(x)):
        np.testing.assert_array_equal(argmax_labels(y), want)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("where", [0, 17, -1])
def test_all_finite_finds_any_nan_or_inf(bad: float, where: int) -> None:
    x = np.random.default_rng(0).normal(size=(3, 5, 7)).astype(np.float32)
    assert kernels.all_finite(x)
    x.reshape(-1)[where] = bad
    assert not kernels.all_finite(x)
    with pytest.raises(CoreInputError, match="NaN or inf"):
        logits_chw(x, "query_logits")


@settings(max_examples=60, deadline=None)
@given(
    st.integers(1, 5),
    st.tuples(st.integers(1, 6), st.integers(1, 7)),
    st.tuples(st.integers(1, 13), st.integers(1, 15)),
    st.integers(0, 2**31 - 1),
)
def test_columns_and_step_equal_take_and_at(n_classes: int, small: tuple[int, int], size: tuple[int, int],
                                            seed: int) -> None:  # fmt: skip
    rng = np.random.default_rng(seed)
    s = ResizedLogits(np.round(rng.normal(size=(n_classes, *small)), 1), size)
    q = np.round(rng.normal(size=(n_classes, *size)), 1).astype(np.float32)
    idx = np.flatnonzero(rng.random(size[0] * size[1]) < 0.5)
    cols, step = s.columns_and_step(q, idx)
    want_cols = np.take(q.reshape(n_classes, -1), idx, axis=1)
    np.testing.assert_array_equal(cols, want_cols)
    np.testing.assert_array_equal(step, s.at(idx) - want_cols)
    s.dense()  # once the whole map exists, the same answer from it
    np.testing.assert_array_equal(s.columns_and_step(q, idx)[1], step)


@settings(max_examples=80, deadline=None)
@given(
    hnp.arrays(np.float32, st.tuples(st.integers(1, 6), st.integers(0, 30)), elements=FEW),
    st.integers(1, 8),
    st.integers(0, 2**31 - 1),
)
def test_pooled_argmax_equals_numpy(cols: np.ndarray, j: int, seed: int) -> None:
    step = np.round(np.random.default_rng(seed).normal(size=cols.shape), 1).astype(np.float32)
    beta = np.float32(j / 8)
    scores = beta * step
    scores += cols  # the NumPy expression of one try
    np.testing.assert_array_equal(kernels.pooled_argmax(cols, step, beta), scores.argmax(axis=0))


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 4), st.integers(1, 5), st.integers(1, 9), st.integers(1, 30), st.integers(0, 2**31 - 1))
def test_lerp_last_equals_the_numpy_width_pass(n_classes: int, h: int, w: int, w_out: int, seed: int) -> None:
    x = np.round(np.random.default_rng(seed).normal(size=(n_classes, h, w)), 1).astype(np.float32)
    lo, hi, frac = _taps(w_out, w)
    np.testing.assert_array_equal(kernels.lerp_last(x, lo, hi, frac.astype(np.float32)), _lerp(x, lo, hi, frac, axis=2))


def test_warm_up_compiles_every_loop() -> None:
    kernels.warm_up()
    for f in (kernels.argmax_rows, kernels.all_finite, kernels.columns_and_step, kernels.pooled_argmax,
              kernels.lerp_last):  # fmt: skip
        assert f.signatures, f  # compiled for the fusion's types
