"""Every refusal of the core says which argument was wrong and what to send instead.

The service turns a ``CoreInputError`` into a 4xx whose message is the error's text, and the research code
calls these functions directly: a message that names the wrong argument (or none) sends a user to fix the
wrong thing. So each case below pins the argument's name and the expected form, word for word where the
message is a fixed sentence. Each input is wrong in exactly one way, so the check that must fire is known.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from app.core import calibrated as ca
from app.core import checks
from app.core import fusion as fu
from app.core.checks import CoreInputError

C, H, W = 3, 4, 5


def whole(message: str) -> str:
    """A pattern that matches exactly ``message``: a fixed sentence is pinned whole, not found inside another."""
    return "^" + re.escape(message) + "$"


def _q() -> np.ndarray:
    return np.random.default_rng(0).standard_normal((C, H, W)).astype(np.float32)


def _cov() -> np.ndarray:
    return np.full(C, 1.0 / C)


def _inputs(**change: object) -> dict[str, object]:
    args: dict[str, object] = {
        "query_logits": _q(),
        "template_logits": _q(),
        "coverage_k": _cov(),
        "coverage_l": _cov(),
        "road_class": 0,
        "sigma_fallback": np.ones(C),
    }
    args.update(change)
    return args


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"query_logits": np.zeros((H, W), np.float32)}, "query_logits must be a (C, H, W) logit array"),
        ({"template_logits": np.zeros((H, W), np.float32)}, "template_logits must be a (C, H, W) logit array"),
        (
            {"template_logits": fu.ResizedLogits(np.full((C, 2, 2), np.nan, np.float32), (H, W))},
            "template_logits contains NaN or inf",
        ),
        (
            {"template_logits": np.zeros((C, H, W + 1), np.float32)},
            f"query_logits {(C, H, W)} and template_logits {(C, H, W + 1)} must have the same (C, H, W); "
            "resize the template to the query's logit size first (app.core.fusion.make_template)",
        ),
        ({"sigma_fallback": np.ones(C + 1)}, f"sigma_fallback must have shape ({C},) (one value per class)"),
        ({"coverage_k": np.full(C + 1, 0.25)}, f"coverage_k must have shape ({C},)"),
        ({"coverage_l": np.full(C + 1, 0.25)}, f"coverage_l must have shape ({C},)"),
        ({"coverage_l": np.array([1.5, 0.0, 0.0])}, "coverage_l holds fractions of pixels and must lie in [0, 1]"),
        ({"road_class": []}, "^road_class must be a class index or a non-empty sequence of them$"),
        ({"road_class": [1.5]}, "target class 1.5 is not an integer index"),
        ({"road_class": [True]}, "target class True is not an integer index"),
        ({"road_class": [C]}, f"target class {C} is outside 0..{C - 1}"),
    ],
)
def test_the_fusion_names_the_argument_that_is_wrong(change: dict[str, object], message: str) -> None:
    exact = message.startswith("^")
    with pytest.raises(CoreInputError, match=whole(message[1:-1]) if exact else re.escape(message)):
        fu.fusion_inputs(**_inputs(**change))  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("shape", "dtype"),
    [((1, H, W), np.float32), ((C, 0, W), np.float32), ((C, H, 0), np.float32), ((1, 1, 1), np.float64)],
)
def test_logits_need_two_classes_and_a_pixel(shape: tuple[int, int, int], dtype: type) -> None:
    # each shape is short in one dimension only: a guard that tests the dimensions together lets it pass
    message = f"x needs at least 2 classes and 1x1 pixels, got shape {shape}"
    with pytest.raises(CoreInputError, match=re.escape(message)):
        checks.logits_chw(np.zeros(shape, dtype), "x")


@pytest.mark.parametrize(
    "x",
    [
        np.array([[[0.0, np.inf]], [[0.0, 0.0]]]),  # float64: NumPy's check, not the float32 kernel
        np.array([[[0.0, np.nan]], [[0.0, 0.0]]], np.float16),
        np.ascontiguousarray(np.array([[[0.0, 0.0, np.nan]], [[0.0, 0.0, 0.0]]], np.float32))[:, :, ::2],  # strided
        np.array([[[0.0, -np.inf]], [[0.0, 0.0]]], np.float32),
    ],
)
def test_logits_with_nan_or_inf_are_refused_whatever_their_dtype_and_layout(x: np.ndarray) -> None:
    with pytest.raises(CoreInputError, match="x contains NaN or inf; the segmenter output must be finite"):
        checks.logits_chw(x, "x")
    finite = np.nan_to_num(x, nan=0.0, posinf=0.0, neginf=0.0)
    assert checks.logits_chw(finite, "x") is not None  # the same array, finite, passes


def test_class_vectors_come_back_as_float64_and_name_themselves() -> None:
    out = checks.class_vector([1, 2, 3], 3, "v")  # Python ints: the float64 the fusion computes in
    assert out.dtype == np.float64
    np.testing.assert_array_equal(out, [1.0, 2.0, 3.0])
    with pytest.raises(CoreInputError, match=re.escape("cov must have shape (3,)")):
        checks.coverage_vector([0.5, 0.5], 3, "cov")
    with pytest.raises(CoreInputError, match=re.escape("query_coverage must have shape (3,)")):
        ca.calibrated_fusion(_q(), _q(), _cov(), _cov(), 0, np.linspace(0, 1, 20), query_coverage=np.array([0.5, 0.5]))


def test_statistics_refuse_what_they_cannot_be_computed_from() -> None:
    with pytest.raises(CoreInputError, match=whole("coverage of an empty label map is undefined")):
        fu.coverage(np.zeros((0, 4), np.int64), 3)
    deviations = "reference_deviations must be a non-empty 1-D array (the index's calibration)"
    for ref in (np.array([]), np.ones((2, 3))):  # empty, and 2-D though not empty
        with pytest.raises(CoreInputError, match=whole(deviations)):
            ca.p_value(0.1, ref)
    confidences = "reference_confidences must be a non-empty 1-D array (the index's confidences)"
    for ref in (np.array([]), np.ones((2, 3))):
        with pytest.raises(CoreInputError, match=whole(confidences)):
            ca.confidence_p_value(0.5, ref)
    with pytest.raises(CoreInputError, match=whole("need at least one calibration reference")):
        ca.prior_weight(0.5, 0)
    for alpha in (0.0, 1.0, -0.1, 1.5):  # the open interval: at 0 or 1 the weight is meaningless
        with pytest.raises(CoreInputError, match=re.escape(f"alpha must lie in (0, 1), got {alpha}")):
            ca.prior_weight(0.5, 99, alpha)
    refs = np.zeros((2, C, H, W), np.float32)
    for bad in (refs[0], np.zeros((0, C, H, W), np.float32)):  # a single map, and no references
        with pytest.raises(CoreInputError, match=re.escape("reference_logits must be (k, C, h, w) with k >= 1")):
            fu.template_mean(bad)
    np.testing.assert_array_equal(fu.template_mean(refs[:1]), refs[0])  # one reference is its own mean
    np.testing.assert_array_equal(fu.template_mean(np.zeros((2, 1, H, W), np.float32)), np.zeros((1, H, W)))


def test_the_prior_weight_is_clipped_to_one_below_the_least_p_value() -> None:
    # 99 references at alpha 0.05: floor = 5, and the least p-value 1/100 gives ln(5)/ln(5) = 1 exactly
    assert ca.prior_weight(1 / 100, 99) == pytest.approx(1.0)
    assert ca.prior_weight(1e-9, 99) == 1.0  # a p below every p-value there is: still at most 1
    assert ca.prior_weight(0.05, 99) == 0.0
    assert ca.prior_weight(0.9, 99) == 0.0  # above alpha the log is negative: clipped to 0


class _HeldMap:
    """A ``LogitMap`` (logits held elsewhere) of a given shape: only its shape is read before the checks fail."""

    def __init__(self, shape: tuple[int, ...]) -> None:
        self.shape = shape

    def columns(self, idx: np.ndarray) -> np.ndarray:
        raise AssertionError("a map of the wrong shape is refused before it is read")

    def dense(self) -> np.ndarray:
        raise AssertionError("a map of the wrong shape is refused before it is read")


@pytest.mark.parametrize(
    ("shape", "message"),
    [
        ((1, H, W), f"query_logits needs at least 2 classes and 1x1 pixels, got shape {(1, H, W)}"),
        ((H, W), f"query_logits must be a (C, H, W) logit array, got shape {(H, W)} (rank 2)"),
    ],
)
def test_a_held_logit_map_of_the_wrong_shape_is_named_as_the_query(shape: tuple[int, ...], message: str) -> None:
    with pytest.raises(CoreInputError, match=whole(message)):
        fu.fusion_inputs(**_inputs(query_logits=_HeldMap(shape)))  # type: ignore[arg-type]


def test_nested_lists_are_taken_as_arrays() -> None:
    # research code may hand the core plain lists: they are checked and converted like an array, not
    # mistaken for a held map (which a list is not: it hands out no columns)
    q = _q()
    got = fu.fusion_inputs(**_inputs(query_logits=q.tolist(), template_logits=q.tolist()))
    assert isinstance(got[0], np.ndarray) and np.array_equal(got[0], q.astype(np.float64))
    with pytest.raises(CoreInputError, match=re.escape("query_logits needs at least 2 classes")):
        fu.fusion_inputs(**_inputs(query_logits=q[:1].tolist()))
