import numpy as np
import pytest

from logosp.evaluation import confusion_matrix, hungarian_match, segmentation_metrics
from logosp.exceptions import InputError


def test_hand_worked_example():
    # gt classes: 0 0 0 1 1 2 2 2 (and one ignored point)
    gt = np.array([0, 0, 0, 1, 1, 2, 2, 2, -1])
    # clusters: 7 covers class 0 (3/3 + one of class 1), 3 covers class 2 (2/3), 5 takes the rest
    pred = np.array([7, 7, 7, 7, 5, 3, 3, 5, 3])
    m = segmentation_metrics(pred, gt, num_classes=3, class_names=["a", "b", "c"])
    assert m["matching"] == {7: 0, 5: 1, 3: 2}
    # matched: class0 tp=3 pred=4 gt=3 -> IoU 3/4; class1 tp=1 pred=2 gt=2 -> 1/3;
    # class2 tp=2 pred=2 gt=3 -> 2/3
    assert m["per_class_iou"] == pytest.approx({"a": 0.75, "b": 1 / 3, "c": 2 / 3})
    assert m["OA"] == pytest.approx(6 / 8)
    assert m["mAcc"] == pytest.approx((1 + 0.5 + 2 / 3) / 3)
    assert m["mIoU"] == pytest.approx((0.75 + 1 / 3 + 2 / 3) / 3)
    assert m["n_points"] == 8
    assert np.array(m["confusion"]).sum() == 8


def test_more_clusters_than_classes_and_unmatched_are_misses():
    gt = np.array([0, 0, 1, 1])
    pred = np.array([0, 1, 2, 2])  # cluster 1 stays unmatched
    m = segmentation_metrics(pred, gt, num_classes=2)
    assert m["OA"] == pytest.approx(0.75)
    assert m["per_class_iou"]["0"] == pytest.approx(0.5)
    assert m["per_class_iou"]["1"] == pytest.approx(1.0)


def test_permutation_invariance_and_perfect_score():
    rng = np.random.default_rng(0)
    gt = rng.integers(0, 5, 1000)
    perm = rng.permutation(5) + 10
    m = segmentation_metrics(perm[gt], gt, num_classes=5)
    assert m["OA"] == m["mIoU"] == m["mAcc"] == 1.0


def test_negative_predictions_count_as_wrong():
    m = segmentation_metrics([-1, 0, 0, 1], [0, 0, 0, 1], num_classes=2)
    assert m["OA"] == pytest.approx(0.75)


def test_fixed_matching():
    m = segmentation_metrics([0, 0, 1, 1], [0, 0, 1, 1], num_classes=2, matching={0: 1, 1: 0})
    assert m["OA"] == 0.0


def test_confusion_and_match_helpers():
    cm = confusion_matrix([0, 1, 1], [1, 0, 0], 2, 2)
    np.testing.assert_array_equal(cm, [[0, 1], [2, 0]])
    assert hungarian_match(cm) == {0: 1, 1: 0}


@pytest.mark.parametrize("pred, gt, n, match", [
    ([0, 1], [0], 2, "lengths differ"),
    ([[0, 1], [1, 0]], [[0, 1], [1, 0]], 2, "1-D"),
    ([0.5, 1], [0, 1], 2, "integer ids"),
    ([0, 1], [0, 5], 2, "outside"),
    ([0, 1], [-1, -1], 2, "every point is ignored"),
])
def test_bad_input(pred, gt, n, match):
    with pytest.raises(InputError, match=match):
        segmentation_metrics(pred, gt, num_classes=n)
