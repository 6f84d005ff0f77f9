"""The feature loss that trains the forecaster: cosine + Huber on L1 features, plus a patch InfoNCE term.

loss = L_sim + lambda_nce * L_nce, with L_sim = 1 - cos + lambda_huber * Huber (the paper's Eq. 8) computed on
the patch tokens and on the prefix tokens separately and averaged with equal weight (a per-token average would
let the h*w patches drown the handful of prefix tokens the paper also supervises).

L_nce is df3's reading: the paper sets lambda_nce = 0.5 but never defines the term. Here every forecast patch token
must pick its own cell of the same sample's true target (positive) among that frame's other cells (negatives),
logits cosine / nce_temperature (0.1). The term is not neutral (docs/forecaster.md), so Table II carries a
``loss.lambda_nce=0`` row (experiments/README.md).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

SUPERVISE = ("last", "all", "rollout")


class FeatureLoss(nn.Module):
    """Feature-level supervision of a forecast against the true L1 features of the target frame(s).

    Args:
        num_prefix_tokens: P, prefix tokens at the start of every token sequence.
        lambda_huber, lambda_nce: weights of the Huber and InfoNCE terms (the paper: 0.5, 0.5; the InfoNCE term
            itself is df3's reading, see ``info_nce``).
        nce_temperature: softmax temperature of the InfoNCE logits (cosine / temperature).
        huber_delta: where the Huber loss turns from quadratic to linear.
        lambda_task: weight of ``task_distillation`` (df3's extension, 0 = the paper's feature-only objective),
            added by the training loop, which holds the frozen segmenter (``stage.segmenter_ckpt``).
        supervise: ``last`` (the forecast of frame T+1 only: ``forecaster(context)``), ``all`` (the paper's Eq. 8,
            every context step t = 1..T forecasting frame t+1: ``forecaster.forward_all(frames)``) or ``rollout`'
            (df3's extension: the K target frames of
            ``data.num_targets`` forecast autoregressively, ``forecaster.rollout(context, K)``, gradients through
            the fed-back forecasts, as the mid-term protocol runs it); read by the training loop, the loss
            accepts both shapes.
    forward(pred, target): [B, N, C] or [B, K, N, C] -> dict(loss, cos, huber, nce) of scalars, where ``cos`` is
    the 1 - cos term and ``huber`` the unweighted Huber term (both averaged over patch and prefix parts).
    """

    def __init__(self, num_prefix_tokens: int, lambda_huber: float = 0.5, lambda_nce: float = 0.5,
                 nce_temperature: float = 0.1, huber_delta: float = 1.0, supervise: str = "last",
                 lambda_task: float = 0.0):
        super().__init__()
        if supervise not in SUPERVISE:
            raise ValueError(f"loss.supervise={supervise!r}; expected one of {SUPERVISE}")
        if nce_temperature <= 0:
            raise ValueError(f"loss.nce_temperature={nce_temperature}: expected > 0")
        self.num_prefix_tokens = int(num_prefix_tokens)
        self.lambda_huber, self.lambda_nce = float(lambda_huber), float(lambda_nce)
        self.nce_temperature, self.huber_delta = float(nce_temperature), float(huber_delta)
        self.supervise = supervise
        if lambda_task < 0:
            raise ValueError(f"loss.lambda_task={lambda_task}: expected >= 0")
        self.lambda_task = float(lambda_task)

    def forward(self, pred: torch.Tensor, target: torch.Tensor) -> dict[str, torch.Tensor]:
        # pred, target: [B, N, C] or [B, K, N, C] (K supervised steps, flattened into the batch)
        if pred.shape != target.shape or pred.dim() not in (3, 4):
            raise ValueError(f"FeatureLoss: pred {tuple(pred.shape)} and target {tuple(target.shape)} must both be "
                             "[B, N, C] or [B, K, N, C]")
        if pred.dim() == 4:
            pred, target = pred.flatten(0, 1), target.flatten(0, 1)
        P = self.num_prefix_tokens
        parts = [(pred[:, P:], target[:, P:])] + ([(pred[:, :P], target[:, :P])] if P else [])
        cos = torch.stack([(1 - F.cosine_similarity(p, t, dim=-1)).mean() for p, t in parts]).mean()
        huber = torch.stack([F.huber_loss(p, t, delta=self.huber_delta) for p, t in parts]).mean()
        nce = self.info_nce(pred[:, P:], target[:, P:])
        loss = cos + self.lambda_huber * huber + self.lambda_nce * nce
        return {"loss": loss, "cos": cos, "huber": huber, "nce": nce}

    @staticmethod
    def task_distillation(student: torch.Tensor, teacher: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
        """KL(teacher || student) of per-pixel class distributions, averaged over pixels (df3's extension).

        student, teacher: EoMT semantic scores [B, K, h, w] (non-negative, ``semantic_from_predictions``) of the
        forecast and of the true target, read by the frozen stage-1 segmenter; normalised over the K classes.
        Label-free: the teacher is the segmenter on the true future features, the oracle row's read-out.
        """
        log_s = F.log_softmax(torch.log(student + eps), dim=1)
        log_t = F.log_softmax(torch.log(teacher + eps), dim=1)
        return (log_t.exp() * (log_t - log_s)).sum(1).mean()

    def info_nce(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """df3's reading of the paper's undefined L_nce: InfoNCE over locations, positive = the same cell of the true
        target, negatives = the other cells of that frame (not other samples or frames), temperature τ."""
        # pred, target: [B, hw, C] -> scalar
        logits = F.normalize(pred, dim=-1) @ F.normalize(target, dim=-1).transpose(1, 2) / self.nce_temperature
        B, S, _ = logits.shape
        labels = torch.arange(S, device=logits.device).expand(B, S)
        return F.cross_entropy(logits.flatten(0, 1), labels.flatten())
