"""The gate's frame test (app.core.photometry): each statistic moves the way its condition moves it, the
leave-one-out scores are the references' distances to the others, and the conformal p-value refuses a clear
frame no more often than its level."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image, ImageFilter

from app.core.checks import CoreInputError
from app.core.photometry import (
    STATISTICS,
    fit_max_null,
    fit_null,
    frame_p_value,
    frame_statistics,
    max_deviation_scores,
    reference_scores,
)
from tests.helpers import synthetic_scene


def _stat(image: np.ndarray, name: str) -> float:
    return float(frame_statistics(image)[STATISTICS.index(name)])


def test_each_statistic_follows_its_condition() -> None:
    clear = synthetic_scene(3, 72, 96)
    fog = (0.45 * clear + 0.55 * 210).astype(np.uint8)  # airlight: every channel lifted, contrast flattened
    dark = (clear * 0.2).astype(np.uint8)
    # the airlight model I' = t I + (1 - t) A moves the dark channel and the contrast by t exactly (to a grey level)
    assert _stat(fog, "haze") == pytest.approx(0.45 * _stat(clear, "haze") + 0.55 * 210 / 255, abs=2 / 255)
    assert _stat(fog, "contrast") == pytest.approx(0.45 * _stat(clear, "contrast"), abs=2 / 255)
    assert _stat(fog, "colourfulness") < 0.6 * _stat(clear, "colourfulness")
    assert _stat(dark, "brightness") < 0.25 * _stat(clear, "brightness")
    grey = np.full((8, 8, 3), 128, np.uint8)
    np.testing.assert_allclose(frame_statistics(grey), [128 / 255, 0.0, 128 / 255, 0.0, 0, 0, 0, 0, 0], atol=1e-9)


def test_the_fine_structure_statistics_see_blur_and_noise_and_not_exposure() -> None:
    # a natural picture's neighbouring pixels are correlated (the synthetic scene's texture alone is not)
    clear = np.asarray(Image.fromarray(synthetic_scene(3, 72, 96)).filter(ImageFilter.GaussianBlur(1)))
    blurred = np.asarray(Image.fromarray(clear).filter(ImageFilter.GaussianBlur(2)))
    noise = np.random.default_rng(0).normal(0, 25, clear.shape)
    noisy = np.clip(clear + noise, 0, 255).astype(np.uint8)
    # noise decorrelates neighbouring coefficients and adds detail; blur removes detail
    for name in ("mscn_horizontal", "mscn_vertical"):
        assert _stat(noisy, name) < _stat(clear, name) - 0.3
    assert _stat(noisy, "mscn_variance") > 2 * _stat(clear, "mscn_variance")
    assert _stat(noisy, "gradient") > 2 * _stat(clear, "gradient")
    assert _stat(blurred, "mscn_variance") < 0.5 * _stat(clear, "mscn_variance")
    assert _stat(blurred, "gradient") < 0.7 * _stat(clear, "gradient")
    # the MSCN coefficients are normalised by the local contrast: an exposure change moves the global four, and
    # their shape and correlations hardly (their variance does, where the local contrast nears the floor)
    exposed = (0.6 * clear.astype(np.float64) + 80).astype(np.uint8)
    assert _stat(exposed, "brightness") > _stat(clear, "brightness") + 0.1
    assert _stat(exposed, "contrast") < 0.7 * _stat(clear, "contrast")
    assert _stat(exposed, "mscn_kurtosis") == pytest.approx(_stat(clear, "mscn_kurtosis"), rel=0.1)
    for name in ("mscn_horizontal", "mscn_vertical"):
        assert _stat(exposed, name) == pytest.approx(_stat(clear, name), abs=0.1)


def test_reference_scores_are_leave_one_out_mahalanobis_distances() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(size=(30, 4)) * [1.0, 3.0, 0.1, 10.0]
    scores = reference_scores(x)
    for i in (0, 7, 29):
        others = np.delete(x, i, axis=0)
        d = x[i] - others.mean(axis=0)
        assert scores[i] == pytest.approx(d @ np.linalg.inv(np.cov(others.T)) @ d, rel=1e-6)


def test_the_p_value_refuses_exchangeable_frames_at_its_level_and_a_far_one_at_the_smallest() -> None:
    rng = np.random.default_rng(2)
    trials = [frame_p_value(rng.normal(size=4), rng.normal(size=(80, 4))) for _ in range(400)]
    refused = np.mean(np.asarray(trials) < 0.05)
    assert 0.02 <= refused <= 0.08  # the level, within the spread of 400 trials
    ref = rng.normal(size=(80, 4))
    assert frame_p_value(ref.mean(axis=0) + 10 * ref.std(axis=0), ref) == pytest.approx(1 / 81)
    assert frame_p_value(ref.mean(axis=0), ref) > 0.9


def test_the_largest_deviation_is_leave_one_out_and_sees_what_the_quadratic_distance_spreads() -> None:
    rng = np.random.default_rng(3)
    ref = rng.normal(size=(400, 9)) * [1.0, 1.0, 2.0, 0.5, 1.0, 1.0, 1.0, 1.0, 3.0]
    ref[:, 1] = ref[:, 0] + 0.1 * rng.normal(size=400)  # two statistics one trace moves together (luma, dark channel)
    scores = max_deviation_scores(ref)
    for i in (0, 9, 399):
        others = np.delete(ref, i, axis=0)
        assert scores[i] == pytest.approx(np.max(np.abs(ref[i] - others.mean(0)) / others.std(0, ddof=1)), rel=1e-6)
    quadratic, largest = fit_null(ref), fit_max_null(ref)
    # one trace moved four spreads along the references' own correlation: the quadratic distance finds it ordinary
    one = ref.mean(0).copy()
    one[[0, 1]] += 4 * ref[:, :2].std(0)
    assert quadratic.p_value(one) > 0.05 and largest.p_value(one) < 0.01
    # every statistic moved part of the way: the largest deviation finds it ordinary
    spread = ref.mean(0) + 1.6 * ref.std(0)
    assert largest.p_value(spread) > 0.3 and quadratic.p_value(spread) < 0.03
    trials = [fit_max_null(rng.normal(size=(80, 9))).p_value(rng.normal(size=9)) for _ in range(400)]
    assert 0.02 <= float(np.mean(np.asarray(trials) < 0.05)) <= 0.08  # exchangeable frames: refused at the level


def test_bad_shapes_are_refused_by_name() -> None:
    with pytest.raises(CoreInputError, match="H, W, 3"):
        frame_statistics(np.zeros((4, 4), np.uint8))
    with pytest.raises(CoreInputError, match="N >= d \\+ 3"):
        reference_scores(np.zeros((5, 4)))
    with pytest.raises(CoreInputError, match="N >= 4"):
        max_deviation_scores(np.zeros((3, 4)))
    with pytest.raises(CoreInputError, match="need \\(9,\\) statistics"):
        fit_max_null(np.random.default_rng(0).normal(size=(20, 9))).p_value(np.zeros(4))
    with pytest.raises(CoreInputError, match="against"):
        frame_p_value(np.zeros(3), np.zeros((10, 4)))
