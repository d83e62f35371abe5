"""epc.metrics.segmentation, pinned by hand-derived numbers: the scores of a two-class confusion matrix
with unequal classes, pooled over images.
"""
import numpy as np
import pytest

from epc import metrics as ev
from protocol_cases import row


def test_confusion_scores_unequal_classes():
    # rows = GT: [[TN 6, FP 1], [FN 2, TP 1]]
    gt = np.array([0] * 7 + [1] * 3)
    pred = np.array([0] * 6 + [1] + [0, 0, 1])
    cm = ev.ConfusionMatrix(2).add(gt, pred)
    assert cm.matrix.tolist() == [[6, 1], [2, 1]]
    s = cm.scores()
    iou0, iou1 = 6 / (7 + 8 - 6), 1 / (3 + 2 - 1)
    assert s["pixel_acc"] == pytest.approx(0.7, rel=1e-14)
    assert s["mean_acc"] == pytest.approx((6 / 7 + 1 / 3) / 2, rel=1e-14)
    assert s["miou"] == pytest.approx((iou0 + iou1) / 2, rel=1e-14)
    assert s["fwiou"] == pytest.approx(0.7 * iou0 + 0.3 * iou1, rel=1e-14)
    assert s["n"] == 10.0


def test_confusion_class_absent_from_gt_but_predicted():
    s = ev.segmentation_scores(row(0, 0, 0, 0), row(0, 0, 0, 1))
    # [[3, 1], [0, 0]]: mean_acc over GT classes only, mIoU counts the predicted class (IoU 0).
    assert s["pixel_acc"] == 0.75 and s["mean_acc"] == 0.75
    assert s["miou"] == 0.375 and s["fwiou"] == 0.75


def test_confusion_pooled_and_valid_mask():
    cm = ev.ConfusionMatrix(2)
    cm.add(row(1, 1, 0, 0), row(1, 0, 0, 1), valid=row(1, 1, 1, 0) > 0)
    cm.add(row(0, 0), row(0, 0))
    # pooled [[3, 0], [1, 1]]; the mean of per-image pixel accuracies would be (2/3 + 1) / 2
    assert cm.matrix.tolist() == [[3, 0], [1, 1]] and cm.scores()["pixel_acc"] == 0.8
    # obj_map ids > 1 are "moving" for the two-class score
    assert ev.segmentation_scores(row(0, 3, 5), row(0, 1, 0))["pixel_acc"] == pytest.approx(2 / 3)
