"""The fusion core: hand-computed numbers and properties over random inputs (METHOD.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from app.core.checks import CoreInputError
from app.core.fusion import (
    ResizedLogits,
    argmax_labels,
    bayes_update,
    class_sigma,
    coverage,
    gain_from_omega,
    make_template,
    omega_and_gain,
    resize_logits,
    similar_place_fusion,
)

# ----------------------------------------------------------------------------- a worked example
# Two classes, one row of four pixels, road = class 1.
Q = np.array([[[2.0, 1.0, 0.0, 0.0]], [[0.0, 0.0, 1.0, 3.0]]], dtype=np.float32)  # a_q = 0 0 1 1
S = np.array([[[1.0, 0.0, 0.0, 0.0]], [[0.0, 2.0, 2.0, 4.0]]], dtype=np.float32)  # a_s = 0 1 1 1
C_K = [0.25, 0.75]
C_L = [0.35, 0.65]
FALLBACK = [0.5, 0.5]


def test_hand_computed_sigma_omega_gain_and_labels() -> None:
    r = similar_place_fusion(Q, S, C_K, C_L, road_class=1, sigma_fallback=FALLBACK)
    # sigma_q: class 0 over pixels {0,1} = std(2, 1) = sqrt(0.5); class 1 over {2,3} = std(1, 3) = sqrt(2)
    assert r.sigma_query == pytest.approx([math.sqrt(0.5), math.sqrt(2.0)])
    # sigma_s: class 0 has a single pixel -> fallback 0.5; class 1 over {1,2,3} = std(2, 2, 4) = sqrt(4/3)
    assert r.sigma_template == pytest.approx([0.5, math.sqrt(4.0 / 3.0)])
    assert r.coverage_query == pytest.approx([0.5, 0.5])
    # a = |C_l - C_k| = 0.1, d = |C_q - C_l| = 0.15, eps = 1/4 -> omega = 0.35 / 0.40
    assert r.omega == pytest.approx([0.875, 0.875])
    # g = sq^2 (d+eps)^2 / (sq^2 (d+eps)^2 + ss^2 (a+eps)^2)
    g0 = 0.5 * 0.16 / (0.5 * 0.16 + 0.25 * 0.1225)
    g1 = 2.0 * 0.16 / (2.0 * 0.16 + (4.0 / 3.0) * 0.1225)
    assert r.gain == pytest.approx([g0, g1])
    assert g0 == pytest.approx(0.723164, abs=1e-6) and g1 == pytest.approx(0.662069, abs=1e-6)
    # union = a_q==1 or a_s==1 = pixels 1, 2, 3; pixel 0 is the query's own (2, 0)
    assert r.union.tolist() == [[False, True, True, True]]
    expected = np.array([[[2.0, 1.0 - g0, 0.0, 0.0]], [[0.0, 2.0 * g1, 1.0 + g1, 3.0 + g1]]], dtype=np.float32)
    np.testing.assert_allclose(r.logits, expected, rtol=1e-6)
    # pixel 1 flips from the query's class 0 to road: 0.2768 < 1.3241
    assert r.labels.tolist() == [[0, 1, 1, 1]]
    assert r.road_mask.tolist() == [[False, True, True, True]]


def test_paper_literal_differs_from_bayes() -> None:
    lit = similar_place_fusion(Q, S, C_K, C_L, road_class=1, sigma_fallback=FALLBACK, variant="paper-literal")
    # tau^2 = (omega ss)^2: class 0 0.765625*0.25, class 1 0.765625*4/3
    t0, t1 = 0.765625 * 0.25, 0.765625 * 4.0 / 3.0
    x0 = (1.0 / 0.5 + 0.0 / t0) / (0.5 + t0)  # pixel 1, class 0: 2.8927
    x1 = (0.0 / 2.0 + 2.0 / t1) / (2.0 + t1)  # pixel 1, class 1: 0.6486
    assert lit.logits[0, 0, 1] == pytest.approx(x0, rel=1e-5)
    assert lit.logits[1, 0, 1] == pytest.approx(x1, rel=1e-5)
    assert lit.labels.tolist() == [[0, 0, 1, 1]]  # pixel 1 stays class 0, unlike "bayes"


def test_multi_class_targets_extend_the_union() -> None:
    # targets (1, 0): the union covers every pixel predicted 0 or 1 by either side -> all four
    r = similar_place_fusion(Q, S, C_K, C_L, road_class=(1, 0), sigma_fallback=FALLBACK)
    assert r.union.all()
    assert r.road_mask.tolist() == (r.labels == 1).tolist()


# ----------------------------------------------------------------------------- input validation


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"query_logits": np.zeros((2, 3), np.float32)}, "rank 2"),
        ({"query_logits": np.zeros((3, 1, 4), np.float32)}, "same (C, H, W)"),
        ({"coverage_k": [0.5, 0.5, 0.0]}, "shape (2,)"),
        ({"coverage_l": [1.5, 0.0]}, "[0, 1]"),
        ({"road_class": 2}, "outside 0..1"),
        ({"road_class": ()}, "non-empty"),
        ({"sigma_fallback": [np.nan, 1.0]}, "NaN"),
        ({"variant": "other"}, "variant must be"),
        ({"query_logits": np.full((2, 1, 4), np.inf, np.float32)}, "NaN or inf"),
        ({"query_logits": np.zeros((2, 1, 4), np.int32)}, "float array"),
    ],
)
def test_bad_inputs_say_what_was_expected(kwargs: dict[str, object], message: str) -> None:
    args: dict[str, object] = {
        "query_logits": Q,
        "template_logits": S,
        "coverage_k": C_K,
        "coverage_l": C_L,
        "road_class": 1,
        "sigma_fallback": FALLBACK,
    }
    args.update(kwargs)
    with pytest.raises(CoreInputError, match=message.replace("(", r"\(").replace(")", r"\)").replace("[", r"\[")):
        similar_place_fusion(**args)  # type: ignore[arg-type]


# ----------------------------------------------------------------------------- properties


@st.composite
def fusion_inputs(draw: st.DrawFn) -> dict[str, object]:
    c = draw(st.integers(2, 6))
    h = draw(st.integers(1, 9))
    w = draw(st.integers(1, 9))
    elems = st.floats(-50, 50, allow_nan=False, allow_infinity=False, width=32)
    q = draw(hnp.arrays(np.float32, (c, h, w), elements=elems))
    s = draw(hnp.arrays(np.float32, (c, h, w), elements=elems))
    cov = st.floats(0, 1, allow_nan=False)
    ck = np.array(draw(st.lists(cov, min_size=c, max_size=c)))
    cl = ck.copy() if draw(st.booleans()) else np.array(draw(st.lists(cov, min_size=c, max_size=c)))
    fb = None if draw(st.booleans()) else np.array(draw(st.lists(st.floats(0, 10), min_size=c, max_size=c)))
    road = draw(st.integers(0, c - 1))
    return {"q": q, "s": s, "ck": ck, "cl": cl, "fb": fb, "road": road}


@settings(max_examples=300, deadline=None)
@given(fusion_inputs())
def test_fusion_invariants(x: dict[str, np.ndarray]) -> None:
    q, s = x["q"], x["s"]
    r = similar_place_fusion(q, s, x["ck"], x["cl"], int(x["road"]), sigma_fallback=x["fb"])
    assert np.all((r.gain >= 0) & (r.gain <= 1))
    assert np.isfinite(r.logits).all() and np.isfinite(r.omega).all() and np.isfinite(r.gain).all()
    assert (r.sigma_query > 0).all() and (r.sigma_template > 0).all()
    outside = ~r.union
    # bit-identical outside the union
    assert np.array_equal(r.logits[:, outside].view(np.uint32), q[:, outside].view(np.uint32))
    # inside, each channel lies between query and template (a convex combination)
    lo, hi = np.minimum(q, s), np.maximum(q, s)
    inside = r.union[None].repeat(q.shape[0], 0)
    assert np.all(r.logits[inside] >= lo[inside] - 1e-4) and np.all(r.logits[inside] <= hi[inside] + 1e-4)
    assert np.array_equal(r.road_mask, r.labels == int(x["road"]))
    lit = similar_place_fusion(q, s, x["ck"], x["cl"], int(x["road"]), x["fb"], variant="paper-literal")
    assert np.isfinite(lit.logits).all()


@settings(max_examples=200, deadline=None)
@given(fusion_inputs())
def test_template_equal_to_query_returns_the_query(x: dict[str, np.ndarray]) -> None:
    q = x["q"]
    r = similar_place_fusion(q, q.copy(), x["ck"], x["cl"], int(x["road"]), sigma_fallback=x["fb"])
    assert np.array_equal(r.logits, q)
    assert np.array_equal(r.labels, q.argmax(0))


@settings(max_examples=200, deadline=None)
@given(fusion_inputs())
def test_omega_limits(x: dict[str, np.ndarray]) -> None:
    q, s = x["q"], x["s"]
    c = q.shape[0]
    sq = class_sigma(q)
    ss = class_sigma(s)
    mask = np.ones(q.shape[1:], bool)
    # omega -> 0: the prior is trusted, the output is the template
    g0 = gain_from_omega(np.full(c, 1e-12), sq, ss)
    np.testing.assert_allclose(bayes_update(q, s, g0, mask), s, atol=1e-3)
    # omega -> inf: the query is trusted, the output is the query
    ginf = gain_from_omega(np.full(c, 1e12), sq, ss)
    np.testing.assert_allclose(bayes_update(q, s, ginf, mask), q, atol=1e-3)


def test_edge_cases_stay_finite() -> None:
    # constant logits, absent classes, one-pixel classes, zero coverage differences
    q = np.zeros((3, 4, 4), np.float32)
    q[1, 0, 0] = 1.0  # class 1: one pixel; class 2 absent
    s = np.full((3, 4, 4), 7.0, np.float32)
    for ck, cl in [
        ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
        ([1.0, 0.0, 0.0], [1.0, 0.0, 0.0]),
        ([0, 0, 1], [0, 1, 0]),
    ]:
        r = similar_place_fusion(q, s, ck, cl, road_class=1)
        assert np.isfinite(r.logits).all() and np.isfinite(r.gain).all() and np.isfinite(r.omega).all()
    # a 1x1 image
    r = similar_place_fusion(np.ones((2, 1, 1), np.float32), np.zeros((2, 1, 1), np.float32), [0, 1], [0, 1], 0)
    assert np.isfinite(r.logits).all()


def test_omega_and_gain_safe_form_matches_definition() -> None:
    cq, ck, cl = np.array([0.3, 0.7]), np.array([0.2, 0.8]), np.array([0.25, 0.75])
    sq, ss = np.array([1.0, 2.0]), np.array([0.5, 3.0])
    omega, gain = omega_and_gain(cq, ck, cl, sq, ss, n_pixels=100)
    eps = 0.01
    expected_omega = (np.abs(cl - ck) + eps) / (np.abs(cq - cl) + eps)
    np.testing.assert_allclose(omega, expected_omega)
    np.testing.assert_allclose(gain, sq**2 / (sq**2 + (expected_omega * ss) ** 2))


def test_class_sigma_fallback_and_floor() -> None:
    x = np.zeros((2, 10, 10), np.float32)
    x[1, :, 5:] = np.arange(50, dtype=np.float32).reshape(10, 5)  # class 1: 50 pixels, a real spread
    sigma = class_sigma(x, fallback=np.array([0.25, 9.0]))
    # class 0 is constant (std 0) -> floored; class 1 = std of 0..49 except the column where 0 wins
    labels = x.argmax(0)
    vals = x[1][labels == 1]
    assert sigma[1] == pytest.approx(vals.std(ddof=1))
    assert sigma[0] == pytest.approx(1e-3)
    # a class with fewer than 2 pixels falls back
    y = np.zeros((2, 10, 10), np.float32)
    y[1, 0, 0] = 1.0
    assert class_sigma(y, fallback=np.array([0.25, 9.0]))[1] == pytest.approx(9.0)


@settings(max_examples=60, deadline=None)
@given(
    hnp.arrays(np.float32, st.tuples(st.integers(1, 6), st.integers(1, 5), st.integers(1, 7)),
               elements=st.sampled_from([-1.0, 0.0, 0.5, 2.0]))  # few values: many exact ties
)  # fmt: skip
def test_argmax_labels_equal_numpy_ties_to_the_lower_class(x: np.ndarray) -> None:
    got = argmax_labels(x)
    np.testing.assert_array_equal(got, x.argmax(axis=0))
    assert got.dtype == np.int64


def test_coverage_counts_pixels() -> None:
    lab = np.array([[0, 1, 1], [2, 2, 2]])
    np.testing.assert_allclose(coverage(lab, 4), [1 / 6, 2 / 6, 3 / 6, 0.0])


def test_template_is_mean_then_resize() -> None:
    rng = np.random.default_rng(0)
    refs = rng.normal(size=(5, 3, 6, 8)).astype(np.float16)
    t = make_template(refs, (12, 16))
    each = np.stack([resize_logits(r.astype(np.float32), (12, 16)) for r in refs]).mean(0)
    np.testing.assert_allclose(t, each, atol=1e-5)
    assert t.dtype == np.float32 and t.shape == (3, 12, 16)
    with pytest.raises(CoreInputError, match=r"\(k, C, h, w\)"):
        make_template(refs[0], (12, 16))


def _smooth_fields(seed: int) -> np.ndarray:
    """Smooth class fields (as logits are) with real class boundaries, (5, 6, 8)."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:6, 0:8]
    small = np.stack([np.sin(0.7 * yy + c) + np.cos(0.5 * xx * (c % 3 + 1)) for c in range(5)]).astype(np.float32)
    return small + rng.normal(scale=0.3, size=small.shape).astype(np.float32)


