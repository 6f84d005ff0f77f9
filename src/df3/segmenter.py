"""EoMT-style task queries: semantic segmentation read out of any L1 tokens by the frozen terminal blocks.

The paper (Sec. "DF³ Pipeline") follows EoMT (Kerssies et al., CVPR 2025): learnable ``task_queries`` are
concatenated with L1 tokens and run through the same frozen terminal blocks; a class head and a mask head read
the queries out. The L1 tokens may be the true features of a frame (oracle), the last context frame
(copy-last) or a forecast (DF³, DINO-Foresight-style): the segmenter only sees a ``[B, N, C]`` tensor,
so one trained segmenter scores all of them.

Sequence inside the terminal blocks: ``[task_queries (Q) | prefix tokens | patch tokens row-major h*w]``.
Attention is joint (patches attend to the queries too, as in EoMT); task queries carry no position (RoPE cell
-1, no absolute position embedding), the L1 tokens keep theirs.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
import torch.distributed as dist
import torch.nn.functional as F
from timm.layers import LayerNorm2d
from torch import nn

from df3.attention import block_forward
from df3.backbone import FrozenViT
from df3.data.cityscapes import IGNORE_INDEX, NUM_CLASSES
from df3.data.windows import split_windows, stitch_windows


class ScaleBlock(nn.Module):
    """EoMT's 2x upscaling block: ConvTranspose2d 2x, GELU, depthwise 3x3 conv, LayerNorm2d."""

    def __init__(self, dim: int):
        super().__init__()
        self.conv1 = nn.ConvTranspose2d(dim, dim, kernel_size=2, stride=2)
        self.act = nn.GELU()
        self.conv2 = nn.Conv2d(dim, dim, kernel_size=3, padding=1, groups=dim, bias=False)
        self.norm = LayerNorm2d(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # x: [B, C, h, w] -> [B, C, 2h, 2w]
        return self.norm(self.conv2(self.act(self.conv1(x))))


def eomt_annealing_windows(num_blocks: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """EoMT's staggered schedule as fractions of training, cut into ``num_blocks + 2`` equal parts: block i
    anneals over part i+1 (its configs: COCO starts 14782, 29564, ... of 88.7k steps; ADE20K 6520, ...)."""
    parts = num_blocks + 2
    return tuple((i + 1) / parts for i in range(num_blocks)), tuple(
        (i + 2) / parts for i in range(num_blocks)
    )


def semantic_targets(labels: torch.Tensor, num_classes: int, ignore_index: int = IGNORE_INDEX) -> list[dict]:
    """Semantic labels -> one binary mask target per class present, as EoMT builds them for semantic seg.

    labels: [B, H, W] trainIds -> per image ``dict(masks=[n, H, W] bool, labels=[n] long)``; ignored pixels
    are negatives of every mask (as in EoMT / Mask2Former). An all-ignore image gets zero targets.
    """
    if labels.dim() != 3:
        raise ValueError(f"labels must be [B, H, W] trainIds, got shape {tuple(labels.shape)}")
    targets = []
    for label in labels:
        classes = torch.unique(label)
        classes = classes[classes != ignore_index]
        bad = classes[(classes < 0) | (classes >= num_classes)]
        if bad.numel():
            raise ValueError(
                f"labels contain class ids {bad.tolist()}; expected 0..{num_classes - 1} or "
                f"ignore_index={ignore_index}"
            )
        targets.append(dict(masks=label[None] == classes[:, None, None], labels=classes.long()))
    return targets


class MaskClassificationLoss(nn.Module):
    """Mask2Former's mask-classification loss with Hungarian matching, summed over every block's prediction.

    Source: transformers' Mask2Former matcher + loss terms; EoMT's DDP mask count and per-block weighted sum.

    Images whose labels are all ``ignore_index`` are left out of the loss (they carry no supervision).
    """

    def __init__(
        self,
        num_classes: int = NUM_CLASSES,
        num_points: int = 12544,
        oversample_ratio: float = 3.0,
        importance_sample_ratio: float = 0.75,
        class_weight: float = 2.0,
        mask_weight: float = 5.0,
        dice_weight: float = 5.0,
        no_object_weight: float = 0.1,
        ignore_index: int = IGNORE_INDEX,
    ):
        super().__init__()
        from transformers import Mask2FormerConfig
        from transformers.models.mask2former.modeling_mask2former import Mask2FormerLoss

        if num_points < 1 or not 0.0 <= importance_sample_ratio <= 1.0 or oversample_ratio < 1.0:
            raise ValueError(
                f"loss: num_points={num_points} (>= 1), importance_sample_ratio="
                f"{importance_sample_ratio} (in [0, 1]), oversample_ratio={oversample_ratio} (>= 1)"
            )
        config = Mask2FormerConfig(
            num_labels=num_classes, no_object_weight=no_object_weight, class_weight=class_weight,
            mask_weight=mask_weight, dice_weight=dice_weight, train_num_points=num_points,
            oversample_ratio=oversample_ratio, importance_sample_ratio=importance_sample_ratio,
        )  # fmt: skip
        self.num_classes, self.ignore_index = num_classes, ignore_index
        self.weights = {
            "loss_cross_entropy": class_weight,
            "loss_mask": mask_weight,
            "loss_dice": dice_weight,
        }
        self.m2f = Mask2FormerLoss(config, weight_dict=self.weights)
        # the no-object weight comes from the config, never from a checkpoint
        self.m2f.register_buffer("empty_weight", self.m2f.empty_weight, persistent=False)

    def _num_masks(self, targets: list[dict], device) -> torch.Tensor:
        """Masks per rank, averaged over DDP ranks (every rank calls all_reduce, even with no masks)."""
        n = torch.tensor(float(sum(len(t["labels"]) for t in targets)), device=device)
        if dist.is_available() and dist.is_initialized():
            dist.all_reduce(n)
            n = n / dist.get_world_size()
        return n.clamp(min=1.0)

    def forward(
        self, outputs: Mapping[str, Sequence[torch.Tensor]], labels: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """outputs: ``EoMTSegmenter.forward``'s dict (lists over blocks); labels: [B, H, W] trainIds.

        Returns ``loss`` (weighted sum over blocks and terms) and each unweighted term; the final block's
        terms have no suffix, intermediate ones ``_block_{i}``.
        """
        mask_list, class_list = outputs["mask_logits"], outputs["class_logits"]
        targets = semantic_targets(labels, self.num_classes, self.ignore_index)
        keep = [i for i, t in enumerate(targets) if len(t["labels"])]
        num_masks = self._num_masks(targets, labels.device)
        losses: dict[str, torch.Tensor] = {}
        total = 0.0
        for b, (mask_logits, class_logits) in enumerate(zip(mask_list, class_list)):
            suffix = "" if b == len(mask_list) - 1 else f"_block_{b}"
            if keep:
                m, c = mask_logits[keep], class_logits[keep]
                mask_labels = [targets[i]["masks"].to(m.dtype) for i in keep]
                class_labels = [targets[i]["labels"] for i in keep]
                indices = self.m2f.matcher(m, c, mask_labels, class_labels)
                terms = {**self.m2f.loss_masks(m, mask_labels, indices, num_masks),
                         **self.m2f.loss_labels(c, class_labels, indices)}  # fmt: skip
            else:  # nothing labelled on this rank: a zero that still reaches every output (for DDP)
                zero = mask_logits.sum() * 0.0 + class_logits.sum() * 0.0
                terms = {k: zero for k in self.weights}
            for key, value in terms.items():
                losses[key + suffix] = value.detach()
                total = total + self.weights[key] * value
        losses["loss"] = total
        return losses


class EoMTSegmenter(nn.Module):
    """Task queries + EoMT heads on the frozen terminal blocks of ``backbone``.

    Args:
        backbone: the frozen ViT (its terminal blocks, final norm and RoPE are used; it never trains).
        image_size: (H, W) the segmenter sees: token grid of ``forward``, sliding window of ``segment``.
        num_classes: K semantic classes (the class head predicts K + 1, the last being "no object").
        num_queries: number of task queries Q.
        num_upscale_blocks: 2x ScaleBlocks from the patch grid to the mask resolution; default
            ``max(1, int(log2(patch_size)) - 2)`` (EoMT's rule: 1/4 of the input for patch 16).
        masked_attn: EoMT's masked attention with annealing (intermediate predictions restrict query->patch
            attention in every terminal block; used only while training, with per-block probability).
        mask_annealing_start, mask_annealing_end: per terminal block, the fractions of training between which
            its masking probability falls from 1 to 0 (default: EoMT's staggered ``eomt_annealing_windows``).
        poly_power: exponent of the polynomial decay (EoMT: 0.9).
        loss: a ``MaskClassificationLoss`` (or its kwargs); default: EoMT's, built on the first ``loss`` call.
    """

    def __init__(
        self,
        backbone: FrozenViT,
        image_size: Sequence[int],
        num_classes: int = NUM_CLASSES,
        num_queries: int = 100,
        num_upscale_blocks: int | None = None,
        masked_attn: bool = True,
        mask_annealing_start: Sequence[float] | None = None,
        mask_annealing_end: Sequence[float] | None = None,
        poly_power: float = 0.9,
        loss: MaskClassificationLoss | Mapping | None = None,
    ):
        super().__init__()
        if len(image_size) != 2:
            raise ValueError(f"segmenter.image_size={image_size!r}; expected (H, W)")
        if num_classes < 1 or num_queries < 1:
            raise ValueError(f"segmenter.num_classes={num_classes}, num_queries={num_queries}; expected >= 1")
        self.backbone = backbone
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.grid = backbone.grid_size(self.image_size)
        self.num_classes, self.num_queries = num_classes, num_queries
        self.masked_attn = bool(masked_attn)
        C = backbone.embed_dim

        self.task_queries = nn.Parameter(torch.randn(num_queries, C))
        self.class_head = nn.Linear(C, num_classes + 1)
        self.mask_head = nn.Sequential(
            nn.Linear(C, C), nn.GELU(), nn.Linear(C, C), nn.GELU(), nn.Linear(C, C)
        )
        if num_upscale_blocks is None:
            num_upscale_blocks = max(1, int(math.log2(backbone.patch_size)) - 2)
        if num_upscale_blocks < 0:
            raise ValueError(f"segmenter.num_upscale_blocks={num_upscale_blocks}; expected >= 0")
        self.upscale = nn.Sequential(*[ScaleBlock(C) for _ in range(num_upscale_blocks)])

        K = len(backbone.terminal_blocks)
        starts, ends = eomt_annealing_windows(K)
        starts = tuple(
            float(s) for s in (mask_annealing_start if mask_annealing_start is not None else starts)
        )
        ends = tuple(float(e) for e in (mask_annealing_end if mask_annealing_end is not None else ends))
        if len(starts) != K or len(ends) != K or any(not 0.0 <= s < e <= 1.0 for s, e in zip(starts, ends)):
            raise ValueError(
                f"segmenter.mask_annealing_start={list(starts)}, mask_annealing_end={list(ends)}: "
                f"expected {K} values each (one per terminal block) with 0 <= start < end <= 1"
            )
        self.mask_annealing_start, self.mask_annealing_end, self.poly_power = starts, ends, float(poly_power)
        # Python floats, not a buffer: whether a block masks is decided without reading tensor data (meta).
        self.attn_mask_probs: tuple[float, ...] = (1.0,) * K

        if isinstance(loss, Mapping):
            loss = MaskClassificationLoss(**{"num_classes": num_classes, **loss})
        if loss is not None and loss.num_classes != num_classes:
            raise ValueError(
                f"segmenter.loss.num_classes={loss.num_classes} but segmenter.num_classes={num_classes}"
            )
        # loss=None: a default one is built on the first ``loss`` call, so inference never imports it
        self.criterion: MaskClassificationLoss | None = loss

    # --- masked-attention annealing ----------------------------------------------------------------------
    def set_mask_annealing(self, progress: float) -> None:
        """Set each terminal block's masking probability for training ``progress`` (0 = start, 1 = end)."""
        p = float(progress)
        probs = []
        for s, e in zip(self.mask_annealing_start, self.mask_annealing_end):
            if p >= 1.0 or p >= e:
                probs.append(0.0)
            elif p < s:
                probs.append(1.0)
            else:
                probs.append((1.0 - (p - s) / (e - s)) ** self.poly_power)
        self.attn_mask_probs = tuple(probs)

    def _masking(self, block_index: int) -> bool:
        return self.masked_attn and self.training and self.attn_mask_probs[block_index] > 0.0

    def attention_mask(
        self, mask_logits: torch.Tensor, grid: tuple[int, int], prob: float = 1.0
    ) -> torch.Tensor:
        """EoMT's masked attention: a query attends to the patches of its predicted mask (logit > 0 on the
        patch grid) and to every query and prefix token; with probability ``1 - prob`` a query is left
        unmasked. Other rows attend everywhere.

        mask_logits: [B, Q, h', w'] -> bool [B, 1, S, S], S = Q + n_prefix + h*w (True = may attend).
        """
        B, Q = mask_logits.shape[:2]
        n_pre, hw = self.backbone.num_prefix_tokens, grid[0] * grid[1]
        S = Q + n_pre + hw
        on_grid = F.interpolate(mask_logits.detach(), size=grid, mode="bilinear")  # [B, Q, h, w]
        inside = (on_grid > 0).flatten(2)  # [B, Q, h*w]
        if prob < 1.0:
            inside = inside | (torch.rand(B, Q, 1, device=mask_logits.device) > prob)
        dev = mask_logits.device
        query_rows = torch.cat([torch.ones(B, Q, Q + n_pre, dtype=torch.bool, device=dev), inside], 2)
        other_rows = torch.ones(B, S - Q, S, dtype=torch.bool, device=dev)
        return torch.cat([query_rows, other_rows], 1)[:, None]

    # --- heads ---------------------------------------------------------------------------------------------
    def _predict(self, x: torch.Tensor, grid: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
        # x: [B, Q + N, C] block states -> mask logits [B, Q, h', w'], class logits [B, Q, K + 1]
        x = self.backbone.final_norm(x)
        q = x[:, : self.num_queries]
        patches = x[:, self.num_queries + self.backbone.num_prefix_tokens :]
        patches = patches.transpose(1, 2).reshape(x.shape[0], -1, *grid)  # [B, C, h, w]
        mask_logits = torch.einsum("bqc,bchw->bqhw", self.mask_head(q), self.upscale(patches))
        return mask_logits, self.class_head(q)

    def _check_tokens(self, tokens: torch.Tensor, grid: tuple[int, int]) -> None:
        N, C = self.backbone.num_tokens(grid), self.backbone.embed_dim
        if tokens.dim() != 3 or tokens.shape[1] != N or tokens.shape[2] != C:
            raise ValueError(
                f"segmenter tokens: expected L1 tokens [B, {N}, {C}] (n_prefix="
                f"{self.backbone.num_prefix_tokens} + grid {grid[0]}x{grid[1]}), got {tuple(tokens.shape)}"
            )

    def _run(self, tokens: torch.Tensor, grid: tuple[int, int] | None, all_blocks: bool):
        # tokens: [B, N, C] -> lists of mask logits [B, Q, h', w'] and class logits [B, Q, K + 1]
        grid = self.grid if grid is None else (int(grid[0]), int(grid[1]))
        self._check_tokens(tokens, grid)
        B = tokens.shape[0]
        queries = self.task_queries.to(tokens.dtype)[None].expand(B, -1, -1)
        x = torch.cat([queries, tokens], 1)  # [B, Q + N, C]
        query_cells = torch.full((self.num_queries,), -1, dtype=torch.long, device=tokens.device)
        positions = torch.cat([query_cells, self.backbone.positions(grid, device=tokens.device)])
        rope = self.backbone.rope(positions, grid)
        masks, classes = [], []
        for i, blk in enumerate(self.backbone.terminal_blocks):
            attn_mask = None
            if self._masking(i) or (all_blocks and self.masked_attn):
                mask_logits, class_logits = self._predict(x, grid)
                masks.append(mask_logits)
                classes.append(class_logits)
                if self._masking(i):
                    attn_mask = self.attention_mask(mask_logits, grid, self.attn_mask_probs[i])
            x = block_forward(blk, x, rope, attn_mask)
        mask_logits, class_logits = self._predict(x, grid)
        return masks + [mask_logits], classes + [class_logits]

    def forward(
        self, tokens: torch.Tensor, grid: tuple[int, int] | None = None
    ) -> dict[str, list[torch.Tensor]]:
        """Mask and class logits of each prediction (per terminal block with masked attention, then final).

        tokens: [B, N, C] L1 tokens (true, copied or forecast) of a ``grid`` (default: ``image_size``'s) ->
        ``dict(mask_logits=[[B, Q, h', w']], class_logits=[[B, Q, K + 1]])``; the last entry is the final one.
        """
        # tokens: [B, N, C]
        masks, classes = self._run(tokens, grid, all_blocks=True)
        return dict(mask_logits=masks, class_logits=classes)

    def loss(
        self, outputs: Mapping[str, Sequence[torch.Tensor]], labels: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """Deep-supervised mask-classification loss of ``forward``'s outputs against labels [B, H, W]."""
        if self.criterion is None:
            self.criterion = MaskClassificationLoss(num_classes=self.num_classes).to(labels.device)
        return self.criterion(outputs, labels)

    # --- inference -----------------------------------------------------------------------------------------
    @staticmethod
    def semantic_from_predictions(mask_logits: torch.Tensor, class_logits: torch.Tensor) -> torch.Tensor:
        """EoMT's semantic inference: sum over queries of class probabilities (no "no object") x sigmoid mask.

        mask_logits: [B, Q, h', w'], class_logits: [B, Q, K + 1] -> class scores [B, K, h', w'].
        """
        return torch.einsum("bqhw,bqk->bkhw", mask_logits.sigmoid(), class_logits.softmax(-1)[..., :-1])

    def semantic_logits(
        self, tokens: torch.Tensor, out_size: Sequence[int] | None = None, grid: tuple[int, int] | None = None
    ) -> torch.Tensor:
        """Per-pixel class scores of the final prediction, bilinearly resized to ``out_size`` (or image_size).

        tokens: [B, N, C] -> [B, K, H, W]. Only the final prediction is computed unless masking is active.
        """
        # tokens: [B, N, C]
        masks, classes = self._run(tokens, grid, all_blocks=False)
        scores = self.semantic_from_predictions(masks[-1], classes[-1])
        size = self.image_size if out_size is None else (int(out_size[0]), int(out_size[1]))
        return F.interpolate(scores, size=size, mode="bilinear", align_corners=False)

    @torch.no_grad()
    def segment_logits(
        self, images: torch.Tensor, window: Sequence[int] | None = None, stride: Sequence[int] | None = None
    ) -> torch.Tensor:
        """Encode normalised images with the backbone and score them window by window (``df3.data.windows``).

        images: [B, 3, H, W] -> [B, K, H, W]; window defaults to ``image_size``, stride to the window.
        Inference: call in eval mode (in train mode the masked-attention schedule would apply).
        """
        # images: [B, 3, H, W]
        window = self.image_size if window is None else (int(window[0]), int(window[1]))
        crops, layout = split_windows(images, window, stride)  # [B * nw, 3, h, w]
        tokens = self.backbone.encode(crops)
        scores = self.semantic_logits(tokens, window, grid=self.backbone.grid_size(window))
        return stitch_windows(scores, layout)

    @torch.no_grad()
    def segment(
        self, images: torch.Tensor, window: Sequence[int] | None = None, stride: Sequence[int] | None = None
    ) -> torch.Tensor:
        """Class map [B, H, W] (argmax of ``segment_logits``)."""
        return self.segment_logits(images, window, stride).argmax(1)

    def extra_repr(self) -> str:
        return (
            f"num_queries={self.num_queries}, num_classes={self.num_classes}, image_size={self.image_size}, "
            f"masked_attn={self.masked_attn}, attn_mask_probs={self.attn_mask_probs}"
        )
