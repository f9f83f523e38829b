"""IoU scoring against hand-counted confusion matrices; GT pseudo-logits; the three baselines."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.core.baselines import (
    base_labels,
    class_mean_logits,
    dataset_average_labels,
    gt_pseudo_logits,
    similar_place_labels,
)
from app.core.checks import CoreInputError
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
    assert pseudo.shape == (2, 2, 2) and pseudo.dtype == np.float32  # float64 means in, float32 logits out
    assert pseudo[:, 0, 0].tolist() == [3.0, 1.0]
    assert pseudo[:, 1, 1].tolist() == pytest.approx(overall.tolist())  # void: the overall mean


def test_dataset_average_labels_resizes_logits() -> None:
    mean = np.zeros((2, 2, 2), np.float32)
    mean[1, :, 1] = 5.0  # right half: class 1
    labels = dataset_average_labels(mean, (4, 4))
    assert labels[:, 0].tolist() == [0, 0, 0, 0] and labels[:, 3].tolist() == [1, 1, 1, 1]


def test_confusion_matrix_edges_by_hand() -> None:
    # truth 3 is outside 3 classes (not scored), truth 1 is void; prediction 3 is "no valid class"
    truth = np.array([0, 0, 1, 2, 2, 3, -1])
    pred = np.array([0, 3, 2, 2, 1, 0, 0])
    cm = confusion_matrix(pred, truth, 3, void=1)
    # rows: truth 0 -> (pred 0) + missed; truth 2 -> pred 2 and pred 1; the last column counts misses
    np.testing.assert_array_equal(cm, [[1, 0, 0, 1], [0, 0, 0, 0], [0, 1, 1, 0]])
    assert cm.dtype == np.int64
    # without the void, truth 1's pixel counts (predicted 2)
    np.testing.assert_array_equal(confusion_matrix(pred, truth, 3)[1], [0, 0, 1, 0])
    # any integer or float input of whole numbers counts alike
    np.testing.assert_array_equal(confusion_matrix(pred.astype(np.float32), truth.astype(np.float64), 3, 1), cm)
    with pytest.raises(CoreInputError, match=r"prediction \(2,\) and truth \(3,\) differ in size"):
        confusion_matrix(np.zeros(2), np.zeros(3), 3)


def test_iou_of_a_single_pixel_class_is_one_not_nan() -> None:
    cm = confusion_matrix(np.array([0, 1, 1]), np.array([0, 1, 1]), 3)
    iou = iou_from_confusion(cm)
    assert iou[0] == 1.0 and iou[1] == 1.0 and np.isnan(iou[2])
    assert iou.dtype == np.float64
    # a union of 2 with an intersection of 1: 0.5 (not 1 / max(2, 2) by accident: union 3 gives 1/3)
    three = iou_from_confusion(confusion_matrix(np.array([0, 0, 1]), np.array([0, 1, 1]), 2))
    np.testing.assert_allclose(three, [0.5, 0.5])


def test_binary_iou_reads_any_mask_as_its_truth() -> None:
    pred = np.array([0, 255, 255, 0], np.uint8)
    truth = np.array([0.0, 1.0, 0.0, 0.0])
    assert binary_iou(pred, truth) == 0.5
    assert binary_iou(pred, truth, valid=np.array([True, True, False, True])) == 1.0
    assert binary_iou(np.array([True]), np.array([True])) == 1.0  # a union of one pixel
    assert np.isnan(binary_iou(np.zeros(3), np.zeros(3)))


def test_the_accumulator_ignores_void_and_keeps_each_frame() -> None:
    acc = IoUAccumulator(n_classes=3, void=2)  # the void is one of the scored label values
    assert acc.cm.dtype == np.int64
    f1 = acc.add(np.array([0, 1, 1]), np.array([0, 1, 2]))  # the void truth pixel is skipped
    np.testing.assert_array_equal(f1[:2], [1.0, 1.0])
    assert np.isnan(f1[2])  # not counted as a class with a wrong pixel
    f2 = acc.add(np.array([1, 1]), np.array([0, 1]))
    assert len(acc.per_frame) == 2 and acc.per_frame[0] is f1 and acc.per_frame[1] is f2
    np.testing.assert_allclose(acc.iou()[:2], [1 / 2, 2 / 3])


def test_class_means_by_hand_and_their_refusals() -> None:
    # 2 classes of logits on a 1x4 image; labels 0, 0, 1 and the void label 2
    logits = np.array([[[1, 3, 5, 7]], [[2, 2, 2, 2]]], np.float32)
    labels = np.array([[0, 0, 1, 2]], np.uint8)
    sums, total, counts = class_mean_logits(logits, labels, 3, void=2)
    np.testing.assert_array_equal(sums, [[4, 4], [5, 2], [0, 0]])
    np.testing.assert_array_equal(total, [16, 8])
    np.testing.assert_array_equal(counts, [2, 1, 0])
    assert sums.dtype == np.float64 and counts.dtype == np.int64
    # float16 inputs are summed in float64: 1000 + 1000 + 1000 + 0.5 is 3000 in float16's own arithmetic
    half = np.array([[[1000, 1000, 1000, 0.5]], [[0, 0, 0, 0]]], np.float16)
    total_half = class_mean_logits(half, labels, 3)[1]
    assert total_half.dtype == np.float64 and float(total_half[0]) == 3000.5
    # labels of any numeric type count alike
    np.testing.assert_array_equal(class_mean_logits(logits, labels.astype(np.float32), 3, void=2)[2], [2, 1, 0])
    with pytest.raises(CoreInputError, match=r"labels \(1, 3\) do not match the logits' size \(1, 4\)"):
        class_mean_logits(logits, labels[:, :3], 3)
    with pytest.raises(CoreInputError, match=r"labels must lie in 0\.\.2, got 0\.\.3"):
        class_mean_logits(logits, np.array([[0, 0, 1, 3]]), 3)
    with pytest.raises(CoreInputError, match=r"labels must lie in 0\.\.2, got -1\.\.1"):
        class_mean_logits(logits, np.array([[0, -1, 1, 1]]), 3)


def test_pseudo_logits_take_labels_of_any_numeric_type() -> None:
    mu = np.array([[1.0, 0.0], [0.0, 1.0]])
    out = gt_pseudo_logits(np.array([[0.0, 1.0]]), mu, np.zeros(2), None)
    np.testing.assert_array_equal(out[:, 0, :], [[1, 0], [0, 1]])


def test_the_label_baselines_are_the_argmaxes() -> None:
    q = np.array([[[0.0, 2.0]], [[1.0, 1.0]]], np.float32)
    np.testing.assert_array_equal(base_labels(q), [[1, 0]])
    np.testing.assert_array_equal(similar_place_labels(-q), [[0, 1]])
