"""``attn`` ablation: the queries attend to all context tokens through one added (trainable) attention layer.

Keys are every token of the T context frames (prefix and patch). L1 tokens of a RoPE backbone carry no absolute
position, so queries and keys get a fixed 2D sin-cos embedding of their cell (prefix tokens none) and keys a
learned per-frame embedding. patch = q + (f_T - q) + Attn(q, context): the output projection starts at zero, so
the residual starts at copy-last. ``shortcut=False``: q + Attn(q, context).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from timm.layers import build_sincos2d_pos_embed
from torch import nn

from df3.fusion.base import ContextFusion, register_fusion


@register_fusion("attn")
class AttnFusion(ContextFusion):
    """One multi-head cross-attention layer from patch queries to the T*N context tokens, residual."""

    def __init__(self, dim, grid, num_prefix, num_context, hidden_dim: int | None = None, num_heads: int = 4,
                 shortcut: bool = True):
        super().__init__(dim, grid, num_prefix, num_context, hidden_dim, shortcut)
        if dim % num_heads or dim % 4:
            raise ValueError(f"fusion.num_heads={num_heads}: embed dim {dim} must be divisible by it (and by 4)")
        self.num_heads = num_heads
        self.norm_q, self.norm_kv = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.to_q, self.to_k, self.to_v = nn.Linear(dim, dim), nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.frame_embed = nn.Parameter(torch.zeros(num_context, dim))
        self.proj = nn.Linear(dim, dim)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def fuse_patch(self, q_patch, context):
        # q_patch: [B, hw, C]; context: [B, T, N, C] -> [B, hw, C]
        B, T, N, C = context.shape
        cell = build_sincos2d_pos_embed(list(self.grid), dim=C, device=context.device, dtype=context.dtype)
        token_pos = torch.cat([cell.new_zeros(self.num_prefix, C), cell])  # [N, C]
        kv_in = self.norm_kv(context) + token_pos + self.frame_embed[:, None]  # [B, T, N, C]
        heads = lambda t: t.unflatten(-1, (self.num_heads, -1)).transpose(1, 2)  # noqa: E731  [B, S, C] -> [B, H, S, D]
        q = heads(self.to_q(self.norm_q(q_patch) + cell))
        k = heads(self.to_k(kv_in.flatten(1, 2)))
        v = heads(self.to_v(self.norm_kv(context).flatten(1, 2)))
        out = self.proj(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).flatten(2))
        base = self.patches(context)[:, -1] if self.shortcut else q_patch  # q + (f_T - q), or q alone
        return base + out
