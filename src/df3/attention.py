"""Structured query attention: running a frozen ViT block on any token set.

DF³ injects queries into the frozen terminal blocks. This module walks a block through its own submodules
(norms, qkv, q/k norms, layer scale, mlp: no copy of the ViT) so that a block can run on

* an arbitrary token sequence with a boolean attention mask and per-token RoPE (``block_forward``), and
* the paper's structured mask without building it (``context_block`` + ``query_block``): context rows attend
  to context keys only, query rows attend to every key. Those are two unmasked attention calls, so fused
  SDPA kernels stay usable and memory stays linear in the sequence length.

Token positions: RoPE is given per token as ``Rope(sin, cos)`` of shape ``[S, head_dim]`` (or ``[B, S, D]``);
prefix tokens and prefix queries carry ``sin = 0, cos = 1``, the exact identity rotation.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from timm.layers.pos_embed_sincos import apply_rot_embed
from torch import nn


@dataclass
class Rope:
    """Per-token rotary embedding. sin, cos: [S, D] or [B, S, D] (D = head dim)."""

    sin: torch.Tensor
    cos: torch.Tensor
    half: bool  # rotate-half layout (DINOv3) vs interleaved pairs

    def rotate(self, x: torch.Tensor) -> torch.Tensor:
        # x: [B, H, S, D]
        sin, cos = self.sin, self.cos
        if sin.dim() == 3:  # [B, S, D] -> [B, 1, S, D]
            sin, cos = sin[:, None], cos[:, None]
        return apply_rot_embed(x, sin.to(x.dtype), cos.to(x.dtype), half=self.half)

    def index(self, idx: torch.Tensor | slice) -> Rope:
        """Rope of a subset of tokens (along the sequence dimension)."""
        return Rope(self.sin[..., idx, :], self.cos[..., idx, :], self.half)

    @staticmethod
    def cat(ropes: list[Rope]) -> Rope:
        return Rope(torch.cat([r.sin for r in ropes], -2), torch.cat([r.cos for r in ropes], -2), ropes[0].half)


def token_rope(patch_sin: torch.Tensor, patch_cos: torch.Tensor, positions: torch.Tensor, half: bool) -> Rope:
    """Gather the RoPE of each token's grid cell; ``positions < 0`` (prefix tokens / queries) get identity.

    patch_sin, patch_cos: [h*w, D]; positions: [S] long (cell index row-major, -1 for prefix).
    """
    cell = positions.clamp(min=0)
    is_prefix = (positions < 0)[:, None]
    sin = torch.where(is_prefix, torch.zeros_like(patch_sin[:1]), patch_sin[cell])
    cos = torch.where(is_prefix, torch.ones_like(patch_cos[:1]), patch_cos[cell])
    return Rope(sin, cos, half)


# --------------------------------------------------------------------------------------------------------
# Block families. Each knows where its library keeps the block's submodules; nothing else differs.
# --------------------------------------------------------------------------------------------------------


class BlockOps:
    """The pieces of one pre-norm ViT block: x + ls1(attn(norm1(x))); x + ls2(mlp(norm2(x)))."""

    def __init__(self, block: nn.Module):
        self.block = block

    def norm1(self, x):
        return self.block.norm1(x)

    def norm2(self, x):
        return self.block.norm2(x)

    def mlp(self, x):
        return self.block.mlp(x)

    def qkv(self, xn: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        raise NotImplementedError

    def out(self, o: torch.Tensor, xn: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def ls1(self, x):
        raise NotImplementedError

    def ls2(self, x):
        raise NotImplementedError

    @property
    def num_heads(self) -> int:
        raise NotImplementedError


def _heads(t: torch.Tensor, num_heads: int) -> torch.Tensor:
    # [B, S, H*D] -> [B, H, S, D]
    B, S, _ = t.shape
    return t.reshape(B, S, num_heads, -1).transpose(1, 2)


def _merge(o: torch.Tensor) -> torch.Tensor:
    # [B, H, S, D] -> [B, S, H*D]
    B, H, S, D = o.shape
    return o.transpose(1, 2).reshape(B, S, H * D)


class TimmEvaOps(BlockOps):
    """timm ``EvaBlock`` (DINOv3, EVA02): optional fused qkv with q/v bias, scale norm, gamma layer scale."""

    @property
    def num_heads(self):
        return self.block.attn.num_heads

    def qkv(self, xn):
        a = self.block.attn
        if a.qkv is not None:
            if a.q_bias is None:
                qkv = a.qkv(xn)
            else:
                bias = torch.cat((a.q_bias, a.k_bias, a.v_bias))
                qkv = F.linear(xn, a.qkv.weight) + bias if a.qkv_bias_separate else F.linear(xn, a.qkv.weight, bias)
            B, S, _ = qkv.shape
            q, k, v = qkv.reshape(B, S, 3, a.num_heads, -1).permute(2, 0, 3, 1, 4).unbind(0)
        else:
            q, k, v = (_heads(p(xn), a.num_heads) for p in (a.q_proj, a.k_proj, a.v_proj))
        return a.q_norm(q), a.k_norm(k), v

    def out(self, o, xn):
        a = self.block.attn
        x = a.norm(_merge(o))
        if a.gate is not None:
            x = x * a.gate(xn).sigmoid()
        return a.proj(x)

    def ls1(self, x):
        return x if self.block.gamma_1 is None else self.block.gamma_1 * x

    def ls2(self, x):
        return x if self.block.gamma_2 is None else self.block.gamma_2 * x


class TimmViTOps(BlockOps):
    """timm ``vision_transformer.Block`` (DINOv2, DeiT, ...): fused qkv, LayerScale modules ls1/ls2."""

    @property
    def num_heads(self):
        return self.block.attn.num_heads

    def qkv(self, xn):
        a = self.block.attn
        qkv = a.qkv(xn)
        B, S, _ = qkv.shape
        q, k, v = qkv.reshape(B, S, 3, a.num_heads, -1).permute(2, 0, 3, 1, 4).unbind(0)
        return a.q_norm(q), a.k_norm(k), v

    def out(self, o, xn):
        a = self.block.attn
        x = _merge(o)
        if getattr(a, "norm", None) is not None:
            x = a.norm(x)
        if getattr(a, "gate", None) is not None:
            x = x * a.gate(xn).sigmoid()
        return a.proj(x)

    def ls1(self, x):
        return self.block.ls1(x)

    def ls2(self, x):
        return self.block.ls2(x)


class HFDinov3Ops(BlockOps):
    """transformers ``DINOv3ViTLayer``: separate q/k/v projections, o_proj, layer_scale1/2."""

    @property
    def num_heads(self):
        return self.block.attention.num_heads

    def qkv(self, xn):
        a = self.block.attention
        return tuple(_heads(p(xn), a.num_heads) for p in (a.q_proj, a.k_proj, a.v_proj))

    def out(self, o, xn):
        return self.block.attention.o_proj(_merge(o))

    def ls1(self, x):
        return self.block.layer_scale1(x)

    def ls2(self, x):
        return self.block.layer_scale2(x)


HF_DINOV3_MODULE = "transformers.models.dinov3_vit.modeling_dinov3_vit"


def _adapters() -> list[tuple[type, type[BlockOps]]]:
    """(block class, ops adapter) pairs; the transformers class only once transformers is imported (a block of its
    class implies it; importing transformers to learn that a block is not one of its own would cost seconds)."""
    from timm.models.eva import EvaBlock
    from timm.models.vision_transformer import Block

    pairs: list[tuple[type, type[BlockOps]]] = [(EvaBlock, TimmEvaOps), (Block, TimmViTOps)]
    hf = sys.modules.get(HF_DINOV3_MODULE)
    if hf is not None:
        pairs.append((hf.DINOv3ViTLayer, HFDinov3Ops))
    return pairs


_ADAPTER_OF: dict[type, type[BlockOps] | None] = {}


def _adapter_of(cls: type) -> type[BlockOps] | None:
    """The ops adapter of a block class (``issubclass`` against each supported class), looked up once per class:
    block_forward runs in every block of every forward. A plain dict, not ``functools.cache``: torch.compile traces
    through a cache wrapper, into ``_adapters``' ``sys.modules`` lookup, and recompiles whenever a module is
    imported; a dict hit is one stable guard."""
    if cls not in _ADAPTER_OF:
        _ADAPTER_OF[cls] = next((ops for base, ops in _adapters() if issubclass(cls, base)), None)
    return _ADAPTER_OF[cls]


def block_ops(block: nn.Module) -> BlockOps:
    """The ops adapter for a block, by its class (subclasses of a supported block are supported; one registry, no
    name checks elsewhere)."""
    ops = _adapter_of(type(block))
    if ops is None:
        raise TypeError(
            f"df3 cannot walk a block of type {type(block).__module__}.{type(block).__qualname__}; supported: "
            "timm.models.eva.EvaBlock (DINOv3), timm.models.vision_transformer.Block (DINOv2 / ViT), "
            f"{HF_DINOV3_MODULE}.DINOv3ViTLayer (transformers DINOv3)."
        )
    return ops(block)


# --------------------------------------------------------------------------------------------------------
# Running blocks
# --------------------------------------------------------------------------------------------------------


def _project(ops: BlockOps, x: torch.Tensor, rope: Rope | None):
    # x: [B, S, C] -> normed x, q/k/v [B, H, S, D] with RoPE applied
    xn = ops.norm1(x)
    q, k, v = ops.qkv(xn)
    if rope is not None:
        q, k = rope.rotate(q).type_as(v), rope.rotate(k).type_as(v)
    return xn, q, k, v


def _finish(ops: BlockOps, x: torch.Tensor, xn: torch.Tensor, o: torch.Tensor) -> torch.Tensor:
    # residual attention + residual MLP, row-wise: x, xn: [B, S, C]; o: [B, H, S, D]
    x = x + ops.ls1(ops.out(o, xn))
    return x + ops.ls2(ops.mlp(ops.norm2(x)))


def block_forward(
    block: nn.Module, x: torch.Tensor, rope: Rope | None = None, attn_mask: torch.Tensor | None = None
) -> torch.Tensor:
    """One block on any token set. x: [B, S, C]; attn_mask: bool [S, S] or [B, 1|H, S, S], True = may attend."""
    ops = block_ops(block)
    xn, q, k, v = _project(ops, x, rope)
    o = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)
    return _finish(ops, x, xn, o)


@dataclass
class ContextKV:
    """Keys and values of the context tokens at one terminal block. k, v: [B, H, S_ctx, D]."""

    k: torch.Tensor
    v: torch.Tensor

    @staticmethod
    def cat(kvs: list[ContextKV]) -> ContextKV:
        return ContextKV(torch.cat([c.k for c in kvs], 2), torch.cat([c.v for c in kvs], 2))


def _frames(num_frames: int, length: int) -> list[slice]:
    """The token range of each of ``num_frames`` frames laid end to end in a sequence of ``length`` tokens."""
    if num_frames < 1 or length % num_frames:
        raise ValueError(f"a context of {length} tokens does not split into num_frames={num_frames} frames")
    n = length // num_frames
    return [slice(t * n, (t + 1) * n) for t in range(num_frames)]


def _by_frames(frames: list[slice], length: int, dim: int, fn):
    """``fn(f)`` for each frame's token range ``f``, written into tensors of ``length`` tokens along ``dim`` as they
    come, so that one frame's outputs are held beside the result, not all T frames' (as a torch.cat of them would).
    fn returns a tensor or a tuple of tensors -> the same, joined."""
    out = None
    for f in frames:
        part = fn(f)
        part = part if isinstance(part, tuple) else (part,)
        if out is None:
            out = tuple(p.new_empty(*p.shape[:dim], length, *p.shape[dim + 1:]) for p in part)
        for o, p in zip(out, part):
            o[(slice(None),) * dim + (f,)] = p
        del part
    return out


def _project_frames(ops: BlockOps, ctx: torch.Tensor, rope: Rope | None, frames: list[slice]):
    # ctx: [B, T*N, C] -> q, k, v [B, H, T*N, D], projected frame by frame (the projections are per token, so
    # the working memory is one frame's; each of q, k, v comes out as its own tensor, not a view of a fused qkv)
    return _by_frames(frames, ctx.shape[1], 2,
                      lambda f: _project(ops, ctx[:, f], None if rope is None else rope.index(f))[1:])


def _attend_by_frame(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, frames: list[slice], causal: bool):
    # q, k, v: [B, H, T*N, D] -> [B, H, T*N, D]: one unmasked call per frame, over that frame (frame mode) or over
    # the frames up to it (causal mode)
    (o,) = _by_frames(frames, q.shape[2], 2, lambda f: F.scaled_dot_product_attention(
        q[:, :, f], k[:, :, :f.stop] if causal else k[:, :, f], v[:, :, :f.stop] if causal else v[:, :, f]))
    return o


def context_block(
    block: nn.Module, ctx: torch.Tensor, rope: Rope | None, num_frames: int, context_attention: str = "joint"
) -> tuple[torch.Tensor, ContextKV]:
    """Context rows of the structured mask: context attends to context only, never to queries.

    ctx: [B, T*N, C] (frames concatenated); rope: per-token over T*N; ``context_attention``:
    ``joint`` (across all T frames, the paper), ``frame`` (within each frame; cacheable per frame) or ``causal``
    (frame t attends to frames <= t: every step of a window supervised in one pass, see DF3Forecaster.forward_all).
    Returns the block's output for the context and the keys/values the queries attend to.

    Everything but the attention is per token, so it runs frame by frame: the working memory beyond the
    context's q, k, v is one frame's, whatever T (the same result as one pass over all T*N tokens).
    """
    ops = block_ops(block)
    frames = _frames(num_frames, ctx.shape[1])
    q, k, v = _project_frames(ops, ctx, rope, frames)
    if context_attention == "joint":
        o = F.scaled_dot_product_attention(q, k, v)
    elif context_attention in ("frame", "causal"):
        o = _attend_by_frame(q, k, v, frames, causal=context_attention == "causal")
    else:
        raise ValueError(f"context_attention={context_attention!r}; expected 'joint', 'frame' or 'causal'")
    del q
    (out,) = _by_frames(frames, ctx.shape[1], 1, lambda f: _finish(ops, ctx[:, f], ops.norm1(ctx[:, f]), o[:, :, f]))
    return out, ContextKV(k, v)


def context_kv(block: nn.Module, ctx: torch.Tensor, rope: Rope | None, num_frames: int = 1) -> ContextKV:
    """Keys/values of the context at a block's input without running the block (the last terminal block:
    queries read its keys, nobody reads its context output). ctx: [B, T*N, C], projected frame by frame."""
    _, k, v = _project_frames(block_ops(block), ctx, rope, _frames(num_frames, ctx.shape[1]))
    return ContextKV(k, v)


def query_block(
    block: nn.Module, queries: torch.Tensor, rope: Rope | None, ctx_kv: ContextKV,
    query_mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Query rows of the structured mask: queries attend to [queries ; context] keys.

    queries: [B, Nq, C]; ctx_kv: keys/values of the context at this block's input (``context_block``);
    query_mask: optional bool [B, 1|H, Nq, Nq + S_ctx] (True = may attend), e.g. EoMT's masked attention.
    """
    ops = block_ops(block)
    xn, q, k, v = _project(ops, queries, rope)
    k = torch.cat([k, ctx_kv.k.expand(k.shape[0], -1, -1, -1)], 2)
    v = torch.cat([v, ctx_kv.v.expand(v.shape[0], -1, -1, -1)], 2)
    o = F.scaled_dot_product_attention(q, k, v, attn_mask=query_mask)
    return _finish(ops, queries, xn, o)


def structured_mask(num_queries: int, num_context: int, device=None) -> torch.Tensor:
    """The paper's mask M as a dense bool tensor [Nq+Nc, Nq+Nc] (True = may attend).

    Context rows (i >= Nq) may not attend to query columns (j < Nq); queries attend everywhere. Used only to
    check the two-call form against the masked form; the model never builds it.
    """
    n = num_queries + num_context
    mask = torch.ones(n, n, dtype=torch.bool, device=device)
    mask[num_queries:, :num_queries] = False
    return mask


def attention_entropy(block: nn.Module, x: torch.Tensor, rope: Rope | None, rows: slice | None = None) -> torch.Tensor:
    """Mean entropy (nats) of one block's attention distributions over the given query rows. x: [B, S, C]."""
    ops = block_ops(block)
    _, q, k, _ = _project(ops, x, rope)
    if rows is not None:
        q = q[:, :, rows]
    p = (q @ k.transpose(-2, -1) * q.shape[-1] ** -0.5).softmax(-1)
    return -(p * p.clamp_min(1e-12).log()).sum(-1).mean()
