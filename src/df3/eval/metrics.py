"""Segmentation metrics in one place: mIoU, MO-mIoU, per-class IoU, pixel accuracy from one confusion matrix.

Built on torchmetrics' ``MulticlassConfusionMatrix`` (its state is summed across DDP ranks by torchmetrics).
All values are percentages (0-100).

Which classes are averaged: a class enters mIoU when its union is non-zero over the whole evaluated set,
i.e. it occurs in the ground truth or is predicted on a non-ignored pixel. On Cityscapes val all 19 classes
occur, so this is the standard mIoU; on the synthetic world only some do, and averaging the absent classes in
as IoU 0 (or dropping predicted-but-absent classes) would be wrong. A class neither seen nor predicted
has NaN in ``per_class``. MO-mIoU is the same average over the moving-object classes (``MOVING_CLASS_IDS``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torchmetrics.classification import MulticlassConfusionMatrix

from df3.data.cityscapes import CLASS_NAMES, IGNORE_INDEX, MOVING_CLASS_IDS, NUM_CLASSES


def _present_mean(values: torch.Tensor, present: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` over the ``present`` entries of the last dim; NaN where none is present."""
    n = present.sum(-1)
    nan = torch.full_like(values[..., 0], float("nan"))
    return torch.where(n > 0, (values * present).sum(-1) / n.clamp(min=1), nan)


def scores_from_confusion(
    confmat: torch.Tensor, class_names: Sequence[str], moving_class_ids: Sequence[int]
) -> dict:
    """mIoU, MO-mIoU, per-class IoU, pixel accuracy (percent) of a confusion matrix [K, K] (rows = target), or of
    a stack of them [..., K, K] (each value then [...]: the bootstrap scores all its draws at once)."""
    cm = confmat.double()
    tp = cm.diagonal(dim1=-2, dim2=-1)
    union = cm.sum(-2) + cm.sum(-1) - tp
    present = union > 0
    iou = torch.where(present, tp / union.clamp(min=1), torch.full_like(tp, float("nan"))) * 100
    iou0 = torch.nan_to_num(iou)
    moving = torch.zeros_like(present)
    moving[..., list(moving_class_ids)] = True
    total = cm.sum((-2, -1))
    pixel_acc = torch.where(
        total > 0, tp.sum(-1) / total.clamp(min=1) * 100, torch.full_like(total, float("nan"))
    )
    # counts in float64 (exact up to 2^53 pixels), results in float32 (what loggers and every device accept)
    return dict(
        miou=_present_mean(iou0, present).float(),
        mo_miou=_present_mean(iou0, present & moving).float(),
        per_class={name: iou[..., k].float() for k, name in enumerate(class_names)},
        pixel_acc=pixel_acc.float(),
    )


def labels_at(scores: torch.Tensor, size: Sequence[int]) -> torch.Tensor:
    """Class ids at ``size``: the scores upsampled bilinearly (align_corners=False) to it, then the argmax.

    scores: [B, K, h, w] -> [B, *size]. The one place where a prediction meets a label of another resolution."""
    size = tuple(int(s) for s in size)
    if tuple(scores.shape[-2:]) != size:
        scores = F.interpolate(scores.float(), size=size, mode="bilinear", align_corners=False)
    return scores.argmax(1)


