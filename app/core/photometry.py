"""Whether a frame *looks* like the references: a test of the picture itself, beside the network's own tests.

A network can segment a frame well and the frame still make a bad reference: ESPNetv2 segments fog nearly as
well as a clear day, yet a foggy reference is retrieved by foggy and snowy queries, whose templates it then
fills with its own haze. The network's tests cannot see that; the frame's photometry can. Four statistics of
a small copy of the frame, each the physical trace of a condition:

- **brightness**: the mean luma (night darkens it; snow, frost and over-exposure raise it);
- **contrast**: the luma's standard deviation (fog, haze and a flat exposure lower it);
- **haze**: the median of the dark channel (He, Sun and Tang, CVPR 2009: in a clear outdoor picture most
  patches hold a pixel dark in some channel; airlight, snow and frost lift every channel);
- **colourfulness**: the mean saturation (fog and rain wash colour out).

The test is conformal, like the coverage and confidence tests: the frame's Mahalanobis distance to the
references' statistics against each reference's own distance to the others (leave one out),
``p = (1 + #{s_ref >= s}) / (n + 1)``. Nothing is fitted to a condition: the references' spread is the
scale, and the level is the gate's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from app.core.calibrated import p_value
from app.core.checks import CoreInputError

#: The statistics' names, in their order in ``frame_statistics``.
STATISTICS = ("brightness", "contrast", "haze", "colourfulness")


def frame_statistics(image: NDArray[np.uint8]) -> NDArray[np.float64]:
    """(4,) the ``STATISTICS`` of an (H, W, 3) uint8 picture (a thumbnail: they are global)."""
    if image.ndim != 3 or image.shape[2] != 3 or min(image.shape[:2]) < 1:
        raise CoreInputError(f"need an (H, W, 3) picture, got shape {image.shape}")
    x = image.astype(np.float64) / 255.0
    luma = x @ np.array([0.299, 0.587, 0.114])
    darkest = x.min(axis=2)
    # the dark channel over 3x3 patches (edge pixels see the patch that fits)
    padded = np.pad(darkest, 1, mode="edge")
    h, w = darkest.shape
    dark = np.min([padded[i : i + h, j : j + w] for i in range(3) for j in range(3)], axis=0)
    brightest = x.max(axis=2)
    saturation = np.where(brightest > 0, (brightest - darkest) / np.maximum(brightest, 1e-12), 0.0)
    return np.array([luma.mean(), luma.std(), float(np.median(dark)), saturation.mean()])


def _guarded_inverse(cov: NDArray[np.float64]) -> NDArray[np.float64]:
    """Inverse of covariances (batched over leading axes), each variance raised by 1e-9 of itself (and 1e-18)
    so that a constant statistic does not make it singular: a numerical guard, not a scale."""
    diag = np.diagonal(cov, axis1=-2, axis2=-1)
    guarded = cov + (1e-9 * diag + 1e-18)[..., None] * np.eye(cov.shape[-1])
    return np.asarray(np.linalg.inv(guarded), dtype=np.float64)


def reference_scores(stats: NDArray[np.floating]) -> NDArray[np.float64]:
    """(N,) each reference's squared Mahalanobis distance to the other references' statistics (leave one
    out: the mean and the covariance without it, by the rank-one downdate of the scatter matrix)."""
    s = np.asarray(stats, dtype=np.float64)
    n, d = s.shape if s.ndim == 2 else (0, 0)
    if s.ndim != 2 or n < d + 3:
        raise CoreInputError(f"need (N, d) statistics with N >= d + 3, got shape {s.shape}")
    mean = s.mean(axis=0)
    dev = s - mean
    scatter = dev.T @ dev
    # without reference i: mean_i = mean - dev_i / (n - 1); scatter_i = scatter - n / (n - 1) dev_i dev_i^T
    scatter_i = scatter[None] - (n / (n - 1)) * np.einsum("ni,nj->nij", dev, dev)
    inv = _guarded_inverse(scatter_i / (n - 2))
    away = dev * (n / (n - 1))  # x_i - mean_i
    scores: NDArray[np.float64] = np.einsum("ni,nij,nj->n", away, inv, away)
    return scores


@dataclass(frozen=True)
class PhotometryNull:
    """The references' statistics as the frame test needs them, fitted once per index and window."""

    mean: NDArray[np.float64]
    inverse: NDArray[np.float64]  # of the references' covariance
    scores: NDArray[np.float64]  # ``reference_scores``

    def p_value(self, stats: NDArray[np.floating]) -> float:
        """``(1 + #{s_ref >= s}) / (n + 1)``: the share of references at least as far from the others as the
        frame is from them all."""
        x = np.asarray(stats, dtype=np.float64)
        if x.shape != self.mean.shape:
            raise CoreInputError(f"need {self.mean.shape} statistics against the references', got {x.shape}")
        away = x - self.mean
        return p_value(float(away @ self.inverse @ away), self.scores)


def fit_null(reference_stats: NDArray[np.floating]) -> PhotometryNull:
    """The frame test's null from (N, d) reference statistics."""
    ref = np.asarray(reference_stats, dtype=np.float64)
    scores = reference_scores(ref)  # checks the shape
    dev = ref - ref.mean(axis=0)
    return PhotometryNull(ref.mean(axis=0), _guarded_inverse(dev.T @ dev / (ref.shape[0] - 1)), scores)


def frame_p_value(stats: NDArray[np.floating], reference_stats: NDArray[np.floating]) -> float:
    """The frame test's p-value against (N, d) reference statistics (``fit_null`` once where many frames are
    tested against the same references)."""
    return fit_null(reference_stats).p_value(stats)
