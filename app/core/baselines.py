"""The paper's comparison rows (Table I) and ground-truth pseudo-logits (Table IV). Pure NumPy."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from app.core.checks import CoreInputError
from app.core.fusion import argmax_labels, resize_logits


def base_labels(query_logits: NDArray[np.floating]) -> NDArray[np.int64]:
    """Base network: ``argmax Q`` -> (H, W)."""
    return argmax_labels(query_logits)


def dataset_average_labels(mean_logits: NDArray[np.floating], size: tuple[int, int]) -> NDArray[np.int64]:
    """Dataset-Avg Prior: argmax of the mean logits over all references (query-independent)."""
    return argmax_labels(resize_logits(mean_logits, size))


def similar_place_labels(template_logits: NDArray[np.floating]) -> NDArray[np.int64]:
    """Similar Place Prior: ``argmax S``, the template alone."""
    return argmax_labels(template_logits)


def class_mean_logits(
    logits: NDArray[np.floating], labels: NDArray[np.integer], n_label_classes: int, void: int | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """Sums of logit vectors per ground-truth label, for the GT-prior means ``mu[c]``.

    Args:
        logits: (C, H, W) network logits of one reference image.
        labels: (H, W) ground-truth labels in ``0..n_label_classes-1``.
        n_label_classes: number of label values (void included).
        void: the void label, whose pixels are not counted per class.

    Returns:
        (sums (L, C), overall sum (C,), counts (L,)) in float64, to be accumulated over images.
    """
    x = np.asarray(logits, dtype=np.float64)
    n_classes = x.shape[0]
    lab = np.asarray(labels, dtype=np.int64).ravel()
    if lab.size != x.shape[1] * x.shape[2]:
        raise CoreInputError(f"labels {np.shape(labels)} do not match the logits' size {x.shape[1:]}")
    if lab.min() < 0 or lab.max() >= n_label_classes:
        raise CoreInputError(f"labels must lie in 0..{n_label_classes - 1}, got {lab.min()}..{lab.max()}")
    flat = x.reshape(n_classes, -1)
    counts = np.bincount(lab, minlength=n_label_classes).astype(np.int64)
    sums = np.stack([np.bincount(lab, weights=flat[c], minlength=n_label_classes) for c in range(n_classes)], 1)
    if void is not None:
        counts[void] = 0
        sums[void] = 0.0
    return sums.astype(np.float64), flat.sum(axis=1), counts


def gt_pseudo_logits(
    labels: NDArray[np.integer],
    mu: NDArray[np.floating],
    overall_mean: NDArray[np.floating],
    void: int | None,
) -> NDArray[np.float32]:
    """GT pseudo-logits ``R[:, p] = mu[L(p)]`` (void pixels: the overall mean logit vector).

    Args:
        labels: (H, W) ground-truth labels.
        mu: (L, C) mean logit vector of the base network per label class.
        overall_mean: (C,) mean logit vector over all reference pixels.
        void: the void label, or None.

    Returns:
        (C, H, W) float32.
    """
    table = np.asarray(mu, dtype=np.float32).copy()
    if void is not None:
        table[void] = np.asarray(overall_mean, dtype=np.float32)
    lab = np.asarray(labels, dtype=np.int64)
    return np.ascontiguousarray(np.moveaxis(table[lab], -1, 0))
