"""Small layers the fusion variants share: token <-> map reshapes, the per-part-normalised MLP and the gate."""

from __future__ import annotations

import torch
from torch import nn


def to_map(tokens: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    # tokens: [B, h*w, K] (row-major) -> map [B, K, h, w]
    return tokens.transpose(1, 2).unflatten(2, grid)


def to_tokens(fmap: torch.Tensor) -> torch.Tensor:
    # map: [B, K, h, w] -> tokens [B, h*w, K]
    return fmap.flatten(2).transpose(1, 2)


class MLP(nn.Module):
    """LayerNorm per input part -> Linear -> GELU -> Linear.

    Each part has its own norm, so a large-norm query cannot drown a small motion signal it is concatenated with.
    ``zero_init`` zeroes the last layer: the MLP starts as 0, so a shortcut added around it starts exact.
    """

    def __init__(self, in_dims: list[int], hidden_dim: int, out_dim: int, zero_init: bool = False):
        super().__init__()
        self.norms = nn.ModuleList(nn.LayerNorm(d) for d in in_dims)
        self.fc1 = nn.Linear(sum(in_dims), hidden_dim)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_dim, out_dim)
        if zero_init:
            nn.init.zeros_(self.fc2.weight)
            nn.init.zeros_(self.fc2.bias)

    def forward(self, *parts: torch.Tensor) -> torch.Tensor:
        # parts: [..., in_dims[i]] each -> [..., out_dim]
        x = torch.cat([norm(p) for norm, p in zip(self.norms, parts, strict=True)], -1)
        return self.fc2(self.act(self.fc1(x)))


class Gate(nn.Module):
    """The paper's sigmoid gate G(q), per channel. Zero weights: it starts at sigmoid(init) for every query."""

    def __init__(self, dim: int, init: float):
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.proj = nn.Linear(dim, dim)
        nn.init.zeros_(self.proj.weight)
        nn.init.constant_(self.proj.bias, init)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        # q: [B, S, C] -> gate in (0, 1): [B, S, C]
        return torch.sigmoid(self.proj(self.norm(q)))
