"""The frozen vision foundation model, whatever library it comes from.

``FrozenViT`` hides whether the ViT is a timm model (DINOv3 with RoPE, DINOv2 with absolute position
embeddings, ...) or a Hugging Face ``DINOv3ViTModel``. It exposes the paper's split of the encoder:
the initial embedding and the context blocks produce the L1 features ``encode(images) -> [B, N, C]``;
the terminal blocks (L2) run on any token set through :mod:`df3.attention`.

Token layout everywhere: ``[prefix tokens (cls, registers) | patch tokens row-major h*w]``, as timm orders them.
Positions: a token's *cell* is its patch index (row-major), ``-1`` for prefix tokens and prefix queries.

Weights load only through the library's own loaders (timm ``pretrained_cfg_overlay=dict(file=...)``, which also
reads Meta's official DINOv3 ``.pth`` layout; transformers ``from_pretrained(dir)``). The backbone never trains:
every parameter has ``requires_grad=False`` and the module stays in eval mode whatever its parent does.
"""

from __future__ import annotations

import difflib
import sys
from pathlib import Path

import torch
from torch import nn

from df3.attention import Rope, block_forward, token_rope
from df3.data.transforms import IMAGENET_MEAN, IMAGENET_STD


class CheckpointMismatchError(RuntimeError):
    """A checkpoint whose tensors do not fit the configured model."""


# --------------------------------------------------------------------------------------------------------
# Sources: one small class per library; the registry below is the only place a source name is read.
# --------------------------------------------------------------------------------------------------------


class _TimmSource:
    """A timm ViT (``vit_base_patch16_dinov3``, ``vit_base_patch14_reg4_dinov2``, ...)."""

    def __init__(self, name: str, checkpoint: str | None, pretrained: bool, model_kwargs: dict):
        import timm

        if not timm.is_model(name):
            close = difflib.get_close_matches(name, timm.list_models(), n=5, cutoff=0.5)
            raise ValueError(f"backbone.name={name!r} is not a timm model; close names: {close}")
        kwargs = dict(num_classes=0, **model_kwargs)
        if checkpoint is not None:
            path = _existing_file(checkpoint)
            try:
                self.model = timm.create_model(
                    name, pretrained=True, pretrained_cfg_overlay=dict(file=str(path)), **kwargs
                )
            except RuntimeError as err:  # timm's strict load_state_dict: shapes or keys do not fit
                raise CheckpointMismatchError(_describe_mismatch(path, timm.create_model(name, **kwargs), err)) from err
        else:
            self.model = timm.create_model(name, pretrained=pretrained, **kwargs)
        m = self.model
        self.blocks = m.blocks
        self.embed_dim = m.embed_dim
        self.num_prefix_tokens = m.num_prefix_tokens
        self.patch_size = m.patch_embed.patch_size[0]
        self.rope_half = bool(getattr(getattr(m, "rope", None), "rotate_half", False))
        cfg = m.pretrained_cfg
        self.mean, self.std = tuple(cfg.get("mean", IMAGENET_MEAN)), tuple(cfg.get("std", IMAGENET_STD))
        self.final_norm = m.norm

    def embed(self, images: torch.Tensor) -> torch.Tensor:
        # images: [B, 3, H, W] -> tokens [B, N, C] (patch embed + position embedding + prefix tokens)
        m = self.model
        x = m.patch_embed(images)
        x = m._pos_embed(x)
        if isinstance(x, tuple):  # Eva returns (tokens, rope)
            x = x[0]
        if getattr(m, "patch_drop", None) is not None:
            x = m.patch_drop(x)
        return m.norm_pre(x)

    def patch_rope(self, grid: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor] | None:
        rope = getattr(self.model, "rope", None)
        if rope is None:
            return None
        emb = rope.get_embed(shape=list(grid))  # [h*w, 2*D] = [sin | cos]
        sin, cos = emb.chunk(2, -1)
        return sin, cos

    def patch_pos_embed(self, grid: tuple[int, int]) -> torch.Tensor | None:
        m = self.model
        if getattr(m, "pos_embed", None) is None:
            return None
        from timm.layers import resample_abs_pos_embed

        npt = 0 if m.no_embed_class else m.num_prefix_tokens
        pos = resample_abs_pos_embed(m.pos_embed, new_size=list(grid), old_size=m.patch_embed.grid_size,
                                     num_prefix_tokens=npt)
        return pos[0, npt:]  # [h*w, C]


