"""Stage 2: prediction queries and the context fusion learn to forecast the next frame's L1 features.

Validation scores the paper's rows on the same samples in one pass: oracle (task queries on the true
target features), copy-last (on the last context frame) and DF³ (on the forecast; t+3 autoregressively),
all read out by one frozen stage-1 segmenter where the samples carry labels; and, labels or not, the feature-level
rows (cosine and the feature loss's terms of copy-last and DF³ against the true future features, per sample, for a
paired bootstrap of DF³ − copy-last). An action-conditioned forecaster (``model=df3_actions``) takes
the batch's ``actions`` (``data.actions=true``), one per forecast step, in training and validation alike.
"""

from __future__ import annotations

import time
from collections.abc import Mapping

import torch
import torch.nn.functional as F

from df3.actions.forecaster import is_conditioned
from df3.data.windows import clip_windows, stitch_windows
from df3.fusion.pixel_flow import clip_pixel_flow
from df3.lit.common import (
    ContextCache,
    FeatureCache,
    FrozenBackboneCheckpoint,
    PaperRows,
    StageModule,
    check_finite,
    frame_keys,
)
from df3.lit.readout import stitched

HORIZON_OF_VAL_SET = {"eval_short": "short", "eval_mid": "mid"}
METHODS = ("oracle", "copy_last", "df3")


def step_actions(name: str, actions: torch.Tensor | None, steps) -> dict:
    """The keyword a forecaster takes the forecast steps' actions by: {} for the paper's (``actions`` None), else
    ``{name: actions[:, steps]}`` (df3.actions.forecaster). actions: [B', T - 1 + K, A]."""
    return {} if actions is None else {name: actions[:, steps]}


def patch_cosine(pred: torch.Tensor, target: torch.Tensor, num_prefix: int) -> torch.Tensor:
    """Mean cosine similarity of patch tokens. pred, target: [B, N, C] -> [B]."""
    return F.cosine_similarity(pred[:, num_prefix:], target[:, num_prefix:], dim=-1).mean(-1)


