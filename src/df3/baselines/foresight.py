"""A DINO-Foresight-style forecaster: the decoder-based baseline DF³ is compared against.

Follows Karypidis et al., "DINO-Foresight: Looking into the Future with DINO" (2025; github.com/Sta8is/DINO-Foresight):
the features of four layers of the frozen ViT (the 3rd, 6th, 9th and 12th of a 12-block model, each through the
final norm) are concatenated per patch, standardised and reduced by PCA (1152 dims), and a masked feature
transformer (12 layers, hidden 1152, 8 heads, MLP ratio 4, each layer temporal attention across the frames at one
location, then spatial attention within a frame, then the MLP; learned broadcast spatio-temporal position
embeddings) fills in the future frame, whose tokens are all replaced by a learned mask token. The prediction is
mapped back by the inverse PCA, and a DPT head (:mod:`df3.baselines.dpt`) reads segmentation out of it. As in that
paper, the PCA and the head come first, on the true (PCA-reconstructed) features of annotated frames, and the
predictor then learns against that fixed PCA (``stage=foresight_head``, then ``stage=foresight``).

Simplified against the public code: the future frame is always fully masked (the inference setting; the paper
also trains with partial arccos-scheduled masks), the mask token replaces the embedded token ("simple_replace"
masking), no feature-crop / high-resolution adaptation schedule, and the PCA is fitted with ``torch.pca_lowrank``
instead of scikit-learn. The backbone is df3's own :class:`~df3.backbone.FrozenViT` (DINOv3 by default, where the
paper used DINOv2), walked once through :func:`df3.attention.block_forward` to collect the layers. It trains and
scores its rows in the Lightning pipeline through :class:`df3.lit.foresight.ForesightModule`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn

from df3.attention import block_forward
from df3.backbone import FrozenViT


def default_layers(num_blocks: int, num_layers: int = 4) -> list[int]:
    """Evenly spaced blocks ending at the last one (1-based): 12 blocks -> [3, 6, 9, 12], as the paper."""
    return [(i + 1) * num_blocks // num_layers for i in range(num_layers)]


def resolve_layers(backbone: FrozenViT, layers: Sequence[int] | None = None) -> list[int]:
    """``model.layers``, checked (increasing 1-based block indices), or the paper's default for this backbone."""
    layers = list(layers) if layers is not None else default_layers(backbone.num_blocks)
    if not layers or any(not 1 <= i <= backbone.num_blocks for i in layers) or sorted(set(layers)) != layers:
        raise ValueError(f"foresight layers={layers}: expected increasing 1-based block indices in "
                         f"1..{backbone.num_blocks}")
    return layers


@torch.no_grad()
def layer_features(backbone: FrozenViT, tokens: torch.Tensor, grid: tuple[int, int], layers: Sequence[int]):
    """One walk of the blocks collecting the final-normed patch tokens of ``layers``. tokens: [B, N, C] (embedded)
    -> [B, hw, len(layers) * C], shallow layer first."""
    rope = backbone.rope(backbone.positions(grid, device=tokens.device), grid)
    x, out = tokens, []
    for i, blk in enumerate(backbone.blocks[: layers[-1]], start=1):
        x = block_forward(blk, x, rope)
        if i in layers:
            out.append(backbone.final_norm(x)[:, backbone.num_prefix_tokens:])
    return torch.cat(out, -1)


@torch.no_grad()
def image_features(backbone: FrozenViT, images: torch.Tensor, layers: Sequence[int]) -> torch.Tensor:
    """Multi-layer patch features of images [M, 3, H, W] -> [M, hw, len(layers) * C]."""
    return layer_features(backbone, backbone.embed(images), backbone.grid_size(images.shape[-2:]), layers)


class FeaturePCA(nn.Module):
    """Standardise per channel, project to ``dim`` principal components; the inverse maps back.

    Buffers only (fitted, not trained). Before ``fit`` it is a fixed random orthonormal projection with unit
    scale, so that the forecaster can be built and costed without training features.
    """

    def __init__(self, in_dim: int, dim: int, seed: int = 0):
        super().__init__()
        self.in_dim, self.dim = in_dim, dim
        self.register_buffer("mean", torch.zeros(in_dim))
        self.register_buffer("scale", torch.ones(in_dim))
        self.register_buffer("components", torch.empty(dim, in_dim))  # rows orthonormal
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))
        if not self.components.is_meta:
            gen = torch.Generator().manual_seed(seed)  # on the CPU whatever the default device: same on every device
            q, _ = torch.linalg.qr(torch.randn(in_dim, dim, generator=gen, device="cpu"))
            self.components.copy_(q.T)

    @torch.no_grad()
    def fit(self, features: torch.Tensor, niter: int = 4) -> FeaturePCA:
        """features: [..., in_dim] training features (many patches); stores mean, scale and components."""
        x = features.reshape(-1, self.in_dim).float()
        if x.shape[0] < self.dim:
            raise ValueError(f"fit_pca needs at least pca_dim={self.dim} feature vectors, got {x.shape[0]}")
        mean, scale = x.mean(0), x.std(0).clamp_min(1e-6)
        z = (x - mean) / scale
        _, _, v = torch.pca_lowrank(z, q=self.dim, center=True, niter=niter)  # v: [in_dim, dim]
        self.mean.copy_(mean)
        self.scale.copy_(scale)
        self.components.copy_(v.T)
        self.fitted.fill_(True)
        return self

    def transform(self, x: torch.Tensor) -> torch.Tensor:
        # x: [..., in_dim] -> [..., dim]
        return ((x - self.mean) / self.scale) @ self.components.T

    def inverse(self, z: torch.Tensor) -> torch.Tensor:
        # z: [..., dim] -> [..., in_dim]
        return (z @ self.components) * self.scale + self.mean


