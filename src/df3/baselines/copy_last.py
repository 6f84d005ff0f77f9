"""The copy-last forecaster: the next frame looks like the last one. The floor every forecaster must beat.

It works on any context layout ``[B, T, ...]``: DF³'s L1 tokens ``[B, T, N, C]`` or the DINO-Foresight-style
baseline's multi-layer patch features ``[B, T, hw, 4C]``. No parameters, so nothing to train.
"""

from __future__ import annotations

import torch
from torch import nn


class CopyLast(nn.Module):
    """Forecast = the last context frame, at every horizon."""

    def forward(self, context: torch.Tensor) -> torch.Tensor:
        # context: [B, T, ...] -> [B, ...]
        return context[:, -1]

    def rollout(self, context: torch.Tensor, steps: int) -> torch.Tensor:
        # context: [B, T, ...] -> [B, steps, ...]
        return context[:, -1:].expand(-1, steps, *context.shape[2:])