SIZES = [(24, 32), (36, 48), (7, 9), (6, 8), (6, 20), (30, 8), (5, 3)]


@pytest.mark.parametrize("size", SIZES)
def test_resized_labels_equal_the_full_argmax(size: tuple[int, int]) -> None:
    # Enlarged, shrunk, unchanged, and resized on one axis.
    small = _smooth_fields(size[0] * 100 + size[1])
    got = ResizedLogits(small, size).labels()
    np.testing.assert_array_equal(got, resize_logits(small, size).argmax(0))
    assert got.dtype == np.int64 and got.shape == size


@pytest.mark.parametrize("size", SIZES)
def test_resized_logits_at_some_pixels_equal_the_whole_map_bit_for_bit(size: tuple[int, int]) -> None:
    small = _smooth_fields(size[0] + size[1])
    idx = np.random.default_rng(0).choice(size[0] * size[1], size=min(17, size[0] * size[1]), replace=False)
    lazy = ResizedLogits(small, size)
    cols = lazy.at(idx)  # before the whole map exists
    whole = ResizedLogits(small, size).dense()
    assert cols.dtype == np.float32 and cols.shape == (5, idx.size) and cols.flags.c_contiguous
    np.testing.assert_array_equal(cols, whole.reshape(5, -1)[:, idx])
    np.testing.assert_array_equal(lazy.dense(), whole)
    np.testing.assert_array_equal(lazy.at(idx), cols)  # and after it does
    assert lazy.shape == whole.shape == (5, *size)


