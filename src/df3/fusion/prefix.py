"""The prefix extrapolator: forecast the prefix tokens (cls, registers) from their historical change.

The paper: "predicts the evolution of global semantics based on the historical difference ... injecting this
extrapolated motion". Every fusion variant uses it for the prefix tokens.
"""

from __future__ import annotations

import torch
from torch import nn

from df3.fusion.layers import MLP


class PrefixExtrapolator(nn.Module):
    """Forecast prefix tokens (cls, registers) from their historical change (the paper's temporal extrapolator).

    prefix = f_T + alpha * Delta + MLP([q_prefix, Delta]),  Delta = f_T - f_{T-1} (L1 prefix tokens).
    alpha (per channel, starts 0) is the explicit constant-velocity extrapolation: alpha = 1 gives
    f_T + Delta; the MLP (starts 0) lets the queries' view of the whole window correct the change.
    """

    def __init__(self, dim: int, hidden_dim: int):
        super().__init__()
        self.alpha = nn.Parameter(torch.zeros(dim))
        self.mlp = MLP([dim, dim], hidden_dim, dim, zero_init=True)

    def forward(self, q_prefix: torch.Tensor, last: torch.Tensor, prev: torch.Tensor) -> torch.Tensor:
        # q_prefix, last (f_T^pref), prev (f_{T-1}^pref): [B, P, C] -> [B, P, C]
        delta = last - prev
        return last + self.alpha * delta + self.mlp(q_prefix, delta)
