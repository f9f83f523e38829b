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

and five of the picture's fine structure, which the global four cannot see (drops on the lens, flakes, blur,
noise): the natural-scene statistics of no-reference image quality (Mittal, Moorthy and Bovik's BRISQUE and
NIQE, 2012-13), in moments rather than fitted distributions. The luma's mean-subtracted contrast-normalised
(MSCN) coefficients, ``(I - mu) / (sigma + 1/255)`` over a 7x7 Gaussian window (sigma 7/6), are close to
unit-variance and Gaussian-like in a natural picture, and each degradation moves them its own way:

- **mscn_variance** and **mscn_kurtosis**: their spread and peakedness (blur flattens them; drops and flakes
  make them heavy-tailed);
- **mscn_horizontal**, **mscn_vertical**: the correlation of neighbouring coefficients (blur raises it, noise
  lowers it);
- **gradient**: the mean absolute luma difference between neighbouring pixels (the picture's detail).

The test is conformal, like the coverage and confidence tests: the frame's Mahalanobis distance to the
references' statistics against each reference's own distance to the others (leave one out),
``p = (1 + #{s_ref >= s}) / (n + 1)``. Nothing is fitted to a condition: the references' spread is the
scale, and the level is the gate's. A quadratic distance is most powerful against a change spread over the
statistics; against one that moves a single statistic far (a night frame's brightness) the frame's *largest*
standardised deviation is (``fit_max_null``, conformal the same way), and the gate may take both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from app.core.calibrated import p_value
from app.core.checks import CoreInputError

#: The statistics' names, in their order in ``frame_statistics``.
STATISTICS = (
    "brightness", "contrast", "haze", "colourfulness",
    "mscn_variance", "mscn_kurtosis", "mscn_horizontal", "mscn_vertical", "gradient",
)  # fmt: skip
#: The statistics of the picture's structure normalised for its exposure: the MSCN coefficients' four moments.
STRUCTURE = ("mscn_variance", "mscn_kurtosis", "mscn_horizontal", "mscn_vertical")
#: BRISQUE's local window: 7x7 taps of a Gaussian of this standard deviation (pixels).
MSCN_SIGMA = 7 / 6
#: ... and the constant that keeps the normalisation finite on flat patches (one grey level).
MSCN_FLOOR = 1 / 255


def _gaussian_blur(x: NDArray[np.float64], sigma: float = MSCN_SIGMA, radius: int = 3) -> NDArray[np.float64]:
    """A separable Gaussian over (2 radius + 1)^2 taps, edges repeated."""
    taps = np.exp(-0.5 * (np.arange(-radius, radius + 1) / sigma) ** 2)
    taps /= taps.sum()
    h, w = x.shape
    p = np.pad(x, radius, mode="edge")
    rows = np.zeros((h, w + 2 * radius))
    for i, t in enumerate(taps):
        rows += t * p[i : i + h, :]
    out = np.zeros((h, w))
    for j, t in enumerate(taps):
        out += t * rows[:, j : j + w]
    return out


def _structure(luma: NDArray[np.float64]) -> list[float]:
    """The five fine-structure statistics of a luma plane (``STATISTICS[4:]``); zeros for a flat one."""
    mu = _gaussian_blur(luma)
    sigma = np.sqrt(np.abs(_gaussian_blur(luma * luma) - mu * mu))
    m = (luma - mu) / (sigma + MSCN_FLOOR)
    var = float((m * m).mean())
    gradient = float(np.abs(np.diff(luma, axis=1)).mean() if luma.shape[1] > 1 else 0.0) + float(
        np.abs(np.diff(luma, axis=0)).mean() if luma.shape[0] > 1 else 0.0
    )
    if var <= 1e-12:  # a flat picture: no structure to normalise
        return [0.0, 0.0, 0.0, 0.0, gradient]
    kurtosis = float((m**4).mean()) / var**2
    horizontal = float((m[:, 1:] * m[:, :-1]).mean()) / var if m.shape[1] > 1 else 0.0
    vertical = float((m[1:] * m[:-1]).mean()) / var if m.shape[0] > 1 else 0.0
    return [var, kurtosis, horizontal, vertical, gradient]


def frame_statistics(image: NDArray[np.uint8]) -> NDArray[np.float64]:
    """(9,) the ``STATISTICS`` of an (H, W, 3) uint8 picture (a thumbnail: they are global)."""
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
    return np.array([luma.mean(), luma.std(), float(np.median(dark)), saturation.mean(), *_structure(luma)])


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


def _guarded_scale(var: NDArray[np.float64]) -> NDArray[np.float64]:
    """Standard deviations from variances, raised as ``_guarded_inverse`` raises them (a constant statistic)."""
    return np.asarray(np.sqrt(var + 1e-9 * var + 1e-18), dtype=np.float64)


def max_deviation_scores(stats: NDArray[np.floating]) -> NDArray[np.float64]:
    """(N,) each reference's largest standardised deviation in any one statistic from the other references
    (leave one out: their mean and standard deviation without it)."""
    s = np.asarray(stats, dtype=np.float64)
    n = s.shape[0] if s.ndim == 2 else 0
    if s.ndim != 2 or n < 4:
        raise CoreInputError(f"need (N, d) statistics with N >= 4, got shape {s.shape}")
    total, squares = s.sum(axis=0), (s * s).sum(axis=0)
    mean_i = (total[None] - s) / (n - 1)
    var_i = np.maximum((squares[None] - s * s - (n - 1) * mean_i * mean_i) / (n - 2), 0.0)
    scores: NDArray[np.float64] = (np.abs(s - mean_i) / _guarded_scale(var_i)).max(axis=1)
    return scores


@dataclass(frozen=True)
class MaxDeviationNull:
    """The frame test as a test of its largest single deviation: the frame's greatest standardised distance from
    the references in any one statistic, against each reference's own (leave one out). Each statistic is one
    condition's trace, so a condition moves one or two of them a long way; a quadratic distance over all nine
    spreads that over the seven it leaves alone."""

    mean: NDArray[np.float64]
    scale: NDArray[np.float64]
    scores: NDArray[np.float64]  # ``max_deviation_scores``

    def p_value(self, stats: NDArray[np.floating]) -> float:
        x = np.asarray(stats, dtype=np.float64)
        if x.shape != self.mean.shape:
            raise CoreInputError(f"need {self.mean.shape} statistics against the references', got {x.shape}")
        return p_value(float(np.max(np.abs(x - self.mean) / self.scale)), self.scores)


def fit_max_null(reference_stats: NDArray[np.floating]) -> MaxDeviationNull:
    """The largest-deviation frame test's null from (N, d) reference statistics."""
    ref = np.asarray(reference_stats, dtype=np.float64)
    scores = max_deviation_scores(ref)  # checks the shape
    return MaxDeviationNull(ref.mean(axis=0), _guarded_scale(ref.var(axis=0, ddof=1)), scores)