def test_resized_labels_read_the_full_map_only_at_mixed_blocks(monkeypatch: pytest.MonkeyPatch) -> None:
    asked: list[np.ndarray] = []
    real_at = ResizedLogits.at

    def spy(self: ResizedLogits, idx: np.ndarray) -> np.ndarray:
        asked.append(np.asarray(idx).copy())
        return real_at(self, idx)

    monkeypatch.setattr(ResizedLogits, "at", spy)
    # A map whose stored labels agree everywhere: no full-resolution pixel is evaluated.
    small = np.zeros((3, 4, 4), dtype=np.float32)
    small[2] = 1.0
    np.testing.assert_array_equal(ResizedLogits(small, (8, 8)).labels(), np.full((8, 8), 2))
    assert asked == []
    # Stored pixel (1, 1) of another class: it is in the source blocks of output rows and columns 0-4
    # (sources 0.5 i - 0.25, clamped), and only those 25 pixels are evaluated at full resolution.
    small[1, 1, 1] = 5.0
    got = ResizedLogits(small, (8, 8)).labels()
    assert len(asked) == 1
    np.testing.assert_array_equal(np.sort(asked[0]), [8 * r + c for r in range(5) for c in range(5)])
    np.testing.assert_array_equal(got, resize_logits(small, (8, 8)).argmax(0))
    with pytest.raises(CoreInputError, match=r"\(C, h, w\)"):
        ResizedLogits(small[0], (8, 8))
    with pytest.raises(CoreInputError, match="positive"):
        ResizedLogits(small, (0, 8))


