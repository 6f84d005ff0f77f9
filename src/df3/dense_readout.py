"""Depth and surface normals read out of L1 tokens by the frozen terminal blocks, decoder-free.

The tokens (true, copied or forecast: a ``[B, N, C]`` tensor, as the segmenter takes it) run through the backbone's
own terminal blocks and its final norm; each patch token then goes through one linear layer per task:

- **depth**: the depth probe of DINOv2 and DINOv3, classification over ``depth_bins`` bins spaced uniformly from
  ``min_depth`` to ``max_depth``, read as the softmax-weighted mean of the bin centres, per patch, then upsampled
  bilinearly to the label; trained with the scale-invariant log loss (Eigen et al. 2014, lambda 0.85, as DINOv2's
  probe) on the label's valid pixels;
- **normals**: three numbers per patch, upsampled bilinearly and normalised to unit length; trained with the angle
  to the label (the metric's own quantity) on its valid pixels.

Why per-patch linear heads rather than task queries with per-query heads (AdaBins, BinsFormer): the linear probe is
the standard read-out of a frozen foundation model's geometry (DINOv2, DINOv3 report theirs), it adds about
C x 259 parameters for both tasks (199,171 at ViT-B's C = 768) against 24.8 M for transformers' DPT head (neck and
head) at the same width, and it reads the
forecast exactly as it reads the true features, token by token, with nothing that could learn to repair a blurred
forecast. Bin queries would add a set-prediction stage and a matching loss for a single scalar per pixel.
``param_counts`` states both heads next to transformers' DPT head for the same backbone width.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from df3.backbone import FrozenViT
from df3.data.depth_normals import DENSE_TARGETS, DEPTH_CAP_M

SILOG_LAMBDA = 0.85


def silog_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Scale-invariant log loss over valid pixels: sqrt(mean g^2 - lambda mean(g)^2), g = log pred - log target.
    pred, target: [B, H, W] metres, valid [B, H, W] bool -> scalar (0 with no valid pixel)."""
    if not valid.any():
        return pred.sum() * 0.0
    g = torch.log(pred[valid].clamp_min(1e-3)) - torch.log(target[valid])
    return torch.sqrt((g**2).mean() - SILOG_LAMBDA * g.mean() ** 2 + 1e-8)