class Attention(nn.Module):
    """Plain multi-head self-attention (fused qkv, SDPA) over the second-to-last axis."""

    def __init__(self, dim: int, num_heads: int, dropout: float = 0.0):
        super().__init__()
        if dim % num_heads:
            raise ValueError(f"foresight hidden_dim={dim} is not divisible by num_heads={num_heads}")
        self.num_heads = num_heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # x: [B, S, D]
        B, S, D = x.shape
        q, k, v = self.qkv(x).reshape(B, S, 3, self.num_heads, D // self.num_heads).permute(2, 0, 3, 1, 4).unbind(0)
        o = F.scaled_dot_product_attention(q, k, v)
        return self.drop(self.proj(o.transpose(1, 2).reshape(B, S, D)))


class SeparableLayer(nn.Module):
    """One masked-transformer layer: temporal attention, spatial attention, MLP; each pre-norm and residual."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.norm_t, self.attn_t = nn.LayerNorm(dim), Attention(dim, num_heads, dropout)
        self.norm_s, self.attn_s = nn.LayerNorm(dim), Attention(dim, num_heads, dropout)
        hidden = int(dim * mlp_ratio)
        self.norm_m = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, dim),
                                 nn.Dropout(dropout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # x: [B, T, hw, D]
        B, T, S, D = x.shape
        xt = x.transpose(1, 2).reshape(B * S, T, D)  # each location across the frames
        xt = xt + self.attn_t(self.norm_t(xt))
        xs = xt.reshape(B, S, T, D).transpose(1, 2)  # [B, T, hw, D]: each frame across the locations
        return torch.stack([self._spatial(xs[:, t]) for t in range(T)], 1)

    def _spatial(self, x: torch.Tensor) -> torch.Tensor:
        # x: [B, hw, D], one frame: spatial attention and MLP run frame by frame (working memory of one frame,
        # as DF³'s terminal blocks run theirs; the same result as one batch of B*T frames)
        x = x + self.attn_s(self.norm_s(x))
        return x + self.mlp(self.norm_m(x))


class BroadcastPosEmbed(nn.Module):
    """Learned factorised position embedding: [e_t | e_y | e_x], each a third of the hidden size."""

    def __init__(self, num_frames: int, grid: tuple[int, int], dim: int):
        super().__init__()
        if dim % 3:
            raise ValueError(f"foresight hidden_dim={dim} must be divisible by 3 (time | row | column embeddings)")
        d = dim // 3
        self.t = nn.Parameter(torch.zeros(num_frames, d))
        self.y = nn.Parameter(torch.zeros(grid[0], d))
        self.x = nn.Parameter(torch.zeros(grid[1], d))
        for p in (self.t, self.y, self.x):
            nn.init.trunc_normal_(p, std=0.02)

    def forward(self) -> torch.Tensor:
        # -> [T, h*w, D]
        (T, _), (h, _), (w, _) = self.t.shape, self.y.shape, self.x.shape
        e = torch.cat([self.t[:, None, None].expand(T, h, w, -1), self.y[None, :, None].expand(T, h, w, -1),
                       self.x[None, None, :].expand(T, h, w, -1)], -1)
        return e.reshape(T, h * w, -1)


class ForesightForecaster(nn.Module):
    """Multi-layer features -> PCA -> masked spatio-temporal transformer -> inverse PCA (next frame).

    Args:
        backbone: the frozen ViT (never trained).
        image_size: (H, W) of the images (windows) it runs on; sets the position-embedding grid.
        num_context: context frames T; the transformer sees T + 1 frames (the last one masked).
        layers: 1-based blocks whose outputs are concatenated; default evenly spaced ending at the last block.
        pca_dim: PCA dimensions (``min(pca_dim, len(layers) * C)``).
        depth, hidden_dim, num_heads, mlp_ratio, dropout: the masked feature transformer.
        loss_beta: smooth-L1 beta on PCA features (the public code's 0.1).
    """

    def __init__(
        self,
        backbone: FrozenViT,
        image_size: Sequence[int],
        num_context: int = 4,
        layers: Sequence[int] | None = None,
        pca_dim: int = 1152,
        depth: int = 12,
        hidden_dim: int = 1152,
        num_heads: int = 8,
        mlp_ratio: float = 4.0,
        dropout: float = 0.1,
        loss_beta: float = 0.1,
    ):
        super().__init__()
        self.backbone = backbone
        self.image_size = tuple(int(v) for v in image_size)
        self.grid = backbone.grid_size(self.image_size)
        self.num_context = num_context
        self.layers = layers = resolve_layers(backbone, layers)
        self.layer_dim = backbone.embed_dim
        self.feature_dim = len(layers) * backbone.embed_dim
        self.loss_beta = loss_beta
        self.pca = FeaturePCA(self.feature_dim, min(pca_dim, self.feature_dim))
        self.embed = nn.Linear(self.pca.dim, hidden_dim)
        self.mask_token = nn.Parameter(torch.zeros(hidden_dim))
        nn.init.normal_(self.mask_token, std=0.02)
        self.pos_embed = BroadcastPosEmbed(num_context + 1, self.grid, hidden_dim)
        self.blocks = nn.ModuleList(SeparableLayer(hidden_dim, num_heads, mlp_ratio, dropout) for _ in range(depth))
        self.head = nn.Linear(hidden_dim, self.pca.dim)
        nn.init.zeros_(self.head.weight)  # the public code starts from a zero prediction (the PCA mean)
        nn.init.zeros_(self.head.bias)

    # --- features ----------------------------------------------------------------------------------------
    @torch.no_grad()
    def features(self, frames: torch.Tensor) -> torch.Tensor:
        """Multi-layer patch features of every frame, frame by frame (as ``FrozenViT.encode_context``).
        frames: [B, T, 3, H, W] -> [B, T, hw, 4C]."""
        grid = self.backbone.grid_size(frames.shape[-2:])
        return torch.stack([self.layer_features(self.backbone.embed(frames[:, t]), grid)
                            for t in range(frames.shape[1])], 1)

    def layer_features(self, tokens: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
        """:func:`layer_features` of this forecaster's layers. tokens: [B, N, C] (embedded) -> [B, hw, 4C]."""
        return layer_features(self.backbone, tokens, grid, self.layers)

    def split_layers(self, feats: torch.Tensor) -> list[torch.Tensor]:
        """[..., 4C] -> four [..., C] (what the DPT head takes)."""
        return list(feats.split(self.layer_dim, -1))

    def fit_pca(self, features: torch.Tensor, niter: int = 4) -> ForesightForecaster:
        """Fit the PCA on training features [..., 4C] (e.g. ``features(frames)`` of training clips)."""
        self.pca.fit(features, niter)
        return self

    # --- forecasting -------------------------------------------------------------------------------------
    def predict_pca(self, z: torch.Tensor) -> torch.Tensor:
        """Masked-transformer pass in PCA space. z: [B, T, hw, P] -> next frame [B, hw, P]."""
        B, T, S, _ = z.shape
        if T != self.num_context:
            raise ValueError(f"foresight was built for num_context={self.num_context} frames, got {T}")
        if S != self.grid[0] * self.grid[1]:
            raise ValueError(f"foresight was built for a {self.grid[0]}x{self.grid[1]} patch grid "
                             f"(image_size={self.image_size}); got {S} patches")
        x = self.embed(z)  # [B, T, hw, D]
        future = self.mask_token.expand(B, 1, S, -1)
        x = torch.cat([x, future], 1) + self.pos_embed()  # [B, T+1, hw, D]
        for blk in self.blocks:
            x = blk(x)
        return self.head(x[:, -1])

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        # feats: [B, T, hw, 4C] -> predicted next-frame feats [B, hw, 4C]
        return self.pca.inverse(self.predict_pca(self.pca.transform(feats)))

    def rollout(self, feats: torch.Tensor, steps: int) -> torch.Tensor:
        """Autoregressive: append each forecast, drop the oldest frame. feats: [B, T, hw, 4C] -> [B, steps, hw, 4C]."""
        window, preds = feats, []
        for _ in range(steps):
            pred = self(window)
            preds.append(pred)
            window = torch.cat([window[:, 1:], pred[:, None]], 1)
        return torch.stack(preds, 1)

    def loss(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Smooth-L1 between forecast and true features in PCA space (the paper's objective). [B, hw, 4C] each."""
        return F.smooth_l1_loss(self.pca.transform(pred), self.pca.transform(target), beta=self.loss_beta)