class SegmentationMetrics(MulticlassConfusionMatrix):
    """A confusion matrix over the train classes (``ignore_index`` pixels dropped) whose ``compute`` gives
    ``dict(miou, mo_miou, per_class={name: IoU}, pixel_acc)`` in percent.

    ``update(preds, target)``: preds [B, H, W] class ids or [B, K, h, w] scores (argmax taken), target
    [B, H, W]. Scores at another resolution than the target are upsampled bilinearly to it first: a target at its
    native resolution (``data.score_at=native``, Cityscapes' 1024x2048) is scored as DINO-Foresight scores it,
    logits to the label, never the label to the logits.
    ``class_names`` and ``moving_class_ids`` default to Cityscapes' for 19 classes (otherwise
    generic names and no moving classes).
    """

    def __init__(
        self,
        num_classes: int = NUM_CLASSES,
        ignore_index: int = IGNORE_INDEX,
        class_names: Sequence[str] | None = None,
        moving_class_ids: Sequence[int] | None = None,
        validate_args: bool = True,
        **kwargs,
    ):
        super().__init__(
            num_classes=num_classes, ignore_index=ignore_index, validate_args=validate_args, **kwargs
        )
        if class_names is None:
            class_names = (
                CLASS_NAMES if num_classes == NUM_CLASSES else tuple(f"class_{k}" for k in range(num_classes))
            )
        if len(class_names) != num_classes:
            raise ValueError(
                f"metrics.class_names has {len(class_names)} names; expected num_classes={num_classes}"
            )
        if moving_class_ids is None:
            moving_class_ids = MOVING_CLASS_IDS if num_classes == NUM_CLASSES else ()
        bad = [k for k in moving_class_ids if not 0 <= k < num_classes]
        if bad:
            raise ValueError(f"metrics.moving_class_ids {bad} are outside 0..{num_classes - 1}")
        self.class_names = tuple(class_names)
        self.moving_class_ids = tuple(int(k) for k in moving_class_ids)

    def update(self, preds: torch.Tensor, target: torch.Tensor) -> None:
        # preds: [B, H, W] ids or [B, K, h, w] scores; target: [B, H, W]
        if preds.dim() == target.dim() + 1 and preds.shape[-2:] != target.shape[-2:]:
            preds = labels_at(preds, target.shape[-2:])
        if preds.shape[-2:] != target.shape[-2:] or preds.dim() not in (target.dim(), target.dim() + 1):
            raise ValueError(
                f"metrics.update: preds {tuple(preds.shape)} do not match target {tuple(target.shape)}; "
                "expected [B, H, W] ids or [B, K, H, W] scores for a [B, H, W] target"
            )
        super().update(preds, target)

    def compute(self) -> dict:
        return scores_from_confusion(self.confmat, self.class_names, self.moving_class_ids)


def sample_confusions(preds: torch.Tensor, target: torch.Tensor, num_classes: int = NUM_CLASSES,
                      ignore_index: int = IGNORE_INDEX) -> torch.Tensor:  # fmt: skip
    """One confusion matrix per sample (rows = target): [B, H, W] class ids, [B, H, W] labels -> [B, K, K]."""
    B = preds.shape[0]
    p, t = preds.reshape(B, -1).long(), target.reshape(B, -1).long()
    keep = t != ignore_index
    idx = (torch.arange(B, device=t.device)[:, None] * num_classes * num_classes + t * num_classes + p)[keep]
    return torch.bincount(idx, minlength=B * num_classes**2).reshape(B, num_classes, num_classes)


def paired_bootstrap(statistic, S: int, draws: int, seed: int, level: float) -> dict:
    """``statistic(weights)`` -> [D] on all S samples (weights [1, S] of ones) and on ``draws`` resamples of them
    with replacement (weights [draws, S]: how often each sample was drawn; one draw shared by every row the
    statistic compares) -> {"value", "low", "high", "draws", "level"}. All draws in one batched pass, no Python
    loop over draws."""
    g = torch.Generator().manual_seed(seed)
    index = torch.randint(S, (draws, S), generator=g)  # the same draws as one randint(S, (S,)) per draw
    ones = torch.ones(draws, S, dtype=torch.float64)
    weights = torch.zeros_like(ones).scatter_add_(1, index, ones)
    values = statistic(weights).float()  # float32, as a resample-by-resample score is
    values = values[~values.isnan()]
    q = torch.tensor([(1 - level) / 2, (1 + level) / 2], dtype=values.dtype)
    low, high = (torch.quantile(values, q).tolist() if values.numel() else (float("nan"),) * 2)
    value = float(statistic(torch.ones(1, S, dtype=torch.float64))[0])
    return {"value": value, "low": low, "high": high, "draws": int(values.numel()), "level": level}