def angular_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean angle (radians) between unit normals over the target's valid pixels (0 marks invalid).
    pred, target: [B, 3, H, W] -> scalar."""
    valid = target.norm(dim=1) > 0.5
    if not valid.any():
        return pred.sum() * 0.0
    cos = (F.normalize(pred, dim=1) * target).sum(1)[valid]
    return torch.acos(cos.clamp(-1 + 1e-6, 1 - 1e-6)).mean()


def bins_to_depth(logits: torch.Tensor, centres: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """The depth probe's read: the softmax over the bins (``dim`` of ``logits``) weighting their centres (metres).
    logits [..., bins, ...] -> depth with ``dim`` removed."""
    probs = logits.softmax(dim).movedim(dim, -1)
    return probs @ centres.to(probs)


class DenseReadout(nn.Module):
    """Per-patch linear depth and normal heads after the frozen terminal blocks (module docstring).

    Args:
        backbone: the frozen ViT whose terminal blocks read the tokens (not trained here).
        image_size: (H, W) of the window the tokens come from.
        tasks: some of ``DENSE_TARGETS``.
        depth_bins, min_depth, max_depth: the depth head's bins (metres).
    """

    def __init__(self, backbone: FrozenViT, image_size: Sequence[int], tasks: Sequence[str] = DENSE_TARGETS,
                 depth_bins: int = 256, min_depth: float = 0.5, max_depth: float = DEPTH_CAP_M):
        super().__init__()
        unknown = sorted(set(tasks) - set(DENSE_TARGETS))
        if unknown or not tasks:
            raise ValueError(f"readout.tasks={list(tasks)}: expected one or more of {list(DENSE_TARGETS)}")
        if not 0 < min_depth < max_depth or depth_bins < 2:
            raise ValueError(f"readout depth bins: {depth_bins} bins from {min_depth} to {max_depth} m; expected "
                             "at least 2 bins and 0 < min_depth < max_depth")
        self.backbone = backbone
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.grid = backbone.grid_size(self.image_size)
        self.tasks = tuple(t for t in DENSE_TARGETS if t in tasks)
        C = backbone.embed_dim
        self.heads = nn.ModuleDict()
        if "depth" in self.tasks:
            self.heads["depth"] = nn.Linear(C, depth_bins)
            self.register_buffer("bin_centres", torch.linspace(min_depth, max_depth, depth_bins), persistent=False)
        if "normals" in self.tasks:
            self.heads["normals"] = nn.Linear(C, 3)

    def patches(self, tokens: torch.Tensor, grid: tuple[int, int] | None = None) -> torch.Tensor:
        """tokens [B, N, C] (L1) -> the terminal blocks' final-normed patch tokens [B, C, h, w]."""
        grid = self.grid if grid is None else (int(grid[0]), int(grid[1]))
        N = self.backbone.num_tokens(grid)
        if tokens.dim() != 3 or tokens.shape[1] != N or tokens.shape[2] != self.backbone.embed_dim:
            raise ValueError(f"readout tokens: expected L1 tokens [B, {N}, {self.backbone.embed_dim}] of a "
                             f"{grid[0]}x{grid[1]} grid, got {tuple(tokens.shape)}")
        x = self.backbone.final_norm(self.backbone.run_terminal(tokens, grid))
        patches = x[:, self.backbone.num_prefix_tokens:]  # [B, h*w, C]
        return patches.transpose(1, 2).reshape(tokens.shape[0], -1, *grid)

    def forward(self, tokens: torch.Tensor, out_size: Sequence[int] | None = None,
                grid: tuple[int, int] | None = None) -> dict[str, torch.Tensor]:
        """tokens [B, N, C] -> {"depth": [B, H, W] metres, "normals": [B, 3, H, W] unit} at ``out_size`` (default
        image_size), the tasks this read-out has."""
        # tokens: [B, N, C]
        size = self.image_size if out_size is None else (int(out_size[0]), int(out_size[1]))
        x = self.patches(tokens, grid).movedim(1, -1)  # [B, h, w, C]
        out = {}
        if "depth" in self.heads:
            depth = bins_to_depth(self.heads["depth"](x), self.bin_centres)  # [B, h, w, bins] -> [B, h, w]
            out["depth"] = F.interpolate(depth[:, None], size=size, mode="bilinear", align_corners=False)[:, 0]
        if "normals" in self.heads:
            n = self.heads["normals"](x).movedim(-1, 1)  # [B, 3, h, w]
            out["normals"] = F.normalize(F.interpolate(n, size=size, mode="bilinear", align_corners=False), dim=1)
        return out

    def loss(self, outputs: Mapping[str, torch.Tensor], targets: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Each task's loss against its labels (depth [B, H, W] metres, 0 invalid; normals [B, 3, H, W], 0
        invalid) at the outputs' size, and their sum as ``loss``."""
        losses = {}
        if "depth" in outputs:
            depth = targets["depth"]
            valid = (depth > 0) & (depth <= float(self.bin_centres[-1]))
            losses["depth"] = silog_loss(outputs["depth"], depth, valid)
        if "normals" in outputs:
            losses["normals"] = angular_loss(outputs["normals"], targets["normals"])
        losses["loss"] = sum(losses.values())
        return losses

    def extra_repr(self) -> str:
        return f"tasks={self.tasks}, image_size={self.image_size}"


def param_counts(embed_dim: int, depth_bins: int = 256) -> dict[str, int]:
    """Parameters of each linear head at a backbone width, and of transformers' DPT depth head (neck + head, its
    default configuration: 4 reassembled layers, fusion width 256) at the same width, built at random init."""
    from transformers import DPTConfig, DPTForDepthEstimation  # lazy: only to count the DPT head

    counts = {"depth": embed_dim * depth_bins + depth_bins, "normals": embed_dim * 3 + 3}
    config = DPTConfig(hidden_size=embed_dim, num_hidden_layers=4, num_attention_heads=max(1, embed_dim // 64),
                       intermediate_size=4 * embed_dim, image_size=64, backbone_out_indices=[0, 1, 2, 3])
    dpt = DPTForDepthEstimation(config)
    counts["dpt_head"] = sum(p.numel() for n, p in dpt.named_parameters() if not n.startswith("dpt."))
    return counts
