"""The gate's frame test (app.core.photometry): each statistic moves the way its condition moves it, the
leave-one-out scores are the references' distances to the others, and the conformal p-value refuses a clear
frame no more often than its level."""

from __future__ import annotations

import numpy as np
import pytest

from app.core.checks import CoreInputError
from app.core.photometry import STATISTICS, frame_p_value, frame_statistics, reference_scores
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
    np.testing.assert_allclose(frame_statistics(grey), [128 / 255, 0.0, 128 / 255, 0.0], atol=1e-9)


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


def test_bad_shapes_are_refused_by_name() -> None:
    with pytest.raises(CoreInputError, match="H, W, 3"):
        frame_statistics(np.zeros((4, 4), np.uint8))
    with pytest.raises(CoreInputError, match="N >= d \\+ 3"):
        reference_scores(np.zeros((5, 4)))
    with pytest.raises(CoreInputError, match="against"):
        frame_p_value(np.zeros(3), np.zeros((10, 4)))
