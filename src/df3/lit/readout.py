"""Depth and normals: the per-patch linear read-out learns to read them out of true L1 features (what stage 1 is for
segmentation; df3.dense_readout)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import torch
import torch.nn.functional as F

from df3.data.windows import label_windows, split_windows, stitch_windows
from df3.eval.dense import DenseMetrics
from df3.lit.common import (
    FeatureCache,
    FrozenBackboneCheckpoint,
    StageModule,
    check_finite,
    encode_frames,
    export_part,
)


def target_windows(batch: Mapping, tasks, window, stride) -> dict[str, torch.Tensor]:
    """The batch's depth [B, H, W] and normals [B, 3, H, W] cut into the windows the tokens come from."""
    out = {}
    if "depth" in tasks:
        out["depth"] = label_windows(batch["depth"], window, stride)
    if "normals" in tasks:
        out["normals"] = split_windows(batch["normals"], window, stride)[0]
    return out


def stitched(outputs: Mapping[str, torch.Tensor], layout, size) -> dict[str, torch.Tensor]:
    """Per-window read-outs placed back on the image (overlaps averaged) and resized to ``size`` (the labels');
    normals renormalised. depth [B*nw, h, w] -> [B, *size]; normals [B*nw, 3, h, w] -> [B, 3, *size]."""
    out = {}
    if "depth" in outputs:
        depth = stitch_windows(outputs["depth"][:, None], layout)
        out["depth"] = F.interpolate(depth, size=size, mode="bilinear", align_corners=False)[:, 0]
    if "normals" in outputs:
        normals = stitch_windows(outputs["normals"], layout)
        out["normals"] = F.normalize(F.interpolate(normals, size=size, mode="bilinear", align_corners=False), dim=1)
    return out


class ReadoutModule(FrozenBackboneCheckpoint, StageModule):
    """Trains ``readout`` (df3.dense_readout.DenseReadout) on labelled frames' depth and normals; validates AbsRel,
    RMSE, delta1, the mean angle and the share within 11.25 degrees (df3.eval.dense).

    Args (df3.lit.build): readout: the read-out on the frozen backbone (readout group); window, stride: the
    windows over the data image; feature_cache: compute each frame's L1 features once (needs data.augment=false);
    export: also write a slim read-out checkpoint there at the end; optimizer, scheduler, config: ``StageModule``.
    """

    def __init__(self, readout, window, stride, feature_cache: bool = False, export: str | None = None, *,
                 optimizer, scheduler, config: Mapping):
        super().__init__(optimizer, scheduler, config)
        self.window, self.stride = tuple(window), tuple(stride)
        self.readout, self.backbone = readout, readout.backbone
        self.export = export
        alignment = config["data"].get("depth_alignment")  # relative pseudo-depth: aligned per sample, then scored
        self.val_metrics = torch.nn.ModuleDict({t: DenseMetrics(t, alignment=alignment) for t in readout.tasks})
        self.cache = FeatureCache() if feature_cache else None

    def encode(self, batch: Mapping) -> tuple[torch.Tensor, object]:
        # batch["frames"]: [B, 1, 3, H, W] -> L1 tokens of every window [B*nw, N, C]
        return encode_frames(self.backbone, self.cache, batch, self.window, self.stride)

    def training_step(self, batch, batch_idx):
        tokens, _ = self.encode(batch)
        targets = target_windows(batch, self.readout.tasks, self.window, self.stride)
        losses = self.readout.loss(self.readout(tokens), targets)
        check_finite(losses["loss"], self)
        B = len(tokens)
        self.log_dict({f"train/{k}": v for k, v in losses.items() if k != "loss"}, batch_size=B)
        self.log("train/loss", losses["loss"], prog_bar=True, batch_size=B)
        return losses["loss"]

    def validation_step(self, batch, batch_idx, dataloader_idx: int = 0):
        tokens, layout = self.encode(batch)
        size = tuple(batch["label"].shape[-2:])  # the labels' resolution (data.score_at)
        outputs = stitched(self.readout(tokens), layout, size)
        for task, metric in self.val_metrics.items():
            metric.update(outputs[task], batch[task])

    def on_validation_epoch_end(self):
        for task, metric in self.val_metrics.items():
            self.log_dict({f"val/{task}_{k}": v for k, v in metric.compute().items()}, prog_bar=task == "depth",
                          sync_dist=False)
            metric.reset()

    def parameters_to_train(self):
        return self.readout.heads.parameters()

    def on_train_end(self):
        if self.export and self.trainer.is_global_zero:
            export_readout(self, self.export)


def export_readout(module: ReadoutModule, path: str | Path) -> Path:
    """A read-out checkpoint without optimizer or loop state: what ``stage.readout_ckpt`` reads (the trained heads,
    the run config), written atomically, with a JSON card of how it was made."""
    return export_part(module, "readout", path, tasks=list(module.readout.tasks))
