"""The DPT head DINO-Foresight reads segmentation out of (multi-layer) ViT features with, and its depth and normal
heads (``DenseHeads``).

Ranftl et al., "Vision Transformers for Dense Prediction" (2021), in the Depth Anything form DINO-Foresight's
code imports: per layer a 1x1 projection and a reassemble to 4x, 2x, 1x, 1/2x of the patch grid; 3x3 convs to
``features`` channels; four fusion blocks (residual conv units, x2 bilinear upsampling) from coarse to fine. The
segmentation output here is a 3x3 conv + BN + ReLU + 1x1 classifier at 8x the patch grid, upsampled bilinearly
to the label size (DINO-Foresight upsamples its logits bicubically).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from df3.data.depth_normals import DENSE_TARGETS, DEPTH_CAP_M
from df3.dense_readout import angular_loss, bins_to_depth, silog_loss

REASSEMBLE_SCALES = (4.0, 2.0, 1.0, 0.5)  # per layer, shallow to deep


def _reassemble(channels: int, scale: float) -> nn.Module:
    if scale > 1:
        k = int(scale)
        return nn.ConvTranspose2d(channels, channels, kernel_size=k, stride=k)
    if scale == 1:
        return nn.Identity()
    return nn.Conv2d(channels, channels, kernel_size=3, stride=int(1 / scale), padding=1)


class ResidualConvUnit(nn.Module):
    def __init__(self, features: int):
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(F.relu(self.conv1(F.relu(x))))


class FusionBlock(nn.Module):
    """Add the (refined) skip to the coarser path, refine, upsample to ``size`` (or x2), 1x1 conv."""

    def __init__(self, features: int):
        super().__init__()
        self.skip = ResidualConvUnit(features)
        self.refine = ResidualConvUnit(features)
        self.out_conv = nn.Conv2d(features, features, 1)

    def forward(self, path: torch.Tensor, skip: torch.Tensor | None = None, size=None) -> torch.Tensor:
        if skip is not None:
            path = path + self.skip(skip)
        path = self.refine(path)
        if size is None:
            path = F.interpolate(path, scale_factor=2, mode="bilinear", align_corners=True)
        else:
            path = F.interpolate(path, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(path)


class DPTHead(nn.Module):
    """Per-pixel class logits from the features of four ViT layers of one frame.

    Args:
        in_dim: channels of one layer's features (the ViT width C).
        num_layers: layers taken (four: one per reassemble scale).
        features: channels of the fusion path; out_channels: per-layer projection widths.
        num_classes: logits per pixel; patch_size: the ViT's, for the default output size.
    """

    def __init__(self, in_dim: int, num_layers: int = 4, features: int = 256,
                 out_channels: Sequence[int] = (128, 256, 512, 512), num_classes: int = 19, patch_size: int = 16):
        super().__init__()
        out_channels = tuple(int(c) for c in out_channels)
        if num_layers != len(REASSEMBLE_SCALES) or len(out_channels) != num_layers:
            raise ValueError(f"dpt num_layers={num_layers}, out_channels={list(out_channels)}: the DPT head takes "
                             f"{len(REASSEMBLE_SCALES)} layers (one per reassemble scale {REASSEMBLE_SCALES}) and "
                             "one out_channels entry per layer")
        self.in_dim, self.num_layers, self.patch_size = in_dim, num_layers, patch_size
        self.project = nn.ModuleList(nn.Conv2d(in_dim, c, 1) for c in out_channels)
        self.reassemble = nn.ModuleList(_reassemble(c, s) for c, s in zip(out_channels, REASSEMBLE_SCALES))
        self.to_features = nn.ModuleList(nn.Conv2d(c, features, 3, padding=1, bias=False) for c in out_channels)
        self.fusion = nn.ModuleList(FusionBlock(features) for _ in out_channels)
        self.classifier = nn.Sequential(nn.Conv2d(features, features, 3, padding=1), nn.BatchNorm2d(features),
                                        nn.ReLU(), nn.Conv2d(features, num_classes, 1))

    def forward(self, feats: torch.Tensor | Sequence[torch.Tensor], grid: tuple[int, int],
                out_size: tuple[int, int] | None = None) -> torch.Tensor:
        """feats: [B, hw, num_layers*C] (concatenated, shallow first) or a list of [B, hw, C] -> [B, K, H, W]."""
        if isinstance(feats, torch.Tensor):
            feats = feats.split(self.in_dim, -1)
        if len(feats) != self.num_layers:
            raise ValueError(f"DPTHead expects {self.num_layers} layers of {self.in_dim} channels, got {len(feats)}")
        h, w = grid
        maps = []
        for f, proj, resize, conv in zip(feats, self.project, self.reassemble, self.to_features):
            x = f.transpose(1, 2).reshape(f.shape[0], self.in_dim, h, w)  # [B, C, h, w]
            maps.append(conv(resize(proj(x))))
        l1, l2, l3, l4 = maps  # 4x, 2x, 1x, 1/2x of the grid
        path = self.fusion[3](l4, size=l3.shape[-2:])
        path = self.fusion[2](path, l3, size=l2.shape[-2:])
        path = self.fusion[1](path, l2, size=l1.shape[-2:])
        path = self.fusion[0](path, l1)  # -> 8x the grid
        logits = self.classifier(path)
        size = tuple(out_size) if out_size is not None else (h * self.patch_size, w * self.patch_size)
        return F.interpolate(logits, size=size, mode="bilinear", align_corners=False)


DEPTH_BINS, MIN_DEPTH_M = 256, 0.5  # the depth head's bins, as df3's read-out's (conf/readout/linear.yaml)


class DenseHeads(nn.Module):
    """DINO-Foresight's depth and normal heads: one DPT head per task on the same multi-layer features as the
    segmentation head. Depth: classification over ``DEPTH_BINS`` bins from ``MIN_DEPTH_M`` to the depth cap, read
    as their softmax-weighted mean (``bins_to_depth``); normals: three channels, normalised. Trained with the losses
    of df3's read-out (SiLog, the angle)."""

    def __init__(self, backbone, num_layers: int, dpt: Mapping | None, tasks):
        """backbone: the ViT (its width and patch size); num_layers: layers of the features; dpt: ``DPTHead``
        kwargs (``stage.dpt``); tasks: some of ``DENSE_TARGETS``."""
        super().__init__()
        unknown = sorted(set(tasks) - set(DENSE_TARGETS))
        if unknown:
            raise ValueError(f"stage.dense_tasks={list(tasks)}: expected some of {list(DENSE_TARGETS)}")
        self.tasks = tuple(t for t in DENSE_TARGETS if t in tasks)
        channels = {"depth": DEPTH_BINS, "normals": 3}
        self.heads = nn.ModuleDict({t: DPTHead(backbone.embed_dim, num_layers=num_layers, num_classes=channels[t],
                                               patch_size=backbone.patch_size, **dict(dpt or {})) for t in self.tasks})
        self.register_buffer("bin_centres", torch.linspace(MIN_DEPTH_M, DEPTH_CAP_M, DEPTH_BINS), persistent=False)

    def forward(self, feats: torch.Tensor, grid, size) -> dict[str, torch.Tensor]:
        """feats [M, hw, LC] (PCA-reconstructed) -> {"depth": [M, H, W] m, "normals": [M, 3, H, W] unit}."""
        out = {}
        if "depth" in self.heads:
            out["depth"] = bins_to_depth(self.heads["depth"](feats, grid, size), self.bin_centres, dim=1)
        if "normals" in self.heads:
            out["normals"] = F.normalize(self.heads["normals"](feats, grid, size), dim=1)
        return out

    def loss(self, outputs: Mapping[str, torch.Tensor], targets: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """The sum of the tasks' losses: SiLog on the valid depth pixels, the angle on the valid normals."""
        total = 0.0
        if "depth" in outputs:
            depth = targets["depth"]
            total = total + silog_loss(outputs["depth"], depth, (depth > 0) & (depth <= DEPTH_CAP_M))
        if "normals" in outputs:
            total = total + angular_loss(outputs["normals"], targets["normals"])
        return total