class ForecastingModule(FrozenBackboneCheckpoint, StageModule):
    """Trains ``forecaster`` with the feature loss; validates feature cosine and the paper's mIoU rows.

    Args (built by df3.lit.build from their groups, or from ``stage.module``):
        forecaster: DF³ on the frozen backbone (model + fusion groups).
        loss: the feature loss (loss group); ``loss.supervise`` picks what is supervised.
        frozen_segmenter: the stage-1 segmenter (``stage.segmenter_ckpt``), frozen, reading out oracle, copy-last
            and DF³ alike; None (or a set without labels, such as ``data=video``): only the feature level is scored.
        window, stride: the windows the models run at over the data image.
        val_sets, num_targets, actions: the data group's validation loaders, target frames per training clip and
            whether clips carry the ego's actions.
        feature_cache: compute each frame's L1 features once (needs data.augment=false).
        context_cache: also compute each context frame's keys/values at every terminal block once (needs
            feature_cache and model.context_attention=frame, where they depend on that frame alone).
        optimizer, scheduler, config: ``StageModule``.
    """

    def __init__(self, forecaster, loss, frozen_segmenter, window, stride, val_sets, num_targets: int = 1,
                 actions: bool = False, feature_cache: bool = False, context_cache: bool = False,
                 frozen_readout=None, *, optimizer, scheduler, config: Mapping):
        super().__init__(optimizer, scheduler, config)
        self.window, self.stride = tuple(window), tuple(stride)
        self.forecaster, self.backbone, self.loss = forecaster, forecaster.backbone, loss
        if is_conditioned(self.forecaster) and not actions:
            raise ValueError("model=df3_actions forecasts from the ego's action of every step, read from the vehicle "
                             "files: set data.actions=true")
        self.segmenter, self.readout = frozen_segmenter, frozen_readout
        self.horizons = [HORIZON_OF_VAL_SET[v] for v in val_sets if v in HORIZON_OF_VAL_SET]
        self.paper_rows = PaperRows(self.horizons, METHODS, scored=self.segmenter is not None, per_sample=True,
                                    dense_tasks=() if frozen_readout is None else frozen_readout.tasks,
                                    depth_alignment=config["data"].get("depth_alignment"))
        if self.loss.lambda_task and self.segmenter is None:
            raise ValueError(f"loss.lambda_task={self.loss.lambda_task} reads the forecast through the stage-1 "
                             "segmenter: set stage.segmenter_ckpt")
        if getattr(forecaster, "pixel_flow", None) and (self.loss.supervise == "all" or is_conditioned(forecaster)):
            raise ValueError(f"model.pixel_flow={forecaster.pixel_flow!r} is the prior of the last context step: it "
                             f"trains with loss.supervise=last or rollout (got {self.loss.supervise!r}) and the "
                             "paper's forecaster (model=df3; the action-conditioned one has its own known flow)")
        if (self.loss.supervise == "rollout") != (num_targets > 1):
            raise ValueError(f"loss.supervise={self.loss.supervise!r} with data.num_targets={num_targets}: a rollout "
                             "trains on K > 1 target frames, the other modes on exactly one")
        self.cache = FeatureCache() if feature_cache else None
        if context_cache and not (feature_cache and forecaster.context_attention == "frame"):
            raise ValueError(f"stage.context_cache=true keeps each frame's keys/values by the frame's name: it needs "
                             f"stage.feature_cache=true (got {feature_cache}) and model.context_attention=frame (got "
                             f"{forecaster.context_attention!r}), where a frame's keys/values depend on it alone")
        self.context_cache = ContextCache() if context_cache else None
        self.rows: list[dict] = []
        self.features: dict | None = None  # PaperRows.compute_features of the last validation epoch
        self.dense_differences: list[dict] = []  # PaperRows.compute_dense of the last validation epoch
        self.readout_seconds = 0.0  # wall time the depth and normal read-out took in the last validation epoch

    def train(self, mode: bool = True):
        super().train(mode)
        for frozen in (self.segmenter, self.readout):
            if frozen is not None:
                frozen.eval()  # the read-outs are trained: their annealing and dropout stay off
        return self

    # --- features ----------------------------------------------------------------------------------------
    def encode_clip(self, batch: Mapping, field: str) -> tuple[torch.Tensor, object]:
        # batch[field]: [B, T, 3, H, W] -> L1 tokens [B*nw, T, N, C] and the window layout
        windows, layout = clip_windows(batch[field], self.window, self.stride)
        if self.cache is not None:
            ids = "context_frame_ids" if field == "frames" else "target_frame_ids"
            flat = self.cache.encode(self.backbone, windows.flatten(0, 1), frame_keys(batch, ids, layout.num_windows))
            return flat.unflatten(0, windows.shape[:2]), layout
        return self.backbone.encode_context(windows), layout

    def context_kv(self, batch: Mapping, context: torch.Tensor, num_windows: int) -> list | None:
        """The context frames' keys/values at every terminal block from ``stage.context_cache`` (per frame, per
        block: ``StreamingContext.kv``'s layout), or None without it. context: [B', T, N, C] from ``encode_clip``."""
        if self.context_cache is None:
            return None
        return self.context_cache.context_kv(self.forecaster, context,
                                             frame_keys(batch, "context_frame_ids", num_windows))

    def batch_actions(self, batch: Mapping, num_windows: int) -> torch.Tensor | None:
        """The batch's actions, one row per window like ``encode_clip``: [B', T - 1 + K, A] (step j: frame j to
        j + 1 of context + targets), or None for an observation-only forecaster (which ignores them)."""
        if not is_conditioned(self.forecaster):
            return None
        if "actions" not in batch:
            raise ValueError("model=df3_actions needs the ego's action of every forecast step, but the batch has no "
                             "'actions': set data.actions=true (the reader then reads vehicle_sequence/)")
        return batch["actions"].repeat_interleave(num_windows, 0)

    def pixel_flows(self, batch: Mapping, steps: int | None = None) -> dict:
        """``model.pixel_flow`` (df3's extension, df3.fusion.pixel_flow): the warp branch's prior from the last two
        context frames of every window, as the forecaster's keyword: {} without it, else ``{"known_flow": [B', hw,
        2]}`` (``steps`` None) or ``{"known_flows": [B', steps, hw, 2]}``, the same flow at every rollout step."""
        if not getattr(self.forecaster, "pixel_flow", None):
            return {}
        windows, _ = clip_windows(batch["frames"][:, -2:], self.window, self.stride)  # [B', 2, 3, h, w]
        flow = clip_pixel_flow(windows, self.backbone.patch_size, self.backbone.mean, self.backbone.std,
                               self.forecaster.pixel_flow)
        return {"known_flow": flow} if steps is None else {"known_flows": flow[:, None].expand(-1, steps, -1, -1)}

    def rollout_batch(self, batch: Mapping, context: torch.Tensor, num_windows: int) -> torch.Tensor:
        """The forecasts of every target step of ``batch`` from its encoded context [B', T, N, C], autoregressively,
        with the batch's actions when the forecaster is conditioned -> [B', K, N, C]."""
        steps = batch["target_frames"].shape[1]
        actions = self.batch_actions(batch, num_windows)
        return self.forecaster.rollout(context, steps, context_kv=self.context_kv(batch, context, num_windows),
                                       **step_actions("actions", actions, slice(-steps, None)),
                                       **self.pixel_flows(batch, steps))

    # --- training ----------------------------------------------------------------------------------------
    def training_step(self, batch, batch_idx):
        context, layout = self.encode_clip(batch, "frames")  # [B', T, N, C]
        target, _ = self.encode_clip(batch, "target_frames")  # [B', K, N, C]
        actions = self.batch_actions(batch, layout.num_windows)  # [B', T - 1 + K, A] or None
        kv = self.context_kv(batch, context, layout.num_windows)  # cached per-frame keys/values, or None
        T, K = context.shape[1], target.shape[1]
        if self.loss.supervise == "all":
            pred, true = self.forecaster.forward_all(torch.cat([context, target], 1), context_kv=kv,
                                                     **step_actions("actions", actions, slice(None, T)))
        elif self.loss.supervise == "rollout":
            pred = self.forecaster.rollout(context, K, context_kv=kv,
                                           **step_actions("actions", actions, slice(T - 1, None)),
                                           **self.pixel_flows(batch, K))
            true = target
        else:
            pred = self.forecaster(context, context_kv=kv, **step_actions("action", actions, T - 1),
                                   **self.pixel_flows(batch))
            true = target[:, 0]
        losses = self.loss(pred, true)
        if self.loss.lambda_task:
            losses["task"] = self.task_distillation(pred, true)
            losses["loss"] = losses["loss"] + self.loss.lambda_task * losses["task"]
        check_finite(losses["loss"], self)
        n = context.shape[0]
        self.log_dict({f"train/{k}": v for k, v in losses.items() if k != "loss"}, batch_size=n)
        self.log("train/loss", losses["loss"], prog_bar=True, batch_size=n)
        return losses["loss"]

    def task_distillation(self, pred: torch.Tensor, true: torch.Tensor) -> torch.Tensor:
        """The frozen segmenter's class distribution on the forecast vs on the true target (loss.lambda_task)."""
        # pred, true: [B, N, C] or [B, K, N, C]; scores at the mask resolution (a quarter of the window)
        pred, true = pred.reshape(-1, *pred.shape[-2:]), true.reshape(-1, *true.shape[-2:])
        size = (self.window[0] // 4, self.window[1] // 4)
        with torch.no_grad():
            teacher = self.segmenter.semantic_logits(true, size)
        return self.loss.task_distillation(self.segmenter.semantic_logits(pred, size), teacher)

    # --- validation: the paper's rows --------------------------------------------------------------------
    def validation_step(self, batch, batch_idx, dataloader_idx: int = 0):
        horizon = self.horizons[dataloader_idx]
        context, layout = self.encode_clip(batch, "frames")  # [B', T, N, C]
        target = self.encode_clip({**batch, "target_frames": batch["target_frames"][:, -1:],
                                   "target_frame_ids": batch["target_frame_ids"][:, -1:]}, "target_frames")[0][:, 0]
        forecast = self.rollout_batch(batch, context, layout.num_windows)[:, -1]  # the scored frame (t+1 or t+3)
        tokens = {"oracle": target, "copy_last": context[:, -1], "df3": forecast}
        npt = self.backbone.num_prefix_tokens
        bsz = batch["frames"].shape[0]
        for method in METHODS[1:]:
            self.paper_rows.update_cosine(horizon, method, patch_cosine(tokens[method], target, npt).mean(), bsz)
        self.paper_rows.update_samples(horizon, {m: self.sample_features(tokens[m], target, layout.num_windows)
                                                 for m in METHODS[1:]}, batch["has_label"])
        if not bool(batch["has_label"].any()):
            return  # no label in this batch to score a read-out against
        label = batch["label"]
        if self.readout is not None:
            missing = [t for t in self.readout.tasks if t not in batch]
            if missing:
                raise ValueError(f"stage.readout_ckpt reads {list(self.readout.tasks)}, but the batches carry no "
                                 f"{missing}: set data.targets={list(self.readout.tasks)} (docs/data.md, *Depth and "
                                 "normals*)")
            start = time.perf_counter()
            for method, t in tokens.items():  # scored at the label's size, as segmentation is
                outputs = stitched(self.readout(t), layout, tuple(label.shape[-2:]))
                for task in self.readout.tasks:
                    self.paper_rows.update_dense(horizon, method, task, outputs[task], batch[task])
            self.readout_seconds += time.perf_counter() - start
        if self.segmenter is None:
            return
        for method, t in tokens.items():
            # scored at the label's size
            logits = stitch_windows(self.segmenter.semantic_logits(t, self.window), layout)
            self.paper_rows.update_segmentation(horizon, method, logits, label)

    def sample_features(self, pred: torch.Tensor, target: torch.Tensor, num_windows: int) -> dict[str, torch.Tensor]:
        """Per sample: the patch cosine of ``pred`` to ``target`` (``feature_cos``) and the feature loss's terms
        (the loss group's own forward, one window at a time), each sample's windows averaged."""
        # pred, target: [B * nw, N, C] (batch-major windows) -> {key: [B]}
        terms = [self.loss(p[None], t[None]) for p, t in zip(pred, target)]
        values = {"feature_cos": patch_cosine(pred, target, self.backbone.num_prefix_tokens),
                  **{k: torch.stack([t[k] for t in terms]) for k in terms[0]}}
        return {k: v.detach().float().unflatten(0, (-1, num_windows)).mean(1) for k, v in values.items()}

    def on_validation_epoch_start(self):
        self.readout_seconds = 0.0

    def on_validation_epoch_end(self):
        self.rows = self.paper_rows.compute(self, prog_bar_method="df3")
        if self.readout is not None:
            start = time.perf_counter()
            self.paper_rows.compute_dense(self.rows)
            self.readout_seconds += time.perf_counter() - start  # the rows' scores and their bootstrap intervals
            self.dense_differences = self.paper_rows.dense_differences
            for row in self.rows:
                for k, v in row.items():
                    if k.startswith(tuple(f"{t}_" for t in self.readout.tasks)):
                        self.log(f"val/{row['horizon']}/{row['method']}/{k}", v)
        self.features = self.paper_rows.compute_features()

    def parameters_to_train(self):
        return self.forecaster.parameters()
