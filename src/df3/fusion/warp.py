"""Flow-based warp branch, and the ``warp`` ablation (the flow branch alone, with the same gating as MACF).

Sign convention: a flow Delta p = (dx, dy), in patch units, is the displacement of the content between frame T
and the forecast frame, given at the *destination* cell. The warp samples backwards,
``warped(y, x) = f_T(y - dy, x - dx)`` (bilinear, align_corners=True on the h x w grid, border replicated), so a
constant flow of one patch to the right (dx = +1) moves the map one patch to the right.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from df3.fusion.base import ContextFusion, register_fusion
from df3.fusion.layers import MLP, Gate, to_map, to_tokens


def _normalise(coord: torch.Tensor, size: int) -> torch.Tensor:
    # cell coordinate in [0, size - 1] -> grid_sample's [-1, 1] with align_corners=True (a 1-cell side -> 0)
    return coord * (2.0 / (size - 1)) - 1.0 if size > 1 else torch.zeros_like(coord)


def warp(fmap: torch.Tensor, flow: torch.Tensor) -> torch.Tensor:
    """Move ``fmap`` by ``flow``: output(y, x) = fmap(y - dy, x - dx). fmap: [B, C, h, w]; flow: [B, 2, h, w]."""
    _, _, h, w = fmap.shape
    ys = torch.arange(h, device=flow.device, dtype=flow.dtype)[None, :, None]
    xs = torch.arange(w, device=flow.device, dtype=flow.dtype)[None, None, :]
    grid = torch.stack([_normalise(xs - flow[:, 0], w), _normalise(ys - flow[:, 1], h)], -1)  # [B, h, w, (x, y)]
    return F.grid_sample(fmap, grid.to(fmap.dtype), mode="bilinear", padding_mode="border", align_corners=True)


class ConstantVelocityPrior(nn.Linear):
    """The flow prior (df3's extension, ``fusion.flow_from_xcorr``): the cross-correlation's match offsets d_hist
    (dx, dy per radius, where content of f_T was in f_{T-1}) -> the flow "keep moving as from T-1 to T", minus their
    mean over radii at init; learned from there. [B, hw, 2R] -> [B, hw, 2]."""

    def __init__(self, motion_dim: int):
        super().__init__(motion_dim, 2, bias=False)
        with torch.no_grad():
            self.weight.copy_(-torch.eye(2).repeat(1, motion_dim // 2) / (motion_dim // 2))


@dataclass
class WarpAnchor:
    """A rollout's warp state (``model.rollout_warp=anchor``, df3's extension): the last *observed* frame's patch
    tokens [B, hw, C] and the flow composed from it to the frame forecast last [B, hw, 2]. Empty at the first step;
    the warp branch fills and updates it in place, so that step k samples the observed frame once, by the motion of
    k steps, instead of resampling its own previous forecast (a bilinear resample per step blurs a rollout)."""

    tokens: torch.Tensor | None = None
    flow: torch.Tensor | None = None

    def compose(self, step_flow: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
        """The flow from the anchor frame to this step's: total(x) = step(x) + before(x - step(x)), [B, hw, 2]."""
        if self.flow is None:
            return step_flow
        return step_flow + to_tokens(warp(to_map(self.flow, grid), to_map(step_flow, grid)))


class WarpBranch(nn.Module):
    """Delta p = MLP_flow(q_patch); M_warp = MLP_warp(warp(f_T, Delta p) - q_patch), MLP_warp(x) = x + mlp(x).

    Starts with zero flow and MLP_warp = identity, so M_warp = f_T - q_patch at init. ``shortcut=False``: MLP_warp
    is a plain MLP (default init, no identity path), as the paper writes it.

    ``motion_dim`` > 0 (df3's extension, off in the paper's formulation): the flow also reads the cross-correlation's
    historical match offsets, Delta p = P(d_hist) + MLP_flow([q_patch, d_hist]), P the ``ConstantVelocityPrior``.

    ``known_flow`` [B, hw, 2] (``ContextFusion``): a flow known from outside the images, added to Delta p.
    """

    def __init__(self, dim: int, grid: tuple[int, int], hidden_dim: int, motion_dim: int = 0, shortcut: bool = True):
        super().__init__()
        self.grid, self.shortcut = tuple(grid), bool(shortcut)
        self.mlp_flow = MLP([dim] + ([motion_dim] if motion_dim else []), hidden_dim, 2, zero_init=True)
        self.mlp_warp = MLP([dim], hidden_dim, dim, zero_init=self.shortcut)
        self.prior = ConstantVelocityPrior(motion_dim) if motion_dim else None

    def flow(self, q_patch: torch.Tensor, motion: torch.Tensor | None = None,
             known_flow: torch.Tensor | None = None) -> torch.Tensor:
        # q_patch: [B, hw, C], motion: [B, hw, 2R] or None, known_flow: [B, hw, 2] or None
        # -> flow [B, hw, 2] = (dx, dy) in patches
        if self.prior is None:
            flow = self.mlp_flow(q_patch)
        else:
            flow = self.prior(motion) + self.mlp_flow(q_patch, motion)
        return flow if known_flow is None else flow + known_flow

    def forward(self, q_patch: torch.Tensor, last: torch.Tensor, motion: torch.Tensor | None = None,
                known_flow: torch.Tensor | None = None, anchor: WarpAnchor | None = None) -> torch.Tensor:
        # q_patch, last (f_T patch tokens): [B, hw, C] -> M_warp [B, hw, C]. anchor (model.rollout_warp=anchor):
        # warp the anchor's observed frame by the composed flow instead of `last`, and update the anchor
        flow = self.flow(q_patch, motion, known_flow)
        if anchor is not None:
            if anchor.tokens is None:
                anchor.tokens = last
            anchor.flow = anchor.compose(flow, self.grid)
            last, flow = anchor.tokens, anchor.flow
        warped = to_tokens(warp(to_map(last, self.grid), to_map(flow, self.grid)))
        offset = warped - q_patch
        return offset + self.mlp_warp(offset) if self.shortcut else self.mlp_warp(offset)


@register_fusion("warp")
class WarpFusion(ContextFusion):
    """The flow branch alone: patch = q + sigmoid(G(q)) * MLP_fuse(M_warp), MLP_fuse(x) = x + mlp(x)
    (``shortcut=False``: mlp(x), and MLP_warp without its identity path)."""

    has_warp = True

    def __init__(self, dim, grid, num_prefix, num_context, hidden_dim: int | None = None, gate_init: float = 4.0,
                 shortcut: bool = True):
        super().__init__(dim, grid, num_prefix, num_context, hidden_dim, shortcut)
        self.warp = WarpBranch(dim, self.grid, self.hidden_dim, shortcut=self.shortcut)
        self.gate = Gate(dim, gate_init)
        self.mlp_fuse = MLP([dim], self.hidden_dim, dim, zero_init=True)

    def fuse_patch(self, q_patch, context, anchor=None, known_flow=None):
        # q_patch: [B, hw, C]; context: [B, T, N, C]; anchor: WarpAnchor or None; known_flow: [B, hw, 2] or None
        # -> [B, hw, C]
        m_warp = self.warp(q_patch, self.patches(context)[:, -1], known_flow=known_flow, anchor=anchor)
        fused = m_warp + self.mlp_fuse(m_warp) if self.shortcut else self.mlp_fuse(m_warp)
        return q_patch + self.gate(q_patch) * fused
