"""The DINO-Foresight-style baseline in the same Lightning pipeline as DF³: training and its accuracy rows.

Kept apart from :mod:`df3.baselines.foresight` so that the model (and df3-bench, which builds it) does not import
Lightning. Run with ``df3-train stage=forecasting model=foresight stage.module=df3.baselines.foresight_module.
ForesightModule stage.monitor=val/short/foresight/miou``.
"""

from __future__ import annotations

from collections.abc import Mapping

import hydra
import lightning as L
import torch
import torch.nn.functional as F

from df3.baselines.dpt import DPTHead
from df3.baselines.foresight import ForesightForecaster
from df3.data.cityscapes import IGNORE_INDEX, NUM_CLASSES
from df3.lit.common import (
    FrozenBackboneCheckpoint,
    PaperRows,
    check_finite,
    clip_windows,
    label_windows,
    paper_optimizer,
    plain,
    stitch,
)
from df3.lit.forecasting import HORIZON_OF_VAL_SET

ROWS = ("oracle", "copy_last", "foresight")  # all read out by the same DPT head


class ForesightModule(FrozenBackboneCheckpoint, L.LightningModule):
    """Trains the baseline on the forecasting data and scores its rows (oracle, copy-last, foresight).

    As DINO-Foresight: the DPT head learns segmentation from the *true* features (here of each batch's target
    frame, cross-entropy), the predictor learns the next frame's PCA features (smooth-L1); no gradient crosses
    between them. The PCA is fitted on the first ``stage.pca_batches`` training batches before the first step.
    The ``fusion`` group is ignored; ``+stage.dpt={...}`` sets the head, ``+stage.pca_batches=N`` the PCA sample.
    """

    def __init__(self, cfg: Mapping):
        super().__init__()
        cfg = plain(cfg)
        if int(cfg["data"].get("num_targets", 1)) != 1:
            raise ValueError(f"stage=foresight trains one-step forecasts (DINO-Foresight): set data.num_targets=1, "
                             f"got {cfg['data']['num_targets']}")
        self.init_stage(cfg)
        self.forecaster = hydra.utils.instantiate(cfg["model"], backbone=self.backbone, image_size=self.window,
                                                  _convert_="all")
        if not isinstance(self.forecaster, ForesightForecaster):
            raise TypeError(f"ForesightModule needs model=foresight; model._target_ built {type(self.forecaster)}")
        self.head = DPTHead(self.backbone.embed_dim, num_layers=len(self.forecaster.layers), num_classes=NUM_CLASSES,
                            patch_size=self.backbone.patch_size, **dict(cfg["stage"].get("dpt") or {}))
        self.pca_batches = int(cfg["stage"].get("pca_batches", 8))
        self.horizons = [HORIZON_OF_VAL_SET[v] for v in cfg["data"]["val_sets"] if v in HORIZON_OF_VAL_SET]
        self.paper_rows = PaperRows(self.horizons, ROWS)
        self.rows: list[dict] = []

    # --- features ----------------------------------------------------------------------------------------
    def clip_features(self, frames: torch.Tensor):
        # frames: [B, T, 3, H, W] -> multi-layer features of every window [B*nw, T, hw, 4C] and the layout
        windows, layout = clip_windows(frames, self.window, self.stride)
        return self.forecaster.features(windows), layout

    def segment(self, feats: torch.Tensor, layout) -> torch.Tensor:
        # feats: [B*nw, hw, 4C] -> logits [B, K, H, W]
        return stitch(self.head(feats, self.forecaster.grid, self.window), layout)

    def on_train_start(self) -> None:
        if bool(self.forecaster.pca.fitted):  # resumed: the checkpoint carries the fitted PCA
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
        feature_loss = self.forecaster.loss(self.forecaster(context), target)
        labels = label_windows(batch["label"], self.window, self.stride)
        logits = self.head(target, self.forecaster.grid, self.window)
        if (labels != IGNORE_INDEX).any():
            head_loss = F.cross_entropy(logits, labels, ignore_index=IGNORE_INDEX)
        else:  # no label in this batch: a zero that still reaches the head
            head_loss = logits.sum() * 0.0
        loss = feature_loss + head_loss
        check_finite(loss, self)
        n = context.shape[0]
        self.log_dict({"train/feature_loss": feature_loss.detach(), "train/head_ce": head_loss.detach()}, batch_size=n)
        self.log("train/loss", loss, prog_bar=True, batch_size=n)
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
            self.paper_rows.update_segmentation(horizon, method, self.segment(f, layout).argmax(1), batch["label"])

    def on_validation_epoch_end(self):
        self.rows = self.paper_rows.compute(self, prog_bar_method="foresight")

    def configure_optimizers(self):
        o = self.cfg["stage"]["optim"]
        params = [*self.forecaster.parameters(), *self.head.parameters()]
        return paper_optimizer(self, params, o["lr"], o["weight_decay"], o["warmup"])
