"""IoU scoring against hand-counted confusion matrices; GT pseudo-logits; the three baselines."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.core.baselines import class_mean_logits, dataset_average_labels, gt_pseudo_logits
from app.core.metrics import IoUAccumulator, binary_iou, confusion_matrix, iou_from_confusion

VOID = 3


def test_confusion_matrix_hand_counted_with_void() -> None:
    truth = np.array([[0, 0, 1, 1], [2, 2, VOID, VOID]])
    pred = np.array([[0, 1, 1, 1], [2, 0, 2, 1]])
    cm = confusion_matrix(pred, truth, n_classes=3, void=VOID)
    # rows truth, columns prediction (+ a last column for invalid predictions); void pixels skipped
    assert cm.tolist() == [[1, 1, 0, 0], [0, 2, 0, 0], [1, 0, 1, 0]]
    iou = iou_from_confusion(cm)
    # class 0: I=1, U = 2 (truth) + 2 (pred) - 1 = 3; class 1: I=2, U=2+3-2=3; class 2: I=1, U=2+1-1=2
    assert iou == pytest.approx([1 / 3, 2 / 3, 1 / 2])


def test_invalid_predictions_count_as_wrong() -> None:
    truth = np.array([0, 0, 1, 1])
    pred = np.array([0, 7, 1, 1])  # 7: a class the dataset does not have (e.g. background)
    iou = iou_from_confusion(confusion_matrix(pred, truth, n_classes=2))
    assert iou == pytest.approx([1 / 2, 1.0])


def test_pooled_iou_is_not_the_mean_of_frames() -> None:
    acc = IoUAccumulator(n_classes=2, void=None)
    f1 = acc.add(np.array([1, 1, 1, 1]), np.array([1, 1, 1, 1]))  # road IoU 1
    f2 = acc.add(np.array([0, 0, 1, 0]), np.array([1, 1, 1, 1]))  # road IoU 1/4
    assert f1[1] == 1.0 and f2[1] == 0.25
    # pooled: I = 4 + 1 = 5, U = 4 + 4 = 8
    assert acc.iou()[1] == pytest.approx(5 / 8)
    assert len(acc.per_frame) == 2
    assert acc.miou() == pytest.approx(np.nanmean([0.0, 5 / 8]))


def test_absent_class_is_nan_not_zero() -> None:
    iou = iou_from_confusion(confusion_matrix(np.array([0, 0]), np.array([0, 0]), n_classes=2))
    assert iou[0] == 1.0 and math.isnan(iou[1])


def test_binary_iou() -> None:
    p = np.array([True, True, False, False])
    t = np.array([True, False, True, False])
    assert binary_iou(p, t) == pytest.approx(1 / 3)
    assert binary_iou(p, t, valid=np.array([True, True, False, True])) == pytest.approx(1 / 2)
    assert math.isnan(binary_iou(np.zeros(3, bool), np.zeros(3, bool)))


def test_gt_pseudo_logits_from_class_means() -> None:
    logits = np.array([[[4.0, 2.0], [0.0, 1.0]], [[0.0, 2.0], [6.0, 3.0]]])  # (C=2, 2, 2)
    labels = np.array([[0, 0], [1, 2]])  # label 2 is void
    sums, total, counts = class_mean_logits(logits, labels, n_label_classes=3, void=2)
    assert counts.tolist() == [2, 1, 0]
    mu = sums / np.maximum(counts, 1)[:, None]
    assert mu[0].tolist() == [3.0, 1.0] and mu[1].tolist() == [0.0, 6.0]
    overall = total / 4
    pseudo = gt_pseudo_logits(labels, mu, overall, void=2)
    assert pseudo.shape == (2, 2, 2)
    assert pseudo[:, 0, 0].tolist() == [3.0, 1.0]
    assert pseudo[:, 1, 1].tolist() == pytest.approx(overall.tolist())  # void: the overall mean


def test_dataset_average_labels_resizes_logits() -> None:
    mean = np.zeros((2, 2, 2), np.float32)
    mean[1, :, 1] = 5.0  # right half: class 1
    labels = dataset_average_labels(mean, (4, 4))
    assert labels[:, 0].tolist() == [0, 0, 0, 0] and labels[:, 3].tolist() == [1, 1, 1, 1]
