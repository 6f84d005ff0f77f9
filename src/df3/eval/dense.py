"""Depth and surface-normal metrics, DINO-Foresight's columns: AbsRel, RMSE and δ1 for depth; the mean angular error
and the share of pixels within 11.25° for normals.

Written by hand: torchmetrics has no AbsRel, δ1 or angular error. Each metric is a ratio of sums over the valid
pixels of the whole evaluated set (pixel-pooled, as the segmentation confusion matrix is), so a set is scored from
per-sample sums (``depth_stats``, ``normal_stats``: one row per sample), which is also what the paired bootstrap
resamples. ``DenseMetrics`` keeps the sums as torchmetrics states (summed across DDP ranks).

Valid pixels: depth where the label is in (0, ``cap``] (``DEPTH_CAP_M`` by default, the range the world writes);
normals where the label is a unit vector (0 marks invalid). The prediction is clamped to [``MIN_DEPTH_M``, cap]
before it is scored, the usual practice of depth benchmarks. Relative depth (a pseudo-label without scale) needs
``align_depth`` first (median scaling, or least-squares scale and shift, per sample): ``data.depth_alignment``
names it, and the rows, the intervals and ``DenseMetrics`` then score the aligned prediction.
"""

from __future__ import annotations

import math

import torch
from torchmetrics import Metric

from df3.data.depth_normals import DEPTH_ALIGNMENTS, DEPTH_CAP_M
from df3.eval.metrics import paired_bootstrap

MIN_DEPTH_M = 1e-3
DEPTH_STATS = ("pixels", "abs_rel", "sq_err", "delta1")  # per sample: valid pixels, then sums over them
NORMAL_STATS = ("pixels", "angle", "within")  # valid pixels, sum of angles (degrees), count within WITHIN_DEG
WITHIN_DEG = 11.25
ALIGNMENTS = DEPTH_ALIGNMENTS  # data.depth_alignment


def _depth_valid(target: torch.Tensor, cap: float) -> torch.Tensor:
    return (target > 0) & (target <= cap)


def align_depth(pred: torch.Tensor, target: torch.Tensor, mode: str | None, cap: float = DEPTH_CAP_M) -> torch.Tensor:
    """A relative prediction put in the label's scale, per sample, over the label's valid pixels: ``median``
    multiplies by median(target) / median(pred); ``lstsq`` fits target ~ s * pred + t. pred, target: [B, H, W]."""
    if mode not in ALIGNMENTS:
        raise ValueError(f"depth alignment {mode!r}; expected one of {list(ALIGNMENTS)}")
    if mode is None:
        return pred
    out = pred.clone()
    for b in range(pred.shape[0]):
        valid = _depth_valid(target[b], cap)
        if not valid.any():
            continue
        p, t = pred[b][valid].double(), target[b][valid].double()
        if mode == "median":
            out[b] = pred[b] * (t.median() / p.median().clamp_min(1e-12)).to(pred.dtype)
        else:
            A = torch.stack([p, torch.ones_like(p)], 1)
            s, c = torch.linalg.lstsq(A, t[:, None]).solution[:, 0]
            out[b] = (pred[b].double() * s + c).to(pred.dtype)
    return out


def depth_stats(pred: torch.Tensor, target: torch.Tensor, cap: float = DEPTH_CAP_M) -> torch.Tensor:
    """Per-sample sums of the depth metrics. pred, target: [B, H, W] metres (target 0 = invalid) -> [B, 4]
    float64 (``DEPTH_STATS``)."""
    if pred.shape != target.shape:
        raise ValueError(f"depth_stats: pred {tuple(pred.shape)} and target {tuple(target.shape)} differ")
    valid = _depth_valid(target, cap)
    p = pred.double().clamp(MIN_DEPTH_M, cap)
    t = torch.where(valid, target.double(), torch.ones_like(p))
    ratio = torch.maximum(p / t, t / p)
    v = valid.double()
    return torch.stack([v.flatten(1).sum(1), ((p - t).abs() / t * v).flatten(1).sum(1),
                        ((p - t) ** 2 * v).flatten(1).sum(1), ((ratio < 1.25).double() * v).flatten(1).sum(1)], 1)


def depth_scores(stats: torch.Tensor) -> dict[str, torch.Tensor]:
    """``depth_stats`` summed over samples ([..., 4]) -> abs_rel, rmse (m) and delta1 (percent), NaN with no
    valid pixel."""
    n = stats[..., 0]
    n = torch.where(n > 0, n, torch.full_like(n, math.nan))
    return {"abs_rel": stats[..., 1] / n, "rmse": (stats[..., 2] / n).sqrt(), "delta1": 100 * stats[..., 3] / n}


