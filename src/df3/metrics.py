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
    """Mean of ``values`` over ``present`` entries; NaN when none is present."""
    n = present.sum()
    return torch.where(
        n > 0, (values * present).sum() / n.clamp(min=1), torch.full_like(values[0], float("nan"))
    )


def scores_from_confusion(
    confmat: torch.Tensor, class_names: Sequence[str], moving_class_ids: Sequence[int]
) -> dict:
    """mIoU, MO-mIoU, per-class IoU, pixel accuracy (percent) of a confusion matrix [K, K] (rows = target)."""
    cm = confmat.double()
    tp = cm.diagonal()
    union = cm.sum(0) + cm.sum(1) - tp
    present = union > 0
    iou = torch.where(present, tp / union.clamp(min=1), torch.full_like(tp, float("nan"))) * 100
    iou0 = torch.nan_to_num(iou)
    moving = torch.zeros_like(present)
    moving[list(moving_class_ids)] = True
    total = cm.sum()
    pixel_acc = torch.where(
        total > 0, tp.sum() / total.clamp(min=1) * 100, torch.full_like(total, float("nan"))
    )
    # counts in float64 (exact up to 2^53 pixels), results in float32 (what loggers and every device accept)
    return dict(
        miou=_present_mean(iou0, present).float(),
        mo_miou=_present_mean(iou0, present & moving).float(),
        per_class={name: iou[k].float() for k, name in enumerate(class_names)},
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
    logits to the label, never the label to the logits. ``class_names`` and ``moving_class_ids`` default to Cityscapes' for 19 classes (otherwise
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


def _paired_bootstrap(statistic, S: int, draws: int, seed: int, level: float) -> dict:
    """``statistic(index)`` on all S samples (index None) and on ``draws`` resamples of them with replacement (one
    index [S] per draw, shared by every row the statistic compares) -> {"value", "low", "high", "draws", "level"}."""
    g = torch.Generator().manual_seed(seed)
    values = torch.tensor([statistic(torch.randint(S, (S,), generator=g)) for _ in range(draws)])
    values = values[~values.isnan()]
    q = torch.tensor([(1 - level) / 2, (1 + level) / 2], dtype=values.dtype)
    low, high = (torch.quantile(values, q).tolist() if values.numel() else (float("nan"),) * 2)
    return {"value": statistic(None), "low": low, "high": high, "draws": int(values.numel()), "level": level}


def _metric(confusions: Mapping[str, torch.Tensor], name: str, index: torch.Tensor | None, metric: str) -> float:
    """``metric`` of row ``name`` from its per-sample confusions [S, K, K], summed over ``index`` (None: all)."""
    c = confusions[name] if index is None else confusions[name][index]
    return float(scores_from_confusion(c.sum(0), CLASS_NAMES, MOVING_CLASS_IDS)[metric])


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

    def closed(index: torch.Tensor | None) -> float:
        o, c, d = (_metric(confusions, m, index, metric) for m in ("oracle", "copy_last", method))
        return 100.0 * (d - c) / (o - c) if abs(o - c) > 1e-9 else float("nan")

    return _paired_bootstrap(closed, confusions[method].shape[0], draws, seed, level)


def bootstrap_difference(confusions: Mapping[str, torch.Tensor], method: str, baseline: str, metric: str,
                         draws: int = 1000, seed: int = 0, level: float = 0.95) -> dict:  # fmt: skip
    """``metric(method) - metric(baseline)`` in points on the same samples, with its paired bootstrap interval.

    confusions: {method: [S, K, K], baseline: [S, K, K]} per-sample confusion matrices of the same S samples;
    each draw resamples the samples with replacement, the same draw for both. -> {"value", "low", "high",
    "draws", "level"}: an interval that excludes 0 says which one is better beyond the sampling spread.
    """
    _check_metric(metric, "bootstrap_difference")

    def diff(index: torch.Tensor | None) -> float:
        return _metric(confusions, method, index, metric) - _metric(confusions, baseline, index, metric)

    return _paired_bootstrap(diff, confusions[method].shape[0], draws, seed, level)