def _metric(confusions: Mapping[str, torch.Tensor], name: str, weights: torch.Tensor, metric: str) -> torch.Tensor:
    """``metric`` of row ``name`` from its per-sample confusions [S, K, K], summed with ``weights`` [D, S] -> [D]."""
    c = confusions[name]
    summed = (weights @ c.flatten(1).double()).unflatten(1, c.shape[1:])  # [D, K, K], exact: integer counts
    return scores_from_confusion(summed, CLASS_NAMES, MOVING_CLASS_IDS)[metric].double()


def _check_metric(metric: str, caller: str) -> None:
    if metric not in ("miou", "mo_miou"):
        raise ValueError(f"{caller}: metric={metric!r}; expected 'miou' or 'mo_miou'")


def bootstrap_gap_closed(confusions: Mapping[str, torch.Tensor], method: str, metric: str, draws: int = 1000,
                         seed: int = 0, level: float = 0.95) -> dict:  # fmt: skip
    """How much of the copy-last -> oracle gap ``method`` closes, and its bootstrap interval over the samples.

    confusions: {"oracle", "copy_last", method: [S, K, K]} per-sample confusion matrices of the same S samples.
    Each draw resamples the S samples with replacement (the same draw for the three rows) and recomputes the
    metric from the summed matrices. -> {"value", "low", "high", "draws", "level"} in percent of the gap.
    """
    _check_metric(metric, "bootstrap_gap_closed")

    def closed(weights: torch.Tensor) -> torch.Tensor:
        o, c, d = (_metric(confusions, m, weights, metric) for m in ("oracle", "copy_last", method))
        return torch.where((o - c).abs() > 1e-9, 100.0 * (d - c) / (o - c), torch.full_like(o, float("nan")))

    return paired_bootstrap(closed, confusions[method].shape[0], draws, seed, level)


def bootstrap_difference(confusions: Mapping[str, torch.Tensor], method: str, baseline: str, metric: str,
                         draws: int = 1000, seed: int = 0, level: float = 0.95) -> dict:  # fmt: skip
    """``metric(method) - metric(baseline)`` in points on the same samples, with its paired bootstrap interval.

    confusions: {method: [S, K, K], baseline: [S, K, K]} per-sample confusion matrices of the same S samples;
    each draw resamples the samples with replacement, the same draw for both. -> {"value", "low", "high",
    "draws", "level"}: an interval that excludes 0 says which one is better beyond the sampling spread.
    """
    _check_metric(metric, "bootstrap_difference")

    def diff(weights: torch.Tensor) -> torch.Tensor:
        return _metric(confusions, method, weights, metric) - _metric(confusions, baseline, weights, metric)

    return paired_bootstrap(diff, confusions[method].shape[0], draws, seed, level)


def bootstrap_mean_difference(values: torch.Tensor, baseline: torch.Tensor, draws: int = 1000, seed: int = 0,
                              level: float = 0.95) -> dict:  # fmt: skip
    """``mean(values) - mean(baseline)`` of a per-sample scalar (a feature cosine, a loss term) on the same S
    samples, with its paired bootstrap interval: each draw resamples the samples with replacement, the same draw for
    both. values, baseline: [S] -> {"value", "low", "high", "draws", "level"} in the scalar's own unit."""
    if values.dim() != 1 or values.shape != baseline.shape or not values.numel():
        raise ValueError(f"bootstrap_mean_difference: values {tuple(values.shape)} and baseline "
                         f"{tuple(baseline.shape)} must both be [S] over the same S > 0 samples")
    diff = values.double() - baseline.double()  # [S]

    def mean_diff(weights: torch.Tensor) -> torch.Tensor:
        return weights @ diff / weights.sum(1)

    return paired_bootstrap(mean_diff, diff.shape[0], draws, seed, level)
