"""The DINO-Foresight-style baseline in the same Lightning pipeline as DF³: its two training steps and its rows.

As DINO-Foresight trains it, in two steps with a checkpoint each:

1. ``stage=foresight_head`` (:class:`ForesightHeadModule`): the PCA of the multi-layer features, fitted on the first
   ``stage.pca_batches`` training batches, and the DPT head, trained with cross-entropy on the PCA-reconstructed true
   features of annotated training frames (``data.train_mode=segmentation``, the frames DF³'s task queries learn on).
   On real Cityscapes only the 20th frame of a snippet is annotated, so a head trained inside forecasting batches
   would see a label in about one draw in eighteen.
2. ``stage=foresight stage.head_ckpt=<step 1 ckpt>`` (:class:`ForesightModule`): the predictor learns the next
   frame's PCA features (smooth-L1) against step 1's PCA; the head is frozen and reads out the oracle, copy-last and
   foresight rows. Without ``stage.head_ckpt`` the PCA is fitted on forecasting batches and only feature cosine is
   reported (as DF³ without ``stage.segmenter_ckpt``).

Kept apart from :mod:`df3.baselines.foresight` so that the model (and df3-bench, which builds it) does not import
Lightning.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
import torch.nn.functional as F
from torch import nn

from df3.baselines.dpt import DenseHeads, DPTHead
from df3.baselines.foresight import FeaturePCA, image_features
from df3.data.cityscapes import IGNORE_INDEX, NUM_CLASSES
from df3.data.windows import clip_windows, label_windows, stitch_windows
from df3.eval.dense import DenseMetrics
from df3.eval.metrics import SegmentationMetrics
from df3.lit.checkpoint import HEAD_STAGE
from df3.lit.common import FrozenBackboneCheckpoint, PaperRows, StageModule, check_finite
from df3.lit.forecasting import HORIZON_OF_VAL_SET
from df3.lit.readout import stitched, target_windows

ROWS = ("oracle", "copy_last", "foresight")  # all read out by the same DPT head


def build_head(backbone, num_layers: int, dpt: Mapping | None) -> DPTHead:
    """The DPT head on ``num_layers`` layers of ``backbone`` (``stage.dpt``: its kwargs)."""
    return DPTHead(backbone.embed_dim, num_layers=num_layers, num_classes=NUM_CLASSES, patch_size=backbone.patch_size,
                   **dict(dpt or {}))


def projected(pca: FeaturePCA, feats: torch.Tensor) -> torch.Tensor:
    """What the heads read and were trained on: the features reconstructed from the PCA. feats: [M, hw, LC] ->
    [M, hw, LC]. A forecast is already a PCA reconstruction; projecting it again leaves it as it is (orthonormal
    components)."""
    return pca.inverse(pca.transform(feats))


class ForesightHeadModule(FrozenBackboneCheckpoint, StageModule):
    """Step 1: PCA + DPT head on the true (PCA-reconstructed) features of annotated frames; validates mIoU.

    Its checkpoint holds ``pca.*`` and ``head.*`` (and the run config), what ``stage.head_ckpt`` of step 2 reads.
    """

    def __init__(self, backbone, window, stride, feature_layers, pca, train_mode: str, pca_batches: int = 8,
                 dpt: Mapping | None = None, dense_tasks=(), *, optimizer, scheduler, config: Mapping):
        """backbone, window, stride, feature_layers (model.layers resolved), pca (model.pca_dim components,
        unfitted), train_mode (the data group's) come from df3.lit.build; pca_batches, dpt (DPTHead kwargs) and
        dense_tasks (depth, normals: a ``DenseHeads`` head each, trained beside segmentation's) from
        ``stage.module``."""
        super().__init__(optimizer, scheduler, config)
        if train_mode != "segmentation":
            raise ValueError(f"stage={HEAD_STAGE} trains on annotated frames: expected data.train_mode=segmentation, "
                             f"got {train_mode!r}")
        self.backbone, self.window, self.stride = backbone, tuple(window), tuple(stride)
        self.layers, self.pca = list(feature_layers), pca
        self.head = build_head(self.backbone, len(self.layers), dpt)
        self.dense_heads = DenseHeads(self.backbone, len(self.layers), dpt, dense_tasks) if dense_tasks else None
        self.grid = self.backbone.grid_size(self.window)
        self.pca_batches = int(pca_batches)
        self.val_metrics = SegmentationMetrics()
        alignment = config["data"].get("depth_alignment")
        self.dense_metrics = nn.ModuleDict({t: DenseMetrics(t, alignment=alignment) for t in dense_tasks})

    def window_features(self, batch: Mapping):
        # batch["frames"]: [B, 1, 3, H, W] (one annotated frame) -> features of every window [B*nw, hw, LC], layout
        windows, layout = clip_windows(batch["frames"], self.window, self.stride)
        return image_features(self.backbone, windows[:, 0], self.layers), layout

    def on_train_start(self) -> None:
        if bool(self.pca.fitted):  # resumed: the checkpoint carries the fitted PCA
            return
        feats = []
        for i, batch in enumerate(self.trainer.train_dataloader):
            if i >= self.pca_batches:
                break
            feats.append(self.window_features({"frames": batch["frames"].to(self.device)})[0].flatten(0, 1))
        self.pca.fit(torch.cat(feats))

    def training_step(self, batch, batch_idx):
        feats, _ = self.window_features(batch)
        labels = label_windows(batch["label"], self.window, self.stride)
        feats = projected(self.pca, feats)
        logits = self.head(feats, self.grid, self.window)
        loss = F.cross_entropy(logits, labels, ignore_index=IGNORE_INDEX)
        if self.dense_heads is not None:
            targets = target_windows(batch, self.dense_heads.tasks, self.window, self.stride)
            outputs = self.dense_heads(feats, self.grid, self.window)
            loss = loss + self.dense_heads.loss(outputs, targets)
        check_finite(loss, self)
        self.log("train/loss", loss, prog_bar=True, batch_size=len(labels))
        return loss

    def validation_step(self, batch, batch_idx, dataloader_idx: int = 0):
        feats, layout = self.window_features(batch)
        feats = projected(self.pca, feats)
        logits = stitch_windows(self.head(feats, self.grid, self.window), layout)
        self.val_metrics.update(logits, batch["label"])  # upsampled to the label's size (data.score_at)
        if self.dense_heads is not None:
            outputs = stitched(self.dense_heads(feats, self.grid, self.window), layout,
                               tuple(batch["label"].shape[-2:]))
            for task, metric in self.dense_metrics.items():
                metric.update(outputs[task], batch[task])

    def on_validation_epoch_end(self):
        m = self.val_metrics.compute()
        self.log_dict({"val/miou": m["miou"], "val/mo_miou": m["mo_miou"]}, prog_bar=True)
        self.val_metrics.reset()
        for task, metric in self.dense_metrics.items():
            self.log_dict({f"val/{task}_{k}": v for k, v in metric.compute().items()})
            metric.reset()

    def parameters_to_train(self):
        if self.dense_heads is None:
            return self.head.parameters()
        return [*self.head.parameters(), *self.dense_heads.parameters()]


class ForesightModule(FrozenBackboneCheckpoint, StageModule):
    """Step 2: trains the predictor on the forecasting data; scores its rows through step 1's frozen head.

    The predictor learns the next frame's PCA features (smooth-L1) in the PCA of ``stage.head_ckpt`` (or, without
    one, a PCA fitted on the first ``stage.pca_batches`` training batches, and then only feature cosine is scored).
    The ``fusion`` group is ignored.
    """

    def __init__(self, predictor, frozen_head, window, stride, val_sets, num_targets: int = 1, pca_batches: int = 8,
                 frozen_dense_heads=None, *, optimizer, scheduler, config: Mapping):
        """predictor (model=foresight, with step 1's PCA loaded), frozen_head (step 1's DPT head or None),
        frozen_dense_heads (step 1's depth and normal heads, or None), window, stride, val_sets and num_targets (the
        data group's) come from df3.lit.build; pca_batches from ``stage.module``."""
        super().__init__(optimizer, scheduler, config)
        if int(num_targets) != 1:
            raise ValueError(f"stage=foresight trains one-step forecasts (DINO-Foresight): set data.num_targets=1, "
                             f"got {num_targets}")
        self.window, self.stride = tuple(window), tuple(stride)
        self.forecaster, self.backbone, self.head = predictor, predictor.backbone, frozen_head
        self.dense_heads = frozen_dense_heads
        self.pca_batches = int(pca_batches)
        self.horizons = [HORIZON_OF_VAL_SET[v] for v in val_sets if v in HORIZON_OF_VAL_SET]
        self.paper_rows = PaperRows(self.horizons, ROWS, scored=self.head is not None,
                                    dense_tasks=() if frozen_dense_heads is None else frozen_dense_heads.tasks,
                                    depth_alignment=config["data"].get("depth_alignment"))
        self.rows: list[dict] = []
        self.dense_differences: list[dict] = []  # PaperRows.compute_dense of the last validation epoch

    def train(self, mode: bool = True):
        super().train(mode)
        for frozen in (self.head, self.dense_heads):
            if frozen is not None:
                frozen.eval()  # step 1 is done: its batch norm statistics stay as trained
        return self

    # --- features ----------------------------------------------------------------------------------------
    def clip_features(self, frames: torch.Tensor):
        # frames: [B, T, 3, H, W] -> multi-layer features of every window [B*nw, T, hw, 4C] and the layout
        windows, layout = clip_windows(frames, self.window, self.stride)
        return self.forecaster.features(windows), layout

    def segment(self, feats: torch.Tensor, layout) -> torch.Tensor:
        # feats: [B*nw, hw, 4C], PCA-projected (``projected``) -> logits [B, K, H, W]
        return stitch_windows(self.head(feats, self.forecaster.grid, self.window), layout)

    def on_train_start(self) -> None:
        if bool(self.forecaster.pca.fitted):  # step 1's PCA, or resumed: the checkpoint carries the fitted PCA
            return
        feats = []
        for i, batch in enumerate(self.trainer.train_dataloader):
            if i >= self.pca_batches:
                break
            frames = torch.cat([batch["frames"], batch["target_frames"]], 1).to(self.device)
            feats.append(self.clip_features(frames)[0].flatten(0, 2))
        self.forecaster.fit_pca(torch.cat(feats))

    # --- training ----------------------------------------------------------------------------------------
    def training_step(self, batch, batch_idx):
        context, _ = self.clip_features(batch["frames"])  # [B', T, hw, 4C]
        target = self.clip_features(batch["target_frames"][:, -1:])[0][:, 0]  # [B', hw, 4C]
        loss = self.forecaster.loss(self.forecaster(context), target)
        check_finite(loss, self)
        self.log("train/loss", loss, prog_bar=True, batch_size=context.shape[0])
        return loss

    # --- validation: the rows ----------------------------------------------------------------------------
    def validation_step(self, batch, batch_idx, dataloader_idx: int = 0):
        horizon = self.horizons[dataloader_idx]
        context, layout = self.clip_features(batch["frames"])
        target = self.clip_features(batch["target_frames"][:, -1:])[0][:, 0]
        steps = batch["target_frames"].shape[1]
        feats = {"oracle": target, "copy_last": context[:, -1],
                 "foresight": self.forecaster.rollout(context, steps)[:, -1]}
        bsz = batch["frames"].shape[0]
        for method, f in feats.items():
            if method != "oracle":
                cos = F.cosine_similarity(f, target, dim=-1).mean()
                self.paper_rows.update_cosine(horizon, method, cos, bsz)
            if self.head is None and self.dense_heads is None:
                continue
            f = projected(self.forecaster.pca, f)  # once, for every head
            if self.head is not None:
                self.paper_rows.update_segmentation(horizon, method, self.segment(f, layout), batch["label"])
            if self.dense_heads is not None:
                missing = [t for t in self.dense_heads.tasks if t not in batch]
                if missing:
                    raise ValueError(f"stage.head_ckpt has {list(self.dense_heads.tasks)} heads, but the batches carry "
                                     f"no {missing}: set data.targets={list(self.dense_heads.tasks)}")
                outputs = stitched(self.dense_heads(f, self.forecaster.grid, self.window), layout,
                                   tuple(batch["label"].shape[-2:]))
                for task in self.dense_heads.tasks:
                    self.paper_rows.update_dense(horizon, method, task, outputs[task], batch[task])

    def on_validation_epoch_end(self):
        self.rows = self.paper_rows.compute(self, prog_bar_method="foresight")
        if self.dense_heads is not None:
            self.paper_rows.compute_dense(self.rows)
            self.dense_differences = self.paper_rows.dense_differences

    def parameters_to_train(self):
        return self.forecaster.parameters()
