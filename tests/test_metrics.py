"""Segmentation metrics: hand-computed numbers, the ignore index, the moving-object subset, absent classes."""

import math

import pytest
import torch

from df3.data.cityscapes import CLASS_NAMES, IGNORE_INDEX, MOVING_CLASS_IDS
from df3.eval.metrics import SegmentationMetrics


def _pair():
    # one image of 3 classes (0, 1, 2) on a 2x5 grid, two ignored pixels
    target = torch.tensor([[[0, 0, 0, 1, 1],
                            [2, 2, 255, 255, 1]]])  # fmt: skip
    pred = torch.tensor([[[0, 0, 1, 1, 1],
                          [2, 0, 2, 0, 2]]])  # fmt: skip
    return pred, target


def test_hand_computed_confusion_matrix():
    """Non-ignored pixels (target, pred): (0,0)x2 (0,1) (1,1)x2 (2,2) (2,0) (1,2).
    IoU_0 = 2/(3+3-2) = 1/2; IoU_1 = 2/(3+3-2) = 1/2; IoU_2 = 1/(2+2-1) = 1/3; acc = 5/8."""
    pred, target = _pair()
    m = SegmentationMetrics(num_classes=3, moving_class_ids=(2,), class_names=("a", "b", "c"))
    m.update(pred, target)
    assert m.confmat.tolist() == [[2, 1, 0], [0, 2, 1], [1, 0, 1]]
    out = m.compute()
    assert out["per_class"]["a"].item() == pytest.approx(50.0)
    assert out["per_class"]["b"].item() == pytest.approx(50.0)
    assert out["per_class"]["c"].item() == pytest.approx(100 / 3)
    assert out["miou"].item() == pytest.approx((50 + 50 + 100 / 3) / 3)
    assert out["mo_miou"].item() == pytest.approx(100 / 3)
    assert out["pixel_acc"].item() == pytest.approx(62.5)


def test_logits_and_ids_give_the_same_result_and_updates_accumulate():
    pred, target = _pair()
    logits = torch.nn.functional.one_hot(pred, 3).permute(0, 3, 1, 2).float() * 3 + 0.1 * torch.randn(
        1, 3, 2, 5
    )
    a, b = (
        SegmentationMetrics(num_classes=3, moving_class_ids=()),
        SegmentationMetrics(num_classes=3, moving_class_ids=()),
    )
    a.update(pred, target)
    a.update(pred, target)
    b.update(torch.cat([logits, logits]), torch.cat([target, target]))
    assert torch.equal(a.confmat, b.confmat) and a.confmat.sum() == 16


def test_ignored_pixels_count_nowhere():
    """Whatever is predicted on 255 pixels changes nothing; an all-ignore image adds nothing."""
    pred, target = _pair()
    ref = SegmentationMetrics(num_classes=3)
    ref.update(pred, target)
    other = pred.clone()
    other[target == IGNORE_INDEX] = torch.tensor([1, 1])
    m = SegmentationMetrics(num_classes=3)
    m.update(other, target)
    m.update(torch.zeros_like(pred), torch.full_like(target, IGNORE_INDEX))
    assert torch.equal(m.confmat, ref.confmat)
    assert m.compute()["miou"].item() == pytest.approx(ref.compute()["miou"].item())


def test_absent_classes_are_excluded_from_the_means():
    """19 Cityscapes classes, only road (0) and car (13) occur, predicted perfectly: mIoU = MO-mIoU = 100.
    A class predicted but absent from the ground truth (person) does count, with IoU 0."""
    target = torch.zeros(1, 4, 4, dtype=torch.long)
    target[:, 2:, 2:] = 13
    m = SegmentationMetrics()
    m.update(target.clone(), target)
    out = m.compute()
    assert out["miou"].item() == pytest.approx(100.0)
    assert out["mo_miou"].item() == pytest.approx(100.0)
    assert set(out["per_class"]) == set(CLASS_NAMES)
    assert math.isnan(out["per_class"]["sky"].item())

    pred = target.clone()
    pred[0, 0, 0] = 11  # one road pixel predicted as person
    m = SegmentationMetrics()
    m.update(pred, target)
    out = m.compute()
    road, car, person = 11 / 12 * 100, 100.0, 0.0
    assert out["per_class"]["person"].item() == 0.0
    assert out["miou"].item() == pytest.approx((road + car + person) / 3)
    assert out["mo_miou"].item() == pytest.approx((car + person) / 2)  # road is not a moving class
    assert 11 in MOVING_CLASS_IDS and 0 not in MOVING_CLASS_IDS


