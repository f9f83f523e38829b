"""Segmentation scores: pooled confusion matrix over a dataset, void ignored, plus per-frame IoU."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from app.core.checks import CoreInputError


def confusion_matrix(
    pred: NDArray[np.integer], truth: NDArray[np.integer], n_classes: int, void: int | None = None
) -> NDArray[np.int64]:
    """(n, n) counts, rows = truth, columns = prediction; ``void`` truth pixels are skipped.

    Predictions outside ``0..n_classes-1`` (for example a void or unmapped class) count as wrong: they
    land in no column, so they add to the truth row's union but to no intersection.
    """
    p = np.asarray(pred, dtype=np.int64).ravel()
    t = np.asarray(truth, dtype=np.int64).ravel()
    if p.shape != t.shape:
        raise CoreInputError(f"prediction {np.shape(pred)} and truth {np.shape(truth)} differ in size")
    keep = (t >= 0) & (t < n_classes)
    if void is not None:
        keep &= t != void
    p, t = p[keep], t[keep]
    valid = (p >= 0) & (p < n_classes)
    cm = np.bincount(t[valid] * n_classes + p[valid], minlength=n_classes * n_classes)
    cm = cm.reshape(n_classes, n_classes).astype(np.int64)
    # wrong-by-construction predictions: count them in an extra virtual column via the row totals
    missed = np.bincount(t[~valid], minlength=n_classes)[:n_classes]
    return _with_missed(cm, missed)


def _with_missed(cm: NDArray[np.int64], missed: NDArray[np.int64]) -> NDArray[np.int64]:
    # Stored as an (n, n+1) matrix: the last column holds truth pixels predicted as no valid class.
    out = np.zeros((cm.shape[0], cm.shape[1] + 1), dtype=np.int64)
    out[:, :-1] = cm
    out[:, -1] = missed
    return out


def iou_from_confusion(cm: NDArray[np.int64]) -> NDArray[np.float64]:
    """Per-class IoU from an (n, n+1) confusion matrix; NaN where a class is absent from truth and prediction."""
    n = cm.shape[0]
    inter = np.diag(cm[:, :n]).astype(np.float64)
    union = cm.sum(axis=1) + cm[:, :n].sum(axis=0) - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / np.maximum(union, 1), np.nan)


def binary_iou(pred: NDArray[np.bool_], truth: NDArray[np.bool_], valid: NDArray[np.bool_] | None = None) -> float:
    """IoU of two boolean masks over the valid pixels; NaN when both are empty."""
    p = np.asarray(pred, dtype=bool)
    t = np.asarray(truth, dtype=bool)
    if valid is not None:
        p, t = p & valid, t & valid
    union = int(np.count_nonzero(p | t))
    return float("nan") if union == 0 else np.count_nonzero(p & t) / union


@dataclass
class IoUAccumulator:
    """Pooled IoU over a dataset: sums intersections and unions of every frame, then divides once.

    Args:
        n_classes: number of scored classes (label values 0..n-1).
        void: the label value to ignore, or None.
    """

    n_classes: int
    void: int | None = None
    cm: NDArray[np.int64] = field(init=False)
    per_frame: list[NDArray[np.float64]] = field(default_factory=list, init=False)

    def __post_init__(self) -> None:
        self.cm = np.zeros((self.n_classes, self.n_classes + 1), dtype=np.int64)

    def add(self, pred: NDArray[np.integer], truth: NDArray[np.integer]) -> NDArray[np.float64]:
        """Add one frame; returns its own per-class IoU."""
        frame = confusion_matrix(pred, truth, self.n_classes, self.void)
        self.cm += frame
        iou = iou_from_confusion(frame)
        self.per_frame.append(iou)
        return iou

    def iou(self) -> NDArray[np.float64]:
        """Pooled per-class IoU (n_classes,)."""
        return iou_from_confusion(self.cm)

    def miou(self) -> float:
        return float(np.nanmean(self.iou()))