class _HFSource:
    """A transformers ``DINOv3ViTModel`` (a hub repo id or a local ``save_pretrained`` directory)."""

    def __init__(self, name: str, checkpoint: str | None, pretrained: bool, model_kwargs: dict):
        from transformers import AutoConfig, AutoModel, DINOv3ViTConfig

        if checkpoint is not None:
            path = Path(checkpoint).expanduser()
            if not (path / "config.json").is_file():
                raise FileNotFoundError(f"backbone.checkpoint={str(path)!r}: expected a transformers "
                                        "save_pretrained directory with config.json")
            try:
                self.model = AutoModel.from_pretrained(str(path), **model_kwargs)
            except (RuntimeError, ValueError) as err:
                raise CheckpointMismatchError(f"backbone.checkpoint={str(path)!r} does not fit: {err}") from err
        elif pretrained:
            self.model = AutoModel.from_pretrained(name, **model_kwargs)
        else:
            local = Path(name).expanduser()
            config = (AutoConfig.from_pretrained(str(local), **model_kwargs) if (local / "config.json").is_file()
                      else DINOv3ViTConfig(**model_kwargs))
            self.model = AutoModel.from_config(config)
        m = self.model
        if type(m).__name__ != "DINOv3ViTModel":
            raise ValueError(f"backbone.source=hf supports DINOv3ViTModel; {name!r} built {type(m).__name__}")
        c = m.config
        self.blocks = m.model.layer
        self.embed_dim = c.hidden_size
        self.num_prefix_tokens = 1 + c.num_register_tokens
        self.patch_size = c.patch_size if isinstance(c.patch_size, int) else c.patch_size[0]
        self.rope_half = True
        self.mean, self.std = _hf_mean_std(checkpoint or name)
        self.final_norm = m.norm

    def embed(self, images):
        # images: [B, 3, H, W] -> [B, N, C]
        return self.model.embeddings(images.to(self.model.embeddings.patch_embeddings.weight.dtype))

    def patch_rope(self, grid):
        h, w = grid
        dummy = torch.empty(1, 3, h * self.patch_size, w * self.patch_size, device=self.final_norm.weight.device)
        cos, sin = self.model.rotary_emb(dummy)  # [h*w, D] each
        return sin, cos

    def patch_pos_embed(self, grid):
        return None


def _hf_mean_std(name_or_dir: str) -> tuple[tuple, tuple]:
    path = Path(str(name_or_dir)).expanduser() / "preprocessor_config.json"
    if path.is_file():
        import json

        cfg = json.loads(path.read_text())
        return tuple(cfg.get("image_mean", IMAGENET_MEAN)), tuple(cfg.get("image_std", IMAGENET_STD))
    return IMAGENET_MEAN, IMAGENET_STD


BACKBONE_SOURCES = {"timm": _TimmSource, "hf": _HFSource}


def _existing_file(path: str) -> Path:
    p = Path(path).expanduser()
    if not p.is_file():
        raise FileNotFoundError(f"backbone.checkpoint={str(p)!r} does not exist (expected a .safetensors or .pth file)")
    return p