def test_mo_subset_only_moving_classes():
    """Errors on static classes do not move MO-mIoU."""
    target = torch.tensor([[[0, 2, 13, 18]]])
    pred = torch.tensor([[[2, 0, 13, 18]]])  # road and building swapped, car and bicycle right
    m = SegmentationMetrics()
    m.update(pred, target)
    out = m.compute()
    assert out["mo_miou"].item() == pytest.approx(100.0)
    assert out["miou"].item() == pytest.approx(50.0)  # road 0, building 0, car 100, bicycle 100
    assert out["pixel_acc"].item() == pytest.approx(50.0)


def test_empty_metric_is_nan_and_bad_input_is_refused():
    m = SegmentationMetrics()
    assert math.isnan(m.compute()["miou"].item())
    with pytest.raises(ValueError, match="do not match target"):
        m.update(torch.zeros(1, 4, 4, dtype=torch.long), torch.zeros(1, 4, 5, dtype=torch.long))
    with pytest.raises(ValueError, match="class_names"):
        SegmentationMetrics(num_classes=3, class_names=("a",))


def test_bootstrap_gap_closed_matches_the_rows_and_brackets_them():
    from df3.eval.metrics import bootstrap_gap_closed, sample_confusions

    torch.manual_seed(0)
    label = torch.randint(0, 19, (12, 16, 16))
    label[:, 0] = 255  # ignored pixels count nowhere
    copy = torch.randint(0, 19, label.shape)
    half = torch.where(torch.rand(label.shape) < 0.5, label, copy)
    per_sample = {m: sample_confusions(p, label) for m, p in (("oracle", label), ("copy_last", copy), ("df3", half))}
    whole = SegmentationMetrics()
    whole.update(half, label)
    assert torch.equal(per_sample["df3"].sum(0), whole.confmat.to(per_sample["df3"].dtype))  # same confusion matrix
    b = bootstrap_gap_closed(per_sample, "df3", "miou", draws=200)
    assert b["low"] <= b["value"] <= b["high"] and 20 < b["value"] < 80 and b["draws"] == 200
    perfect = bootstrap_gap_closed({**per_sample, "df3": per_sample["oracle"]}, "df3", "mo_miou", draws=50)
    assert perfect["value"] == pytest.approx(100) and perfect["low"] == pytest.approx(100)
    with pytest.raises(ValueError, match="metric='pixel_acc'"):
        bootstrap_gap_closed(per_sample, "df3", "pixel_acc")


def test_the_batched_bootstrap_is_the_resample_by_resample_definition():
    """All draws in one pass: each draw's metric equals summing that resample's confusion matrices and scoring
    them, and a stack of matrices scores as each matrix alone."""
    from df3.eval.metrics import bootstrap_difference, sample_confusions, scores_from_confusion

    torch.manual_seed(1)
    label = torch.randint(0, 19, (9, 8, 8))
    label[:, :, :2] = 3  # a quarter of the pixels one class; the rest drawn over all 19, moving ones among them
    preds = {m: torch.where(torch.rand(label.shape) < p, label, torch.randint(0, 19, label.shape))
             for m, p in (("a", 0.6), ("b", 0.4))}
    per_sample = {m: sample_confusions(p, label) for m, p in preds.items()}
    stack = torch.stack([per_sample["a"][:k + 1].sum(0) for k in range(9)])  # [9, K, K]
    batched = scores_from_confusion(stack, CLASS_NAMES, MOVING_CLASS_IDS)
    for k in range(9):
        one = scores_from_confusion(stack[k], CLASS_NAMES, MOVING_CLASS_IDS)
        assert torch.equal(batched["miou"][k], one["miou"]) and torch.equal(batched["mo_miou"][k], one["mo_miou"])
    draws, g = 40, torch.Generator().manual_seed(0)
    expected = []
    for _ in range(draws):
        index = torch.randint(9, (9,), generator=g)
        m = {n: float(scores_from_confusion(c[index].sum(0), CLASS_NAMES, MOVING_CLASS_IDS)["mo_miou"])
             for n, c in per_sample.items()}
        expected.append(m["a"] - m["b"])
    got = bootstrap_difference(per_sample, "a", "b", "mo_miou", draws=draws)
    q = torch.quantile(torch.tensor(expected), torch.tensor([0.025, 0.975])).tolist()
    assert got["draws"] == draws and (got["low"], got["high"]) == pytest.approx(q, abs=1e-6)
    whole = {n: float(scores_from_confusion(c.sum(0), CLASS_NAMES, MOVING_CLASS_IDS)["mo_miou"])
             for n, c in per_sample.items()}
    assert got["value"] == pytest.approx(whole["a"] - whole["b"], abs=1e-9) and got["value"] != 0