def normal_stats(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-sample sums of the normal metrics. pred, target: [B, 3, H, W] (pred normalised here; target 0 =
    invalid) -> [B, 3] float64 (``NORMAL_STATS``)."""
    if pred.shape != target.shape or pred.shape[1] != 3:
        raise ValueError(f"normal_stats: pred {tuple(pred.shape)} and target {tuple(target.shape)}; expected both "
                         "[B, 3, H, W]")
    valid = target.double().norm(dim=1) > 0.5
    p = torch.nn.functional.normalize(pred.double(), dim=1)
    t = torch.nn.functional.normalize(target.double(), dim=1)
    angle = torch.rad2deg(torch.acos((p * t).sum(1).clamp(-1, 1)))
    v = valid.double()
    return torch.stack([v.flatten(1).sum(1), (angle * v).flatten(1).sum(1),
                        ((angle < WITHIN_DEG).double() * v).flatten(1).sum(1)], 1)


def normal_scores(stats: torch.Tensor) -> dict[str, torch.Tensor]:
    """``normal_stats`` summed over samples ([..., 3]) -> mean_angle (degrees) and within_11_25 (percent)."""
    n = stats[..., 0]
    n = torch.where(n > 0, n, torch.full_like(n, math.nan))
    return {"mean_angle": stats[..., 1] / n, "within_11_25": 100 * stats[..., 2] / n}


SCORES = {"depth": depth_scores, "normals": normal_scores}


def dense_stats(task: str, pred: torch.Tensor, target: torch.Tensor, cap: float = DEPTH_CAP_M,
                alignment: str | None = None) -> torch.Tensor:
    """Per-sample sums of ``task``'s metrics (``depth_stats`` after ``align_depth(alignment)``, or
    ``normal_stats``): [B, k] float64."""
    if task == "depth":
        return depth_stats(align_depth(pred, target, alignment, cap), target, cap)
    return normal_stats(pred, target)


class DenseMetrics(Metric):
    """The sums of one task's metric over a set (``task``: depth or normals; ``alignment``: of a relative depth
    prediction, ``align_depth``), as torchmetrics states; ``update(pred, target)``, ``compute()`` -> its scores
    (``depth_scores`` / ``normal_scores``) as floats."""

    full_state_update = False

    def __init__(self, task: str, cap: float = DEPTH_CAP_M, alignment: str | None = None, **kwargs):
        super().__init__(**kwargs)
        if task not in SCORES:
            raise ValueError(f"DenseMetrics task={task!r}; expected one of {list(SCORES)}")
        if alignment not in ALIGNMENTS:
            raise ValueError(f"DenseMetrics alignment={alignment!r}; expected one of {list(ALIGNMENTS)}")
        self.task, self.cap, self.alignment = task, float(cap), alignment
        size = len(DEPTH_STATS if task == "depth" else NORMAL_STATS)
        self.add_state("sums", default=torch.zeros(size, dtype=torch.float64), dist_reduce_fx="sum")

    def update(self, pred: torch.Tensor, target: torch.Tensor) -> None:
        self.sums += dense_stats(self.task, pred, target, self.cap, self.alignment).sum(0)

    def compute(self) -> dict[str, float]:
        return {k: float(v) for k, v in SCORES[self.task](self.sums).items()}


def bootstrap_dense_difference(stats: torch.Tensor, baseline: torch.Tensor, task: str, metric: str,
                               draws: int = 1000, seed: int = 0, level: float = 0.95) -> dict:
    """``metric`` of one row minus the baseline's on the same S samples, with its paired bootstrap interval (the
    same resample for both). stats, baseline: [S, k] per-sample sums (``depth_stats`` / ``normal_stats``)."""
    if stats.shape != baseline.shape or stats.dim() != 2:
        raise ValueError(f"bootstrap_dense_difference: stats {tuple(stats.shape)} and baseline "
                         f"{tuple(baseline.shape)} must both be [S, k]")
    score = SCORES[task]

    def diff(weights: torch.Tensor) -> torch.Tensor:  # weights [D, S] -> [D]
        return score(weights @ stats.double())[metric] - score(weights @ baseline.double())[metric]

    return paired_bootstrap(diff, stats.shape[0], draws, seed, level)
