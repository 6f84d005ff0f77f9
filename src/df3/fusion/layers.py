"""Small layers the fusion variants share: token <-> map reshapes, the per-part-normalised MLP, the gate, and the
action embedding (``model.action``) with its FiLM heads."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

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
    ``film=(gamma, beta)`` modulates the hidden layer, h * (1 + gamma) + beta (an action conditioning it).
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

    def forward(self, *parts: torch.Tensor, film: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        # parts: [..., in_dims[i]] each; film: gamma, beta [B, 1, hidden] -> [..., out_dim]
        x = torch.cat([norm(p) for norm, p in zip(self.norms, parts, strict=True)], -1)
        h = self.act(self.fc1(x))
        if film is not None:
            h = h * (1 + film[0]) + film[1]
        return self.fc2(h)


class Gate(nn.Module):
    """The paper's sigmoid gate G(q), per channel. Zero weights: it starts at sigmoid(init) for every query."""

    def __init__(self, dim: int, init: float):
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.proj = nn.Linear(dim, dim)
        nn.init.zeros_(self.proj.weight)
        nn.init.constant_(self.proj.bias, init)

    def forward(self, q: torch.Tensor, film: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        # q: [B, S, C]; film: gamma, beta [B, 1, C] on the gate's logits -> gate in (0, 1): [B, S, C]
        logits = self.proj(self.norm(q))
        if film is not None:
            logits = logits * (1 + film[0]) + film[1]
        return torch.sigmoid(logits)


def action_scale(action_dim: int, scale: Sequence[float]) -> torch.Tensor:
    """``model.action_scale`` checked: one positive value per action component -> [A]."""
    if len(scale) != action_dim or min(float(s) for s in scale) <= 0:
        raise ValueError(f"model.action_scale={list(scale)}: expected {action_dim} positive values (one per "
                         "action component)")
    return torch.tensor([float(s) for s in scale])


class ActionEmbedding(nn.Module):
    """One action per forecast step [B, A] (displacement m, heading change rad: df3.data.vehicle) -> [B, out_dim].

    a / scale -> Linear -> GELU -> Linear, the last layer zero-initialised: a new action-conditioned model starts
    as the observation-only one, exactly. ``scale`` puts both components near unit size (a few metres per step,
    a tenth of a radian); no LayerNorm on a 2-vector, which would erase its magnitude, the very information.
    """

    def __init__(self, action_dim: int, hidden_dim: int, out_dim: int, scale: Sequence[float]):
        super().__init__()
        self.register_buffer("scale", action_scale(action_dim, scale), persistent=False)
        self.fc1 = nn.Linear(action_dim, hidden_dim)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_dim, out_dim)
        nn.init.zeros_(self.fc2.weight)
        nn.init.zeros_(self.fc2.bias)

    def forward(self, action: torch.Tensor) -> torch.Tensor:
        # action: [B, A] -> [B, out_dim]
        return self.fc2(self.act(self.fc1(action / self.scale.to(action))))


class ActionFiLM(nn.Module):
    """FiLM parameters for named layers from one action embedding: {name: (gamma, beta), each [B, 1, width]}.

    Zero at init (``ActionEmbedding``'s last layer), so h * (1 + gamma) + beta = h: the conditioned layers start
    as the observation-only ones.
    """

    def __init__(self, action_dim: int, hidden_dim: int, widths: Mapping[str, int], scale: Sequence[float]):
        super().__init__()
        self.widths = {k: int(v) for k, v in widths.items()}
        self.embed = ActionEmbedding(action_dim, hidden_dim, 2 * sum(self.widths.values()), scale)

    def forward(self, action: torch.Tensor) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
        # action: [B, A] -> {name: (gamma [B, 1, width], beta [B, 1, width])}
        parts = self.embed(action)[:, None].split([w for w in self.widths.values() for _ in (0, 1)], -1)
        return {name: (parts[2 * i], parts[2 * i + 1]) for i, name in enumerate(self.widths)}


class EgoFlowField(nn.Module):
    """model.action=flow: the flow a step's ego motion induces, as a learned field per cell per action component.

    For a camera fixed on the vehicle, the first-order image flow of a static scene under a small ego motion is
    the motion times a per-cell field that depends on where the cell looks (on the ground plane, exactly its
    row and column): ``ego_flow(cell) = sum_a (a / scale_a) * F_a(cell)``. Zero at init (the conditioned model
    starts as the observation-only one, exactly), and read as ``GAIN * F`` so that Adam, whose steps are about the
    learning rate in the raw parameter, can reach flows of a few cells in a few hundred steps: at 10 the field
    learned a quarter of the per-metre flow a least-squares fit to the world's true ego flow has; 200 was the best
    of 10, 50, 200, 500, 1000 at t+3 on the embedded default (docs/actions.md, *The ego-flow field*).
    """

    GAIN = 200.0

    def __init__(self, action_dim: int, grid: Sequence[int], scale: Sequence[float]):
        super().__init__()
        self.register_buffer("scale", action_scale(action_dim, scale), persistent=False)
        self.field = nn.Parameter(torch.zeros(action_dim, int(grid[0]) * int(grid[1]), 2))

    def forward(self, action: torch.Tensor) -> dict[str, torch.Tensor]:
        # action: [B, A] -> {"ego_flow": [B, hw, 2]} in patches, (dx, dy) at the destination cell
        a = action / self.scale.to(action)
        return {"ego_flow": torch.einsum("ba,anc->bnc", a, self.GAIN * self.field.to(a))}
