"""Depth and normal metrics (df3.eval.dense) against values computed by hand, their pooling over samples, the
alignment of relative depth, and the paired bootstrap of a difference."""

from __future__ import annotations

import math

import pytest
import torch

from df3.data.datamodule import DF3DataModule
from df3.eval.dense import (
    DenseMetrics,
    align_depth,
    bootstrap_dense_difference,
    depth_scores,
    depth_stats,
    normal_scores,
    normal_stats,
)
from df3.lit.common import PaperRows


def test_depth_metrics_by_hand():
    target = torch.tensor([[[2.0, 4.0], [10.0, 0.0]]])  # the last pixel is invalid
    pred = torch.tensor([[[2.0, 5.0], [5.0, 99.0]]])
    s = depth_scores(depth_stats(pred, target).sum(0))
    # valid: (2, 2), (5, 4), (5, 10): |d - g| / g = 0, 0.25, 0.5; (d - g)^2 = 0, 1, 25; max ratio 1, 1.25, 2
    assert s["abs_rel"].item() == pytest.approx(0.75 / 3)
    assert s["rmse"].item() == pytest.approx(math.sqrt(26 / 3))
    assert s["delta1"].item() == pytest.approx(100 / 3)  # only the exact pixel: 1.25 is not < 1.25
    capped = depth_scores(depth_stats(pred, target, cap=5.0).sum(0))  # 10 m lies beyond a 5 m cap
    assert capped["abs_rel"].item() == pytest.approx(0.25 / 2)


def test_depth_is_pooled_over_pixels_and_relative_depth_is_aligned():
    target = torch.tensor([[[1.0, 1.0]], [[4.0, 0.0]]])
    pred = torch.tensor([[[2.0, 2.0]], [[4.0, 7.0]]])
    m = DenseMetrics("depth")
    m.update(pred[:1], target[:1])
    m.update(pred[1:], target[1:])
    assert m.compute()["abs_rel"] == pytest.approx((1 + 1 + 0) / 3)  # 3 valid pixels, not the mean of 2 samples
    relative = 0.5 * target + 3.0 * (target > 0)
    assert torch.allclose(align_depth(relative, target, "lstsq")[target > 0], target[target > 0], atol=1e-5)
    scaled = align_depth(target * 7.0, target, "median")
    assert torch.allclose(scaled[target > 0], target[target > 0])
    with pytest.raises(ValueError, match="alignment"):
        align_depth(pred, target, "mean")
    # data.depth_alignment: the metric and the stage-2 rows score the aligned prediction
    aligned = DenseMetrics("depth", alignment="median")
    aligned.update(target * 7.0, target)
    assert aligned.compute()["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    rows = PaperRows(["short"], ["oracle", "copy_last", "df3"], dense_tasks=["depth"], depth_alignment="lstsq")
    for method, p in (("oracle", relative), ("copy_last", target * 2.0), ("df3", relative)):
        rows.update_dense("short", method, "depth", p, target)
    out = [{"method": m, "horizon": "short"} for m in ("oracle", "copy_last", "df3")]
    rows.compute_dense(out, draws=10)
    assert all(r["depth_abs_rel"] == pytest.approx(0.0, abs=1e-5) for r in out)
    with pytest.raises(ValueError, match="data.depth_alignment='mean'"):
        DF3DataModule(root="x", source="cityscapes", depth_alignment="mean")


def test_normal_metrics_by_hand():
    target = torch.zeros(1, 3, 1, 3)
    target[0, :, 0, 0] = torch.tensor([0.0, -1.0, 0.0])
    target[0, :, 0, 1] = torch.tensor([1.0, 0.0, 0.0])  # the third pixel stays invalid (0)
    pred = torch.zeros(1, 3, 1, 3)
    pred[0, :, 0, 0] = torch.tensor([0.0, -2.0, 0.0])  # the same direction, not unit: normalised
    pred[0, :, 0, 1] = torch.tensor([math.cos(math.radians(30)), math.sin(math.radians(30)), 0.0])
    pred[0, :, 0, 2] = torch.tensor([1.0, 0.0, 0.0])
    s = normal_scores(normal_stats(pred, target).sum(0))
    assert s["mean_angle"].item() == pytest.approx(15.0, abs=1e-4)  # (0 + 30) / 2
    assert s["within_11_25"].item() == pytest.approx(50.0)


def test_the_bootstrap_of_a_difference_holds_the_point_value():
    g = torch.Generator().manual_seed(0)
    target = torch.rand(12, 8, 8, generator=g) * 20 + 1
    near = target * (1 + 0.05 * torch.randn(12, 8, 8, generator=g))
    far = target * (1 + 0.3 * torch.randn(12, 8, 8, generator=g)).abs()
    a, b = depth_stats(near, target), depth_stats(far, target)
    d = bootstrap_dense_difference(a, b, "depth", "abs_rel", draws=200)
    point = depth_scores(a.sum(0))["abs_rel"] - depth_scores(b.sum(0))["abs_rel"]
    assert d["value"] == pytest.approx(point.item()) and d["low"] <= d["value"] <= d["high"] < 0