def test_resize_matches_torch_bilinear() -> None:
    torch = pytest.importorskip("torch")
    rng = np.random.default_rng(1)
    x = rng.normal(size=(4, 11, 15)).astype(np.float32)
    for size in [(22, 30), (5, 7), (11, 15), (37, 13)]:
        ref = torch.nn.functional.interpolate(torch.from_numpy(x)[None], size=size, mode="bilinear")[0].numpy()
        np.testing.assert_allclose(resize_logits(x, size), ref, atol=1e-5)


def test_gain_from_omega_by_hand() -> None:
    # g = sq^2 / (sq^2 + (omega * ss)^2): sq 3, ss 1, omega 1 -> 9 / 10; sq 3, ss 3, omega 2 -> 9 / 45;
    # sq 1, ss 2, omega 0.5 -> 1 / 2; omega 0 -> 1 (the template alone... no: the query's spread alone)
    g = gain_from_omega(np.array([1.0, 2.0, 0.5, 0.0]), np.array([3.0, 3.0, 1.0, 2.0]), np.array([1.0, 3.0, 2.0, 5.0]))
    np.testing.assert_allclose(g, [0.9, 0.2, 0.5, 1.0], rtol=1e-12)
    assert g.dtype == np.float64
    # float32 inputs are computed in float64: 1e-4 squared would lose digits in float32's own sums
    g32 = gain_from_omega(np.float32([3e-4]), np.float32([1e-4]), np.float32([1.0]))
    np.testing.assert_allclose(g32, [1e-8 / (1e-8 + 9e-8)], rtol=1e-6)