def _describe_mismatch(path: Path, fresh: nn.Module, err: Exception, limit: int = 5) -> str:
    """Name the first keys whose shapes or presence differ between a checkpoint and the model."""
    from timm.models import load_state_dict

    try:
        ckpt = load_state_dict(str(path))
        filter_fn = getattr(sys.modules[type(fresh).__module__], "checkpoint_filter_fn", None)
        if filter_fn is not None:  # the same key filter timm applies when it loads (e.g. Meta's DINOv3 layout)
            ckpt = filter_fn(ckpt, fresh)
    except Exception:  # the diagnosis must never hide the original error
        return f"backbone.checkpoint={str(path)!r} does not fit the model: {err}"
    model_sd = fresh.state_dict()
    shape = [f"{k}: checkpoint {tuple(v.shape)} vs model {tuple(model_sd[k].shape)}"
             for k, v in ckpt.items() if k in model_sd and tuple(v.shape) != tuple(model_sd[k].shape)]
    missing = [k for k in model_sd if k not in ckpt]
    unexpected = [k for k in ckpt if k not in model_sd]
    parts = [f"backbone.checkpoint={str(path)!r} does not fit {type(fresh).__name__}"]
    if shape:
        parts.append(f"shape mismatches ({len(shape)}), first: " + "; ".join(shape[:limit]))
    if missing:
        parts.append(f"missing keys ({len(missing)}), first: {missing[:limit]}")
    if unexpected:
        parts.append(f"unexpected keys ({len(unexpected)}), first: {unexpected[:limit]}")
    if len(parts) == 1:
        parts.append(str(err))
    return ". ".join(parts)


# --------------------------------------------------------------------------------------------------------
# The adapter
# --------------------------------------------------------------------------------------------------------


