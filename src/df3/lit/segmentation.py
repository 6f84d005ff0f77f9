"""Stage 1: EoMT-style task queries learn to read semantic segmentation out of true L1 features."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch

from df3.data.windows import label_windows, stitch_windows
from df3.eval.metrics import SegmentationMetrics
from df3.lit.common import (
    FeatureCache,
    FrozenBackboneCheckpoint,
    StageModule,
    check_finite,
    encode_frames,
    export_part,
)


class SegmentationModule(FrozenBackboneCheckpoint, StageModule):
    """Trains ``segmenter`` (task queries + heads) on annotated frames; validates mIoU / MO-mIoU.

    Args (df3.lit.build): segmenter: the EoMT-style segmenter on the frozen backbone (segmenter group); window,
    stride: the windows over the data image; feature_cache: compute each frame's L1 features once (needs
    data.augment=false); export: also write a slim stage-1 checkpoint there at the end; optimizer, scheduler,
    config: ``StageModule``.
    """

    def __init__(self, segmenter, window, stride, feature_cache: bool = False, export: str | None = None, *,
                 optimizer, scheduler, config: Mapping):
        super().__init__(optimizer, scheduler, config)
        self.window, self.stride = tuple(window), tuple(stride)
        self.segmenter, self.backbone = segmenter, segmenter.backbone
        self.export = export
        self.val_metrics = SegmentationMetrics()
        self.cache = FeatureCache() if feature_cache else None

    def encode(self, batch: Mapping) -> tuple[torch.Tensor, object]:
        # batch["frames"]: [B, 1, 3, H, W] -> L1 tokens of every window [B*nw, N, C]
        return encode_frames(self.backbone, self.cache, batch, self.window, self.stride)

    def training_step(self, batch, batch_idx):
        self.segmenter.set_mask_annealing(self.global_step / max(1, self.trainer.estimated_stepping_batches))
        tokens, _ = self.encode(batch)
        labels = label_windows(batch["label"], self.window, self.stride)
        losses = self.segmenter.loss(self.segmenter(tokens), labels)
        check_finite(losses["loss"], self)
        self.log_dict({f"train/{k}": v for k, v in losses.items() if k != "loss"}, batch_size=len(labels))
        self.log("train/loss", losses["loss"], prog_bar=True, batch_size=len(labels))
        return losses["loss"]

    def validation_step(self, batch, batch_idx, dataloader_idx: int = 0):
        tokens, layout = self.encode(batch)
        logits = stitch_windows(self.segmenter.semantic_logits(tokens, self.window), layout)
        self.val_metrics.update(logits, batch["label"])  # upsampled to the label's size (data.score_at)

    def on_validation_epoch_end(self):
        m = self.val_metrics.compute()
        self.log_dict({"val/miou": m["miou"], "val/mo_miou": m["mo_miou"], "val/pixel_acc": m["pixel_acc"]},
                      prog_bar=True, sync_dist=False)
        for name, iou in m["per_class"].items():
            if iou == iou:  # not NaN: the class occurs
                self.log(f"val_class/{name}", iou)
        self.val_metrics.reset()

    def parameters_to_train(self):
        return self.segmenter.parameters()

    def on_train_end(self):
        if self.export and self.trainer.is_global_zero:
            export_segmenter(self, self.export)


def export_segmenter(module: SegmentationModule, path: str | Path) -> Path:
    """A stage-1 checkpoint without optimizer or loop state: what ``stage.segmenter_ckpt`` reads (the trained
    task queries and heads, the run config), written atomically, with a JSON card of how it was made."""
    return export_part(module, "segmenter", path)
