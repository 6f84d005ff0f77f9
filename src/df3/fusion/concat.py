"""``concat`` ablation: the queries concatenated with every context frame's patch feature at their cell, one MLP.

No motion model. patch = q + MLP_fuse([q, f_1, ..., f_T]) with MLP_fuse's shortcut f_T - q, i.e.
f_T + mlp([q, f_1, ..., f_T]): the residual starts at copy-last. ``shortcut=False``: q + mlp([q, f_1, ..., f_T]).
"""

from __future__ import annotations

from df3.fusion.base import ContextFusion, register_fusion
from df3.fusion.layers import MLP


@register_fusion("concat")
class ConcatFusion(ContextFusion):
    """Per-cell fusion MLP over [q_patch, f_1 ... f_T] (stacked context patch features), residual to q."""

    def __init__(self, dim, grid, num_prefix, num_context, hidden_dim: int | None = None, shortcut: bool = True):
        super().__init__(dim, grid, num_prefix, num_context, hidden_dim, shortcut)
        self.mlp_fuse = MLP([dim] * (num_context + 1), self.hidden_dim, dim, zero_init=True)

    def fuse_patch(self, q_patch, context):
        # q_patch: [B, hw, C]; context: [B, T, N, C] -> [B, hw, C]
        frames = self.patches(context)
        base = frames[:, -1] if self.shortcut else q_patch  # q + (f_T - q), or q alone
        return base + self.mlp_fuse(q_patch, *frames.unbind(1))