class FrozenViT(nn.Module):
    """A frozen ViT split into context blocks (-> L1) and terminal blocks (L2), with a block walker.

    Args:
        source: ``timm`` or ``hf``.
        name: timm model name, or a transformers repo id / local directory.
        checkpoint: local weights (a timm-layout or Meta DINOv3 ``.pth`` / ``.safetensors`` file for timm; a
            ``save_pretrained`` directory for hf). ``None`` = random init, unless ``pretrained``.
        pretrained: download the library's pretrained weights (needs a network).
        context_layer: L1 is the output of this many blocks; the remaining blocks are the terminal blocks.
        model_kwargs: passed to ``timm.create_model`` / the transformers config (e.g. ``embed_dim``, ``depth``).
    """

    def __init__(
        self,
        source: str = "timm",
        name: str = "vit_base_patch16_dinov3",
        checkpoint: str | None = None,
        pretrained: bool = False,
        context_layer: int = 8,
        model_kwargs: dict | None = None,
    ):
        super().__init__()
        if source not in BACKBONE_SOURCES:
            raise ValueError(f"backbone.source={source!r}; expected one of {sorted(BACKBONE_SOURCES)}")
        src = BACKBONE_SOURCES[source](name, checkpoint, pretrained, dict(model_kwargs or {}))
        self._src = src
        self.vit = src.model
        self.source, self.name = source, name
        self.embed_dim: int = src.embed_dim
        self.num_prefix_tokens: int = src.num_prefix_tokens
        self.patch_size: int = src.patch_size
        self.mean, self.std = src.mean, src.std
        self.num_blocks = len(src.blocks)
        if not 1 <= context_layer < self.num_blocks:
            raise ValueError(f"backbone.context_layer={context_layer}: expected 1 <= context_layer < "
                             f"{self.num_blocks} (the number of blocks of {name})")
        self.context_layer = context_layer
        self.requires_grad_(False)
        self.train(False)

    # --- frozen ------------------------------------------------------------------------------------------
    def train(self, mode: bool = True) -> FrozenViT:
        """Stay in eval mode: a frozen backbone has no train-time behaviour (dropout, RoPE jitter)."""
        return super().train(False)

    @property
    def blocks(self) -> nn.ModuleList:
        return self._src.blocks

    @property
    def context_blocks(self) -> nn.ModuleList:
        return self._src.blocks[: self.context_layer]

    @property
    def terminal_blocks(self) -> nn.ModuleList:
        return self._src.blocks[self.context_layer:]

    # --- geometry ----------------------------------------------------------------------------------------
    def grid_size(self, img_size: tuple[int, int]) -> tuple[int, int]:
        """Patch grid (h, w) of an image size (H, W); both must be divisible by the patch size."""
        H, W = int(img_size[0]), int(img_size[1])
        p = self.patch_size
        if H % p or W % p or H <= 0 or W <= 0:
            raise ValueError(f"image size {H}x{W} is not divisible by the patch size {p} of {self.name}; "
                             f"use e.g. {max(p, H // p * p)}x{max(p, W // p * p)}")
        return H // p, W // p

    def num_tokens(self, grid: tuple[int, int]) -> int:
        return self.num_prefix_tokens + grid[0] * grid[1]

    def positions(self, grid: tuple[int, int], num_frames: int = 1, device=None) -> torch.Tensor:
        """Cell of every token of ``num_frames`` frames laid end to end: [-1]*n_prefix + arange(h*w), tiled."""
        one = torch.cat([torch.full((self.num_prefix_tokens,), -1), torch.arange(grid[0] * grid[1])])
        return one.repeat(num_frames).to(device)

    def rope(self, positions: torch.Tensor, grid: tuple[int, int]) -> Rope | None:
        """Per-token RoPE for the given cells (identity for prefix), or None for absolute-position models."""
        pr = self._src.patch_rope(grid)
        if pr is None:
            return None
        sin, cos = (t.to(positions.device) for t in pr)
        return token_rope(sin, cos, positions, self._src.rope_half)

    def add_positions(self, tokens: torch.Tensor, positions: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
        """Give injected queries their cell's absolute position embedding (no-op for RoPE models).

        tokens: [B, S, C]; positions: [S]. Context tokens already carry it from the initial embedding.
        """
        pos = self._src.patch_pos_embed(grid)
        if pos is None:
            return tokens
        pos = pos.to(tokens)
        add = torch.where((positions >= 0)[:, None], pos[positions.clamp(min=0)], torch.zeros_like(pos[:1]))
        return tokens + add

    # --- forward pieces ----------------------------------------------------------------------------------
    def embed(self, images: torch.Tensor) -> torch.Tensor:
        # images: [B, 3, H, W] -> [B, N, C]
        if images.dim() != 4 or images.shape[1] != 3:
            raise ValueError(f"expected images [B, 3, H, W], got {tuple(images.shape)}")
        self.grid_size(images.shape[-2:])
        return self._src.embed(images)

    def run_blocks(self, blocks, tokens: torch.Tensor, grid: tuple[int, int], positions: torch.Tensor | None = None,
                   attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        """Walk ``blocks`` over any token sequence. tokens: [B, S, C]; positions: [S] cells (default: one frame)."""
        if positions is None:
            positions = self.positions(grid, device=tokens.device)
        rope = self.rope(positions, grid)
        for blk in blocks:
            tokens = block_forward(blk, tokens, rope, attn_mask)
        return tokens

    def run_terminal(self, tokens: torch.Tensor, grid: tuple[int, int], positions: torch.Tensor | None = None,
                     attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        """The terminal blocks (L2) on an arbitrary token sequence with a boolean mask (True = may attend)."""
        return self.run_blocks(self.terminal_blocks, tokens, grid, positions, attn_mask)

    def final_norm(self, tokens: torch.Tensor) -> torch.Tensor:
        return self._src.final_norm(tokens)

    @torch.no_grad()
    def encode(self, images: torch.Tensor) -> torch.Tensor:
        """L1 tokens: embed + context blocks. images: [B, 3, H, W] -> [B, N, C]."""
        grid = self.grid_size(images.shape[-2:])
        return self.run_blocks(self.context_blocks, self.embed(images), grid)

    def encode_context(self, frames: torch.Tensor) -> torch.Tensor:
        """frames: [B, T, 3, H, W] -> context [B, T, N, C], encoded frame by frame: the frames are independent
        images, so the working memory of the context blocks is that of B images, whatever T (the same result as
        one batch of B*T images)."""
        return torch.stack([self.encode(frames[:, t]) for t in range(frames.shape[1])], 1)

    @torch.no_grad()
    def forward_features(self, images: torch.Tensor) -> torch.Tensor:
        """All blocks + final norm through the walker (the library's own forward, for faithfulness checks)."""
        grid = self.grid_size(images.shape[-2:])
        return self.final_norm(self.run_blocks(self.blocks, self.embed(images), grid))

    def extra_repr(self) -> str:
        return (f"source={self.source}, name={self.name}, embed_dim={self.embed_dim}, "
                f"context_layer={self.context_layer}/{self.num_blocks}, patch={self.patch_size}, "
                f"prefix={self.num_prefix_tokens}")


def param_count(module: nn.Module, trainable_only: bool = False) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)
